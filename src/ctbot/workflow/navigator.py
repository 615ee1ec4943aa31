"""The navigator: what the supervising computer does between the scanner, the operator and the robot.

:class:`Navigator` is the one object the servers talk to. It ties together three parts,
each in its own module so that each reads in one place:

- :mod:`ctbot.workflow.intake` — images from the SCP, stored durably, registered by a
  worker thread, their consequences applied through the state machine;
- :mod:`ctbot.workflow.robot_session` — the supervised, self-reconnecting robot link on
  its own event-loop thread (keepalive never starved);
- :mod:`ctbot.workflow.move` — the plan's digest and the move sequence from "confirm" to
  MOVE_TO_TARGET.

**The safety chain** (``docs/safety.md`` has the hazard table):

1. A plan is immutable and identified by its digest (:func:`~ctbot.workflow.move.plan_digest`).
2. Each case has a *confirmation epoch*. Any change that could make a confirmation stale —
   a new plan, an unplanned pick in any window (:meth:`Navigator.draft`), a new or failed
   registration, the robot link lost, an emergency stop — bumps it, logs
   ``confirmations_void`` and pushes it to every window (which unticks its confirmation).
   The epoch starts from the server's start time: no confirmation survives a restart.
3. :meth:`Navigator.confirm_move` carries the digest and the epoch the operator's window
   was shown; it is refused unless both are current and nothing blocks motion
   (:meth:`Navigator.blocked_reasons`: phase, plan reachable, no registration alert
   pending, robot configured, connected, not latched, no e-stop latched, no move running).
4. The move sequence checks a permit before every command leaves (same e-stop epoch,
   case still ``positioning``, same plan).
5. The emergency stop bumps the e-stop epoch *first*, then sends EMERGENCY (bypassing
   every lock), then logs; it latches in the navigator as in the robot. Only the operator
   releases it (:meth:`Navigator.release_robot`, also done by the ``reset`` event), which
   is the only code path that sends START_UP to a robot reporting a latched stop. An
   emergency stop the robot did not acknowledge is sent again first on the next connection.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import logging
import math
import threading
import time
from typing import Any, Callable

import numpy as np

from ctbot.errors import CtbotError, InputError, RobotFault, StateError, UnreachableError
from ctbot.workflow.intake import Intake, registration_summary
from ctbot.workflow.machine import TransitionError, Workflow, allowed_events
from ctbot.workflow.move import MoveAborted, plan_digest, run_move, status_json
from ctbot.workflow.robot_session import RobotLink, joints_json
from ctbot.workflow.store import CaseStore, ConflictError, check_case_id

__all__ = ["Navigator", "RobotLink", "registration_summary"]

log = logging.getLogger(__name__)


#: a tip click farther than this from the needle seen in the control scan is refused
TIP_CLICK_TOL_MM = 3.0
#: 1 sigma of a click per axis (half a pixel of 0.5 mm: the operator's share, paper §5)
CLICK_SIGMA_MM = 0.25
#: a displacement is planned from the robot's reported pose; it must still be there (mm, deg)
_SAME_POSE_MM = 0.05
_SAME_POSE_DEG = 0.05


def _psd(cov) -> np.ndarray:
    """The stored covariance (rounded JSON) made exactly symmetric and PSD again."""
    cov = np.asarray(cov, float)
    cov = 0.5 * (cov + cov.T)
    w, V = np.linalg.eigh(cov)
    return (V * np.clip(w, 0.0, None)) @ V.T


def _as_union_result(d: dict, view=None) -> dict:
    """A fiducial set's result in the server's terms: the pose of its union design (the base
    frame) under the key every consumer reads, ``patient_T_fid`` (``pose_frame`` says "base"),
    and, for one slice, ``fid_T_slice`` (the overlay of every member's rods); rods are named
    as the union design names them (``"2:a"``)."""
    if "patient_T_base" in d:
        d["patient_T_fid"] = d.pop("patient_T_base")
        d["pose_frame"] = "base"
        for m in d.get("matches") or []:  # rods named as the union design names them ("2:a")
            if "fiducial" in m:
                m["rod"] = f"{m['fiducial']}:{m['rod']}"
        if view is not None and d["patient_T_fid"] is not None:
            from ctbot.transforms import invert

            d["fid_T_slice"] = (invert(np.asarray(d["patient_T_fid"], float))
                                @ np.asarray(view.patient_T_slice, float)).tolist()
    return d


def _motion_of(plan: dict) -> dict | None:
    """The digest's extra content for a displacement plan: the clicks and the pose it starts from."""
    if plan.get("kind") != "displacement":
        return None
    dd = plan["displacement"]
    return {"kind": "displacement", "tip_patient": dd["tip_patient"], "target_patient": dd["target_patient"],
            "from_patient_T_guide": dd["from_patient_T_guide"], "from_depth_mm": dd["from_depth_mm"]}


class Navigator:
    """Scanner → registration → planning → robot, on a durable case store.

    Parameters
    ----------
    store : CaseStore
    design : Design
        The fiducial mounted on the robot.
    geometry : RobotGeometry, optional
        The positioner (default built-in).
    robot_connect : async callable, optional
        Returns a connected robot client; None: no robot (planning only).
    register : callable(path, design) -> list[dict], optional
        Registers a stored DICOM file, one result dict per frame (default
        :func:`ctbot.registration.api.register`).
    register_series : callable(paths, design) -> dict, optional
        Registers a complete series jointly, the JSON of ``ctbot register --joint``
        (default :func:`ctbot.registration.joint.register_joint`; none when a custom
        ``register`` is given without it).
    series_quiet_s : float, optional
        A series is complete when no slice of it came for this long (default
        :data:`ctbot.workflow.intake.JOINT_QUIET_S`).
    measure_control : callable(path, case) -> dict, optional
        Measures the needle in a control scan (default
        :func:`ctbot.workflow.control_scan.measure_control`).
    robot_backoff_s : (first, max)
        Reconnection delays of the robot link.
    registration_process : bool
        Run the default registration (one slice, and a series jointly) in a child process
        (:class:`~ctbot.workflow.registrar.RegistrationProcess`), started by :meth:`start`,
        so that it does not hold up the DICOM SCP's threads; ``ctbot serve`` does. Ignored
        with a custom ``register``. Default False: in the worker thread.
    lazy_remeasure : bool, optional
        Register each slice first without the spot re-measurement (a *provisional* result,
        stored and pushed at once, never the case's registration), and re-measure only the
        slices that could become the case's registration (:mod:`ctbot.workflow.intake`,
        "Lazy re-measurement"); the others when the server is idle, or when the operator
        opens them. Default: as ``registration_process`` (``ctbot serve``); ignored with a
        custom ``register``.
    """

    def __init__(self, store: CaseStore, design, *, geometry=None, robot_connect: Callable | None = None,
                 register: Callable | None = None, measure_control: Callable | None = None,
                 register_series: Callable | None = None, series_quiet_s: float | None = None,
                 robot_backoff_s: tuple[float, float] = (0.25, 5.0), registration_process: bool = False,
                 lazy_remeasure: bool | None = None):
        from ctbot.robot import builtin_geometry

        from ctbot.fiducial.fiducial_set import FiducialSet

        self.store = store
        self.workflow = Workflow(store)
        # a fiducial set is one rigid object in the base frame: its union design (base_T_fid the
        # identity), so that the registration's pose is patient_T_base and everything downstream
        # (planning, the move, the overlay) works as for one design
        self.fiducial = design
        self.design = design.union if isinstance(design, FiducialSet) else design
        self.geometry = builtin_geometry() if geometry is None else geometry
        self._listeners: list[Callable[[dict], None]] = []
        self._llock = threading.Lock()
        default_series = register_series is None and register is None
        self.registrar = None
        reg, reg_series, warm, order, ahead = register or self._default_register, register_series, None, None, None
        lazy = (registration_process if lazy_remeasure is None else bool(lazy_remeasure)) and register is None
        final, ahead_final = (self._default_register if lazy else None), None
        if lazy:
            reg = self._default_register_provisional
        if default_series:
            reg_series = self._default_register_series
        if registration_process and register is None:
            from ctbot.workflow.intake import series_order, warm_up
            from ctbot.workflow.registrar import RegistrationProcess

            self.registrar = RegistrationProcess(
                self.fiducial, register=(Navigator._default_register_provisional if lazy
                                         else Navigator._default_register),
                register_series=Navigator._default_register_series, warm_up=warm_up, read=series_order,
                final=Navigator._default_register if lazy else None)
            reg, order = self.registrar.register, self.registrar.read  # in this thread until the child is warm
            ahead = self.registrar.prefetch
            if lazy:
                final, ahead_final = self.registrar.register_final, self.registrar.prefetch_final
            if default_series:
                reg_series = self.registrar.register_series
        self.intake = Intake(store, self.fiducial, register=reg, measure=measure_control or self._default_measure,
                             emit=self._emit, on_pose_change=self.invalidate, register_series=reg_series,
                             series_quiet_s=series_quiet_s, warm_up=warm, series_order=order, prefetch=ahead,
                             register_final=final, prefetch_final=ahead_final)
        self.robot = (RobotLink(robot_connect, self._on_robot_event, on_connected=self._on_robot_connected,
                                backoff_s=robot_backoff_s) if robot_connect else None)
        self._lock = threading.RLock()  # epochs, latch, move
        self._epoch_base = int(time.time() * 1000)  # no confirmation given before a restart can match
        self._epochs: dict[str, int] = {}
        self._drafts: dict[str, str] = {}  # case id -> who has unplanned picks (motion blocked meanwhile)
        self._void_reason: dict[str, str] = {}
        self._headers: dict[str, dict] = {}  # sop uid -> header_summary (a stored instance never changes)
        self._hlock = threading.Lock()
        self.estop_epoch = 0
        self.estop_latched = False
        self.estop_unacknowledged = False
        self._move_future: concurrent.futures.Future | None = None
        self._link_up = False

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> "Navigator":
        """Queue every stored instance without a result, start the worker and the robot link."""
        todo = len(self.store.unregistered())
        self.store.append_event(None, "server_started", {"unprocessed_instances": todo}, "system")
        for c in self.store.cases():
            if not c["closed"] and c["phase"] == "positioning":
                # never re-send a motion after a restart: say so, let the operator decide (cancel / e-stop)
                self.store.append_event(c["id"], "alarm", {"what": "the server restarted during a move",
                                                           "why": "the move's outcome is unknown; the robot is not "
                                                                  "moved again. Cancel to re-plan, or stop."},
                                        "navigator")
        if self.registrar is not None:
            self.registrar.start()
        self.intake.start()
        if self.robot is not None:
            self.robot.start()
        return self

    def close(self) -> None:
        self.intake.close()
        if self.registrar is not None:
            self.registrar.close()
        if self.robot is not None:
            self.robot.close()

    def wait_idle(self, timeout: float = 60.0) -> bool:
        """Block until every queued instance is processed (tests, benchmarks)."""
        return self.intake.wait_idle(timeout)

    # ------------------------------------------------------------------ live updates

    def listen(self, cb: Callable[[dict], None]) -> Callable[[], None]:
        """Register ``cb(message)`` for live updates (called from any thread); returns an unsubscribe."""
        with self._llock:
            self._listeners.append(cb)

        def off() -> None:
            with self._llock:
                if cb in self._listeners:
                    self._listeners.remove(cb)

        return off

    def _emit(self, type_: str, **payload) -> None:
        msg = {"type": type_, "ts": time.time(), **payload}
        with self._llock:
            listeners = list(self._listeners)
        for cb in listeners:
            try:
                cb(msg)
            except Exception:  # noqa: BLE001 - a broken listener must not break the server
                log.exception("live-update listener failed")

    # ------------------------------------------------------------------ cases and images

    def active_case(self) -> dict | None:
        open_ = [c for c in self.store.cases() if not c["closed"]]
        return open_[0] if open_ else None

    def new_case(self, label: str = "", actor: str = "operator") -> dict:
        case = self.store.create_case(label=label, actor=actor)
        self._emit("case", case_id=case["id"], phase=case["phase"], source="operator")
        return case

    def case_view(self, case_id: str) -> dict:
        """The case as the GUI shows it: row, phase, allowed events, instances, robot, motion."""
        case = self.store.case(case_id)
        insts = self.store.instances(case_id)
        patient = {"name": None, "id": None}
        for inst in insts:  # what a viewer shows of each image (series, position): read once per instance
            h = self.instance_header(inst["sop_uid"])
            inst.update(series_number=h.get("series_number"), series_description=h.get("series_description"),
                        position_mm=h.get("position_mm"))
            for k in ("name", "id"):
                patient[k] = patient[k] or h.get(f"patient_{k}")
        return {"case": case, "allowed": allowed_events(case["phase"]), "instances": insts,
                "n_instances": len(insts), "n_registered": sum(1 for i in insts if i.get("reg_status")),
                "patient": patient, "robot": self.robot_status(), "motion": self.motion_view(case)}

    def remeasure(self, sop_uid: str) -> str | None:
        """The operator opened a slice: if its result is provisional, re-measure it now.
        Returns ``"now"`` when it is (its final result follows as a ``registration`` event),
        else None (its result is final)."""
        return "now" if self.intake.remeasure(sop_uid) else None

    def instance_header(self, sop_uid: str) -> dict:
        """:func:`ctbot.imaging.dicom.header_summary` of a stored instance (patient, series, position
        along the slice normal), read once and cached; ``{}`` when its file cannot be read."""
        with self._hlock:
            h = self._headers.get(sop_uid)
        if h is not None:
            return h
        from ctbot.imaging.dicom import header_summary

        try:
            h = header_summary(self.store.instance_path(sop_uid))
        except Exception as e:  # noqa: BLE001 - a damaged file still lists; its reason is its registration's
            log.warning("instance %s: header not readable (%s)", sop_uid, e)
            h = {}
        with self._hlock:
            if len(self._headers) > 20000:
                self._headers.clear()
            self._headers[sop_uid] = h
        return h

    def receive_instance(self, data: bytes, **kw) -> dict:
        """Store one received instance durably and queue it (see :meth:`ctbot.workflow.intake.Intake.receive`)."""
        return self.intake.receive(data, **kw)

    @staticmethod
    def _default_register(path, design) -> list[dict]:
        from ctbot.fiducial.fiducial_set import FiducialSet
        from ctbot.registration.api import register_frames

        if not isinstance(design, FiducialSet):
            return [r.to_dict() for r in register_frames(path, design)]
        from ctbot.errors import CtbotError
        from ctbot.registration.joint import register_joint, views_from_files

        views, unreadable, timing = views_from_files([path], design)
        if unreadable and not views:
            raise CtbotError(unreadable[0]["reason"])
        return [_as_union_result(register_joint([v], design, joint=False, timing_ms=timing).to_dict(), v)
                for v in views]

    @staticmethod
    def _default_register_provisional(path, design) -> list[dict]:
        """As :meth:`_default_register`, without the spot re-measurement: a frame whose result it
        would change says ``"provisional": true`` (the others are exactly the full registration's).
        A fiducial set's slices are registered in full (final)."""
        from ctbot.fiducial.fiducial_set import FiducialSet
        from ctbot.registration.api import register_frames

        if isinstance(design, FiducialSet):
            return Navigator._default_register(path, design)
        out = []
        for r in register_frames(path, design, respot=None):
            d = r.to_dict()
            if r.stats.get("respot_deferred"):
                d["provisional"] = True
            out.append(d)
        return out

    @staticmethod
    def _default_register_series(paths, design) -> dict:
        from ctbot.registration.joint import register_joint, views_from_files

        views, unreadable, timing = views_from_files(paths, design)
        if not views:
            return {"status": "failed", "reason": "no slice of the series could be read", "slices_used": [],
                    "slices_rejected": unreadable}
        d = _as_union_result(register_joint(views, design, timing_ms=timing).to_dict())
        d["slices_rejected"] = d["slices_rejected"] + unreadable
        return d

    def _default_measure(self, path, case: dict) -> dict:
        from ctbot.workflow.control_scan import measure_control

        return measure_control(path, case, design=self.design)

    def slice_and_frame_count(self, sop_uid: str, frame: int = 0):
        """Frame ``frame`` of a stored instance as a CTSlice, and how many frames it has."""
        from ctbot.imaging.dicom import read_slices

        slices = read_slices(self.store.instance_path(sop_uid))
        if not 0 <= int(frame) < len(slices):
            raise InputError(f"instance {sop_uid} has {len(slices)} frame(s), frame {frame} asked")
        return slices[int(frame)], len(slices)

    def slice_of(self, sop_uid: str, frame: int = 0):
        return self.slice_and_frame_count(sop_uid, frame)[0]

    def rc_to_patient(self, sop_uid: str, frame: int, row: float, col: float) -> list[float]:
        """Patient coordinates (mm) of pixel (row, col) of a stored slice."""
        for name, v in (("row", row), ("col", col)):
            if not isinstance(v, (int, float)) or not math.isfinite(v):
                raise InputError(f"`{name}` must be a finite number of pixels, got {v!r}")
        slc = self.slice_of(sop_uid, frame)
        return [float(x) for x in slc.rc_to_patient(np.array([[row, col]], float))[0]]

    # ------------------------------------------------------------------ confirmations

    def confirm_epoch(self, case_id: str) -> int:
        with self._lock:
            return self._epochs.get(case_id, self._epoch_base)

    def invalidate(self, case_id: str, reason: str, actor: str = "navigator") -> int:
        """Void every outstanding confirmation of a case (every window): bump its epoch, log, push."""
        with self._lock:
            epoch = self._epochs.get(case_id, self._epoch_base) + 1
            self._epochs[case_id] = epoch
            self._void_reason[case_id] = reason
        self.store.append_event(case_id, "confirmations_void", {"reason": reason, "epoch": epoch}, actor)
        self._emit("confirmations_void", case_id=case_id, epoch=epoch, reason=reason)
        return epoch

    def _invalidate_open(self, reason: str) -> None:
        for c in self.store.cases():
            if not c["closed"] and c["phase"] in ("planning", "positioning"):
                self.invalidate(c["id"], reason)

    def blocked_reasons(self, case: dict) -> list[str]:
        """Why a move cannot be confirmed now (empty: it can), as sentences for the operator."""
        return [text for _, text in self._blocked(case)]

    def _blocked(self, case: dict) -> list[tuple[type, str]]:
        """``(error type, sentence)`` per reason: StateError, UnreachableError or RobotFault."""
        out: list[tuple[type, str]] = []
        if case["phase"] != "planning":
            out.append((StateError, f"the case is in phase {case['phase']!r} (a move is confirmed in 'planning')"))
        plan = case["data"].get("plan")
        if not plan:
            out.append((StateError, "no plan: pick an entry point and a target, then plan"))
        elif plan.get("status") != "ok":
            out.append((UnreachableError, f"the plan cannot be executed: {plan.get('reason')}"))
        elif not plan.get("digest"):
            out.append((StateError, "the plan has no digest (made by an older version): plan again"))
        elif plan["digest"] != self._digest_now(case, plan):
            out.append((StateError, "the plan no longer matches the current registration, fiducial mounting or "
                                    "robot geometry: plan again"))
        moved = self._robot_moved_since(plan) if plan and plan.get("kind") == "displacement" else None
        if moved:
            out.append((StateError, f"the robot has moved since this displacement was planned ({moved}): the move "
                                    "is relative to where the needle was; click the tip and the target again"))
        if case["id"] in self._drafts:
            out.append((StateError, f"the entry or target is being changed in a window ({self._drafts[case['id']]}) "
                                    "and is not planned yet: plan it, or discard the picks in that window"))
        if (case["data"].get("registration") or {}).get("provisional"):
            out.append((StateError, "the case's registration is provisional (its spots not re-measured yet): "
                                    "wait for its final result and plan again"))
        alert = case["data"].get("registration_alert")
        if alert:
            out.append((StateError, f"a newer registration scan failed ({alert.get('reason')}): keep the current "
                                    "registration or rescan"))
        if self.robot is None:
            out.append((RobotFault, "no robot is configured on this server (ctbot serve --robot HOST:PORT)"))
        elif not self.robot.connected:
            out.append((RobotFault, "the robot link is down: the robot's state is unknown (reconnecting)"))
        elif self.robot.state == "latched":
            out.append((RobotFault, f"the robot reports a latched stop ({self.robot.state_text}): the operator must "
                                    "release it"))
        if self.estop_latched:
            out.append((RobotFault, "an emergency stop is latched: the operator must reset (or release the robot)"))
        if self._move_future is not None and not self._move_future.done():
            out.append((StateError, "a move is already running"))
        return out

    def _digest_now(self, case: dict, plan: dict) -> str | None:
        """The digest the stored plan would have with today's registration, design and geometry."""
        reg = case["data"].get("registration")
        return self._digest_of(reg, plan) if reg else None

    def _digest_of(self, reg: dict, plan: dict) -> str:
        """A plan's digest on registration ``reg`` with this server's design and geometry."""
        return plan_digest(registration=reg, entry_patient=plan["entry_patient"], target_patient=plan["target_patient"],
                           base_T_guide=plan.get("base_T_guide"), base_T_fid=self.design.base_T_fid,
                           geometry_fingerprint=self.geometry.fingerprint, motion=_motion_of(plan))

    def motion_view(self, case: dict) -> dict:
        """What the GUI needs to offer (or refuse) a move: epoch, digest, blocked reasons."""
        plan = case["data"].get("plan") or {}
        blocked = self.blocked_reasons(case)
        return {"epoch": self.confirm_epoch(case["id"]), "digest": plan.get("digest"), "plan_id": plan.get("plan_id"),
                "blocked": blocked, "confirmable": not blocked,
                "last_void_reason": self._void_reason.get(case["id"])}

    def draft(self, case_id: str, *, actor: str = "operator", discard: bool = False) -> int:
        """A window changed the entry or target without planning: void every confirmation of the case.

        Until the picks are planned (:meth:`plan`) or that window discards them
        (``discard=True``), motion is blocked in every window: the operator's intent has
        changed, the current plan may no longer be wanted. Returns the new epoch.
        """
        self.store.case(check_case_id(case_id))
        with self._lock:
            if discard:
                self._drafts.pop(case_id, None)
            else:
                self._drafts[case_id] = actor
        reason = ("the unplanned picks were discarded: the current plan is shown again" if discard else
                  "the entry or target was changed in a window and is not planned yet")
        return self.invalidate(case_id, reason, actor)

    def keep_registration(self, case_id: str, sop_instance_uid: str, *, actor: str = "operator") -> dict:
        """The operator saw the failed newer registration ``sop_instance_uid`` and keeps the current pose."""
        case = self.store.case(check_case_id(case_id))
        alert = case["data"].get("registration_alert")
        if not alert:
            raise StateError("no registration alert is pending in this case")
        if alert.get("sop_instance_uid") != sop_instance_uid:
            raise StateError(f"the pending alert is about {alert.get('sop_instance_uid')}, not {sop_instance_uid}; "
                             "reload and look at it")
        case, _ = self.workflow.apply(case_id, "keep_registration", {"failed_sop_instance_uid": sop_instance_uid,
                                                                     "reason": alert.get("reason")},
                                      actor=actor, data={"registration_alert": None}, expected_version=case["version"])
        self.invalidate(case_id, "the operator kept the registration after a failed newer scan", actor)
        self._emit("phase", case_id=case_id, phase=case["phase"])
        return case

    def accept_registration_offer(self, case_id: str, *, actor: str = "operator") -> dict:
        """Use the registration offered while the operator was planning (the joint registration
        of the series, or a better slice of it): it becomes the case's registration and the plan
        made on the old one is void."""
        case = self.store.case(check_case_id(case_id))
        offer = case["data"].get("registration_offer")
        if not offer:
            raise StateError("no registration is offered in this case")
        if offer.get("provisional"):
            raise StateError("the registration offered is provisional (its spots not re-measured yet): "
                             "it cannot be used; wait for its final result")
        if case["phase"] not in ("registration_scan", "planning"):
            raise TransitionError(f"a registration can only be changed while planning; the case is in {case['phase']!r}")
        note = {"plan_invalidated": True} if case["data"].get("plan") else {}
        case, _ = self.workflow.apply(case_id, "registered", {"sop_instance_uid": offer.get("sop_instance_uid"),
                                                              "frame": offer.get("frame"), "joint": offer.get("joint"),
                                                              "accepted_offer": True, **note},
                                      actor=actor, data={"registration": offer, "registration_offer": None,
                                                         "plan": None, "registration_alert": None},
                                      expected_version=case["version"])
        which = "the joint registration of the series" if offer.get("joint") else "a better slice's registration"
        self.invalidate(case_id, f"the operator chose {which}: plan again", actor)
        self._emit("phase", case_id=case_id, phase=case["phase"])
        return case

    # ------------------------------------------------------------------ planning

    def plan(self, case_id: str, entry_patient, target_patient, *, actor: str = "operator",
             expected_version: int | None = None) -> dict:
        """Plan a trajectory on the case's current registration; log ``plan``; void confirmations.

        The plan (reachable or not, with its reason and nearest alternative) is stored in
        the case with its digest; only a reachable plan can be confirmed.
        """
        from ctbot.planning.trajectory import plan_trajectory

        case = self.store.case(check_case_id(case_id))
        reg, cov = self._planning_registration(case, "planning needs phase 'planning'")
        p = plan_trajectory(entry_patient, target_patient, reg["patient_T_fid"], cov,
                            base_T_fid=self.design.base_T_fid, geometry=self.geometry)
        d = p.to_dict()
        return self._record_plan(case_id, reg, d, {"entry_patient": d["entry_patient"],
                                                   "target_patient": d["target_patient"]},
                                 data={}, actor=actor, expected_version=expected_version,
                                 note=lambda pid: f"a new plan ({pid}) was made")

    def _planning_registration(self, case: dict, phase_rule: str) -> tuple[dict, np.ndarray]:
        """The case's registration and its covariance (symmetric PSD), if a plan can be made now."""
        if case["phase"] != "planning":
            raise TransitionError(f"{phase_rule}; the case is in {case['phase']!r}")
        reg = case["data"].get("registration")
        if not reg or reg.get("status") != "ok":
            raise StateError("no successful registration in this case yet: send a registration scan first")
        if reg.get("provisional"):  # never planned on: only a re-measured (final) registration is
            raise StateError("the case's registration is provisional (its spots not re-measured yet): "
                             "wait for its final result, then plan")
        if reg.get("pose_covariance") is None:
            raise StateError("the case's registration has no pose covariance: cannot predict the error; rescan")
        return reg, _psd(reg["pose_covariance"])

    def _record_plan(self, case_id: str, reg: dict, d: dict, payload: dict, *, data: dict, actor: str,
                     expected_version: int | None, note) -> dict:
        """Give plan ``d`` its digest and id, store it as the case's plan (event ``plan``: the
        common fields and ``payload``; ``data`` merged into the case), and void every
        confirmation (``note(plan_id)`` says why)."""
        d["digest"] = self._digest_of(reg, d)
        d["plan_id"] = d["digest"][:12]
        d["registration_sop_instance_uid"] = reg["sop_instance_uid"]
        d["geometry_fingerprint"] = self.geometry.fingerprint
        self.workflow.apply(case_id, "plan", {"plan_id": d["plan_id"], "digest": d["digest"], "status": d["status"],
                                              "reason": d["reason"], **payload,
                                              "insertion_depth_mm": d["insertion_depth_mm"],
                                              "predicted_error": d["predicted_error"]},
                            actor=actor, data={"plan": d, "control": None, **data}, expected_version=expected_version)
        with self._lock:
            self._drafts.pop(case_id, None)  # the picks are planned now
        self.invalidate(case_id, note(d["plan_id"]), actor)
        self._emit("plan", case_id=case_id, plan=d)
        return d

    def plan_displacement(self, case_id: str, tip_patient, target_patient, *, actor: str = "operator",
                          expected_version: int | None = None) -> dict:
        """The paper's point-and-click move, as a plan: translate the needle from the clicked tip
        to the clicked target (CT-Bot paper §4.3; :func:`ctbot.planning.displacement.plan_displacement`).

        Needs what a radiologist would check: a successful registration, a needle the robot
        placed in this case (its executed plan gives the insertion depth), a scan showing that
        needle measured (the tip click must lie on it, within ``TIP_CLICK_TOL_MM``), and the
        robot's current pose (the move starts from where the robot reports it is). Stored as
        the case's plan (``kind: "displacement"``) with its digest, which covers the clicks and
        that starting pose: it is confirmed, voided and executed exactly like a trajectory,
        and refused if the robot moves in between.
        """
        from ctbot.planning.displacement import plan_displacement

        case = self.store.case(check_case_id(case_id))
        reg, cov = self._planning_registration(
            case, "a displacement is planned in phase 'planning' (after a control scan: 'replan')")
        done = self._placed_needle(case)
        tip = np.asarray(tip_patient, float)
        target = np.asarray(target_patient, float)
        needle = self._seen_needle(case)
        self._check_tip_on_needle(needle, tip)
        client = self.robot.client if self.robot is not None and self.robot.connected else None
        if client is None or client.position is None:
            raise RobotFault("the robot's current pose is unknown (no robot link, or it has not reported its "
                             "position): the displacement starts from where the robot is")
        # the clicks' share: a click is good to CLICK_SIGMA_MM per axis; the tip's also carries the
        # control scan's own uncertainty of where the needle ends
        tip_sigma = float(needle.get("tip_sigma_mm") or 0.0)
        cov_target = CLICK_SIGMA_MM**2 * np.eye(3)
        cov_tip = cov_target + tip_sigma**2 / 3 * np.eye(3)
        d = plan_displacement(tip, target, reg["patient_T_fid"], cov, base_T_fid=self.design.base_T_fid,
                              cov_tip_patient=cov_tip, cov_target_patient=cov_target,
                              patient_T_guide_now=client.position, depth_now_mm=done["insertion_depth_mm"],
                              geometry=self.geometry,
                              joints_now=None if client.joints is None else client.joints["q"][:5])
        # the control scan after this move is judged against the clicked target, on the new line
        dirp = np.asarray(d["direction_patient"], float)
        d["control_target_patient"] = [round(float(x), 4) for x in target]
        d["control_entry_patient"] = [round(float(x), 4) for x in target - d["skin_to_target_mm"] * dirp]
        dd = d["displacement"]
        return self._record_plan(case_id, reg, d, {"kind": "displacement", "tip_patient": dd["tip_patient"],
                                                   "target_patient": dd["target_patient"],
                                                   "delta_base_mm": dd["delta_base_mm"],
                                                   "from_plan_id": done["plan_id"]},
                                 data={"needle": needle}, actor=actor, expected_version=expected_version,
                                 note=lambda pid: f"a new displacement ({pid}) was planned")

    def _placed_needle(self, case: dict) -> dict:
        """The plan the robot last executed in this case (it holds the needle there)."""
        pos = case["data"].get("position") or {}
        plan = case["data"].get("plan") or {}
        executed = case["data"].get("executed_plan") or (plan if pos.get("plan_id") == plan.get("plan_id") else None)
        if not pos.get("ok") or not executed:
            raise StateError("the robot has not placed a needle in this case yet: plan and execute a trajectory "
                             "first, then click on the needle's tip in a scan showing it")
        return executed

    @staticmethod
    def _seen_needle(case: dict) -> dict:
        """The needle as the last measured control scan shows it (kept as ``needle`` once a
        displacement is planned from it, so that the clicks can be made again)."""
        ctl = case["data"].get("control")
        if ctl and ctl.get("status") == "ok" and ctl.get("tip_patient") is not None:
            return ctl
        kept = case["data"].get("needle")
        if kept:
            return kept
        if ctl and ctl.get("status") == "ok":
            raise StateError("the control scan cuts the needle across and does not show its tip: scan a series "
                             "over the tip (or a slice along the needle), then click on the tip")
        raise StateError("no scan showing the needle has been measured in this case: send a control scan of "
                         "the needle, then click on its tip")

    @staticmethod
    def _check_tip_on_needle(ctl: dict, tip: np.ndarray) -> None:
        t = np.asarray(ctl["tip_patient"], float)
        a = np.asarray(ctl["axis_patient"], float)
        a = a / np.linalg.norm(a)
        v = tip - t
        along = float(v @ a)
        off = float(np.linalg.norm(v - along * a)) if along <= 0 else float(np.linalg.norm(v))
        if off > TIP_CLICK_TOL_MM:
            raise InputError(f"the tip click is {off:.1f} mm from the needle the control scan shows (its tip at "
                             f"{np.round(t, 1).tolist()} mm, patient): click on the needle's tip, or use the "
                             f"detected tip")

    # ------------------------------------------------------------------ robot state

    def robot_status(self) -> dict:
        st: dict[str, Any] = {"configured": self.robot is not None, "estop_latched": self.estop_latched,
                              "estop_unacknowledged": self.estop_unacknowledged}
        if self.robot is None:
            st.update(connected=False, state="none", state_text="", error=None, patient_T_guide=None, joints=None,
                      moving=False)
            return st
        st.update(self.robot.status())
        connected = st["connected"]
        st["moving"] = st["state"] == "moving" if connected else None  # as the robot says; None: unknown
        client = self.robot.client if connected else None
        # what the robot said last on this link (the 10 Hz events are only for pushing to the GUI)
        pose = None if client is None or client.position is None else np.asarray(client.position).tolist()
        st["patient_T_guide"] = pose
        st["position_is_current"] = pose is not None
        st["joints"] = joints_json(client.joints) if client is not None else None
        st["reconnect_attempts"] = self.robot.attempts
        return st

    def _on_robot_event(self, kind: str, payload: dict) -> None:
        if kind == "position":
            self._emit("robot", **self.robot_status())
            return
        if kind == "state":
            if payload["state"] == "latched":
                self._invalidate_open(f"the robot reports a latched stop ({payload['text']})")
            self._emit("robot", **self.robot_status())
            return
        if kind == "connection":
            case = self.active_case()
            self.store.append_event(case["id"] if case else None, "robot_link", payload, "robot")
            was_up, self._link_up = self._link_up, bool(payload.get("connected"))
            if was_up and not self._link_up:  # once per loss, not per failed reconnection attempt
                self._invalidate_open("the robot link was lost: the robot's state is unknown")
            self._emit("robot", **self.robot_status())

    async def _on_robot_connected(self, client) -> None:
        """First thing on every new connection: an emergency stop the robot never acknowledged is sent again."""
        if self.estop_unacknowledged:
            s = await client.emergency()
            self.estop_unacknowledged = False
            case = self.active_case()
            self.store.append_event(case["id"] if case else None, "robot_status",
                                    {"command": "EMERGENCY", "resent_on_reconnect": True, **status_json(s)}, "robot")

    # ------------------------------------------------------------------ motion

    def confirm_move(self, case_id: str, digest: str, epoch: int, *, actor: str = "operator"
                     ) -> concurrent.futures.Future:
        """The operator confirms the plan ``digest`` as shown at confirmation ``epoch``: move the robot.

        Refused (nothing moves, nothing changes) unless the case's current plan has this
        digest, the epoch is current and :meth:`blocked_reasons` is empty. Logs
        ``confirm_move`` (planning → positioning), then runs the move sequence
        (:func:`ctbot.workflow.move.run_move`) on the robot thread. Returns a future
        resolved with the outcome.
        """
        case = self.store.case(check_case_id(case_id))
        plan = case["data"].get("plan") or {}
        if case["phase"] != "planning":
            raise TransitionError(f"a move can be confirmed in phase 'planning' only; the case is in {case['phase']!r}")
        if not plan:
            raise StateError("no plan to confirm: pick an entry point and a target first")
        if plan.get("digest") != digest:
            raise StateError(f"the plan changed since it was shown (current {plan.get('plan_id')}, confirmed "
                             f"{str(digest)[:12]!r}); review the new plan and confirm again")
        with self._lock:
            current = self.confirm_epoch(case_id)
            if epoch != current:
                raise StateError("this confirmation was given before a change "
                                 f"({self._void_reason.get(case_id, 'server restarted')}); review the plan and "
                                 "confirm again")
            blocked = self._blocked(case)
            if blocked:  # the first reason's kind decides the answer (409 / 422 / 503); all are said
                raise blocked[0][0]("cannot move: " + "; ".join(text for _, text in blocked))
            estop0 = self.estop_epoch
            reg = case["data"]["registration"]
            if reg.get("provisional"):  # _blocked says so too; this is the last door before the robot
                raise StateError("cannot move: the case's registration is provisional")
            self.workflow.apply(case_id, "confirm_move", {"plan_id": plan["plan_id"], "digest": digest,
                                                          "confirm_epoch": epoch, "confirmed_by": actor},
                                actor=actor, expected_version=case["version"])
            self._emit("phase", case_id=case_id, phase="positioning")
            self._move_future = self.robot.submit(self._move(case_id, plan, np.asarray(
                reg["patient_T_fid"], float), estop0))
            return self._move_future

    def _permit(self, case_id: str, digest: str, estop0: int) -> Callable[[str], None]:
        """The check made immediately before each command of a move leaves (see :mod:`ctbot.workflow.move`)."""
        def permit(what: str) -> None:
            if self.estop_epoch != estop0 or self.estop_latched:
                raise MoveAborted(f"an emergency stop was pressed: {what} not sent")
            c = self.store.case(case_id)
            if c["phase"] != "positioning":
                raise MoveAborted(f"the case left 'positioning' (now {c['phase']!r}): {what} not sent")
            plan = c["data"].get("plan") or {}
            if plan.get("digest") != digest:
                raise MoveAborted(f"the plan changed: {what} not sent")
            if plan.get("kind") == "displacement":
                moved = self._robot_moved_since(plan)
                if moved:
                    raise MoveAborted(f"the robot moved since the displacement was planned ({moved}): {what} not sent")
        return permit

    def _robot_moved_since(self, plan: dict) -> str | None:
        """Why the robot's reported pose is not the one a displacement plan starts from (None: it is)."""
        client = self.robot.client if self.robot is not None and self.robot.connected else None
        if client is None or client.position is None:
            return "its current pose is unknown"
        G0 = np.asarray(plan["displacement"]["from_patient_T_guide"], float)
        G = np.asarray(client.position, float)
        dist = float(np.linalg.norm(G[:3, 3] - G0[:3, 3]))
        ang = math.degrees(math.acos(min(1.0, max(-1.0, float(G[:3, 2] @ G0[:3, 2])))))
        if dist > _SAME_POSE_MM or ang > _SAME_POSE_DEG:
            return f"guide exit {dist:.2f} mm, direction {ang:.2f} deg from the pose planned from"
        return None

    def _log_robot(self, case_id: str, kind: str, payload: dict) -> None:
        self.store.append_event(case_id, kind, payload, "robot" if kind.startswith("robot_") else "navigator")
        self._emit("audit", case_id=case_id, kind=kind, payload=payload)

    async def _move(self, case_id: str, plan: dict, patient_T_fid: np.ndarray, estop0: int) -> dict:
        """Runs on the robot loop. Every command and answer goes to the audit log."""
        step = ["connect"]

        def log_event(kind: str, payload: dict) -> None:
            if kind == "command_sent":
                step[0] = payload["command"]
            self._log_robot(case_id, kind, payload)

        try:
            client = self.robot.client_or_raise()
            out = await run_move(client, plan=plan, patient_T_fid=patient_T_fid, base_T_fid=self.design.base_T_fid,
                                 geometry=self.geometry, permit=self._permit(case_id, plan["digest"], estop0),
                                 log_event=log_event)
            out = {"ok": True, "plan_id": plan["plan_id"], **out}
            try:
                self.workflow.apply(case_id, "move_done", {"plan_id": plan["plan_id"]}, actor="robot",
                                    data={"position": out, "needle": None, "executed_plan": {
                                        k: plan.get(k) for k in ("plan_id", "kind", "insertion_depth_mm",
                                                                 "target_patient", "entry_patient")}})
            except TransitionError as e:  # e.g. emergency stop meanwhile: leave the phase alone
                self._log_robot(case_id, "alarm", {"what": "move finished but the case has moved on", "why": str(e)})
            self._emit("phase", case_id=case_id, phase=self.store.case(case_id)["phase"])
            self._emit("robot", **self.robot_status())
            return out
        except (CtbotError, OSError, asyncio.TimeoutError) as e:
            what = "move aborted before a command left" if isinstance(e, MoveAborted) else "move failed"
            log.error("%s: %s: %s", what, step[0], e)
            self._log_robot(case_id, "alarm", {"what": what, "step": step[0], "why": str(e),
                                               "code": getattr(e, "code", None), "subcode": getattr(e, "subcode", None)})
            try:
                if self.store.case(case_id)["phase"] == "positioning":
                    self.workflow.apply(case_id, "move_failed", {"step": step[0], "reason": str(e)}, actor="robot")
            except (TransitionError, ConflictError) as e2:
                log.warning("move_failed not applied: %s", e2)
            self._emit("phase", case_id=case_id, phase=self.store.case(case_id)["phase"])
            self._emit("robot", **self.robot_status())
            return {"ok": False, "reason": f"{step[0]}: {e}"}

    def emergency_stop(self, case_id: str | None = None, *, actor: str = "operator") -> dict:
        """Stop the robot now and latch it; put the cases it may be moving for in ``emergency_stop``.

        The e-stop epoch is bumped first (no further command of a running move can leave),
        then EMERGENCY is sent, bypassing every lock; then the transitions and the robot's
        answer are logged. Works in every phase, with or without a case, with or without a
        robot link (then it is logged as an alarm and sent again on reconnection).

        Nothing about the request can prevent the stop: a malformed or unknown ``case_id``
        is reported (``case_error``), never refused. The cases put in ``emergency_stop`` are
        every open case in ``positioning`` (the robot may be moving for it, whatever window
        pressed the stop) and the named case — or, with neither, the active case.
        """
        with self._lock:
            self.estop_epoch += 1
            self.estop_latched = True
            self.estop_unacknowledged = self.robot is not None
        fut = None
        if self.robot is not None:
            async def _estop():
                return await self.robot.client_or_raise().emergency()

            fut = self.robot.submit(_estop())
        out: dict[str, Any] = {}
        targets: list[str] = []
        if case_id is not None:
            try:
                targets.append(self.store.case(check_case_id(str(case_id)))["id"])
            except CtbotError as e:  # the stop is sent anyway; say what was wrong with the request
                out["case_error"] = str(e)
        targets += [c["id"] for c in self.store.cases() if not c["closed"] and c["phase"] == "positioning"]
        if not targets and (active := self.active_case()):
            targets.append(active["id"])
        targets = list(dict.fromkeys(targets))
        out["case_id"] = targets[0] if targets else None
        out["cases"] = {}
        for cid in targets:
            try:
                case, _ = self.workflow.apply(cid, "emergency_stop", {"by": actor}, actor=actor)
                out["cases"][cid] = case["phase"]
            except CtbotError as e:
                log.error("emergency stop: case %s not updated: %s", cid, e)
                out["cases"][cid] = f"not updated: {e}"
        if out["case_id"]:
            out["phase"] = out["cases"][out["case_id"]]
        if not targets or "case_error" in out:
            self.store.append_event(None, "emergency_stop", {"by": actor, "case_id": case_id,
                                                            "case_error": out.get("case_error")}, actor)
        log_case = out["case_id"]
        if fut is not None:
            try:
                s = fut.result(timeout=2.0)
                self.estop_unacknowledged = False
                ans = status_json(s)
                self.store.append_event(log_case, "robot_status", {"command": "EMERGENCY", **ans}, "robot")
                out["robot"] = ans
            except Exception as e:  # noqa: BLE001 - report, never hide
                self.store.append_event(log_case, "alarm", {"what": "emergency stop not acknowledged by the robot",
                                                            "why": str(e) or type(e).__name__,
                                                            "action": "sent again first on the next connection"},
                                        "navigator")
                out["robot_error"] = str(e) or type(e).__name__
        else:
            self.store.append_event(log_case, "alarm", {"what": "emergency stop with no robot configured"}, "navigator")
        for cid in targets:
            self.invalidate(cid, "emergency stop", actor)
            self._emit("phase", case_id=cid, phase=out["cases"][cid], emergency=True)
        if not targets:
            self._emit("phase", case_id=None, phase=None, emergency=True)
        self._emit("robot", **self.robot_status())
        return out

    def release_robot(self, *, actor: str = "operator", case_id: str | None = None, _reset: bool = False) -> dict:
        """The operator releases a latched stop: START_UP, logged. The only path that sends it after a stop.

        Refused while a move runs, and while a case is in ``emergency_stop`` (there the
        release is the case's ``reset``, which voids every confirmation and keeps the case's data).
        Every confirmation of every open case is void afterwards: the robot starts afresh.
        """
        if self._move_future is not None and not self._move_future.done():
            raise StateError("a move is running: stop it first")
        if case_id is not None:
            case_id = self.store.case(check_case_id(case_id))["id"]  # unknown: NotFoundError, nothing sent
        if self.robot is not None and self.estop_unacknowledged:
            raise RobotFault("the robot has not acknowledged the emergency stop yet: it cannot be released")
        stopped = [c["id"] for c in self.store.cases() if not c["closed"] and c["phase"] == "emergency_stop"]
        if not _reset and stopped:
            raise StateError(f"case {stopped[0]} is in emergency stop: Reset it to release the robot "
                             "(its registration and plan are kept; the plan must be confirmed again)")
        case_id = case_id or (self.active_case() or {}).get("id")
        out: dict[str, Any] = {"case_id": case_id}
        if self.robot is not None:
            async def _release():
                return await self.robot.client_or_raise().start_up()

            try:
                s = self.robot.call(_release(), timeout=10.0)
            except CtbotError as e:
                raise RobotFault(f"the robot could not be released: {e}") from None
            out["robot"] = status_json(s)
        with self._lock:
            self.estop_latched = False
        self.store.append_event(case_id, "robot_released", {"by": actor, **out}, actor)
        for c in self.store.cases():
            if not c["closed"] and c["phase"] in ("planning", "positioning"):
                self.invalidate(c["id"], "the robot was released: it starts afresh", actor)
        self._emit("robot", **self.robot_status())
        return out

    def operator_event(self, case_id: str, event: str, *, actor: str = "operator", payload: dict | None = None,
                       expected_version: int | None = None) -> dict:
        """Apply a plain operator event (begin_scan, cancel, begin_control, accept, replan, reset, close).

        ``reset`` (after an emergency stop) first releases the robot (:meth:`release_robot`):
        if that fails nothing changes. It keeps the registration, the plan and any registration
        alert; every confirmation is void (the plan must be confirmed again).
        """
        if event not in ("begin_scan", "cancel", "begin_control", "accept", "replan", "reset", "close"):
            raise InputError(f"event {event!r} cannot be sent this way; use the dedicated endpoint")
        case = self.store.case(check_case_id(case_id))
        data = None
        if event == "reset":
            if case["phase"] != "emergency_stop":
                raise TransitionError(f"reset is for a case in emergency_stop; the case is in {case['phase']!r}")
            self.release_robot(actor=actor, case_id=case_id, _reset=True)
        if event == "replan":
            data = {"plan": None}
        if event == "cancel" and self.robot is not None and self.robot.connected:
            self.robot.submit(self.robot.client.stop())
        case, ev = self.workflow.apply(case_id, event, payload, actor=actor, data=data,
                                       expected_version=expected_version)
        self.invalidate(case_id, f"operator event {event}", actor)
        self._emit("phase", case_id=case_id, phase=case["phase"])
        return case
