"""The lazy re-measurement (issue 14): every slice's detector-only result at once, marked
provisional; the re-measured (final) one for the slices that may become the case's
registration; a provisional result never becomes the registration, is never planned on,
offered or moved with."""

import numpy as np
import pytest

from ctbot.errors import StateError
from ctbot.workflow.intake import _better, may_become, registration_summary
from ctbot.workflow.navigator import Navigator
from ctbot.workflow.store import CaseStore


def _nav(tmp_path, sc, **kw):
    kw.setdefault("series_quiet_s", 0.3)
    return Navigator(CaseStore(tmp_path / "st"), sc["design"], lazy_remeasure=True, **kw)


def _events(nav):
    out = []
    nav.listen(out.append)
    return out


def test_the_provisional_result_is_the_detector_only_one_and_a_skipped_step_is_said(tmp_path, wf):
    from ctbot.registration.api import register_frames

    sc, files = wf.series(tmp_path, 3, n=1)
    prov = Navigator._default_register_provisional(files[0], sc["design"])
    full = Navigator._default_register(files[0], sc["design"])
    assert prov[0]["provisional"] is True and "provisional" not in full[0]
    assert prov[0]["status"] == full[0]["status"] == "ok"
    assert prov[0]["predicted_tre_mm"] != full[0]["predicted_tre_mm"]  # the re-measurement changes it
    r = register_frames(files[0], sc["design"], respot=None)[0]
    assert r.stats["respot_deferred"] is True and r.stats["respot"] is False
    assert register_frames(files[0], sc["design"])[0].stats["respot_deferred"] is False


def test_a_provisional_result_never_decides(tmp_path):
    cur = {"series_instance_uid": "1.2", "n_rods": 6, "predicted_tre_mm": 0.5, "status": "ok"}
    prov = {"series_instance_uid": "1.2", "n_rods": 6, "predicted_tre_mm": 0.1, "status": "ok", "provisional": True}
    assert not _better(prov, cur) and not _better(prov, None)
    assert _better({**prov, "provisional": False}, cur)
    summary = registration_summary("1.2.3", "1.2", 0, {"status": "ok", "provisional": True})
    assert summary["provisional"] is True  # carried along: nothing downstream can take it for final
    # the test of which slices are re-measured: conservative where it cannot tell
    assert may_become({**prov, "predicted_tre_mm": float("nan")}, cur)
    assert may_become({**prov, "predicted_tre_mm": None}, cur)
    assert may_become({**prov, "n_rods": 7, "predicted_tre_mm": 5.0}, cur)
    assert not may_become({**prov, "n_rods": 5, "predicted_tre_mm": 0.01}, cur)
    assert may_become({**prov, "series_instance_uid": "1.3", "n_rods": 4}, cur)


def test_every_slice_has_a_result_at_once_and_the_registration_is_always_final(tmp_path, wf):
    sc, files = wf.series(tmp_path, 3, n=4)
    nav = _nav(tmp_path, sc).start()
    ev = _events(nav)
    try:
        for f in files:
            wf.receive(nav, f)
        assert nav.wait_idle(60)
        regs = [e for e in ev if e["type"] == "registration" and not e.get("joint")]
        first = {}
        for e in regs:
            first.setdefault(e["sop_instance_uid"], e)
        assert len(first) == 4 and all(e["provisional"] for e in first.values())
        assert first[regs[0]["sop_instance_uid"]]["remeasure"] == "now"  # the first slice: at once
        # no provisional event ever applied a registration; every applied one is a re-measured result
        assert not any(e.get("applied") for e in regs if e.get("provisional"))
        applied = [e for e in regs if e.get("applied")]
        assert applied and all(e.get("remeasured") for e in applied)
        case = nav.active_case()
        reg = case["data"]["registration"]
        assert reg["status"] == "ok" and not reg.get("provisional")
        # the case's history: each registration event names a slice whose stored result is final
        for e in nav.store.events(case["id"]):
            if e["kind"] == "registered" and not (e["payload"] or {}).get("joint"):
                assert not nav.store.registration(e["payload"]["sop_instance_uid"]).get("provisional")
    finally:
        nav.close()


def test_the_final_result_is_the_full_registration(tmp_path, wf):
    sc, files = wf.series(tmp_path, 7, n=2)
    nav = _nav(tmp_path, sc, register_series=lambda paths, design: {"status": "failed", "reason": "off"}).start()
    try:
        for f in files:
            wf.receive(nav, f)
        assert nav.wait_idle(60)
        reg = nav.active_case()["data"]["registration"]
        stored = nav.store.registration(reg["sop_instance_uid"])
        assert stored.get("remeasured") and not stored.get("provisional")
        full = Navigator._default_register(nav.store.instance_path(reg["sop_instance_uid"]), sc["design"])
        for a, b in zip(stored["frames"], full):
            assert a["status"] == b["status"] and a["n_rods"] == b["n_rods"]
            assert a["predicted_tre_mm"] == b["predicted_tre_mm"]
            assert np.array_equal(np.asarray(a["patient_T_fid"]), np.asarray(b["patient_T_fid"]))
    finally:
        nav.close()


def _make_provisional(nav, cid):
    """What a bug would do: put a provisional result in the case as its registration."""
    case = nav.store.case(cid)
    reg = dict(case["data"]["registration"], provisional=True)
    nav.store.update_case(cid, expected_version=case["version"], data={"registration": reg})


def test_planning_on_a_provisional_registration_is_refused(tmp_path, wf):
    with wf.registered(tmp_path) as r:
        nav, cid = r.nav, r.cid
        entry, target, _ = wf.plan_points(r.sc)
        assert nav.store.case(cid)["phase"] == "planning"
        _make_provisional(nav, cid)
        with pytest.raises(StateError, match="provisional"):
            nav.plan(cid, entry, target)
        assert not nav.store.case(cid)["data"].get("plan")


def test_a_move_on_a_provisional_registration_is_refused(tmp_path, wf):
    with wf.registered(tmp_path) as r:
        nav, cid = r.nav, r.cid
        entry, target, _ = wf.plan_points(r.sc)
        plan = nav.plan(cid, entry, target)
        _make_provisional(nav, cid)
        case = nav.store.case(cid)
        assert any("provisional" in b for b in nav.blocked_reasons(case))
        with pytest.raises(StateError, match="provisional"):
            nav.confirm_move(cid, plan["digest"], nav.confirm_epoch(cid))
        assert nav.store.case(cid)["phase"] == "planning"


def test_a_provisional_offer_cannot_be_accepted(tmp_path, wf):
    with wf.registered(tmp_path) as r:
        nav, cid = r.nav, r.cid
        case = nav.store.case(cid)
        offer = dict(case["data"]["registration"], provisional=True, predicted_tre_mm=0.01)
        nav.store.update_case(cid, expected_version=case["version"], data={"registration_offer": offer})
        with pytest.raises(StateError, match="provisional"):
            nav.accept_registration_offer(cid)
        assert not nav.store.case(cid)["data"]["registration"].get("provisional")


def test_a_slice_the_operator_opens_is_remeasured_on_demand(tmp_path, wf):
    sc, files = wf.series(tmp_path, 3, n=3)
    # no joint registration, and the registration made unbeatable: the others stay provisional
    nav = _nav(tmp_path, sc, register_series=lambda paths, design: {"status": "failed", "reason": "off"}).start()
    try:
        first = wf.receive(nav, files[0])
        assert nav.wait_idle(60)
        cid = first["case_id"]
        case = nav.store.case(cid)
        reg = dict(case["data"]["registration"], n_rods=99)
        nav.store.update_case(cid, expected_version=case["version"], data={"registration": reg})
        uids = [wf.receive(nav, f)["sop_uid"] for f in files[1:]]
        assert nav.wait_idle(60)
        for u in uids:
            assert nav.store.registration(u)["provisional"]
        assert [i["reg_provisional"] for i in nav.store.instances(cid)] == [False, True, True]
        assert nav.remeasure(uids[0]) == "now"
        assert nav.wait_idle(60)
        assert not nav.store.registration(uids[0]).get("provisional")
        assert nav.store.registration(uids[0])["remeasured"]
        assert nav.store.registration(uids[1])["provisional"]
        assert nav.remeasure(first["sop_uid"]) is None  # final already: nothing to do
        assert nav.store.case(cid)["data"]["registration"]["n_rods"] == 99  # not beaten: unchanged
    finally:
        nav.close()


def test_provisional_results_left_at_a_restart_are_remeasured(tmp_path, wf):
    sc, files = wf.series(tmp_path, 3, n=2)
    store = CaseStore(tmp_path / "st")
    nav = Navigator(store, sc["design"], lazy_remeasure=True,
                    register_series=lambda paths, design: {"status": "failed", "reason": "off"})
    nav.intake._remeasure_now = nav.intake._add_later = lambda *a: None  # killed before any re-measurement
    nav.start()
    try:
        for f in files:
            wf.receive(nav, f)
        assert nav.wait_idle(60)
    finally:
        nav.close()
    cid = store.cases()[0]["id"]
    assert all(i["reg_provisional"] for i in store.instances(cid))
    assert not store.case(cid)["data"].get("registration")
    nav = Navigator(store, sc["design"], lazy_remeasure=True,
                    register_series=lambda paths, design: {"status": "failed", "reason": "off"}).start()
    try:
        assert nav.wait_idle(60)
        reg = store.case(cid)["data"]["registration"]
        assert reg["status"] == "ok" and not reg.get("provisional")
        assert not store.registration(reg["sop_instance_uid"]).get("provisional")
    finally:
        nav.close()
        store.close()


def test_a_burst_defers_the_remeasurement_of_the_registrations_own_series(tmp_path, wf):
    """Slices waiting for the worker (a burst) get their first results before a better slice of
    the registration's own series is re-measured; that is done once idle, and the case ends on
    a final registration at least as good as every slice's re-measured result."""
    import threading

    sc, files = wf.series(tmp_path, 3, n=6)
    nav = _nav(tmp_path, sc, register_series=lambda paths, design: {"status": "failed", "reason": "off"}).start()
    ev = _events(nav)
    try:
        wf.receive(nav, files[0])
        assert nav.wait_idle(60)
        assert nav.active_case()["data"]["registration"]["sop_instance_uid"] == str(
            nav.store.instances(nav.active_case()["id"])[0]["sop_uid"])
        gate, real = threading.Event(), nav.intake._register
        nav.intake._register = lambda path, design: (gate.wait(30), real(path, design))[1]
        uids = [str(wf.receive(nav, f)["sop_uid"]) for f in files[1:]]  # the worker is held: a backlog
        gate.set()
        assert nav.wait_idle(60)
        first = {}
        for e in ev:
            if e["type"] == "registration" and e.get("provisional"):
                first.setdefault(e["sop_instance_uid"], e)
        backlog = [first[u]["remeasure"] for u in uids[:-1]]  # processed with slices waiting behind
        assert "now" not in backlog and "later" in backlog, backlog
        case = nav.active_case()
        reg = case["data"]["registration"]
        assert not reg.get("provisional") and nav.store.registration(reg["sop_instance_uid"]).get("remeasured")
        for u in uids:  # the re-measured slices: none ranks above the registration the case ended on
            r = nav.store.registration(u)
            if r.get("remeasured"):
                from ctbot.workflow.intake import _ranks_above

                best = max((f for f in r["frames"] if f.get("status") == "ok"), key=lambda f: f.get("n_rods") or 0,
                           default=None)
                if best is not None and u != reg["sop_instance_uid"]:
                    assert not _ranks_above(registration_summary(u, reg["series_instance_uid"], 0, best), reg)
    finally:
        nav.close()


def test_the_series_order_given_on_receipt_is_used_and_equals_the_files(tmp_path, wf):
    """The SCP hands over the series order from the header it decoded (series_order_of): the
    worker uses it and does not read the file for it; it is what series_order reads from the
    stored file."""
    from pydicom import dcmread

    from ctbot.workflow.intake import series_order, series_order_of

    sc, files = wf.series(tmp_path, 3, n=2)
    ds = dcmread(files[0])
    ds.SeriesDate, ds.SeriesTime, ds.SeriesNumber = "20240131", "142501", 7
    ds.save_as(files[0])
    assert series_order_of(dcmread(files[0])) == series_order(files[0]) == "20240131142501       |0000000007"
    assert series_order_of(dcmread(files[1])) == series_order(files[1])
    nav = _nav(tmp_path, sc, register_series=lambda paths, design: {"status": "failed", "reason": "off"}).start()
    try:
        def unread(path):
            raise AssertionError("read again")

        nav.intake._series_order = unread
        a = wf.receive(nav, files[0], series_order=series_order_of(dcmread(files[0])))
        b = wf.receive(nav, files[1], series_order="given")
        assert nav.wait_idle(60)
        given = {a["sop_uid"]: "20240131142501       |0000000007", b["sop_uid"]: "given"}
        reg = nav.active_case()["data"]["registration"]  # the order kept with the case's registration
        assert reg["series_order"] == given[reg["sop_instance_uid"]]
        for uid, order in given.items():  # and with a provisional result
            r = nav.store.registration(uid)
            assert r.get("series_order", order) == order
    finally:
        nav.close()
