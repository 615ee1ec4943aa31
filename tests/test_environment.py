"""In CI every real peer the tests name must be there: a skipped browser or DICOM test is not a pass."""

import os
import shutil

import pytest

REAL_PEERS = {
    "chromium (GUI tests)": "/usr/bin/chromium",
    "dcmtk storescu (DICOM SCP tests)": "storescu",
    "dcmtk echoscu (DICOM SCP tests)": "echoscu",
    "dcmtk dcmdump (DICOM writer tests)": "dcmdump",
    "dicom3tools dciodvfy (DICOM writer tests)": "dciodvfy",
}


@pytest.mark.skipif(not os.environ.get("CI"), reason="only enforced in CI (CI=true)")
@pytest.mark.parametrize("what", sorted(REAL_PEERS))
def test_real_peer_installed(what):
    exe = REAL_PEERS[what]
    assert (os.path.exists(exe) if exe.startswith("/") else shutil.which(exe)), f"{what} is missing: `make test` must install it"


@pytest.mark.skipif(not os.environ.get("CI"), reason="only enforced in CI (CI=true)")
@pytest.mark.parametrize("module", ["playwright.sync_api", "SimpleITK", "pyigtl", "hypothesis"])
def test_test_oracles_installed(module):
    __import__(module)
