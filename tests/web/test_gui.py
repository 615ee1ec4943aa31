"""The GUI in real headless Chromium (Playwright driving /usr/bin/chromium), against real servers.

Open the case, see the registration overlay, pick an entry point and a target on the
images, plan, confirm, watch the simulated robot move, press the emergency stop.
Screenshots go to test-artifacts/ (gitignored).
"""

import math
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from .conftest import CHROMIUM, joint_decided

ARTIFACTS = Path(__file__).resolve().parents[2] / "test-artifacts"

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(not os.path.exists(CHROMIUM), reason="Debian chromium not installed"),
              pytest.mark.skipif(shutil.which("storescu") is None, reason="dcmtk not installed")]


def _scan_to_target(servers, seed=4):
    """A registration series long enough to hold both the entry and the target (so they can be clicked)."""
    from ctbot.cli.demo import SCAN, scene
    from ctbot.imaging.dicom_write import write_series
    from ctbot.imaging.simulate import simulate_series
    from ctbot.net.dicom_scp import send_files

    sc = scene(seed)
    entry, target = sc["entry"], sc["target"]
    spacing = 2.5
    half = max(abs(entry[2]), abs(target[2]), 5.0)
    n = 2 * int(math.ceil(half / spacing)) + 3  # centred on z = 0, where the fiducial is
    vol = simulate_series(sc["design"], sc["patient_T_fid"], n_slices=n, spacing_mm=spacing, seed=seed,
                          n_blobs=2, supersample=2, patient_T_slice=sc["patient_T_slice"], **SCAN)
    paths = write_series(vol, servers["files"] / "gui-series")
    assert all(s == 0 for s in send_files(paths, servers["dicom_host"], servers["dicom_port"]))
    _settled(servers)
    return vol, entry, target


def _settled(servers):
    """Wait until the active case's series has its joint registration decided (applied or
    not): a registration that changes after the operator ticked rightly voids the tick, and on
    a loaded machine the decision can come after the plan."""
    from ctbot.cli.demo import Api

    api = Api(servers["web"], servers["token"])
    joint_decided(api, api.wait(lambda: api("GET", "/api/status")["active_case"], "case"))


def _pick(page, vol, p_patient, which):
    """Scroll to the slice nearest to the point, click its pixel."""
    zs = [ct.patient_T_slice[2, 3] for ct, _ in vol]
    k = int(np.argmin([abs(z - p_patient[2]) for z in zs]))
    ct = vol[k][0]
    rc = ct.slice_to_rc(ct.patient_to_slice(np.asarray(p_patient)[None])[:, :2])[0]
    page.evaluate(f"window.ctbot.show({k})")
    page.wait_for_function(f"document.getElementById('slice').value == {k}")
    page.check(f"input[name=pick][value={which}]")
    x, y = page.evaluate(f"window.ctbot.rcToClient({rc[0]}, {rc[1]})")
    page.mouse.click(x, y)


def test_gui_register_plan_move_estop(servers, browser):
    ARTIFACTS.mkdir(exist_ok=True)
    vol, entry, target = _scan_to_target(servers)
    page = browser.new_page()
    errors = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(servers["gui"])
    # the registration arrives and is described in plain words, with the overlay drawn
    page.wait_for_function("document.getElementById('reg-status').textContent.includes('Robot registered')",
                           timeout=30000)
    page.wait_for_function("document.getElementById('phase').dataset.phase == 'planning'")
    page.wait_for_function("(() => { const p = document.getElementById('progress-text').textContent;"
                           " const m = p.match(/(\\d+)\\/(\\d+)/); return m && m[1] == m[2]; })()", timeout=30000)
    # the series' joint registration decided before the page opened (_settled): all slices' rods
    status = page.text_content("#reg-status")
    assert "Joint registration of the series" in status and "rods matched" in status, status
    reg = page.evaluate("window.ctbot.state.view.case.data.registration")
    page.evaluate(f"window.ctbot.show(window.ctbot.state.series.findIndex(i => i.sop_uid == '{reg['sop_instance_uid']}'))")
    page.wait_for_timeout(300)
    n_green = page.evaluate("""(() => { const c = document.getElementById('view'), d = c.getContext('2d')
        .getImageData(0, 0, c.width, c.height).data; let n = 0;
        for (let i = 0; i < d.length; i += 4) if (d[i] < 90 && d[i+1] > 220 && d[i+2] < 140) n++; return n; })()""")
    assert n_green > 100  # matched-rod circles (#39ff6a) are drawn
    page.screenshot(path=str(ARTIFACTS / "gui-registration.png"))
    # pick the entry and the target on the images, plan
    _pick(page, vol, entry, "entry")
    _pick(page, vol, target, "target")
    page.click("#plan-btn")
    page.wait_for_function("document.getElementById('plan-status').textContent.includes('Reachable')")
    assert "predicted error at target" in page.text_content("#plan-status")
    # the move needs the explicit confirmation
    assert page.is_disabled("#move-btn")
    assert "tick" in page.text_content("#move-blocked")
    page.wait_for_function("!document.getElementById('confirm-check').disabled")
    page.check("#confirm-check")
    try:
        page.wait_for_function("!document.getElementById('move-btn').disabled")
    except Exception as e:  # say why Move stayed disabled
        raise AssertionError(f"Move stayed disabled: {page.text_content('#move-blocked')!r}") from e
    page.screenshot(path=str(ARTIFACTS / "gui-plan.png"))
    page.click("#move-btn")
    page.wait_for_function("document.getElementById('robot-status').textContent.includes('MOVING')", timeout=10000)
    page.screenshot(path=str(ARTIFACTS / "gui-moving.png"))
    page.wait_for_function("document.getElementById('phase').dataset.phase == 'insertion'", timeout=30000)
    assert "needle depth" in page.text_content("#joints")
    # the emergency stop, always visible
    assert page.is_visible("#estop")
    page.click("#estop")
    page.wait_for_function("document.getElementById('phase').dataset.phase == 'emergency_stop'", timeout=10000)
    page.wait_for_function("document.getElementById('robot-status').textContent.includes('EMERGENCY STOP')")
    assert "robot answered: emergency stop" in page.text_content("#robot-status")
    assert page.is_enabled("#reset-btn") and page.is_disabled("#move-btn")
    page.wait_for_function("document.getElementById('history').textContent.includes('emergency_stop')")
    page.screenshot(path=str(ARTIFACTS / "gui-estop.png"))
    # only the operator releases the latched stop: Reset, back to where the stop came (nothing cleared)
    page.click("#reset-btn")
    page.wait_for_function("document.getElementById('phase').dataset.phase == 'insertion'", timeout=10000)
    page.wait_for_function("document.getElementById('history').textContent.includes('robot released')")
    page.wait_for_function("!window.ctbot.state.robot.estop_latched && window.ctbot.state.robot.state != 'latched'",
                           timeout=10000)
    assert page.is_hidden("#release-btn")
    assert errors == []


def test_gui_shows_the_control_scan_error(servers, browser):
    from ctbot.cli.demo import run_through

    res = run_through(servers, servers["files"], seed=5, n_slices=3, log=lambda *a: None)
    page = browser.new_page()
    page.goto(servers["gui"])
    page.wait_for_function(f"window.ctbot.state.view && window.ctbot.state.view.case.id == '{res['case_id']}'")
    page.wait_for_function("document.getElementById('phase').dataset.phase == 'done'")
    text = page.text_content("#control-status")
    assert text.startswith("Needle tip ") and f"{res['measured_tip_error_mm']:.2f} mm from the target" in text
    k = page.evaluate("window.ctbot.state.series.findIndex(i => i.role == 'control')")
    assert k >= 0
    page.evaluate(f"window.ctbot.show({k})")
    page.wait_for_function("document.getElementById('slice-info').textContent.includes('control')")
    page.wait_for_timeout(300)
    n_magenta = page.evaluate("""(() => { const c = document.getElementById('view'), d = c.getContext('2d')
        .getImageData(0, 0, c.width, c.height).data; let n = 0;
        for (let i = 0; i < d.length; i += 4) if (d[i] > 230 && d[i+1] < 30 && d[i+2] > 230) n++; return n; })()""")
    assert n_magenta > 20  # the measured needle tip (#ff00ff) is marked
    # the radiologist can click the tip too: the distance to the target is shown
    tip_rc = page.evaluate("window.ctbot.state.view.case.data.control.tip_rc")
    page.check("input[name=pick][value=tip]")
    x, y = page.evaluate(f"window.ctbot.rcToClient({tip_rc[0]}, {tip_rc[1]})")
    page.mouse.click(x, y)
    manual = page.text_content("#manual-tip")
    assert manual.startswith("Needle tip you clicked")
    d = float(manual.split(":")[1].split("mm")[0])
    assert abs(d - res["measured_tip_error_mm"]) < 0.6  # a click is within a pixel or so of the measured tip
    # window/level and zoom change what is drawn
    def centre_sum():
        return page.evaluate("""(() => { const c = document.getElementById('view'), d = c.getContext('2d')
            .getImageData(c.width / 2 - 50, c.height / 2 - 50, 100, 100).data; let s = 0;
            for (let i = 0; i < d.length; i += 4) s += d[i]; return s; })()""")
    before = centre_sum()
    page.select_option("#preset", "400,40")
    assert centre_sum() != before
    z0 = page.evaluate("window.ctbot.state.zoom")
    box = page.locator("#view").bounding_box()
    page.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
    page.keyboard.down("Control")
    page.mouse.wheel(0, -200)
    page.keyboard.up("Control")
    page.wait_for_function(f"window.ctbot.state.zoom > {z0}")
    page.screenshot(path=str(ARTIFACTS / "gui-control.png"))


def test_without_live_updates_the_window_says_so_and_polls(servers, browser):
    """Issue 14.7: with the WebSocket refused (a proxy, a plain install without a WebSocket
    library), the window says "live updates off", blocks motion with the reason, and still
    follows the case by polling: a registration scan sent meanwhile appears."""
    page = browser.new_page()
    page.route_web_socket("**/ws*", lambda ws: ws.close())  # every live-update socket refused
    page.goto(servers["gui"])
    page.wait_for_function("document.body.dataset.ws == 'closed'", timeout=15000)
    assert page.is_visible("#live-off") and "polling" in page.text_content("#live-off")
    count = ("(() => { let n = 0; for (const o of document.getElementById('case-select').options) {"
             " const m = o.textContent.match(/(\\d+) img/); if (m) n += +m[1]; } return n; })()")
    page.wait_for_timeout(2500)
    before = page.evaluate(count)
    _scan_to_target(servers, seed=9)  # the scanner sends a new study while the window has no live updates
    page.wait_for_function(f"{count} > {before}", timeout=30000)
    page.close()
