"""The registration in a child process (``ctbot serve``): the same results as in the worker thread,
slices registered ahead of the worker, and a child that dies does not leave a slice unregistered."""

import os
import signal

import numpy as np

from ctbot.workflow.intake import series_order, warm_up
from ctbot.workflow.navigator import Navigator
from ctbot.workflow.registrar import RegistrationProcess


def _poses(frames):
    return [None if f.get("patient_T_fid") is None else np.asarray(f["patient_T_fid"]) for f in frames]


def test_the_child_registers_as_the_thread_does_ahead_of_time_and_its_death_changes_nothing(tmp_path, wf):
    sc, files = wf.series(tmp_path, 3, n=3)
    here = [Navigator._default_register(p, sc["design"]) for p in files]
    assert all(f[0]["status"] == "ok" for f in here)
    proc = RegistrationProcess(sc["design"], register=Navigator._default_register, warm_up=warm_up,
                               read=series_order).start()
    try:
        proc.wait_warm()
        assert not proc.in_process
        # one registered on demand, one started ahead (as the intake does when a slice is stored)
        proc.prefetch(files[1])
        there = [proc.register(files[0], sc["design"]), proc.register(files[1], sc["design"])]
        for a, b in zip(here, there):
            assert [f["status"] for f in a] == [f["status"] for f in b]
            for pa, pb in zip(_poses(a), _poses(b)):
                np.testing.assert_allclose(pb, pa, rtol=0, atol=1e-9)
        assert proc.read(files[1]) == series_order(files[1])  # read in the child with the registration
        # the child killed (out of memory, an operator's kill): the next slice is registered here
        (pid,) = list(proc._pool._processes)
        os.kill(pid, signal.SIGKILL)
        last = proc.register(files[2], sc["design"])
        assert proc.in_process
        np.testing.assert_allclose(_poses(last)[0], _poses(here[2])[0], rtol=0, atol=1e-9)
    finally:
        proc.close()


def test_a_navigator_with_the_registration_process_registers_a_series(tmp_path, wf):
    from ctbot.workflow.store import CaseStore

    sc, files = wf.series(tmp_path, 5, n=3)
    store = CaseStore(tmp_path / "st")
    nav = Navigator(store, sc["design"], registration_process=True, series_quiet_s=0.2).start()
    try:
        assert nav.registrar is not None
        nav.registrar.wait_warm()  # until then the worker thread registers (tested below)
        assert not nav.registrar.in_process
        for p in files:
            wf.receive(nav, p)
        assert nav.wait_idle(60)
        cid = nav.active_case()["id"]
        regs = store.registrations(cid)
        assert len(regs) == 3 and set(regs.values()) == {"ok"}
        reg = store.case(cid)["data"]["registration"]
        assert reg["joint"]["n_slices"] == 3  # the series' joint registration ran in the child too
        assert nav.registrar._ahead == {}  # every slice started ahead was taken by the worker
    finally:
        nav.close()
        store.close()
    assert nav.registrar.in_process  # closed: the child is gone


def test_until_the_child_is_warm_slices_are_registered_in_the_thread(tmp_path, wf):
    sc, files = wf.series(tmp_path, 3, n=1)
    slow = RegistrationProcess(sc["design"], register=Navigator._default_register, warm_up=_slow_warm_up).start()
    try:
        assert slow.in_process  # warming up
        slow.prefetch(files[0])  # not started ahead: the worker will not wait behind the warm-up
        assert slow._ahead == {}
        t = __import__("time").perf_counter()
        assert slow.register(files[0], sc["design"])[0]["status"] == "ok"
        assert __import__("time").perf_counter() - t < 2.0  # did not wait for the 3 s warm-up
        slow.wait_warm()
        assert not slow.in_process
    finally:
        slow.close()


def _slow_warm_up(design):
    import time

    time.sleep(3.0)
