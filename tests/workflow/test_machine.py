"""The intervention state machine: the table, emergency stop everywhere, persistence."""

import pytest

from ctbot.errors import InputError
from ctbot.workflow.machine import PHASES, TransitionError, Workflow, allowed_events, next_phase
from ctbot.workflow.store import CaseStore

HAPPY = [("begin_scan", "registration_scan"), ("registered", "planning"), ("plan", "planning"),
         ("confirm_move", "positioning"), ("move_done", "insertion"), ("begin_control", "control_scan"),
         ("control_measured", "control_scan"), ("accept", "done")]


def test_happy_path():
    phase = "setup"
    for ev, to in HAPPY:
        phase = next_phase(phase, ev)
        assert phase == to


@pytest.mark.parametrize("phase", PHASES)
def test_emergency_stop_from_every_phase(phase):
    assert next_phase(phase, "emergency_stop") == "emergency_stop"
    assert "emergency_stop" in allowed_events(phase)


def test_after_emergency_only_reset_leads_back_to_where_the_stop_came_and_keeps_the_data(tmp_path):
    """Issue 14.10: the stop remembers the phase it interrupted; reset returns there (a motion
    to planning), with the case's data as it was; never to planning without a registration."""
    assert allowed_events("emergency_stop") == ["reset", "emergency_stop"]
    with pytest.raises(TransitionError, match="not allowed in phase 'emergency_stop'"):
        next_phase("emergency_stop", "confirm_move")
    store = CaseStore(tmp_path / "st")
    wf = Workflow(store)
    expect = {"setup": "setup", "registration_scan": "registration_scan", "planning": "planning",
              "positioning": "planning", "insertion": "insertion", "control_scan": "control_scan", "done": "done"}
    for phase, back in expect.items():
        cid = store.create_case(phase)["id"]
        reg = {"status": "ok", "patient_T_fid": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}
        data = {"registration": reg, "plan": {"digest": "d" * 64}} if phase not in ("setup", "registration_scan") \
            else {}
        store.update_case(cid, expected_version=store.case(cid)["version"], phase=phase, data=data,
                          event=("test", {}, "test"))
        wf.apply(cid, "emergency_stop")
        wf.apply(cid, "emergency_stop")  # pressed twice: still returns to where the first stop came
        case, ev = wf.apply(cid, "reset")
        assert case["phase"] == back and ev["payload"]["to"] == back, (phase, case["phase"])
        assert {k: case["data"].get(k) for k in data} == data  # nothing cleared
    # a case with no registration never returns to planning
    cid = store.create_case("no registration")["id"]
    store.update_case(cid, expected_version=store.case(cid)["version"], phase="planning", event=("test", {}, "t"))
    wf.apply(cid, "emergency_stop")
    assert wf.apply(cid, "reset")[0]["phase"] == "registration_scan"
    store.close()
    with pytest.raises(TransitionError, match="not allowed in phase 'emergency_stop'"):
        next_phase("emergency_stop", "confirm_move")


def test_a_move_starts_only_from_planning():
    for phase in PHASES:
        if phase != "planning":
            with pytest.raises(TransitionError):
                next_phase(phase, "confirm_move")


def test_unknown_names():
    with pytest.raises(InputError, match="unknown workflow event 'fly'"):
        next_phase("setup", "fly")
    with pytest.raises(InputError, match="unknown phase 'lunch'"):
        next_phase("lunch", "plan")


def test_workflow_persists_and_audits(tmp_path):
    st = CaseStore(tmp_path)
    wf = Workflow(st)
    cid = st.create_case()["id"]
    for ev, to in HAPPY[:5]:
        case, audit = wf.apply(cid, ev, {"n": 1}, actor="op")
        assert case["phase"] == to
        assert audit["kind"] == "transition" and audit["payload"]["to"] == to and audit["actor"] == "op"
    st.close()
    st2 = CaseStore(tmp_path)
    assert Workflow(st2).phase(cid) == "insertion"
    trans = [e["payload"]["event"] for e in st2.events(cid) if e["kind"] == "transition"]
    assert trans == [e for e, _ in HAPPY[:5]]
    with pytest.raises(TransitionError):
        Workflow(st2).apply(cid, "plan")
    assert Workflow(st2).phase(cid) == "insertion"  # a refused event changes nothing
    st2.close()


def test_closed_case_accepts_only_emergency_stop(tmp_path):
    st = CaseStore(tmp_path)
    wf = Workflow(st)
    cid = st.create_case()["id"]
    wf.apply(cid, "close")
    with pytest.raises(TransitionError, match="closed"):
        wf.apply(cid, "begin_scan")
    assert wf.apply(cid, "emergency_stop")[0]["phase"] == "emergency_stop"
    st.close()
