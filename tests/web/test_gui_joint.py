"""The joint registration of a series in the GUI (real Chromium, real servers, dcmtk's storescu).

The series is registered jointly once complete and the window says so; when the operator
has already planned, the joint registration is offered, not imposed, and taking it voids
the plan in the window.
"""

import os
import shutil

import pytest

from .conftest import CHROMIUM, js_text, open_case_tab

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(not os.path.exists(CHROMIUM), reason="Debian chromium not installed"),
              pytest.mark.skipif(shutil.which("storescu") is None, reason="dcmtk not installed")]

QUIET_S = 6.0  # time to plan before the series counts as complete


@pytest.fixture(scope="module")
def slow_series_servers(tmp_path_factory):
    from ctbot.cli.demo import start_servers

    d = tmp_path_factory.mktemp("srv-joint")
    sim, srv, info = start_servers(d / "store", port=0, serve_args=("--series-quiet-s", str(QUIET_S)))
    info["files"] = d
    yield info
    srv.stop()
    sim.stop()


def _series(info, seed):
    from ctbot.cli.demo import SCAN, scene
    from ctbot.imaging.dicom_write import write_series
    from ctbot.imaging.simulate import simulate_series
    from ctbot.net.dicom_scp import send_files

    sc = scene(seed)
    vol = simulate_series(sc["design"], sc["patient_T_fid"], n_slices=3, spacing_mm=2.0, seed=seed, supersample=2,
                          patient_T_slice=sc["patient_T_slice"], **SCAN)
    paths = write_series(vol, info["files"] / f"series{seed}")
    assert all(s == 0 for s in send_files(paths, info["dicom_host"], info["dicom_port"]))
    return sc


def test_the_joint_registration_is_offered_to_a_planning_operator_and_taken_in_the_gui(slow_series_servers, browser):
    from ctbot.cli.demo import Api

    info = slow_series_servers
    api = Api(info["web"], info["token"])
    sc = _series(info, seed=4)
    cid = api.wait(lambda: next((c["id"] for c in api("GET", "/api/cases")
                                 if (c["data"].get("registration") or {}).get("status") == "ok"), None),
                   "a registered case")
    page = open_case_tab(browser, info, cid, registered=True)
    assert "Joint registration" not in page.text_content("#reg-status")  # one slice's, for now
    # the operator plans on it before the series counts as complete
    plan = api("POST", f"/api/cases/{cid}/plan", {"entry": {"patient": sc["entry"].tolist()},
                                                    "target": {"patient": sc["target"].tolist()}})
    assert plan["status"] == "ok"
    page.wait_for_function(f"{js_text('plan-status')}.includes('Reachable')")
    # the joint registration arrives: offered in the window, the plan kept
    page.wait_for_function("!document.getElementById('reg-offer').hidden", timeout=60000)
    text = page.text_content("#reg-offer-text")
    assert "registered jointly (3 slices" in text and "stays valid" in text
    assert "Reachable" in page.text_content("#plan-status")
    page.click("#use-offer-btn")
    page.wait_for_function(f"{js_text('reg-status')}.includes('Joint registration of the series: 3 of 3 slices used')")
    page.wait_for_function("document.getElementById('reg-offer').hidden")
    case = api("GET", f"/api/cases/{cid}")
    assert case["case"]["data"]["plan"] is None and case["case"]["data"]["registration"]["joint"]["n_slices"] == 3
    assert page.errors == []
    page.close()
