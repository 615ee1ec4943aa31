"""The server registers a complete registration series jointly, and plans on the joint pose.

Real DICOM files of a simulated series, a real store, the navigator's own worker and timer.
"""

import numpy as np

from ctbot.workflow.navigator import Navigator
from ctbot.workflow.store import CaseStore


def _tre80(design, A, B):
    pts = design.centre() + 80 * np.vstack([np.eye(3), -np.eye(3)])
    return float(np.max(np.linalg.norm((pts @ A[:3, :3].T + A[:3, 3]) - (pts @ B[:3, :3].T + B[:3, 3]), axis=1)))


def test_a_series_is_registered_jointly_and_planned_on(tmp_path, wf):
    from pydicom import dcmread

    from ctbot.cli.demo import SCAN
    from ctbot.imaging.dicom_write import write_dicom
    from ctbot.imaging.simulate import simulate_slice

    store = CaseStore(tmp_path / "st")
    sc, files = wf.series(tmp_path, 3, n=4)
    # a fifth slice of the same series, the patient moved 0.2 mm before it
    moved = np.array(sc["patient_T_fid"], float)
    moved[:3, 3] += [0.2, 0.0, 0.0]
    P = np.array(dcmread(files[-1], stop_before_pixels=True).ImagePositionPatient, float)
    T = np.array(sc["patient_T_slice"], float)
    T[:3, 3] = P
    T[:3, 3] += 1.0 * T[:3, 2]
    ct, _ = simulate_slice(sc["design"], moved, seed=9, supersample=2, patient_T_slice=T, **SCAN)
    ds0 = dcmread(files[0], stop_before_pixels=True)
    ct.series_uid, ct.study_uid = str(ds0.SeriesInstanceUID), str(ds0.StudyInstanceUID)
    ct.instance_uid = "1.2.826.0.1.3680043.10.999.5"
    write_dicom(ct, tmp_path / "moved.dcm", sidecar=False)
    nav = Navigator(store, sc["design"]).start()
    try:
        insts = [wf.receive(nav, f) for f in files + [tmp_path / "moved.dcm"]]
        assert nav.wait_idle(120)
        cid = insts[0]["case_id"]
        case = store.case(cid)
        reg = case["data"]["registration"]
        joint = reg.get("joint")
        assert joint is not None, reg
        assert joint["status"] == "ok" and joint["n_inputs"] == 5
        # the moved slice is found and named by its SOP Instance UID (no server path)
        rej = {x["sop_instance_uid"]: x["reason"] for x in joint["slices_rejected"]}
        assert "1.2.826.0.1.3680043.10.999.5" in rej and "motion" in rej["1.2.826.0.1.3680043.10.999.5"]
        assert all(str(tmp_path) not in r for r in rej.values())
        singles = [store.registration(i["sop_uid"]) for i in insts]
        best_single = max(f.get("n_rods") or 0 for r in singles for f in r["frames"])
        assert reg["n_rods"] > best_single
        e_joint = _tre80(sc["design"], np.array(reg["patient_T_fid"]), np.array(sc["patient_T_fid"]))
        assert e_joint < 0.15
        assert any(e["kind"] == "transition" and e["payload"].get("joint") for e in store.events(cid))
        # the plan is made on the joint pose
        e, t, _ = wf.plan_points(sc)
        plan = nav.plan(cid, e, t)
        assert plan["status"] == "ok"
        assert np.allclose(store.case(cid)["data"]["registration"]["patient_T_fid"], reg["patient_T_fid"])
        # nothing new: a second pass of the worker (a restart) changes nothing and keeps the plan
        nav.intake._schedule_joint(cid, insts[0]["series_uid"])
        assert nav.wait_idle(60)
        assert store.case(cid)["data"]["plan"] is not None
    finally:
        nav.close()
        store.close()


def test_a_plan_made_before_the_joint_registration_is_kept_and_the_joint_one_offered(tmp_path, wf, monkeypatch):
    import time

    from ctbot.errors import StateError
    from ctbot.workflow import intake

    monkeypatch.setattr(intake, "JOINT_QUIET_S", 2.0)  # time to plan before the series counts as complete
    store = CaseStore(tmp_path / "st")
    sc, files = wf.series(tmp_path, 3, n=3)
    nav = Navigator(store, sc["design"]).start()
    try:
        insts = [wf.receive(nav, f) for f in files]
        cid = insts[0]["case_id"]
        end = time.monotonic() + 60
        while any(not i.get("reg_status") for i in store.instances(cid)) and time.monotonic() < end:
            time.sleep(0.05)
        with __import__("pytest").raises(StateError, match="no registration is offered"):
            nav.accept_registration_offer(cid)
        single = store.case(cid)["data"]["registration"]
        assert "joint" not in single
        e, t, _ = wf.plan_points(sc)
        plan = nav.plan(cid, e, t)
        assert plan["status"] == "ok"
        epoch = nav.confirm_epoch(cid)
        assert nav.wait_idle(60)  # the joint registration ran meanwhile
        case = store.case(cid)
        # the operator's plan and its registration are untouched, confirmations still valid
        assert case["data"]["plan"]["digest"] == plan["digest"] and case["data"]["registration"] == single
        assert nav.confirm_epoch(cid) == epoch
        offer = case["data"]["registration_offer"]
        assert offer["joint"]["status"] == "ok" and offer["n_rods"] > single["n_rods"]
        assert any(ev["kind"] == "joint_registration" and ev["payload"].get("offered") for ev in store.events(cid))
        # accepted: the joint pose is the registration, the plan is void, confirmations too
        nav.accept_registration_offer(cid)
        case = store.case(cid)
        assert case["data"]["registration"] == offer and case["data"]["plan"] is None
        assert case["data"]["registration_offer"] is None
        assert nav.confirm_epoch(cid) != epoch
    finally:
        nav.close()
        store.close()


def test_the_server_registers_a_fiducial_set_as_patient_T_base(tmp_path, wf):
    """`ctbot serve --fiducial SET.json`: each slice and the series give the base's pose; the
    plan uses it (the set's union design: base_T_fid the identity)."""
    from ctbot.cli.demo import SCAN, scene
    from ctbot.fiducial.fiducial_set import fiducial_set_from_dict
    from ctbot.imaging.dicom_write import write_series
    from ctbot.imaging.simulate import simulate_series

    m2 = np.eye(4)
    m2[:3, 3] = [45.0, 0.0, 0.0]
    fs = fiducial_set_from_dict({"name": "two", "fiducials": [
        {"design": "ctbot-facecube", "base_T_fid": np.eye(4).tolist()},
        {"design": "ctbot-cube", "base_T_fid": m2.tolist()}]})
    sc = scene(3)
    truth = np.array(sc["patient_T_fid"], float)  # the base where the demo puts its one cube
    truth[:3, 3] -= truth[:3, :3] @ np.array([22.5, 0.0, 0.0])
    vol = simulate_series(fs.union, truth, n_slices=3, spacing_mm=2.0, seed=3, supersample=2,
                          patient_T_slice=sc["patient_T_slice"], **SCAN)
    assert all(len(t.spots) >= 10 for _, t in vol)
    files = write_series(vol, tmp_path / "set", sidecar=False)
    store = CaseStore(tmp_path / "st")
    nav = Navigator(store, fs).start()
    try:
        insts = [wf.receive(nav, f) for f in files]
        assert nav.wait_idle(120)
        cid = insts[0]["case_id"]
        frames = [store.registration(i["sop_uid"])["frames"][0] for i in insts]
        assert all(f["status"] == "ok" and f["pose_frame"] == "base" for f in frames), [f["reason"] for f in frames]
        reg = store.case(cid)["data"]["registration"]
        assert reg["joint"]["status"] == "ok" and reg["pose_frame"] == "base"
        assert _tre80(fs.union, np.array(reg["patient_T_fid"]), truth) < 0.2
        # the overlay of one slice: every member's rods predicted
        assert len(frames[0]["matches"]) >= 10 and np.asarray(frames[0]["fid_T_slice"]).shape == (4, 4)
        assert {m["rod"] for m in frames[0]["matches"]} <= set(fs.union.ids)
        c = truth[:3, :3] @ fs.union.centre() + truth[:3, 3]
        plan = nav.plan(cid, (c + [0.0, -60.0, 0.0]).tolist(), (c + [0.0, 20.0, 10.0]).tolist())
        assert plan["status"] in ("ok", "unreachable") and "digest" in plan
    finally:
        nav.close()
        store.close()


def test_a_better_slice_of_the_series_planned_on_is_offered_not_imposed(tmp_path, wf, monkeypatch):
    """Issue 14 item 6: a registration the operator is planning on is never silently replaced;
    a later slice of the same series that registers better is offered, like the joint one."""
    import time

    from ctbot.registration import register
    from ctbot.workflow import intake

    monkeypatch.setattr(intake, "JOINT_QUIET_S", 60.0)  # the joint registration stays out of the way
    store = CaseStore(tmp_path / "st")
    sc, files = wf.series(tmp_path, 3, n=4)
    pred = [register(str(f), sc["design"]).predicted_tre_mm for f in files]
    order = np.argsort(pred)[::-1]  # the least precise slice first: the planned-on one
    nav = Navigator(store, sc["design"]).start()
    try:
        first = wf.receive(nav, files[order[0]])
        cid = first["case_id"]
        end = time.monotonic() + 60
        while store.case(cid)["data"].get("registration") is None and time.monotonic() < end:
            time.sleep(0.05)
        single = store.case(cid)["data"]["registration"]
        e, t, _ = wf.plan_points(sc)
        plan = nav.plan(cid, e, t)
        assert plan["status"] == "ok"
        for k in order[1:]:
            wf.receive(nav, files[k])
        while any(not i.get("reg_status") for i in store.instances(cid)) and time.monotonic() < end:
            time.sleep(0.05)
        case = store.case(cid)
        assert case["data"]["registration"] == single  # kept
        assert case["data"]["plan"]["digest"] == plan["digest"]  # and the plan too
        offer = case["data"]["registration_offer"]
        assert offer is not None and "joint" not in offer
        assert offer["predicted_tre_mm"] < single["predicted_tre_mm"] or offer["n_rods"] > single["n_rods"]
        assert any(ev["kind"] == "registration_offered" for ev in store.events(cid))
        nav.accept_registration_offer(cid)
        case = store.case(cid)
        assert case["data"]["registration"] == offer and case["data"]["plan"] is None
    finally:
        nav.close()
        store.close()
