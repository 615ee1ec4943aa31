"""The navigator without the network edges: routing, registration on arrival, plans, restarts, robot faults.

Real DICOM files (simulated scans), a real store on disk, the real robot simulator as a subprocess.
"""

import time

import numpy as np
import pytest

from ctbot.cli.demo import scene
from ctbot.errors import RobotFault
from ctbot.workflow.machine import TransitionError
from ctbot.workflow.navigator import Navigator
from ctbot.workflow.store import CaseStore


@pytest.fixture
def nav(tmp_path):
    store = CaseStore(tmp_path / "store")
    sc = scene(3)
    n = Navigator(store, sc["design"]).start()
    yield n
    n.close()
    store.close()


def test_routing_by_study(nav, tmp_path, wf):
    _, a = wf.series(tmp_path, 3, n=2)
    _, b = wf.series(tmp_path, 5, n=1)
    i1 = wf.receive(nav, a[0])
    i2 = wf.receive(nav, b[0])
    i3 = wf.receive(nav, a[1])
    assert i1["case_id"] == i3["case_id"] != i2["case_id"]
    assert nav.wait_idle(30)
    assert nav.store.case(i1["case_id"])["phase"] == "planning"


def test_a_new_registration_clears_the_plan(nav, tmp_path, wf):
    sc, a = wf.series(tmp_path, 3, n=2)
    wf.receive(nav, a[0])
    nav.wait_idle(30)
    cid = nav.active_case()["id"]
    e, t, _ = wf.plan_points(sc)
    plan = nav.plan(cid, e, t)
    assert plan["status"] == "ok"
    # a rescan: a new series of the same study (the same slice, new UIDs)
    from pydicom import dcmread
    from pydicom.uid import generate_uid

    ds = dcmread(a[1])
    ds.SeriesInstanceUID, ds.SOPInstanceUID = generate_uid(), generate_uid()
    ds.file_meta.MediaStorageSOPInstanceUID = ds.SOPInstanceUID
    p = tmp_path / "rescan.dcm"
    ds.save_as(p)
    wf.receive(nav, p)
    nav.wait_idle(30)
    case = nav.store.case(cid)
    assert case["data"]["registration"]["sop_instance_uid"] == str(ds.SOPInstanceUID)
    assert case["data"]["plan"] is None
    tr = [e for e in nav.store.events(cid) if e["kind"] == "transition" and e["payload"].get("plan_invalidated")]
    assert len(tr) == 1


def test_confirm_without_a_robot_is_refused_and_nothing_changes(nav, tmp_path, wf):
    sc, a = wf.series(tmp_path, 3, n=1)
    wf.receive(nav, a[0])
    nav.wait_idle(30)
    cid = nav.active_case()["id"]
    plan = nav.plan(cid, *wf.plan_points(sc)[:2])
    with pytest.raises(RobotFault, match="no robot is configured"):
        nav.confirm_move(cid, plan["digest"], nav.confirm_epoch(cid))
    assert nav.store.case(cid)["phase"] == "planning"


def test_registration_crash_is_recorded_not_lost(tmp_path, wf):
    store = CaseStore(tmp_path / "st")
    calls = []

    def broken(path, design):  # fault injection: an unexpected bug inside registration
        calls.append(path)
        raise ZeroDivisionError("boom")

    sc, a = wf.series(tmp_path, 3, n=2)
    nav = Navigator(store, sc["design"], register=broken).start()
    try:
        for p in a:
            wf.receive(nav, p)
        assert nav.wait_idle(30)
        cid = nav.active_case()["id"]
        regs = store.registrations(cid)
        assert len(regs) == 2 and set(regs.values()) == {"failed"}
        assert "internal error: boom" in store.registration(store.instances(cid)[0]["sop_uid"])["reason"]
    finally:
        nav.close()
        store.close()


def test_restart_during_a_move_raises_an_alarm_and_does_not_move(tmp_path, wf):
    store = CaseStore(tmp_path / "st")
    sc, a = wf.series(tmp_path, 3, n=1)
    nav = Navigator(store, sc["design"]).start()
    wf.receive(nav, a[0])
    nav.wait_idle(30)
    cid = nav.active_case()["id"]
    nav.plan(cid, *wf.plan_points(sc)[:2])
    nav.workflow.apply(cid, "confirm_move", actor="operator")  # as if the process died right after
    nav.close()
    nav2 = Navigator(store, sc["design"]).start()
    try:
        alarms = [e for e in store.events(cid) if e["kind"] == "alarm"]
        assert alarms and "restarted during a move" in alarms[-1]["payload"]["what"]
        assert store.case(cid)["phase"] == "positioning"
        assert not [e for e in store.events(cid) if e["kind"] == "command_sent"]
        nav2.operator_event(cid, "cancel")
        assert store.case(cid)["phase"] == "planning"
        with pytest.raises(TransitionError):
            nav2.operator_event(cid, "accept")
    finally:
        nav2.close()
        store.close()


def test_robot_unreachable_link_fails_the_move_safely(tmp_path, wf):
    import socket

    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # nothing listens there

    async def connect():
        from ctbot.net.robot_client import RobotClient

        return await RobotClient.connect("127.0.0.1", port, connect_timeout_s=1.0)

    store = CaseStore(tmp_path / "st")
    sc, a = wf.series(tmp_path, 3, n=1)
    nav = Navigator(store, sc["design"], robot_connect=connect).start()
    try:
        wf.receive(nav, a[0])
        nav.wait_idle(30)
        cid = nav.active_case()["id"]
        plan = nav.plan(cid, *wf.plan_points(sc)[:2])
        # the link is down: the robot's state is unknown, the confirmation itself is refused
        assert nav.robot_status()["state"] == "unknown" and nav.robot_status()["moving"] is None
        with pytest.raises(RobotFault, match="the robot link is down"):
            nav.confirm_move(cid, plan["digest"], nav.confirm_epoch(cid))
        assert store.case(cid)["phase"] == "planning"
        kinds = [e["kind"] for e in store.events(cid)]
        assert "command_sent" not in kinds
        assert "cannot connect" in [e for e in store.events(None) if e["kind"] == "robot_link"][-1]["payload"]["error"]
    finally:
        nav.close()
        store.close()


def test_emergency_stop_during_the_move_latches_the_simulator(tmp_path, wf):
    from ctbot.cli.procs import ChildProcess

    sim = ChildProcess(["robot-sim", "--port", "0"], r"listening on ([\d.]+):(\d+)")
    host, port = sim.match.group(1), int(sim.match.group(2))

    async def connect():
        from ctbot.net.robot_client import RobotClient

        return await RobotClient.connect(host, port)

    store = CaseStore(tmp_path / "st")
    sc, a = wf.series(tmp_path, 3, n=1)
    nav = Navigator(store, sc["design"], robot_connect=connect).start()
    try:
        wf.receive(nav, a[0])
        nav.wait_idle(30)
        cid = nav.active_case()["id"]
        plan = nav.plan(cid, *wf.plan_points(sc)[:2])
        fut = nav.confirm_move(cid, plan["digest"], nav.confirm_epoch(cid))
        end = time.monotonic() + 10
        while not any(e["payload"].get("command") == "MOVE_TO_TARGET"
                      for e in store.events(cid) if e["kind"] == "command_sent"):
            assert time.monotonic() < end
            time.sleep(0.005)
        out = nav.emergency_stop(cid)
        res = fut.result(10)
        assert out["phase"] == "emergency_stop" and out["robot"]["code"] == 1
        assert store.case(cid)["phase"] == "emergency_stop"  # the failed move does not overwrite it
        assert not res["ok"]
        with pytest.raises(TransitionError):
            nav.confirm_move(cid, plan["digest"], nav.confirm_epoch(cid))
    finally:
        nav.close()
        store.close()
        sim.stop()


def test_a_displacement_is_blocked_once_the_robot_has_moved_from_where_it_was_planned(tmp_path, wf):
    """The point-and-click move is relative to the pose the robot reported when it was planned:
    if the robot is elsewhere (or its pose is unknown), the move is blocked and, during the
    sequence, no command leaves (the end-to-end flow with the real robot: tests/web/test_point_and_click.py)."""
    from types import SimpleNamespace

    from ctbot.workflow.move import MoveAborted

    with wf.registered(tmp_path) as r:
        G0 = np.eye(4)
        G0[:3, 3] = [10.0, 20.0, 30.0]
        plan = {"kind": "displacement", "digest": "d" * 64, "displacement": {"from_patient_T_guide": G0.tolist()}}
        client = SimpleNamespace(position=G0.copy())
        r.nav.robot = SimpleNamespace(connected=True, client=client, state="idle", state_text="")
        assert r.nav._robot_moved_since(plan) is None
        client.position = G0.copy()
        client.position[0, 3] += 0.2
        assert "0.20 mm" in r.nav._robot_moved_since(plan)
        client.position = None
        assert "unknown" in r.nav._robot_moved_since(plan)
        # the check made before every command of the move refuses to send
        case = r.store.case(r.cid)
        r.store.update_case(r.cid, expected_version=case["version"], phase="positioning", data={"plan": plan},
                            event=("test", {}, "test"))
        permit = r.nav._permit(r.cid, plan["digest"], r.nav.estop_epoch)
        with pytest.raises(MoveAborted, match="the robot moved since the displacement was planned"):
            permit("TARGETING")
        client.position = G0.copy()
        permit("TARGETING")  # back where it was: allowed
        r.nav.robot = None


def test_interleaved_series_the_one_acquired_later_keeps_the_pose(nav, tmp_path, wf):
    """Issue 14.6: "newer series wins" went by arrival, so interleaved series flipped the pose
    (and cleared the plan) at every slice. The series acquired later (Series Date/Time, then
    Series Number) wins whatever order its slices arrive in."""
    from pydicom import dcmread
    from pydicom.uid import generate_uid

    sc, files = wf.series(tmp_path, 3, n=3)
    series = {"old": ("101000", generate_uid(), 2), "new": ("103000", generate_uid(), 3)}
    made = {"old": [], "new": []}
    for k, f in enumerate(files[:2]):
        for name, (time_, uid, number) in series.items():
            ds = dcmread(f)
            ds.SeriesDate, ds.SeriesTime, ds.SeriesNumber = "20261215", time_, number
            ds.SeriesInstanceUID, ds.SOPInstanceUID = uid, generate_uid()
            ds.file_meta.MediaStorageSOPInstanceUID = ds.SOPInstanceUID
            p = tmp_path / f"{name}{k}.dcm"
            ds.save_as(p)
            made[name].append(p)
    # the later series' first slice arrives first, the earlier series' slices after it, interleaved
    for p in (made["new"][0], made["old"][0], made["old"][1], made["new"][1]):
        wf.receive(nav, p)
        nav.wait_idle(30)
    cid = nav.active_case()["id"]
    reg = nav.store.case(cid)["data"]["registration"]
    assert reg["series_instance_uid"] == series["new"][1]
    switches = [e for e in nav.store.events(cid) if e["kind"] == "transition" and e["payload"]["event"] == "registered"]
    series_seen = [nav.store.instance(e["payload"]["sop_instance_uid"])["series_uid"] for e in switches]
    assert series["old"][1] not in series_seen, series_seen  # never took the earlier series' pose


def test_the_case_view_names_the_patient_and_places_each_image(nav, tmp_path, wf):
    """What the viewer lists (issue 14.14): the patient from the stored header, each instance's series
    and position along its slice normal; an image whose file cannot be read still lists."""
    from pydicom import dcmread

    _, files = wf.series(tmp_path, 3, n=3)
    for p in files[::-1]:  # the scanner sends them last to first
        ds = dcmread(p)
        ds.PatientName, ds.PatientID, ds.SeriesDescription = "ROE^Richard^J", "MRN-7", "fiducial scan"
        ds.save_as(p)
        wf.receive(nav, p)
    assert nav.wait_idle(30)
    cid = nav.active_case()["id"]
    v = nav.case_view(cid)
    assert v["patient"] == {"name": "ROE, Richard J", "id": "MRN-7"}
    want = {str(dcmread(p).SOPInstanceUID): float(np.asarray(dcmread(p).ImagePositionPatient, float)
                                                  @ np.cross(*np.asarray(dcmread(p).ImageOrientationPatient,
                                                                         float).reshape(2, 3)))
            for p in files}
    assert {i["sop_uid"]: i["position_mm"] for i in v["instances"]} == pytest.approx(want)
    assert {i["series_description"] for i in v["instances"]} == {"fiducial scan"}
    assert all(i["series_number"] == 1 for i in v["instances"])
    # the stored file gone (a damaged store): the case still lists, with nothing known of that image
    uid = v["instances"][0]["sop_uid"]
    nav._headers.pop(uid)
    nav.store.instance_path(uid).rename(tmp_path / "moved.dcm")
    v2 = nav.case_view(cid)
    gone = next(i for i in v2["instances"] if i["sop_uid"] == uid)
    assert gone["position_mm"] is None and v2["patient"]["name"] == "ROE, Richard J"
