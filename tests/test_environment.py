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
@pytest.mark.parametrize("module", ["playwright.sync_api", "SimpleITK", "pyigtl", "hypothesis",
                                    "distributed", "pyarrow", "cma"])  # the last three: the design-study tests
def test_test_oracles_installed(module):
    __import__(module)


def test_a_plain_install_serves_live_updates():
    """Issue 14.7: the GUI's live updates need a WebSocket library at run time, not only in the
    test extras (a plain ``pip install`` answered 404 on /ws). The installed package's own
    requirements must name one that uvicorn uses."""
    from importlib.metadata import requires

    runtime = [r for r in (requires("ctbot") or []) if "extra ==" not in r]
    assert any(r.replace(" ", "").startswith(("websockets", "wsproto")) for r in runtime), runtime
