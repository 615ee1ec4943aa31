"""The safety chain in the navigator: registration alerts, link loss and reconnection, one workflow authority.

Real DICOM files, a real store, the real robot simulator as a process (killed and started
again on the same port for the link tests).
"""

import socket
import time

import pytest

from ctbot.cli.procs import ChildProcess
from ctbot.errors import InputError, RobotFault, StateError
from ctbot.workflow.machine import MAX_RETRIES, retry_on_conflict
from ctbot.workflow.navigator import Navigator
from ctbot.workflow.store import CaseStore, ConflictError


def _wait(cond, timeout=15.0, what="condition"):
    end = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < end, f"timed out waiting for {what}"
        time.sleep(0.02)


def _free_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def test_a_failed_newer_registration_blocks_motion_until_the_operator_has_seen_it(tmp_path, wf):
    with wf.registered(tmp_path) as r:
        nav, store, first, cid = r.nav, r.store, r.first, r.cid
        plan = nav.plan(cid, *wf.plan_points(r.sc)[:2])
        e0 = nav.confirm_epoch(cid)
        # a newer scan of the same study, 150 mm away from the fiducial: no rods, registration fails
        _, far = wf.series(tmp_path, 4, n=1, name="far", offset_mm=150.0)
        bad = wf.receive(nav, far[0], study_uid=first["study_uid"])
        assert nav.wait_idle(30)
        case = store.case(cid)
        alert = case["data"]["registration_alert"]
        assert alert["sop_instance_uid"] == bad["sop_uid"] and alert["reason"]
        assert case["data"]["registration"]["sop_instance_uid"] == first["sop_uid"]  # the pose is kept...
        assert case["data"]["plan"]["digest"] == plan["digest"]  # ... and the plan, but:
        view = nav.case_view(cid)["motion"]
        assert view["epoch"] > e0 and any(alert["reason"] in b for b in view["blocked"])
        with pytest.raises(StateError, match="before a change"):
            nav.confirm_move(cid, plan["digest"], e0)
        ev = [e for e in store.events(cid) if e["kind"] == "transition" and e["payload"]["event"] == "registration_failed"]
        assert len(ev) == 1 and ev[0]["payload"]["reason"] == alert["reason"]
        # the operator must name the alert they saw
        with pytest.raises(StateError, match="not 1.2.3"):
            nav.keep_registration(cid, "1.2.3")
        nav.keep_registration(cid, bad["sop_uid"])
        view = nav.case_view(cid)["motion"]
        assert not any("registration scan failed" in b for b in view["blocked"])
        assert view["blocked"] == ["no robot is configured on this server (ctbot serve --robot HOST:PORT)"]
        with pytest.raises(StateError, match="no registration alert"):
            nav.keep_registration(cid, bad["sop_uid"])


def test_failed_slices_of_the_registrations_own_series_raise_no_alert(tmp_path, wf):
    with wf.registered(tmp_path) as r:
        _, far = wf.series(tmp_path, 4, n=1, name="far", offset_mm=150.0)
        wf.receive(r.nav, far[0], study_uid=r.first["study_uid"], series_uid=r.first["series_uid"])
        assert r.nav.wait_idle(30)
        assert not r.store.case(r.cid)["data"].get("registration_alert")


def test_link_loss_voids_confirmations_state_unknown_and_reconnects_with_backoff(tmp_path, wf):
    port = _free_port()
    args = ["robot-sim", "--port", str(port)]
    sim = ChildProcess(args, r"listening on ([\d.]+):(\d+)")

    async def connect():
        from ctbot.net.robot_client import RobotClient

        return await RobotClient.connect("127.0.0.1", port, connect_timeout_s=1.0)

    store = CaseStore(tmp_path / "st")
    sc, good = wf.series(tmp_path, 3, n=1)
    nav = Navigator(store, sc["design"], robot_connect=connect, robot_backoff_s=(0.1, 0.8)).start()
    try:
        cid = wf.receive(nav, good[0])["case_id"]
        assert nav.wait_idle(30) and nav.robot.wait_connected(10)
        plan = nav.plan(cid, *wf.plan_points(sc)[:2])
        e0 = nav.confirm_epoch(cid)
        _wait(lambda: nav.robot_status()["state"] in ("idle", "not started"), what="a known robot state")
        sim.stop()  # the robot goes away
        _wait(lambda: nav.confirm_epoch(cid) > e0, what="the link loss to void the confirmations")
        st = nav.robot_status()
        assert not st["connected"] and st["state"] == "unknown" and st["moving"] is None
        assert not st["position_is_current"] and st["joints"] is None and st["patient_T_guide"] is None
        voids = [e["payload"]["reason"] for e in store.events(cid) if e["kind"] == "confirmations_void"]
        assert any("robot link was lost" in r for r in voids)
        with pytest.raises(RobotFault, match="the robot link is down"):
            nav.confirm_move(cid, plan["digest"], nav.confirm_epoch(cid))
        _wait(lambda: nav.robot.attempts >= 2, what="reconnection attempts")
        sim = ChildProcess(args, r"listening on ([\d.]+):(\d+)")  # the robot is back: no operator action needed
        assert nav.robot.wait_connected(10)
        _wait(lambda: nav.robot_status()["state"] != "unknown", what="the robot's state")
        out = nav.confirm_move(cid, plan["digest"], nav.confirm_epoch(cid)).result(60)
        assert out["ok"], out
        assert store.case(cid)["phase"] == "insertion"
    finally:
        nav.close()
        store.close()
        sim.stop()


def test_the_store_refuses_an_unknown_phase_and_a_retry_that_gives_up_raises(tmp_path):
    store = CaseStore(tmp_path / "st")
    try:
        c = store.create_case()
        with pytest.raises(InputError, match="unknown phase 'planing'"):
            store.update_case(c["id"], expected_version=None, phase="planing")
        with pytest.raises(InputError, match="unknown phase"):
            store.create_case(phase="moving")
        assert store.case(c["id"])["phase"] == "setup"
        calls = []

        def always_stale():
            calls.append(1)
            raise ConflictError("stale")

        with pytest.raises(ConflictError, match=f"changed {MAX_RETRIES} times"):
            retry_on_conflict(always_stale, "test change")
        assert len(calls) == MAX_RETRIES
    finally:
        store.close()


def test_no_confirmation_survives_a_restart(tmp_path, wf):
    store = CaseStore(tmp_path / "st")
    sc, good = wf.series(tmp_path, 3, n=1)
    nav = Navigator(store, sc["design"]).start()
    cid = wf.receive(nav, good[0])["case_id"]
    assert nav.wait_idle(30)
    plan = nav.plan(cid, *wf.plan_points(sc)[:2])
    epoch = nav.confirm_epoch(cid)
    nav.close()
    time.sleep(0.01)  # the epoch base is the start time in ms
    nav2 = Navigator(store, sc["design"]).start()
    try:
        assert store.case(cid)["data"]["plan"]["digest"] == plan["digest"]  # the plan is kept...
        with pytest.raises(StateError, match="before a change"):  # ... a confirmation given before is not
            nav2.confirm_move(cid, plan["digest"], epoch)
    finally:
        nav2.close()
        store.close()


def test_a_plan_made_for_another_robot_geometry_cannot_be_confirmed(tmp_path, wf):
    import json
    from importlib import resources

    from ctbot.robot.geometry import geometry_from_dict

    store = CaseStore(tmp_path / "st")
    sc, good = wf.series(tmp_path, 3, n=1)
    nav = Navigator(store, sc["design"]).start()
    cid = wf.receive(nav, good[0])["case_id"]
    assert nav.wait_idle(30)
    plan = nav.plan(cid, *wf.plan_points(sc)[:2])
    assert not any("no longer matches" in b for b in nav.case_view(cid)["motion"]["blocked"])
    nav.close()
    # the server restarts with another geometry file (a recalibrated robot: a tighter tolerance)
    data = json.loads(resources.files("ctbot.robot").joinpath("ctbot-5dof.json").read_text())
    data["target_tolerance"] = {"position_mm": 0.3, "angle_deg": 0.3}
    nav2 = Navigator(store, sc["design"], geometry=geometry_from_dict(data, "recalibrated")).start()
    try:
        view = nav2.case_view(cid)["motion"]
        assert view["digest"] == plan["digest"]
        assert any("no longer matches the current registration, fiducial mounting or robot geometry" in b
                   for b in view["blocked"])
        with pytest.raises(StateError, match="no longer matches"):
            nav2.confirm_move(cid, plan["digest"], view["epoch"])
    finally:
        nav2.close()
        store.close()


def test_unplanned_picks_in_one_window_block_motion_in_every_window(tmp_path, wf):
    """A window that changed its picks blocks the case until they are planned or discarded (the intent changed)."""
    with wf.registered(tmp_path) as r:
        nav, cid = r.nav, r.cid
        entry, target, _ = wf.plan_points(r.sc)
        plan = nav.plan(cid, entry, target)
        nav.draft(cid, actor="operator@window-A")
        view = nav.case_view(cid)["motion"]  # what window B is shown, with the epoch of after the draft
        assert any("being changed in a window (operator@window-A)" in b for b in view["blocked"])
        with pytest.raises(StateError, match="being changed in a window"):
            nav.confirm_move(cid, plan["digest"], view["epoch"])
        nav.draft(cid, actor="operator@window-A", discard=True)  # window A shows the plan again
        assert not any("being changed" in b for b in nav.case_view(cid)["motion"]["blocked"])
        nav.draft(cid)
        nav.plan(cid, entry, [t + 1.0 for t in target])  # ... or plans its picks
        assert not any("being changed" in b for b in nav.case_view(cid)["motion"]["blocked"])
