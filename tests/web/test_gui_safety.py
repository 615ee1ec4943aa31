"""The GUI's half of the safety chain, in real headless Chromium against real processes.

``ctbot serve`` and ``ctbot robot-sim`` run as child processes; the scanner's images are
simulated and sent by DICOM C-STORE; the page is driven as a radiologist would (clicks on
the images, the plan button, the confirmation tick, Move). Each test waits on what the
page shows or on the server's state, never on a fixed delay.

- a pick after planning makes Move impossible until planned again; the move then goes to
  the new target;
- two windows: a confirmation given in one is withdrawn (and shown why) when the other
  re-plans, and the server refuses it;
- a failed newer registration scan is shown (reason, its own slice and overlay) and
  blocks Move until the operator keeps the current registration;
- the robot link lost: the robot's state is unknown and Move disabled; the link back (the
  server reconnects by itself) is shown without a reload; the emergency stop still works.
"""

import math
import os
import shutil
import signal
import socket
from pathlib import Path

import numpy as np
import pytest

from .conftest import CHROMIUM, joint_decided, open_case_tab
from .conftest import js_text as _js_text

ARTIFACTS = Path(__file__).resolve().parents[2] / "test-artifacts"

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(not os.path.exists(CHROMIUM), reason="Debian chromium not installed"),
              pytest.mark.skipif(shutil.which("storescu") is None, reason="dcmtk not installed")]

GREEN = """(() => { const c = document.getElementById('view'), d = c.getContext('2d')
    .getImageData(0, 0, c.width, c.height).data; let n = 0;
    for (let i = 0; i < d.length; i += 4) if (d[i] < 90 && d[i+1] > 220 && d[i+2] < 140) n++; return n; })()"""

CONFIRM_FETCH = """async (t) => { const s = window.ctbot.state;
    const r = await fetch(`/api/cases/${s.caseId}/confirm`, {method: 'POST', headers: {'Authorization': 'Bearer ' + s.token,
      'Content-Type': 'application/json'}, body: JSON.stringify(t)});
    return [r.status, await r.json()]; }"""


# ---------------------------------------------------------------------- scanner, server, page


def _scan(info, seed, name, *, study_uid=None, dz=0.0, n_slices=None):
    """Simulate a registration series of scene ``seed`` and send it by C-STORE; returns (vol, scene).

    Default: enough slices (2.5 mm apart, centred on the fiducial) to hold the scene's entry
    and target. ``dz`` moves the whole series along the table (a slice far from the
    fiducial cannot be registered); ``study_uid`` puts it in an existing study, as a new series.
    """
    from pydicom.uid import generate_uid

    from ctbot.cli.demo import SCAN, scene
    from ctbot.imaging.dicom_write import write_series
    from ctbot.imaging.simulate import simulate_series
    from ctbot.net.dicom_scp import send_files

    sc = scene(seed)
    spacing = 2.5
    if n_slices is None:
        half = max(abs(sc["entry"][2]), abs(sc["target"][2]), 5.0)
        n_slices = 2 * int(math.ceil(half / spacing)) + 3
    P = np.array(sc["patient_T_slice"], float)
    P[2, 3] += dz
    vol = simulate_series(sc["design"], sc["patient_T_fid"], n_slices=n_slices, spacing_mm=spacing, seed=seed,
                          n_blobs=2, supersample=2, patient_T_slice=P, **SCAN)
    kw = {"study_uid": study_uid, "series_uid": generate_uid()} if study_uid else {}
    paths = write_series(vol, info["files"] / name, **kw)
    assert all(s == 0 for s in send_files(paths, info["dicom_host"], info["dicom_port"]))
    return vol, sc


def _registered_case(api, study_uid):
    """The case of a study, once every image is processed and the case is in planning."""
    cid = api.wait(lambda: next((c["id"] for c in api("GET", "/api/cases") if c.get("study_uid") == study_uid), None),
                   "the study's case", timeout=30)
    api.wait(lambda: (lambda v: v["case"]["phase"] == "planning" and v["n_registered"] == v["n_instances"])(
        api("GET", f"/api/cases/{cid}")), "the registration", timeout=30)
    joint_decided(api, cid)
    return cid


def _open(browser, info, case_id):
    return open_case_tab(browser, info, case_id, registered=True)


def _slice_rc(vol, p):
    """(index of the slice nearest to patient point p, its (row, col) there)."""
    zs = [ct.patient_T_slice[2, 3] for ct, _ in vol]
    k = int(np.argmin([abs(z - p[2]) for z in zs]))
    ct = vol[k][0]
    return k, ct.slice_to_rc(ct.patient_to_slice(np.asarray(p, float)[None])[:, :2])[0]


def _click(page, k, rc, which):
    """Show slice k, choose what the click picks, click pixel (row, col)."""
    page.evaluate(f"window.ctbot.show({k})")
    page.wait_for_function(f"document.getElementById('slice').value == {k} && window.ctbot.state.frame == 0 "
                           f"&& window.ctbot.state.idx == {k}")
    page.check(f"input[name=pick][value={which}]")
    x, y = page.evaluate(f"window.ctbot.rcToClient({rc[0]}, {rc[1]})")
    page.mouse.click(x, y)
    return page.evaluate(f"window.ctbot.state.picks.{which}.patient")


def _plan(page):
    """Press "Plan trajectory"; wait until the window draws the server's new plan, reachable. Returns it."""
    old = page.evaluate("window.ctbot.state.plan && window.ctbot.state.plan.digest")
    page.click("#plan-btn")
    page.wait_for_function("(old) => { const s = window.ctbot.state; return s.plan && s.plan.digest != old "
                           "&& s.view.motion.digest == s.plan.digest && s.drawn.mode == 'plan' "
                           "&& s.drawn.digest == s.plan.digest; }", arg=old)
    page.wait_for_function(f"{_js_text('plan-status')}.startsWith('Reachable')")
    return page.evaluate("window.ctbot.state.plan")


def _tick(page):
    """Tick "I have checked the plan" once it can be; wait for Move to be enabled."""
    page.wait_for_function("!document.getElementById('confirm-check').disabled")
    page.check("#confirm-check")
    page.wait_for_function("!document.getElementById('move-btn').disabled", timeout=10000)


def _move_disabled_because(page, words, timeout=10000):
    page.wait_for_function(f"document.getElementById('move-btn').disabled && "
                           f"{_js_text('move-blocked')}.includes({words!r})", timeout=timeout)


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# ---------------------------------------------------------------------- tests


def test_a_pick_after_planning_blocks_move_until_planned_again(servers, browser):
    from ctbot.cli.demo import Api

    api = Api(servers["web"], servers["token"])
    vol, sc = _scan(servers, 6, "pick-series")
    cid = _registered_case(api, vol[0][0].study_uid)
    page = _open(browser, servers, cid)
    ke, rce = _slice_rc(vol, sc["entry"])
    kt, rct = _slice_rc(vol, sc["target"])
    _click(page, ke, rce, "entry")
    old_target = np.array(_click(page, kt, rct, "target"))
    plan1 = _plan(page)
    assert "predicted error at target" in page.text_content("#plan-status")
    assert page.get_attribute("#plan-status", "class").split()[-1] == "good"
    _tick(page)
    # a new target clicked after planning: drawn as not planned, Move impossible, the tick gone
    new_target = np.array(_click(page, kt, rct + np.array([0.0, 12.0]), "target"))  # 6 mm to the side
    assert np.linalg.norm(new_target - old_target) > 5.0
    assert page.is_disabled("#move-btn")
    assert not page.is_checked("#confirm-check") and page.is_disabled("#confirm-check")
    assert "not planned" in page.text_content("#plan-status")
    assert "not planned" in page.text_content("#target-txt")
    assert "not planned" in page.text_content("#move-blocked")
    drawn = page.evaluate("window.ctbot.state.drawn")
    assert drawn["mode"] == "unplanned" and drawn["digest"] is None
    np.testing.assert_allclose(drawn["target"], new_target)
    page.screenshot(path=str(ARTIFACTS / "gui-safety-unplanned.png"))
    # the server was told: every confirmation of the case is void (POST /draft)
    api.wait(lambda: any(e["kind"] == "confirmations_void" and "not planned" in e["payload"]["reason"]
                         for e in api("GET", f"/api/cases/{cid}/events")), "the draft", timeout=10)
    page.wait_for_function(f"{_js_text('history')}.includes('confirmations void')")
    page.wait_for_function("(() => { const s = window.ctbot.state; return s.voidEpoch > 0 "
                           "&& s.view.motion.epoch >= s.voidEpoch; })()")  # the view reloaded after the void
    assert page.is_disabled("#move-btn") and page.is_disabled("#confirm-check")  # still
    # plan again: the new target is the plan; tick; move
    plan2 = _plan(page)
    assert plan2["digest"] != plan1["digest"]
    np.testing.assert_allclose(plan2["target_patient"], new_target, atol=1e-3)
    assert page.is_disabled("#move-btn") and not page.is_checked("#confirm-check")
    _tick(page)
    assert page.evaluate("window.ctbot.state.tick.digest") == plan2["digest"]
    page.click("#move-btn")
    page.wait_for_function("document.getElementById('phase').dataset.phase == 'insertion'", timeout=30000)
    evs = api("GET", f"/api/cases/{cid}/events")
    confirms = [e["payload"] for e in evs if e["kind"] == "transition" and e["payload"].get("event") == "confirm_move"]
    assert [c["digest"] for c in confirms] == [plan2["digest"]]
    targeting = [e["payload"] for e in evs if e["kind"] == "command_sent" and e["payload"]["command"] == "TARGETING"]
    assert len(targeting) == 1 and targeting[0]["plan_id"] == plan2["plan_id"]
    np.testing.assert_allclose(np.asarray(targeting[0]["patient_T_target"])[:3, 3], new_target, atol=1e-3)
    # where the robot is: its needle axis passes through the new target, not the old one
    T = np.asarray(api("GET", f"/api/cases/{cid}")["case"]["data"]["position"]["patient_T_guide"], float)

    def off_axis(p):
        v = np.asarray(p) - T[:3, 3]
        return float(np.linalg.norm(v - v.dot(T[:3, 2]) * T[:3, 2]))

    assert off_axis(new_target) < 0.5 < 3.0 < off_axis(old_target)
    assert page.errors == []
    page.close()


def test_two_windows_a_replan_in_one_withdraws_the_confirmation_in_the_other(servers, browser):
    from ctbot.cli.demo import Api

    api = Api(servers["web"], servers["token"])
    vol, sc = _scan(servers, 8, "two-tabs-series")
    cid = _registered_case(api, vol[0][0].study_uid)
    a = _open(browser, servers, cid)
    ke, rce = _slice_rc(vol, sc["entry"])
    kt, rct = _slice_rc(vol, sc["target"])
    _click(a, ke, rce, "entry")
    _click(a, kt, rct, "target")
    plan1 = _plan(a)
    # window B shows the same plan; the operator there checks it and ticks
    b = _open(browser, servers, cid)
    b.wait_for_function(f"window.ctbot.state.plan && window.ctbot.state.plan.digest == '{plan1['digest']}' "
                        f"&& window.ctbot.state.drawn.mode == 'plan'")
    _tick(b)
    tick_b = b.evaluate("window.ctbot.state.tick")
    assert tick_b["digest"] == plan1["digest"]
    # window A re-plans to another target
    _click(a, kt, rct + np.array([-10.0, 6.0]), "target")
    plan2 = _plan(a)
    assert plan2["digest"] != plan1["digest"]
    # B: unticked within seconds, says why, and shows the new plan (Move disabled until B ticks again)
    b.wait_for_function("!document.getElementById('confirm-check').checked && !window.ctbot.state.tick", timeout=5000)
    b.wait_for_function(f"{_js_text('confirm-note')}.includes('Confirmation withdrawn: ')", timeout=5000)
    b.wait_for_function(f"{_js_text('confirm-note')}.includes('a new plan')", timeout=5000)
    note = b.text_content("#confirm-note")
    assert plan2["plan_id"] in note
    b.wait_for_function(f"window.ctbot.state.drawn.mode == 'plan' && window.ctbot.state.drawn.digest == '{plan2['digest']}'")
    assert b.is_disabled("#move-btn")
    assert "tick" in b.text_content("#move-blocked")
    b.screenshot(path=str(ARTIFACTS / "gui-safety-withdrawn.png"))
    # B's old confirmation, sent anyway, is refused: nothing moves
    status, body = b.evaluate(CONFIRM_FETCH, tick_b)
    assert status == 409, body
    assert "plan changed" in body["error"]
    # ... and so is the old plan's digest at the current epoch (the plan B never saw confirmed)
    epoch = api("GET", f"/api/cases/{cid}")["motion"]["epoch"]
    status, body = b.evaluate(CONFIRM_FETCH, {"digest": plan1["digest"], "epoch": epoch})
    assert status == 409, body
    assert api("GET", f"/api/cases/{cid}")["case"]["phase"] == "planning"
    assert not [e for e in api("GET", f"/api/cases/{cid}/events") if e["kind"] == "command_sent"]
    # A picks a new target without planning: B cannot move to the plan A's screen calls dead (tick again or not)
    _click(a, kt, rct + np.array([8.0, -4.0]), "target")
    b.wait_for_function(f"{_js_text('move-blocked')}.includes('being changed in a window')", timeout=5000)
    assert b.is_disabled("#move-btn")
    b.wait_for_function("!document.getElementById('discard-picks').hidden")
    # B keeps the current plan (the other window's picks are discarded): B may tick and move again
    b.click("#discard-picks")
    b.wait_for_function(f"!{_js_text('move-blocked')}.includes('being changed in a window')", timeout=5000)
    # ... and A's unplanned picks are gone too: no window says the plan that may now run is dead
    a.wait_for_function("window.ctbot.state.drawn.mode == 'plan'", timeout=5000)
    assert "discarded in another window" in a.text_content("#plan-msg")
    assert "not planned" not in a.text_content("#target-txt")
    _tick(b)
    assert a.errors == [] and b.errors == []
    a.close()
    b.close()


def test_a_failed_newer_registration_blocks_move_until_kept(servers, browser):
    from ctbot.cli.demo import Api

    api = Api(servers["web"], servers["token"])
    vol, sc = _scan(servers, 9, "keep-series")
    study = vol[0][0].study_uid
    cid = _registered_case(api, study)
    page = _open(browser, servers, cid)
    ke, rce = _slice_rc(vol, sc["entry"])
    kt, rct = _slice_rc(vol, sc["target"])
    _click(page, ke, rce, "entry")
    _click(page, kt, rct, "target")
    plan = _plan(page)
    _tick(page)
    reg_uid = page.evaluate("window.ctbot.state.view.case.data.registration.sop_instance_uid")
    # a newer registration scan of the same study, 80 mm down the table: the fiducial is not in it
    failed, _ = _scan(servers, 19, "keep-failed-series", study_uid=study, dz=80.0, n_slices=1)
    bad_uid = failed[0][0].instance_uid
    page.wait_for_function("!document.getElementById('reg-alert').hidden", timeout=20000)
    alert = api("GET", f"/api/cases/{cid}")["case"]["data"]["registration_alert"]
    assert alert["sop_instance_uid"] == bad_uid and "fiducial" in alert["reason"]
    text = page.text_content("#reg-alert")
    assert "NEWER REGISTRATION SCAN FAILED" in text and alert["reason"] in text and "new registration scan" in text
    assert page.get_attribute("#reg-alert", "class").split()[-1] == "bad"
    # the tick is withdrawn, Move blocked, with the reason in the list
    page.wait_for_function("!document.getElementById('confirm-check').checked")
    page.wait_for_function(f"{_js_text('confirm-note')}.includes('a newer registration scan failed')")
    _move_disabled_because(page, "a newer registration scan failed")
    assert "Reachable, but a newer registration scan failed" in page.text_content("#plan-status")
    # the viewer shows the failed slice, with its own overlay (no rods of the old registration) and its reason
    page.wait_for_function(f"window.ctbot.state.series[window.ctbot.state.idx].sop_uid == '{bad_uid}' "
                           f"&& {_js_text('slice-info')}.includes({alert['reason']!r})")
    assert "failed: " in page.text_content("#slice-info")
    assert page.evaluate(GREEN) == 0
    page.screenshot(path=str(ARTIFACTS / "gui-safety-registration-alert.png"))
    # the old registration's slice still shows its green rods
    page.evaluate(f"window.ctbot.show(window.ctbot.state.series.findIndex(i => i.sop_uid == '{reg_uid}'))")
    page.wait_for_function(f"window.ctbot.state.series[window.ctbot.state.idx].sop_uid == '{reg_uid}' "
                           f"&& {_js_text('slice-info')}.includes(' ok (')")
    assert page.evaluate(GREEN) > 100
    # ticking does not help while the alert is pending
    if page.is_enabled("#confirm-check"):
        page.check("#confirm-check")
        assert page.is_disabled("#move-btn")
    # the operator keeps the current registration: the alert goes; after re-ticking, Move can be confirmed
    page.click("#keep-reg-btn")
    page.wait_for_function("document.getElementById('reg-alert').hidden")
    page.wait_for_function(f"!{_js_text('move-blocked')}.includes('newer registration')")
    page.wait_for_function("!document.getElementById('confirm-check').checked")  # the keep voided every confirmation
    assert api("GET", f"/api/cases/{cid}")["case"]["data"]["plan"]["digest"] == plan["digest"]
    _tick(page)
    page.click("#move-btn")
    page.wait_for_function("['positioning', 'insertion'].includes(document.getElementById('phase').dataset.phase)",
                           timeout=10000)
    assert page.text_content("#move-msg") == ""
    assert page.errors == []
    page.close()


def test_robot_link_lost_and_back(browser, tmp_path):
    from ctbot.cli.demo import Api
    from ctbot.cli.procs import ChildGroup

    port = _free_port()
    token = "safety-test-token-" + os.urandom(8).hex()
    sim_args, sim_ready = ["robot-sim", "--port", str(port)], r"listening on ([\d.]+):(\d+)"
    with ChildGroup() as kids:
        sim = kids.start(sim_args, sim_ready)
        srv = kids.start(["serve", "--store", str(tmp_path / "store"), "--port", "0", "--dicom-port", "0",
                          "--robot", f"127.0.0.1:{port}"], r"ready web=([\d.]+:\d+) dicom=([\d.]+):(\d+)",
                         env={**os.environ, "CTBOT_TOKEN": token})
        info = {"web": f"http://{srv.match.group(1)}", "dicom_host": srv.match.group(2),
                "dicom_port": int(srv.match.group(3)), "token": token, "files": tmp_path,
                "gui": f"http://{srv.match.group(1)}/#token={token}"}
        api = Api(info["web"], token)
        vol, sc = _scan(info, 12, "link-series")
        cid = _registered_case(api, vol[0][0].study_uid)
        page = _open(browser, info, cid)
        page.wait_for_function(f"{_js_text('link')} == 'robot connected'", timeout=10000)
        ke, rce = _slice_rc(vol, sc["entry"])
        kt, rct = _slice_rc(vol, sc["target"])
        _click(page, ke, rce, "entry")
        _click(page, kt, rct, "target")
        _plan(page)
        assert page.get_attribute("#plan-status", "class").split()[-1] == "good"
        _tick(page)
        page.evaluate("window.__not_reloaded = true")

        # the robot controller dies
        sim.popen.send_signal(signal.SIGKILL)
        sim.popen.wait(10)
        page.wait_for_function("document.body.dataset.robot == 'lost'", timeout=10000)
        page.wait_for_function(f"{_js_text('robot-status')}.includes('UNKNOWN')")
        shown = page.text_content("#robot-status")
        assert "reconnects by itself" in shown and "idle" not in shown, shown
        assert page.evaluate("window.ctbot.state.robot.state") == "unknown", page.evaluate("window.ctbot.state.robot")
        page.wait_for_function(f"/attempt [1-9]/.test({_js_text('link')})", timeout=10000)  # the retries, counted
        page.wait_for_function("!document.getElementById('confirm-check').checked")
        page.wait_for_function(f"{_js_text('confirm-note')}.includes('robot link was lost')")
        _move_disabled_because(page, "robot link is down")
        page.wait_for_function(f"{_js_text('plan-status')}.startsWith('Reachable, but the robot link is down')")
        assert page.get_attribute("#plan-status", "class").split()[-1] == "warn", page.text_content("#plan-status")
        assert page.text_content("#joints") == "", page.text_content("#joints")
        assert page.is_disabled("#confirm-check") or page.is_disabled("#move-btn")
        page.screenshot(path=str(ARTIFACTS / "gui-safety-link-lost.png"))

        # it comes back on the same port: the server reconnects by itself, the window shows it as it is
        sim = kids.start(sim_args, sim_ready)
        page.wait_for_function("document.body.dataset.robot == 'connected'", timeout=20000)
        page.wait_for_function(f"{_js_text('link')} == 'robot connected'")
        page.wait_for_function(f"{_js_text('plan-status')}.startsWith('Reachable.')", timeout=10000)
        assert page.get_attribute("#plan-status", "class").split()[-1] == "good"
        assert page.evaluate("window.__not_reloaded") is True
        _tick(page)  # Move can be confirmed again

        # lost again: the emergency stop still works (and says the robot did not answer)
        sim.stop()
        page.wait_for_function("document.body.dataset.robot == 'lost'", timeout=10000)
        _move_disabled_because(page, "robot link is down")
        page.click("#estop")
        page.wait_for_function("document.getElementById('phase').dataset.phase == 'emergency_stop'", timeout=10000)
        page.wait_for_function(f"{_js_text('robot-status')}.includes('EMERGENCY STOP')")
        page.wait_for_function(f"{_js_text('robot-status')}.includes('NOT ACKNOWLEDGED') "
                               f"&& {_js_text('robot-status')}.includes('robot link is lost')")
        robot = api("GET", f"/api/cases/{cid}")["robot"]
        assert robot["estop_unacknowledged"] is True, robot
        assert page.evaluate("window.__not_reloaded") is True
        assert page.errors == []
        page.close()


@pytest.mark.parametrize("size", [(1400, 900), (900, 600), (500, 400)])
def test_the_emergency_stop_stays_whole_on_screen_in_a_narrow_window(servers, browser, size):
    """A long case title must never push the emergency stop off the screen (found at 900 x 600 and 500 x 400)."""
    page = browser.new_page()
    page.set_viewport_size({"width": size[0], "height": size[1]})
    try:
        page.goto(servers["gui"])
        page.wait_for_function("window.ctbot && document.body.dataset.ws == 'open'")
        page.evaluate("document.getElementById('case-title').textContent = 'study ' + '1.2.840.113619.2.55.3.'.repeat(6)")
        for scroll in ((0, 0), (10000, 0), (10000, 10000)):  # however the page is scrolled
            page.evaluate(f"window.scrollTo({scroll[0]}, {scroll[1]})")
            box = page.evaluate("(() => { const r = document.getElementById('estop').getBoundingClientRect(); "
                                "return {x: r.x, y: r.y, width: r.width, height: r.height}; })()")
            assert box["x"] >= 0 and box["y"] >= 0, (size, scroll, box)
            assert box["x"] + box["width"] <= size[0] and box["y"] + box["height"] <= size[1], (size, scroll, box)
            assert page.evaluate("document.elementFromPoint(%f, %f).id" % (box["x"] + box["width"] / 2,
                                                                           box["y"] + box["height"] / 2)) == "estop"
        assert page.locator("#estop").is_enabled()
    finally:
        page.close()
