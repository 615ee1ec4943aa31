"""The intake: every image the scanner sends, from the SCP to a registration result in the case.

:meth:`Intake.receive` (called by the DICOM SCP, one thread per association) routes the
instance to a case, stores it durably (it returns only when the file is on disk: the SCP
may then acknowledge it) and queues it. One worker thread registers each queued slice
(or, for a control scan, measures the needle) and applies the consequence to the
workflow in the *same* transaction as the result, through the state machine
(:meth:`~ctbot.workflow.machine.Workflow.update_for`). On start every stored instance
with no result yet is queued again: an acknowledged slice is never lost.

Routing: an image of a study already bound to an open case goes to that case; otherwise
to the active (newest open) case if it has no study yet; otherwise a new case is opened.
An image that arrives while its case is in ``insertion`` or ``control_scan`` is a control
scan; otherwise a registration scan.

A registration *series* (two or more slices of one Series Instance UID with at least 3
spots each; of a longer series the ``JOINT_MAX_SLICES`` that matched the most rods) is also
registered **jointly** once it is complete — no slice of it has arrived for ``JOINT_QUIET_S`` and none
is waiting — (:func:`ctbot.registration.joint.register_joint`: one pose from every spot of
every slice, slices that are off left out). An ``ok`` joint result explains more rods than
any one slice of its series, so it becomes the registration by the rule below; its record
in the case says ``joint`` with the slices used and those left out, with their reasons. If
the operator has already planned on the current registration, it is not replaced behind
their back: it is offered (``registration_offer``; accepting it,
:meth:`~ctbot.workflow.navigator.Navigator.accept_registration_offer`, voids the plan).

Registration consequences, in ``setup`` / ``registration_scan`` / ``planning``:

- an ``ok`` slice of the series the operator has planned on, better than the plan's
  registration, is offered (``registration_offer``), not imposed;
- otherwise an ``ok`` slice that is better than the case's registration (another series: the
  newer scan wins; the same series: more rods, then a smaller predicted error) becomes the
  case's registration; a plan made on the old one is void;
- a failed slice of a *newer series* than the registration the operator is planning on
  raises a **registration alert** (its reason): motion is blocked until the operator has
  seen it and chosen (keep the current registration, or rescan). Failed slices of the
  registration's own series are normal (slices that miss the fiducial) and change nothing.

**Lazy re-measurement** (``register_final`` given; ``ctbot serve``): ``register`` gives each
slice at once its detector-only result, without the spot re-measurement; a frame whose
result the re-measurement would change says ``"provisional": true``. Such a slice is stored
and pushed as **provisional** (``"provisional": true`` in its stored result, its
``registration`` event and the instance API) and has no consequence: the rules above only
ever see final results, so a provisional one can never become the case's registration, an
offer or an alert. It is re-measured (``register_final``, the full registration) when it
could have one (:func:`may_become`, conservative: another series, no registration yet,
more rods, or as many rods and a predicted error less than ``TRE_MARGIN`` times the
registration's — the re-measurement never adds a rod, and it moved the predicted error by
0.63-1.02x on the edge benchmark's 360 slices); the final result then replaces the
provisional one and the rules above decide with it. Of those, the slice whose provisional
result is the best seen so far in its case (by the same rules) is re-measured at once —
unless it is of the registration's own series and slices are waiting for the worker (a
burst: their first results come first; a case with no registration yet, or a slice of
another series, is re-measured at once all the same); the others, those deferred, and every
provisional slice found at a restart, when no slice has arrived for
``BACKGROUND_IDLE_S`` and nothing is queued, most promising first, each tested again
against the registration of that moment (a joint registration, with more rods than one
slice has, ends the search). A slice the operator opens is re-measured at once
(:meth:`Intake.remeasure`).
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from typing import Callable

from ctbot.errors import CtbotError
from ctbot.transforms import as_rigid
from ctbot.workflow.machine import TransitionError, Workflow, retry_on_conflict
from ctbot.workflow.store import ConflictError, check_uid

__all__ = ["Intake", "registration_summary", "series_order", "series_order_of", "REG_PHASES", "CONTROL_PHASES",
           "JOINT_QUIET_S", "warm_up", "may_become", "TRE_MARGIN", "BACKGROUND_IDLE_S"]

log = logging.getLogger(__name__)

REG_PHASES = ("setup", "registration_scan", "planning")
CONTROL_PHASES = ("insertion", "control_scan")
JOINT_QUIET_S = 1.0  # a series is complete when no slice of it came for this long and none is queued
JOINT_MAX_SLICES = 24  # slices of one series registered jointly at most (those that matched the most rods)
#: a provisional result with as many rods as the registration is re-measured if its predicted
#: error is below this times the registration's (the re-measurement moved it 0.63-1.02x, see may_become)
TRE_MARGIN = 2.0
BACKGROUND_IDLE_S = 0.5  # provisional slices left are re-measured once no slice came for this long


def _without_path(reason: str, path, sop_uid: str) -> str:
    """A reason for the operator: the server's store path replaced by the image's SOP Instance UID."""
    return str(reason).replace(str(path), f"image {sop_uid}")


def registration_summary(sop_uid: str, series_uid: str | None, frame: int, result: dict) -> dict:
    """The part of a registration result kept in the case (what planning needs)."""
    keys = ("status", "reason", "patient_T_fid", "pose_covariance", "rms_residual_mm", "rms_residual_px",
            "n_rods", "rods_expected", "predicted_tre_mm", "pose_frame")
    out = {k: result.get(k) for k in keys}
    if result.get("provisional"):  # kept visible: nothing downstream may take it for a final result
        out["provisional"] = True
    if out.get("patient_T_fid") is not None:
        # the registration's JSON keeps full precision: a pose that is not rigid is an error, not rounding
        out["patient_T_fid"] = as_rigid(out["patient_T_fid"], "patient_T_fid").tolist()
    out.update(sop_instance_uid=sop_uid, series_instance_uid=series_uid, frame=frame)
    return out


_ORDER_TAGS = ["SeriesDate", "SeriesTime", "AcquisitionDateTime", "AcquisitionDate", "AcquisitionTime", "SeriesNumber"]


def series_order(path) -> str | None:
    """When a slice's series was acquired, as a sortable key, from its header: Series Date and
    Time (else Acquisition Date Time, else Acquisition Date and Time), then Series Number.
    None when the header says nothing (the arrival order decides then)."""
    import pydicom

    try:  # those elements only (the whole header took as long as a tenth of the registration)
        ds = pydicom.dcmread(str(path), stop_before_pixels=True, force=True, specific_tags=_ORDER_TAGS)
    except Exception:  # noqa: BLE001 - unreadable here: the registration says why
        return None
    return series_order_of(ds)


def series_order_of(ds) -> str | None:
    """:func:`series_order` from a data set already read (the DICOM SCP's, as received).

    Parameters
    ----------
    ds : pydicom.dataset.Dataset
        The slice's header (any other elements are ignored).

    Returns
    -------
    str or None

    Examples
    --------
    >>> from pydicom.dataset import Dataset
    >>> ds = Dataset()
    >>> ds.SeriesDate, ds.SeriesTime, ds.SeriesNumber = "20240131", "142501.5", 3
    >>> series_order_of(ds)
    '20240131142501.5     |0000000003'
    >>> series_order_of(Dataset()) is None
    True
    """
    try:
        when = ""
        for date_kw, time_kw in (("SeriesDate", "SeriesTime"), ("AcquisitionDateTime", None),
                                 ("AcquisitionDate", "AcquisitionTime")):
            d = str(ds.get(date_kw, "") or "").strip()
            t = str(ds.get(time_kw, "") or "").strip() if time_kw else ""
            if d or t:
                when = f"{d:<8}{t.replace(':', ''):<13}"[:21]
                break
        try:
            number = int(ds.get("SeriesNumber")) if ds.get("SeriesNumber") not in (None, "") else None
        except (TypeError, ValueError):
            number = None
    except Exception:  # noqa: BLE001 - an element pydicom cannot decode: as if absent
        return None
    if not when and number is None:
        return None
    return f"{when:<21}|{-1 if number is None else number:010d}"


def warm_up(design) -> None:
    """Pay the registration path's one-time costs (imports, the design's match tables, the
    DICOM and detection code): the first slice of a case took about 1 s more than the others
    when they were paid with it (benchmarks/bench_edge.py). Never raises.

    Parameters
    ----------
    design : Design or FiducialSet
        The fiducial the slices will be registered on.

    Examples
    --------
    >>> from ctbot.fiducial import builtin_design
    >>> warm_up(builtin_design())     # a second registration's imports and tables are ready
    """
    try:
        import numpy as np

        import ctbot.imaging.detect  # noqa: F401
        import ctbot.imaging.dicom  # noqa: F401  (pydicom and its pixel decoders)
        from ctbot.fiducial.fiducial_set import as_fiducial_set
        from ctbot import _compiled
        from ctbot.registration.api import register_spots
        from ctbot.registration.refine import predict_spots

        _compiled.warm_up()  # the compiled refinement and planar solver, loaded (or compiled once)

        for d in as_fiducial_set(design).designs:
            S = np.eye(4)
            S[:3, 3] = -(d.centre())  # the block's centre at the slice origin: every rod cut
            xy, _, inside = predict_spots(d, S)
            register_spots(xy[inside][:, ::-1] + 100.0, (1.0, 1.0), d, sigma_px=0.05)
    except Exception:  # noqa: BLE001 - a warm-up that fails costs time later, nothing else
        log.debug("registration warm-up failed", exc_info=True)


_UNREAD = object()  # Intake.receive: no series order given

_series_order = series_order  # Intake's default (its parameter of that name hides the function)


def may_become(provisional: dict, current: dict | None) -> bool:
    """Whether the re-measured result of a slice could replace the case's registration
    ``current``, judged from its provisional (detector-only) summary: conservative.

    The re-measurement only ever leaves spots out (never adds a rod) but may move the
    predicted error either way (0.63-1.02x on the edge benchmark's 360 slices): a slice of
    another series, or with more rods, may; one with fewer rods cannot; one with as many
    rods may if its predicted error is below ``TRE_MARGIN`` times the registration's (or
    either is unknown).

    Parameters
    ----------
    provisional : dict
        :func:`registration_summary` of the provisional frame (any status).
    current : dict or None
        The case's registration (final), or None.

    Returns
    -------
    bool

    Examples
    --------
    >>> cur = {"series_instance_uid": "1.2", "n_rods": 6, "predicted_tre_mm": 0.12}
    >>> may_become({"series_instance_uid": "1.2", "n_rods": 6, "predicted_tre_mm": 0.2}, cur)
    True
    >>> may_become({"series_instance_uid": "1.2", "n_rods": 6, "predicted_tre_mm": 0.3}, cur)
    False
    >>> may_become({"series_instance_uid": "1.2", "n_rods": 5, "predicted_tre_mm": 0.01}, cur)
    False
    >>> may_become({"series_instance_uid": "1.3", "n_rods": 4, "predicted_tre_mm": 0.9}, cur)
    True
    """
    import math

    if current is None or provisional.get("series_instance_uid") != current.get("series_instance_uid"):
        return True
    kn, ko = provisional.get("n_rods") or 0, current.get("n_rods") or 0
    if kn != ko:
        return kn > ko
    tn, to = provisional.get("predicted_tre_mm"), current.get("predicted_tre_mm")
    if tn is None or to is None or not (math.isfinite(tn) and math.isfinite(to)):
        return True
    return tn < TRE_MARGIN * to


def _better(new: dict, old: dict | None) -> bool:
    """Whether registration ``new`` should replace the case's current ``old`` one."""
    if new.get("provisional"):  # never: a provisional result is re-measured first
        return False
    return _ranks_above(new, old)


def _ranks_above(new: dict, old: dict | None) -> bool:
    """The rule of :func:`_better`, on any two summaries (also two provisional ones)."""
    if old is None:
        return True
    if new.get("series_instance_uid") != old.get("series_instance_uid"):
        # another series (the robot or the patient may have moved): the one acquired later wins, by
        # its header, whatever order the slices arrive in (interleaved series must not flip the
        # pose back and forth); without acquisition times, the later arrival
        a, b = new.get("series_order"), old.get("series_order")
        if a and b and a != b:
            return a > b
        return True
    kn, ko = new.get("n_rods") or 0, old.get("n_rods") or 0
    if kn != ko:
        return kn > ko
    tn, to = new.get("predicted_tre_mm"), old.get("predicted_tre_mm")
    if tn is not None and to is not None:
        return tn < to
    return False


class Intake:
    """Route, store, queue and register incoming instances (see the module docstring).

    Parameters
    ----------
    store : CaseStore
    design : Design
    register : callable(path, design) -> list[dict]
        One result dict per frame.
    measure : callable(path, case) -> dict
        The control-scan measurement.
    emit : callable(type, **payload)
        Live updates.
    on_pose_change : callable(case_id, reason)
        Called after a change that voids the operator's confirmations (a new registration,
        a registration alert).
    register_series : callable(paths, design) -> dict, optional
        The joint registration of a complete series; None: none.
    series_quiet_s : float, optional
        A series is complete when no slice of it came for this long (default
        :data:`JOINT_QUIET_S`).
    warm_up : callable(), optional
        Run by the worker before its first slice instead of :func:`warm_up` (the
        registration process's warm-up, when ``register`` runs in one).
    series_order : callable(path) -> str or None, optional
        When a slice's series was acquired (default :func:`series_order`; the registration
        process reads it with the registration).
    prefetch : callable(path, read=True), optional
        Called with the stored file of each new registration slice as it is queued (the
        registration process starts on it while the worker is busy with the ones before);
        ``read=False`` when its series order was given on receipt (nothing to read with it).
    register_final : callable(path, design) -> list[dict], optional
        The full registration of a slice whose ``register`` result had provisional frames
        (see "Lazy re-measurement" above); None: ``register``'s results are all final.
    prefetch_final : callable(path), optional
        Called when a slice is to be re-measured at once (the registration process starts).
    """

    def __init__(self, store, design, *, register: Callable, measure: Callable, emit: Callable,
                 on_pose_change: Callable[[str, str], None], register_series: Callable | None = None,
                 series_quiet_s: float | None = None, warm_up: Callable[[], None] | None = None,
                 series_order: Callable | None = None, prefetch: Callable | None = None,
                 register_final: Callable | None = None, prefetch_final: Callable | None = None):
        self.store = store
        self._register_final = register_final
        self._prefetch_final = prefetch_final
        self._lazy_lock = threading.Lock()
        self._later: dict[str, str] = {}  # sop uid -> case id: provisional, to re-measure when idle
        self._later_cand: dict[str, dict | None] = {}  # sop uid -> its provisional summary
        self._now: set[str] = set()  # sop uids queued for re-measurement at once
        self._orders: dict[str, str | None] = {}  # sop uid -> series_order given on receipt, until processed
        self._lead: dict[str, dict] = {}  # case id -> the best provisional summary re-measured at once
        self._last_receive = 0.0  # time.monotonic() of the last slice stored
        self.workflow = Workflow(store)
        self.design = design
        self._register = register
        self._register_series = register_series
        self._warm_up_fn = warm_up
        self._series_order = series_order or _series_order
        self._prefetch = prefetch
        self._quiet_s = series_quiet_s  # None: JOINT_QUIET_S, read when a slice is processed
        self._joint_due: dict[tuple[str, str], float] = {}  # (case, series) -> when the series counts as complete
        self._joint_lock = threading.Lock()
        self._measure = measure
        self._emit = emit
        self._on_pose_change = on_pose_change
        self._route_lock = threading.Lock()
        self._study_case: dict[str, str] = {}  # StudyInstanceUID -> case id (a cache of the store's binding)
        self._queue: queue.Queue = queue.Queue()
        self._pending = 0
        self._pending_cv = threading.Condition()
        self._worker: threading.Thread | None = None

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> int:
        """Queue every stored instance without a result and start the worker; returns how many."""
        todo = self.store.unregistered()
        for inst in todo:
            self._enqueue(inst["sop_uid"])
        if todo:
            log.info("resuming: %d stored instance(s) had no result yet, queued again", len(todo))
        if self._register_final is not None:  # provisional results of open cases: re-measured when idle
            n = 0
            for c in self.store.cases():
                if c["closed"] or c["phase"] not in REG_PHASES:
                    continue
                for i in self.store.instances(c["id"]):
                    if i.get("reg_status") and i["role"] == "registration" and (
                            self.store.registration(i["sop_uid"]) or {}).get("provisional"):
                        self._add_later(i["sop_uid"], c["id"])
                        n += 1
            if n:
                log.info("resuming: %d provisional result(s) to re-measure when idle", n)
        self._worker = threading.Thread(target=self._work, name="registration-worker", daemon=True)
        self._worker.start()
        return len(todo)

    def close(self) -> None:
        with self._joint_lock:
            self._joint_due.clear()
        with self._lazy_lock:
            dropped, self._later = len(self._later), {}
        if dropped:
            with self._pending_cv:
                self._pending -= dropped
                self._pending_cv.notify_all()
        self._queue.put(None)
        if self._worker is not None:
            self._worker.join(timeout=10.0)

    def wait_idle(self, timeout: float = 60.0) -> bool:
        end = time.monotonic() + timeout
        with self._pending_cv:
            while self._pending > 0:
                left = end - time.monotonic()
                if left <= 0:
                    return False
                self._pending_cv.wait(left)
        return True

    # ------------------------------------------------------------------ routing and storage

    def _route(self, study_uid: str | None) -> dict:
        with self._route_lock:
            cid = self._study_case.get(study_uid) if study_uid else None
            if cid is not None:
                c = self.store.case_head(cid)  # the phase as the store holds it, without a query
                if not c["closed"]:
                    return c
            cases = [c for c in self.store.cases() if not c["closed"]]
            if study_uid:
                for c in cases:
                    if c["study_uid"] == study_uid:
                        self._study_case[study_uid] = c["id"]
                        return c
            if cases and not cases[0]["study_uid"]:
                c = cases[0]
                if study_uid:
                    c, _ = self.store.update_case(c["id"], expected_version=None, study_uid=study_uid,
                                                  event=("study_bound", {"study_instance_uid": study_uid}, "scp"))
                    self._study_case[study_uid] = c["id"]
                return c
            c = self.store.create_case(label=f"study {study_uid}" if study_uid else "", actor="scp")
            if study_uid:
                c, _ = self.store.update_case(c["id"], expected_version=None, study_uid=study_uid,
                                              event=("study_bound", {"study_instance_uid": study_uid}, "scp"))
                self._study_case[study_uid] = c["id"]
            self._emit("case", case_id=c["id"], phase=c["phase"], source="scanner")  # a new study: the GUI tells its open tabs
            return c

    def receive(self, data: bytes, *, sop_uid: str, sop_class_uid: str, study_uid: str | None = None,
                series_uid: str | None = None, instance_number: int | None = None,
                calling_ae: str | None = None, series_order=_UNREAD) -> dict:
        """Store one received instance durably and queue it; returns the instance row.

        Its UIDs are checked *before* it is routed: a refused image opens no case and binds
        no case to its Study UID (``InputError``; the SCP answers 0xC000). ``series_order``:
        :func:`series_order_of` its header, if the caller has it decoded (the SCP does), so
        that the worker does not read the file again for it; else it is read from the file.
        """
        check_uid(sop_uid, "SOPInstanceUID")
        check_uid(sop_class_uid, "SOPClassUID")
        for what, uid in (("StudyInstanceUID", study_uid), ("SeriesInstanceUID", series_uid)):
            if uid is not None:
                check_uid(uid, what)
        case = self._route(study_uid)
        role = "control" if case["phase"] in CONTROL_PHASES else "registration"
        from ctbot.imaging.dicom import same_image

        inst, is_new = self.store.put_instance(case["id"], data, sop_uid=sop_uid, sop_class_uid=sop_class_uid,
                                               study_uid=study_uid, series_uid=series_uid,
                                               instance_number=instance_number, calling_ae=calling_ae, role=role,
                                               same_content=same_image)
        if is_new:
            if case["phase"] == "setup":
                try:
                    self.workflow.apply(case["id"], "begin_scan", {"reason": "first image received"}, actor="scp")
                except (TransitionError, ConflictError) as e:  # another image began it meanwhile
                    log.debug("begin_scan not applied: %s", e)
            known = series_order is not _UNREAD and role == "registration"
            if known:
                with self._lazy_lock:
                    self._orders[inst["sop_uid"]] = series_order
            if self._prefetch is not None and role == "registration":
                # before it is queued: a worker that takes it at once finds it started, not started twice
                path = (self.store.root / inst["path"]).resolve()  # as instance_path() gives it
                try:
                    self._prefetch(path, read=False) if known else self._prefetch(path)
                except Exception:  # noqa: BLE001 - an optimisation: the worker registers it anyway
                    log.debug("prefetch of %s failed", inst["sop_uid"], exc_info=True)
            self._last_receive = time.monotonic()
            self._enqueue(inst["sop_uid"])
            self._emit("image", case_id=inst["case_id"], sop_instance_uid=inst["sop_uid"], role=role,
                       seq=inst["seq"], series_instance_uid=series_uid)
        return inst

    def _enqueue(self, sop_uid: str) -> None:
        with self._pending_cv:
            self._pending += 1
        self._queue.put(sop_uid)

    # ------------------------------------------------------------------ the worker

    def _schedule_joint(self, case_id: str, series_uid: str) -> None:
        """(Re)start the quiet period after which series ``series_uid`` is registered jointly."""
        if self._register_series is None:
            return
        key = (case_id, series_uid)
        quiet = JOINT_QUIET_S if self._quiet_s is None else float(self._quiet_s)
        with self._joint_lock:
            new = key not in self._joint_due
            self._joint_due[key] = time.monotonic() + quiet
        if new:
            with self._pending_cv:
                self._pending += 1  # wait_idle waits for the joint registration too
            self._joint_timer(key, quiet)

    def _joint_timer(self, key, delay: float) -> None:
        t = threading.Timer(delay, self._joint_tick, args=(key,))
        t.daemon = True
        t.start()

    def _joint_tick(self, key) -> None:
        with self._joint_lock:
            due = self._joint_due.get(key)
            if due is None:  # closed meanwhile
                with self._pending_cv:
                    self._pending -= 1
                    self._pending_cv.notify_all()
                return
            left = due - time.monotonic()
            if left <= 0:
                del self._joint_due[key]
        if left > 0:
            self._joint_timer(key, left)
        else:
            self._queue.put(("joint", *key))  # counted in _pending since scheduling

    def _warm_up(self) -> None:
        """Pay the registration path's one-time costs before the first slice comes, not with it
        (:func:`warm_up`); then wait for the ``warm_up`` given (the registration process's).
        This process is warmed up even then: planning and the error bounds shown with a plan
        use the same code (cold, the first plan took a second, and a joint registration
        computed meanwhile replaced the registration it was being made on)."""
        t0 = time.perf_counter()
        warm_up(self.design)
        log.info("registration path warmed up in %.0f ms", (time.perf_counter() - t0) * 1e3)
        if self._warm_up_fn is not None:
            self._warm_up_fn()

    def _work(self) -> None:
        self._warm_up()
        while True:
            try:
                sop = self._queue.get(timeout=0.1 if self._later else None)
            except queue.Empty:
                self._background_step()
                continue
            if sop is None:
                return
            try:
                if isinstance(sop, tuple) and sop[0] == "final":
                    self._process_final(sop[1])
                    continue
                if isinstance(sop, tuple):
                    self._process_joint(*sop[1:])
                    continue
                self._process(sop)
            except Exception as e:  # noqa: BLE001 - keep the worker alive; the instance stays queued on disk
                log.exception("processing instance %s failed", sop)
                if isinstance(sop, tuple) and sop[0] == "final":
                    sop = sop[1]  # its provisional result is replaced by the failure: never used
                try:
                    inst = self.store.instance(sop)
                    self.store.put_registration(sop, {"status": "failed", "reason": f"internal error: {e}",
                                                      "frames": []})
                    self._emit("registration", case_id=inst["case_id"], sop_instance_uid=sop, status="failed")
                except Exception:  # noqa: BLE001
                    log.exception("cannot record the failure of %s", sop)
            finally:
                with self._pending_cv:
                    self._pending -= 1
                    self._pending_cv.notify_all()

    def _process(self, sop_uid: str) -> None:
        inst = self.store.instance(sop_uid)
        path = self.store.instance_path(sop_uid)
        if inst["role"] == "control":
            self._process_control(inst, path)
            return
        frames = self._frames(self._register, path, sop_uid)
        with self._lazy_lock:
            order = self._orders.pop(sop_uid, _UNREAD)
        if order is _UNREAD:  # not given on receipt (a restart, a caller without the header)
            order = self._series_order(path)
        if self._register_final is not None and any(fr.get("provisional") for fr in frames):
            self._store_provisional(inst, frames, order)
        else:
            self._apply(inst, frames, order)
        if inst["series_uid"]:
            self._schedule_joint(inst["case_id"], inst["series_uid"])

    def _frames(self, register: Callable, path, sop_uid: str) -> list[dict]:
        try:
            frames = register(path, self.design)
        except CtbotError as e:
            frames = [{"status": "failed", "reason": _without_path(str(e), path, sop_uid)}]
        for fr in frames:
            if fr.get("reason"):
                fr["reason"] = _without_path(fr["reason"], path, sop_uid)
        return frames

    # ------------------------------------------------------------------ lazy re-measurement

    def _store_provisional(self, inst: dict, frames: list[dict], order) -> None:
        """Store a slice's provisional result (no consequence for the case) and decide whether it
        is re-measured at once, when idle, or not at all (see "Lazy re-measurement")."""
        sop_uid = inst["sop_uid"]
        oks = [f for f in frames if f.get("status") == "ok"]
        status = "ok" if oks else (frames[0].get("status", "failed") if frames else "failed")
        result = {"status": status, "frames": frames, "provisional": True, "series_order": order}
        ev_summary = {"sop_instance_uid": sop_uid, "status": status, "provisional": True,
                      "frames": [{"status": f.get("status"), "reason": f.get("reason"), "n_rods": f.get("n_rods"),
                                  "predicted_tre_mm": f.get("predicted_tre_mm"),
                                  "provisional": bool(f.get("provisional"))} for f in frames]}
        case = self.store.case(inst["case_id"])
        when = None
        cand = self._provisional_summary(inst, frames, order)
        if cand is not None and case["phase"] in REG_PHASES and not case["closed"]:
            cur = case["data"].get("registration")
            if may_become(cand, cur):
                other_series = cur is not None and inst["series_uid"] != cur.get("series_instance_uid")
                # slices waiting for the worker (a burst): their first results come before a better
                # re-measurement of the registration's own series (it is done once idle, most
                # promising first); a case without a registration, or a scan of another series, at once
                backlog = cur is not None and not other_series and self._queue.qsize() > 0
                with self._lazy_lock:
                    lead = self._lead.get(case["id"])
                    now = not backlog and (lead is None or _ranks_above(cand, lead) or other_series)
                    if now:
                        self._lead[case["id"]] = cand
                when = "now" if now else "later"
        self.store.put_registration(sop_uid, result, summary=ev_summary)
        if when == "now":
            self._remeasure_now(sop_uid)
        elif when == "later":
            self._add_later(sop_uid, inst["case_id"], cand)
        self._emit("registration", case_id=inst["case_id"], sop_instance_uid=sop_uid, status=status,
                   provisional=True, remeasure=when, applied=False, alert=False, seq=inst["seq"])

    @staticmethod
    def _provisional_summary(inst: dict, frames: list[dict], order) -> dict | None:
        """The most promising provisional frame's summary (by the selection rule), None if none."""
        best = None
        for i, fr in enumerate(frames):
            if fr.get("provisional"):
                c = registration_summary(inst["sop_uid"], inst["series_uid"], i, fr)
                c["series_order"] = order
                if best is None or _ranks_above(c, best):
                    best = c
        return best

    def _add_later(self, sop_uid: str, case_id: str, cand: dict | None = None) -> None:
        with self._lazy_lock:
            if sop_uid in self._later or sop_uid in self._now:
                return
            self._later[sop_uid] = case_id
            if cand is not None:
                self._later_cand[sop_uid] = cand
        with self._pending_cv:
            self._pending += 1  # wait_idle waits for these too

    def _remeasure_now(self, sop_uid: str) -> None:
        with self._lazy_lock:
            if sop_uid in self._now:
                return
            self._now.add(sop_uid)
            was_later = self._later.pop(sop_uid, None) is not None
            self._later_cand.pop(sop_uid, None)
        if self._prefetch_final is not None:
            try:
                self._prefetch_final(self.store.instance_path(sop_uid))
            except Exception:  # noqa: BLE001 - an optimisation: the worker re-measures it anyway
                log.debug("prefetch of the re-measurement of %s failed", sop_uid, exc_info=True)
        with self._pending_cv:
            self._pending += 1
            if was_later:
                self._pending -= 1
        self._queue.put(("final", sop_uid))

    def remeasure(self, sop_uid: str) -> bool:
        """Re-measure a slice whose stored result is provisional, at once (the operator opened it);
        returns whether it is provisional (and so is being re-measured now)."""
        if self._register_final is None:
            return False
        reg = self.store.registration(sop_uid) or {}
        if not reg.get("provisional"):
            return False
        self._remeasure_now(sop_uid)
        return True

    def remeasuring(self, sop_uid: str) -> str | None:
        """``"now"``, ``"later"`` (when idle) or None: when a provisional slice is re-measured."""
        with self._lazy_lock:
            return "now" if sop_uid in self._now else "later" if sop_uid in self._later else None

    def _background_step(self) -> None:
        """When idle: drop the slices that can no longer become the registration, re-measure the
        most promising of the others (one)."""
        if time.monotonic() - self._last_receive < BACKGROUND_IDLE_S or not self._queue.empty():
            return
        with self._lazy_lock:
            todo = list(self._later.items())
        if not todo:
            return
        cases: dict[str, dict] = {}
        keep = []
        for sop, cid in todo:
            if cid not in cases:
                cases[cid] = self.store.case(cid)
            case = cases[cid]
            cand = self._later_cand.get(sop)
            if cand is None:  # queued at a restart: its summary from the stored result
                inst = self.store.instance(sop)
                reg = self.store.registration(sop) or {}
                cand = self._provisional_summary(inst, reg.get("frames") or [], reg.get("series_order"))
                self._later_cand[sop] = cand
            if (cand is None or case["closed"] or case["phase"] not in REG_PHASES
                    or not may_become(cand, case["data"].get("registration"))):
                self._drop_later(sop)
            else:
                keep.append((sop, cand))
        if not keep:
            return
        best = keep[0]
        for x in keep[1:]:
            if _ranks_above(x[1], best[1]):
                best = x
        self._drop_later(best[0])
        with self._pending_cv:
            self._pending += 1
        try:
            self._process_final(best[0])
        except Exception:  # noqa: BLE001 - keep the worker alive; the slice stays provisional
            log.exception("re-measuring %s failed", best[0])
        finally:
            with self._pending_cv:
                self._pending -= 1
                self._pending_cv.notify_all()

    def _drop_later(self, sop_uid: str) -> None:
        with self._lazy_lock:
            gone = self._later.pop(sop_uid, None) is not None
            self._later_cand.pop(sop_uid, None)
        if gone:
            with self._pending_cv:
                self._pending -= 1
                self._pending_cv.notify_all()

    def _process_final(self, sop_uid: str) -> None:
        """Re-measure a provisional slice (the full registration) and apply the final result."""
        with self._lazy_lock:
            self._now.discard(sop_uid)
        reg = self.store.registration(sop_uid) or {}
        if not reg.get("provisional"):
            return  # already final (re-measured twice: asked by the operator and by the rule)
        inst = self.store.instance(sop_uid)
        path = self.store.instance_path(sop_uid)
        frames = self._frames(self._register_final, path, sop_uid)
        for fr in frames:
            fr.pop("provisional", None)  # the full registration: final
        self._apply(inst, frames, reg.get("series_order"), remeasured=True)

    # ------------------------------------------------------------------ the consequences

    def _apply(self, inst: dict, frames: list[dict], order, *, remeasured: bool = False) -> None:
        """Store a slice's final result and apply its consequence for the case (the rules above)."""
        sop_uid = inst["sop_uid"]
        best_i = None
        for i, fr in enumerate(frames):
            if fr.get("status") == "ok" and not fr.get("provisional"):  # a provisional frame never decides
                cand = registration_summary(sop_uid, inst["series_uid"], i, fr)
                if best_i is None or _better(cand, registration_summary(sop_uid, inst["series_uid"], best_i,
                                                                        frames[best_i])):
                    best_i = i
        status = "ok" if best_i is not None else (frames[0].get("status", "failed") if frames else "failed")
        reason = None if best_i is not None else "; ".join(sorted({str(f.get("reason")) for f in frames})) or None
        result = {"status": status, "frames": frames}
        ev_summary = {"sop_instance_uid": sop_uid, "status": status,
                      "frames": [{"status": f.get("status"), "reason": f.get("reason"), "n_rods": f.get("n_rods"),
                                  "rms_residual_px": f.get("rms_residual_px"),
                                  "predicted_tre_mm": f.get("predicted_tre_mm"),
                                  "patient_T_fid": f.get("patient_T_fid")} for f in frames]}
        if remeasured:  # the final result of a slice first stored as provisional
            result["remeasured"] = ev_summary["remeasured"] = True

        def decide_and_store() -> str | None:
            case = self.store.case(inst["case_id"])
            update, outcome = None, None
            if case["phase"] in REG_PHASES and not case["closed"]:
                cur = case["data"].get("registration")
                if best_i is not None:
                    cand = registration_summary(sop_uid, inst["series_uid"], best_i, frames[best_i])
                    cand["series_order"] = order
                    same_series = cur is not None and inst["series_uid"] == cur.get("series_instance_uid")
                    if (_better(cand, cur) and case["data"].get("plan") and same_series
                            and _better(cand, case["data"].get("registration_offer"))):
                        # a better slice of the series the operator is planning on: offered, not
                        # imposed (accepting it voids the plan), as a joint registration is
                        update = {"expected_version": case["version"], "data": {"registration_offer": cand},
                                  "event": ("registration_offered", {"sop_instance_uid": sop_uid, "frame": best_i},
                                            "registration")}
                    elif _better(cand, cur) and not (case["data"].get("plan") and same_series):
                        data = {"registration": cand, "registration_alert": None, "registration_offer": None}
                        note = {}
                        if case["data"].get("plan"):
                            data["plan"] = None  # the pose changed: the operator must plan (and confirm) again
                            note = {"plan_invalidated": True}
                        update = self.workflow.update_for(case, "registered", {"sop_instance_uid": sop_uid,
                                                                               "frame": best_i, **note},
                                                          actor="registration", data=data)
                        outcome = "a new registration replaced the one the plan was made on"
                elif (case["phase"] == "planning" and cur is not None
                      and inst["series_uid"] != cur.get("series_instance_uid")
                      and (case["data"].get("registration_alert") or {}).get("series_instance_uid")
                      != inst["series_uid"]):
                    alert = {"sop_instance_uid": sop_uid, "series_instance_uid": inst["series_uid"],
                             "seq": inst["seq"], "reason": reason, "ts": time.time()}
                    update = self.workflow.update_for(case, "registration_failed", {"sop_instance_uid": sop_uid,
                                                                                    "reason": reason},
                                                      actor="registration", data={"registration_alert": alert})
                    outcome = f"a newer registration scan failed: {reason}"
            self.store.put_registration(sop_uid, result, summary=ev_summary, case_update=update)
            return outcome

        outcome = retry_on_conflict(decide_and_store, f"registration of {sop_uid}")
        if outcome:
            self._on_pose_change(inst["case_id"], outcome)
        self._emit("registration", case_id=inst["case_id"], sop_instance_uid=sop_uid, status=status,
                   applied=bool(outcome and best_i is not None), alert=bool(outcome and best_i is None),
                   seq=inst["seq"], provisional=False, remeasured=remeasured)

    def _process_joint(self, case_id: str, series_uid: str) -> None:
        """Register a complete registration series jointly; apply it as a registration."""
        case = self.store.case(case_id)
        if case["closed"] or case["phase"] not in REG_PHASES:
            return
        insts = [i for i in self.store.instances(case_id)
                 if i["series_uid"] == series_uid and i["role"] == "registration"]
        if any(not i.get("reg_status") for i in insts):
            return  # a slice of it is still queued: its registration schedules the joint one again
        if len(insts) < 2:
            return
        # slices that can add to the pose: at least 3 spots found in one frame; of a long series
        # (a whole volume through the fiducial), the JOINT_MAX_SLICES that matched the most rods
        scored = []
        for i in insts:
            frames = (self.store.registration(i["sop_uid"]) or {}).get("frames") or []
            spots = max((len(f.get("matches") or []) + len(f.get("unmatched_spots") or []) for f in frames), default=0)
            if spots >= 3:
                scored.append((max((f.get("n_rods") or 0 for f in frames), default=0), i["seq"], i))
        scored.sort(key=lambda x: (-x[0], x[1]))
        chosen = [x[2] for x in scored[:JOINT_MAX_SLICES]]
        if len(chosen) < 2:
            return
        n_series = len(insts)
        insts = sorted(chosen, key=lambda i: i["seq"])
        paths = {str(self.store.instance_path(i["sop_uid"])): i["sop_uid"] for i in insts}

        def where(name: str) -> dict:
            path, _, k = name.partition("#")
            return {"sop_instance_uid": paths.get(path, name), "frame": int(k) if k else 0}

        t0 = time.perf_counter()
        try:
            res = self._register_series(list(paths), self.design)
        except CtbotError as e:
            log.warning("joint registration of series %s failed: %s", series_uid, e)
            return
        for x in res.get("slices_rejected") or []:
            x["reason"] = _without_path(x.get("reason") or "", x["input"].partition("#")[0],
                                        where(x["input"])["sop_instance_uid"])
        joint = {"n_slices": len(res.get("slices_used") or []), "n_inputs": len(insts), "n_series": n_series,
                 "slices_used": [where(n) for n in res.get("slices_used") or []],
                 "slices_rejected": [{**where(x["input"]), "reason": x["reason"]} for x in res.get("slices_rejected") or []],
                 "status": res.get("status"), "reason": res.get("reason"),
                 "ms": round((time.perf_counter() - t0) * 1e3, 1)}
        log.info("joint registration of series %s: %s from %d of %d slices", series_uid, res.get("status"),
                 joint["n_slices"], len(insts))
        if res.get("status") != "ok":
            self.store.append_event(case_id, "joint_registration", joint, actor="registration")
            self._emit("registration", case_id=case_id, joint=True, status=res.get("status"), applied=False)
            return
        # the slice shown with the registration: the current registration's, if the joint one used
        # it (the window does not jump to another slice), else the one with the most matched spots
        counts: dict[str, int] = {}
        for m in res.get("matches") or []:
            counts[m["input"]] = counts.get(m["input"], 0) + 1
        used = [where(n) for n in res.get("slices_used") or []]
        shown = where(max(counts, key=counts.get)) if counts else used[0]
        order = series_order(self.store.instance_path(shown["sop_instance_uid"]))

        def decide_and_store() -> str | None:
            nonlocal cand
            case = self.store.case(case_id)
            if case["phase"] not in REG_PHASES or case["closed"]:
                return None
            cur = case["data"].get("registration")
            at = shown
            if cur and {"sop_instance_uid": cur.get("sop_instance_uid"), "frame": cur.get("frame") or 0} in used:
                at = {"sop_instance_uid": cur["sop_instance_uid"], "frame": cur.get("frame") or 0}
            cand = registration_summary(at["sop_instance_uid"], series_uid, at["frame"], res)
            cand["joint"] = joint
            cand["series_order"] = order
            if not _better(cand, cur):
                self.store.append_event(case_id, "joint_registration", {**joint, "applied": False},
                                        actor="registration")
                return None
            if case["data"].get("plan"):
                # the operator is planning on the current registration: it is not replaced behind
                # their back; the joint one is offered (the GUI says so; accepting it voids the plan)
                self.store.update_case(case_id, expected_version=case["version"],
                                       data={"registration_offer": cand},
                                       event=("joint_registration", {**joint, "applied": False, "offered": True},
                                              "registration"))
                return "offered"
            data = {"registration": cand, "registration_alert": None, "registration_offer": None}
            update = self.workflow.update_for(case, "registered", {"sop_instance_uid": at["sop_instance_uid"],
                                                                   "frame": at["frame"], "joint": joint},
                                              actor="registration", data=data)
            self.store.update_case(case_id, **update)
            return f"the joint registration of its series ({joint['n_slices']} slices) replaced it"

        cand: dict = {}
        outcome = retry_on_conflict(decide_and_store, f"joint registration of series {series_uid}")
        if outcome and outcome != "offered":
            self._on_pose_change(case_id, outcome)
        self._emit("registration", case_id=case_id, sop_instance_uid=cand.get("sop_instance_uid"), joint=True,
                   status="ok", applied=bool(outcome and outcome != "offered"), offered=outcome == "offered")

    def _process_control(self, inst: dict, path) -> None:
        case = self.store.case(inst["case_id"])
        try:
            m = self._measure(path, case)
        except CtbotError as e:
            m = {"status": "failed", "reason": str(e)}
        if m.get("reason"):
            m["reason"] = _without_path(m["reason"], path, inst["sop_uid"])
        m = {**m, "sop_instance_uid": inst["sop_uid"]}
        result = {"status": m.get("status", "failed"), "control": m, "frames": []}

        def decide_and_store() -> None:
            case = self.store.case(inst["case_id"])
            update = None
            if m.get("status") == "ok" and case["phase"] in CONTROL_PHASES:
                # the new measurement is the needle now: a needle kept for re-clicking is stale
                update = self.workflow.update_for(case, "control_measured", m, actor="registration",
                                                  data={"control": m, "needle": None})
            self.store.put_registration(inst["sop_uid"], result,
                                        summary={"sop_instance_uid": inst["sop_uid"], "status": result["status"],
                                                 "control": m}, case_update=update)

        retry_on_conflict(decide_and_store, f"control measurement of {inst['sop_uid']}")
        self._emit("control", case_id=inst["case_id"], sop_instance_uid=inst["sop_uid"], result=m)
