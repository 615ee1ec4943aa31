"""The navigator: what the supervising computer does between the scanner, the operator and the robot.

:class:`Navigator` owns the :class:`~ctbot.workflow.store.CaseStore`, the
:class:`~ctbot.workflow.machine.Workflow`, a registration worker thread and the robot
link. It is driven by three kinds of callers, each on its own threads:

- the DICOM SCP (one thread per association) calls :meth:`Navigator.receive_instance`,
  which stores the instance durably (returns only when it is on disk: the SCP may then
  acknowledge it) and queues it for registration;
- the worker thread registers each queued slice (or, for a control scan, measures the
  needle) and applies the consequence to the workflow in the *same* transaction as the
  result. On start, every stored instance that has no result yet is queued again: an
  acknowledged slice is never lost, even if the process was killed;
- the web API calls the operator actions (:meth:`plan`, :meth:`confirm_move`,
  :meth:`emergency_stop`...) and listens to live updates (:meth:`listen`).

The robot client runs in a dedicated asyncio loop thread so that nothing the web
server or the SCP does can delay its keepalive (the robot halts when navigation falls
silent). The robot object is duck-typed on :class:`ctbot.net.robot_client.RobotClient`
(injected by ``ctbot serve``; imports point downward).

Routing of incoming images to cases: an image of a study already bound to an open case
goes to that case; otherwise to the active (newest open) case if it has no study yet;
otherwise a new case is opened. An image that arrives while its case is in
``insertion`` or ``control_scan`` is a control scan; otherwise a registration scan.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import logging
import math
import queue
import threading
import time
from typing import Any, Callable

import numpy as np

from ctbot.errors import CtbotError, InputError, RobotFault, UnreachableError
from ctbot.transforms import as_rigid
from ctbot.workflow.machine import TransitionError, Workflow, allowed_events
from ctbot.workflow.store import CaseStore, ConflictError, check_case_id

__all__ = ["Navigator", "RobotLink", "registration_summary"]

log = logging.getLogger(__name__)

_REG_PHASES = ("setup", "registration_scan", "planning")
_CONTROL_PHASES = ("insertion", "control_scan")


def registration_summary(sop_uid: str, series_uid: str | None, frame: int, result: dict) -> dict:
    """The part of a registration result kept in the case (what planning needs)."""
    keys = ("status", "reason", "patient_T_fid", "pose_covariance", "rms_residual_mm", "rms_residual_px",
            "n_rods", "rods_expected", "predicted_tre_mm")
    out = {k: result.get(k) for k in keys}
    if out.get("patient_T_fid") is not None:
        # the registration's JSON keeps full precision: a pose that is not rigid is an error, not rounding
        out["patient_T_fid"] = as_rigid(out["patient_T_fid"], "patient_T_fid").tolist()
    out.update(sop_instance_uid=sop_uid, series_instance_uid=series_uid, frame=frame)
    return out


def _better(new: dict, old: dict | None) -> bool:
    """Whether registration ``new`` should replace the case's current ``old`` one."""
    if old is None:
        return True
    if new.get("series_instance_uid") != old.get("series_instance_uid"):
        return True  # a newer series (the robot or patient may have moved): the latest wins
    kn, ko = new.get("n_rods") or 0, old.get("n_rods") or 0
    if kn != ko:
        return kn > ko
    tn, to = new.get("predicted_tre_mm"), old.get("predicted_tre_mm")
    if tn is not None and to is not None:
        return tn < to
    return False


class RobotLink:
    """The robot connection in its own asyncio loop thread (keepalive never starved).

    Parameters
    ----------
    connect : async callable () -> robot client
        E.g. ``lambda: RobotClient.connect(host, port)``.
    on_event : callable(kind: str, payload: dict)
        Receives ``connection``, ``position`` (rate-limited) and ``fault`` events.
    """

    def __init__(self, connect: Callable, on_event: Callable[[str, dict], None]):
        self._connect = connect
        self._on_event = on_event
        self.client = None
        self.loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._run_loop, name="robot-link", daemon=True)
        self._thread.start()
        self._watch: concurrent.futures.Future | None = None
        self.last_error: str | None = None

    def _run_loop(self) -> None:
        asyncio.set_event_loop(self.loop)
        self.loop.run_forever()

    def submit(self, coro) -> concurrent.futures.Future:
        return asyncio.run_coroutine_threadsafe(coro, self.loop)

    def call(self, coro, timeout: float | None = 30.0):
        return self.submit(coro).result(timeout)

    @property
    def connected(self) -> bool:
        c = self.client
        return c is not None and c.failure is None

    async def _ensure(self):
        if self.client is not None and self.client.failure is None:
            return self.client
        if self.client is not None:
            try:
                await self.client.close()
            except Exception:  # noqa: BLE001 - the old link is dead anyway
                pass
            self.client = None
        try:
            self.client = await self._connect()
        except (OSError, CtbotError) as e:
            self.last_error = f"cannot connect to the robot: {e}"
            self._on_event("connection", {"connected": False, "error": self.last_error})
            raise RobotFault(self.last_error) from None
        self.last_error = None
        self._on_event("connection", {"connected": True})
        if self._watch is None or self._watch.done():
            self._watch = asyncio.ensure_future(self._watch_positions(self.client))
        return self.client

    async def _watch_positions(self, client) -> None:
        q = client.subscribe(maxsize=50)
        last = 0.0
        try:
            while client.failure is None:
                try:
                    ts, T = await asyncio.wait_for(q.get(), 0.5)
                except asyncio.TimeoutError:
                    continue
                now = time.monotonic()
                if now - last >= 0.1:  # 10 Hz to the GUI is plenty
                    last = now
                    self._on_event("position", {"patient_T_guide": np.asarray(T).tolist(),
                                                "joints": _joints_json(client.joints)})
            self._on_event("connection", {"connected": False, "error": str(client.failure)})
        finally:
            client.unsubscribe(q)

    async def ensure(self):
        return await self._ensure()

    def close(self) -> None:
        async def _close():
            if self.client is not None:
                await self.client.close()
            me = asyncio.current_task()
            tasks = [t for t in asyncio.all_tasks() if t is not me]
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)

        try:
            self.call(_close(), timeout=5.0)
        except Exception:  # noqa: BLE001 - best effort at shutdown
            pass
        self.loop.call_soon_threadsafe(self.loop.stop)
        self._thread.join(timeout=5.0)
        if not self._thread.is_alive():
            self.loop.close()


def _joints_json(j: dict | None) -> dict | None:
    if not j:
        return None
    q = np.asarray(j.get("q", []), float)
    return {"theta_deg": [round(math.degrees(float(x)), 3) for x in q[:4]],
            "extension_mm": round(float(q[4]), 3) if len(q) > 4 else None,
            "needle_depth_mm": round(float(q[5]), 3) if len(q) > 5 else None,
            "moving": bool(j.get("moving")), "phase": j.get("phase")}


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
    register : callable(path) -> list[dict], optional
        Registers a stored DICOM file, one result dict per frame (default
        :func:`ctbot.registration.api.register`).
    measure_control : callable(path, case) -> dict, optional
        Measures the needle in a control scan (default
        :func:`ctbot.workflow.control.measure_control`).
    """

    def __init__(self, store: CaseStore, design, *, geometry=None, robot_connect: Callable | None = None,
                 register: Callable | None = None, measure_control: Callable | None = None):
        from ctbot.robot import builtin_geometry

        self.store = store
        self.workflow = Workflow(store)
        self.design = design
        self.geometry = builtin_geometry() if geometry is None else geometry
        self._register = register or self._default_register
        self._measure = measure_control or self._default_measure
        self._listeners: list[Callable[[dict], None]] = []
        self._llock = threading.Lock()
        self._route_lock = threading.Lock()
        self._study_case: dict[str, str] = {}  # StudyInstanceUID -> case id (a cache of the store's binding)
        self._queue: queue.Queue = queue.Queue()
        self._pending = 0
        self._pending_cv = threading.Condition()
        self._worker: threading.Thread | None = None
        self._stopping = False
        self.robot = RobotLink(robot_connect, self._on_robot_event) if robot_connect else None
        self.robot_state: dict = {"connected": False, "error": None, "patient_T_guide": None, "joints": None,
                                  "moving": False}
        self._move_future: concurrent.futures.Future | None = None

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> "Navigator":
        """Queue every stored instance without a result, start the worker; log ``server_started``."""
        todo = self.store.unregistered()
        self.store.append_event(None, "server_started", {"unprocessed_instances": len(todo)}, "system")
        for inst in todo:
            self._enqueue(inst["sop_uid"])
        if todo:
            log.info("resuming: %d stored instance(s) had no result yet, queued again", len(todo))
        for c in self.store.cases():
            if not c["closed"] and c["phase"] == "positioning":
                # never re-send a motion after a restart: say so, let the operator decide (cancel / e-stop)
                self.store.append_event(c["id"], "alarm", {"what": "the server restarted during a move",
                                                           "why": "the move's outcome is unknown; the robot is not "
                                                                  "moved again. Cancel to re-plan, or stop."},
                                        "navigator")
        self._worker = threading.Thread(target=self._work, name="registration-worker", daemon=True)
        self._worker.start()
        if self.robot is not None:  # connect early so the GUI shows the link; failures are logged, not fatal
            self.robot.submit(self._connect_quietly())
        return self

    async def _connect_quietly(self) -> None:
        try:
            await self.robot.ensure()
        except CtbotError as e:
            log.warning("%s", e)

    def close(self) -> None:
        self._stopping = True
        self._queue.put(None)
        if self._worker is not None:
            self._worker.join(timeout=10.0)
        if self.robot is not None:
            self.robot.close()

    def wait_idle(self, timeout: float = 60.0) -> bool:
        """Block until every queued instance is processed (tests, benchmarks)."""
        end = time.monotonic() + timeout
        with self._pending_cv:
            while self._pending > 0:
                left = end - time.monotonic()
                if left <= 0:
                    return False
                self._pending_cv.wait(left)
        return True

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

    # ------------------------------------------------------------------ cases

    def active_case(self) -> dict | None:
        open_ = [c for c in self.store.cases() if not c["closed"]]
        return open_[0] if open_ else None

    def new_case(self, label: str = "", actor: str = "operator") -> dict:
        case = self.store.create_case(label=label, actor=actor)
        self._emit("case", case_id=case["id"], phase=case["phase"])
        return case

    def case_view(self, case_id: str) -> dict:
        """The case as the GUI shows it: row, phase, allowed events, instances, robot."""
        case = self.store.case(case_id)
        insts = self.store.instances(case_id)
        return {"case": case, "allowed": allowed_events(case["phase"]), "instances": insts,
                "n_instances": len(insts), "n_registered": sum(1 for i in insts if i.get("reg_status")),
                "robot": self.robot_status()}

    def _route(self, study_uid: str | None) -> dict:
        with self._route_lock:
            cid = self._study_case.get(study_uid) if study_uid else None
            if cid is not None:
                c = self.store.case(cid)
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
            self._emit("case", case_id=c["id"], phase=c["phase"])
            return c

    # ------------------------------------------------------------------ images

    def receive_instance(self, data: bytes, *, sop_uid: str, sop_class_uid: str, study_uid: str | None = None,
                         series_uid: str | None = None, instance_number: int | None = None,
                         calling_ae: str | None = None) -> dict:
        """Store one received instance durably and queue it; returns the instance row.

        Raises :class:`~ctbot.workflow.store.ConflictError` (same UID, other content) or
        :class:`InputError` (bad UIDs); nothing is stored then.
        """
        case = self._route(study_uid)
        role = "control" if case["phase"] in _CONTROL_PHASES else "registration"
        inst, is_new = self.store.put_instance(case["id"], data, sop_uid=sop_uid, sop_class_uid=sop_class_uid,
                                               study_uid=study_uid, series_uid=series_uid,
                                               instance_number=instance_number, calling_ae=calling_ae, role=role)
        if is_new:
            if case["phase"] == "setup":
                try:
                    self.workflow.apply(case["id"], "begin_scan", {"reason": "first image received"}, actor="scp")
                except (TransitionError, ConflictError):
                    pass
            self._enqueue(inst["sop_uid"])
            self._emit("image", case_id=inst["case_id"], sop_instance_uid=inst["sop_uid"], role=role,
                       seq=inst["seq"], series_instance_uid=series_uid)
        return inst

    def _enqueue(self, sop_uid: str) -> None:
        with self._pending_cv:
            self._pending += 1
        self._queue.put(sop_uid)

    def _work(self) -> None:
        while True:
            sop = self._queue.get()
            if sop is None:
                return
            try:
                self._process(sop)
            except Exception as e:  # noqa: BLE001 - keep the worker alive; the instance stays queued on disk
                log.exception("processing instance %s failed", sop)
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

    @staticmethod
    def _default_register(path, design) -> list[dict]:
        from ctbot.registration.api import register

        res = register(path, design)
        res = res if isinstance(res, list) else [res]
        return [r.to_dict() for r in res]

    def _default_measure(self, path, case: dict) -> dict:
        from ctbot.workflow.control import measure_control

        return measure_control(path, case, design=self.design)

    def _process(self, sop_uid: str) -> None:
        inst = self.store.instance(sop_uid)
        path = self.store.instance_path(sop_uid)
        if inst["role"] == "control":
            self._process_control(inst, path)
            return
        try:
            frames = self._register(path, self.design)
        except CtbotError as e:
            frames = [{"status": "failed", "reason": str(e)}]
        best_i = None
        for i, fr in enumerate(frames):
            if fr.get("status") == "ok":
                cand = registration_summary(sop_uid, inst["series_uid"], i, fr)
                if best_i is None or _better(cand, registration_summary(sop_uid, inst["series_uid"], best_i,
                                                                        frames[best_i])):
                    best_i = i
        status = "ok" if best_i is not None else (frames[0].get("status", "failed") if frames else "failed")
        result = {"status": status, "frames": frames}
        ev_summary = {"sop_instance_uid": sop_uid, "status": status,
                      "frames": [{"status": f.get("status"), "reason": f.get("reason"), "n_rods": f.get("n_rods"),
                                  "rms_residual_px": f.get("rms_residual_px"),
                                  "predicted_tre_mm": f.get("predicted_tre_mm"),
                                  "patient_T_fid": f.get("patient_T_fid")} for f in frames]}
        for _ in range(5):
            case = self.store.case(inst["case_id"])
            update = None
            applied = False
            if best_i is not None and case["phase"] in _REG_PHASES and not case["closed"]:
                cand = registration_summary(sop_uid, inst["series_uid"], best_i, frames[best_i])
                if _better(cand, case["data"].get("registration")):
                    data = {"registration": cand}
                    plan_note = {}
                    if case["data"].get("plan"):
                        data["plan"] = None  # the pose changed: the operator must plan (and confirm) again
                        plan_note = {"plan_invalidated": True}
                    update = dict(expected_version=case["version"], phase="planning", data=data,
                                  event=("transition", {"event": "registered", "from": case["phase"], "to": "planning",
                                                        "sop_instance_uid": sop_uid, "frame": best_i, **plan_note},
                                         "registration"))
                    applied = True
            try:
                self.store.put_registration(sop_uid, result, summary=ev_summary, case_update=update)
                break
            except ConflictError:
                continue  # the case changed meanwhile: decide again
        self._emit("registration", case_id=inst["case_id"], sop_instance_uid=sop_uid, status=status,
                   applied=applied, seq=inst["seq"])

    def _process_control(self, inst: dict, path) -> None:
        case = self.store.case(inst["case_id"])
        try:
            m = self._measure(path, case)
        except CtbotError as e:
            m = {"status": "failed", "reason": str(e)}
        m = {**m, "sop_instance_uid": inst["sop_uid"]}
        result = {"status": m.get("status", "failed"), "control": m, "frames": []}
        for _ in range(5):
            case = self.store.case(inst["case_id"])
            update = None
            if m.get("status") == "ok" and case["phase"] in _CONTROL_PHASES:
                update = dict(expected_version=case["version"], phase="control_scan", data={"control": m},
                              event=("transition", {"event": "control_measured", "from": case["phase"],
                                                    "to": "control_scan", **m}, "registration"))
            try:
                self.store.put_registration(inst["sop_uid"], result,
                                            summary={"sop_instance_uid": inst["sop_uid"], "status": result["status"],
                                                     "control": m}, case_update=update)
                break
            except ConflictError:
                continue
        self._emit("control", case_id=inst["case_id"], sop_instance_uid=inst["sop_uid"], result=m)

    # ------------------------------------------------------------------ geometry helpers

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

    # ------------------------------------------------------------------ operator actions

    def plan(self, case_id: str, entry_patient, target_patient, *, actor: str = "operator",
             expected_version: int | None = None) -> dict:
        """Plan a trajectory on the case's current registration; log ``plan``.

        The plan (reachable or not, with its reason and nearest alternative) is stored in
        the case; only a reachable plan can be confirmed.
        """
        from ctbot.planning.trajectory import plan_trajectory

        case = self.store.case(check_case_id(case_id))
        reg = case["data"].get("registration")
        if case["phase"] != "planning":
            raise TransitionError(f"planning needs phase 'planning', the case is in {case['phase']!r}")
        if not reg or reg.get("status") != "ok":
            raise InputError("no successful registration in this case yet: send a registration scan first")
        cov = reg.get("pose_covariance")
        if cov is None:
            raise InputError("the case's registration has no pose covariance: cannot predict the error; rescan")
        # the stored covariance is rounded JSON: make it exactly symmetric and PSD again
        cov = np.asarray(cov, float)
        cov = 0.5 * (cov + cov.T)
        w, V = np.linalg.eigh(cov)
        cov = (V * np.clip(w, 0.0, None)) @ V.T
        p = plan_trajectory(entry_patient, target_patient, reg["patient_T_fid"], cov,
                            base_T_fid=self.design.base_T_fid, geometry=self.geometry)
        d = p.to_dict()
        d["plan_id"] = f"p{case['version'] + 1}-{int(time.time() * 1000) % 10**8}"
        d["registration_sop_instance_uid"] = reg["sop_instance_uid"]
        case, ev = self.workflow.apply(case_id, "plan", {"plan_id": d["plan_id"], "status": d["status"],
                                                         "reason": d["reason"],
                                                         "entry_patient": d["entry_patient"],
                                                         "target_patient": d["target_patient"],
                                                         "insertion_depth_mm": d["insertion_depth_mm"],
                                                         "predicted_error": d["predicted_error"]},
                                       actor=actor, data={"plan": d, "control": None},
                                       expected_version=expected_version)
        self._emit("plan", case_id=case_id, plan=d)
        return d

    def robot_status(self) -> dict:
        st = dict(self.robot_state)
        st["configured"] = self.robot is not None
        st["connected"] = bool(self.robot and self.robot.connected)
        return st

    def _on_robot_event(self, kind: str, payload: dict) -> None:
        if kind == "position":
            self.robot_state.update(patient_T_guide=payload["patient_T_guide"], joints=payload["joints"])
            self._emit("robot", **self.robot_status())
            return
        if kind == "connection":
            self.robot_state.update(error=payload.get("error"))
            case = self.active_case()
            self.store.append_event(case["id"] if case else None, "robot_link", payload, "robot")
            self._emit("robot", **self.robot_status())

    def confirm_move(self, case_id: str, plan_id: str, *, actor: str = "operator") -> concurrent.futures.Future:
        """The operator confirms the plan ``plan_id``: move the robot to it.

        Checks (any failure raises and nothing moves): phase ``planning``; the case's
        current plan is ``plan_id`` (the one the operator saw) and reachable; a robot is
        configured. Logs ``confirm_move`` (planning → positioning), then runs
        START_UP → CALIBRATION → TARGETING → MOVE_TO_TARGET on the robot thread, logging
        every command and answer. Returns a future resolved with the outcome.
        """
        case = self.store.case(check_case_id(case_id))
        plan = case["data"].get("plan")
        if case["phase"] != "planning":
            raise TransitionError(f"a move can be confirmed in phase 'planning' only; the case is in {case['phase']!r}")
        if not plan:
            raise InputError("no plan to confirm: pick an entry point and a target first")
        if plan.get("plan_id") != plan_id:
            raise ConflictError(f"the plan changed since it was shown (current {plan.get('plan_id')}, "
                                f"confirmed {plan_id!r}); review the new plan and confirm again")
        if plan.get("status") != "ok":
            raise UnreachableError(f"the plan cannot be executed: {plan.get('reason')}")
        if self.robot is None:
            raise RobotFault("no robot is configured on this server (ctbot serve --robot HOST:PORT)")
        if self._move_future is not None and not self._move_future.done():
            raise RobotFault("a move is already running")
        reg = case["data"]["registration"]
        patient_T_target = np.eye(4)
        patient_T_target[:3, :3] = np.asarray(plan["patient_T_guide"], float)[:3, :3]
        patient_T_target[:3, 3] = plan["target_patient"]
        self.workflow.apply(case_id, "confirm_move", {"plan_id": plan_id, "confirmed_by": actor},
                            actor=actor, expected_version=case["version"])
        self._emit("phase", case_id=case_id, phase="positioning")
        self._move_future = self.robot.submit(self._move(case_id, plan_id, np.asarray(reg["patient_T_fid"], float),
                                                        patient_T_target))
        return self._move_future

    def _log_robot(self, case_id: str, kind: str, payload: dict) -> None:
        self.store.append_event(case_id, kind, payload, "robot" if kind.startswith("robot_") else "navigator")
        self._emit("audit", case_id=case_id, kind=kind, payload=payload)

    async def _move(self, case_id: str, plan_id: str, patient_T_fid: np.ndarray, patient_T_target: np.ndarray) -> dict:
        """Runs on the robot loop. Every command and answer goes to the audit log."""
        def st(s) -> dict:
            return {"device": s.device_name, "code": int(s.code), "subcode": int(s.subcode),
                    "status": s.status_string}

        step = "connect"
        try:
            robot = await self.robot.ensure()
            for step, coro_f, args in (
                    ("START_UP", robot.start_up, ()),
                    ("CALIBRATION", robot.calibrate_from_registration, (patient_T_fid, self.design.base_T_fid)),
            ):
                self._log_robot(case_id, "command_sent", {"command": step, "plan_id": plan_id})
                s = await coro_f(*args)
                self._log_robot(case_id, "robot_status", {"command": step, **st(s)})
            step = "TARGETING"
            self._log_robot(case_id, "command_sent", {"command": step, "plan_id": plan_id,
                                                      "patient_T_target": patient_T_target.tolist()})
            tgt = await robot.set_target(patient_T_target)
            self._log_robot(case_id, "robot_status", {"command": step, **st(tgt.status),
                                                      "reachable_target": np.asarray(tgt.reachable_T).tolist()})
            # the robot must reach the planned target itself, not a nearby one
            RT = np.asarray(tgt.reachable_T, float)
            dev = float(np.linalg.norm(RT[:3, 3] - patient_T_target[:3, 3]))
            ang = float(np.degrees(np.arccos(np.clip(RT[:3, 2] @ patient_T_target[:3, 2], -1.0, 1.0))))
            if dev > 0.5 or ang > 0.5:
                raise UnreachableError(f"the robot would reach the target only within {dev:.2f} mm and {ang:.2f} deg "
                                       "of the plan (limits 0.5 mm, 0.5 deg); not moving")
            step = "MOVE_TO_TARGET"
            self._log_robot(case_id, "command_sent", {"command": step, "plan_id": plan_id})
            self.robot_state["moving"] = True
            self._emit("robot", **self.robot_status())
            s = await robot.move_to_target()
            self.robot_state["moving"] = False
            pos = robot.position
            self._log_robot(case_id, "robot_status", {"command": step, **st(s),
                                                      "patient_T_guide": None if pos is None else np.asarray(pos).tolist(),
                                                      "joints": _joints_json(robot.joints)})
            self.robot_state.update(patient_T_guide=None if pos is None else np.asarray(pos).tolist(),
                                    joints=_joints_json(robot.joints))
            out = {"ok": True, "plan_id": plan_id,
                   "patient_T_guide": None if pos is None else np.asarray(pos).tolist()}
            try:
                self.workflow.apply(case_id, "move_done", {"plan_id": plan_id}, actor="robot",
                                    data={"position": out})
            except TransitionError as e:  # e.g. emergency stop meanwhile: leave the phase alone
                self._log_robot(case_id, "alarm", {"what": "move finished but the case has moved on", "why": str(e)})
            self._emit("phase", case_id=case_id, phase=self.store.case(case_id)["phase"])
            self._emit("robot", **self.robot_status())
            return out
        except (CtbotError, OSError, asyncio.TimeoutError) as e:
            self.robot_state["moving"] = False
            why = f"{step}: {e}"
            log.error("move failed: %s", why)
            self._log_robot(case_id, "alarm", {"what": "move failed", "step": step, "why": str(e),
                                               "code": getattr(e, "code", None), "subcode": getattr(e, "subcode", None)})
            try:
                if self.store.case(case_id)["phase"] == "positioning":
                    self.workflow.apply(case_id, "move_failed", {"step": step, "reason": str(e)}, actor="robot")
            except TransitionError:
                pass
            self._emit("phase", case_id=case_id, phase=self.store.case(case_id)["phase"])
            self._emit("robot", **self.robot_status())
            return {"ok": False, "reason": why}

    def emergency_stop(self, case_id: str | None = None, *, actor: str = "operator") -> dict:
        """Stop the robot now and latch it; put the case in ``emergency_stop``.

        The EMERGENCY command is sent first (before anything is written), then the
        transition and the robot's answer are logged. Works in every phase, with or
        without a case, with or without a robot link (then it is logged as an alarm).
        """
        fut = None
        if self.robot is not None:
            async def _estop():
                client = self.robot.client
                if client is None or client.failure is not None:
                    client = await self.robot.ensure()
                return await client.emergency()

            fut = self.robot.submit(_estop())
        case_id = case_id or (self.active_case() or {}).get("id")
        out: dict[str, Any] = {"case_id": case_id}
        if case_id:
            case, _ = self.workflow.apply(case_id, "emergency_stop", {"by": actor}, actor=actor)
            out["phase"] = case["phase"]
        else:
            self.store.append_event(None, "emergency_stop", {"by": actor}, actor)
        if fut is not None:
            try:
                s = fut.result(timeout=5.0)
                ans = {"device": s.device_name, "code": int(s.code), "subcode": int(s.subcode),
                       "status": s.status_string}
                self.store.append_event(case_id, "robot_status", {"command": "EMERGENCY", **ans}, "robot")
                out["robot"] = ans
            except Exception as e:  # noqa: BLE001 - report, never hide
                self.store.append_event(case_id, "alarm", {"what": "emergency stop not acknowledged by the robot",
                                                           "why": str(e)}, "navigator")
                out["robot_error"] = str(e)
        else:
            self.store.append_event(case_id, "alarm", {"what": "emergency stop with no robot configured"}, "navigator")
        self.robot_state["moving"] = False
        self._emit("phase", case_id=case_id, phase=out.get("phase"), emergency=True)
        self._emit("robot", **self.robot_status())
        return out

    def operator_event(self, case_id: str, event: str, *, actor: str = "operator", payload: dict | None = None,
                       expected_version: int | None = None) -> dict:
        """Apply a plain operator event (begin_scan, cancel, begin_control, accept, replan, reset, close)."""
        if event not in ("begin_scan", "cancel", "begin_control", "accept", "replan", "reset", "close"):
            raise InputError(f"event {event!r} cannot be sent this way; use the dedicated endpoint")
        data = None
        if event == "reset":
            data = {"registration": None, "plan": None}  # a new registration scan is required
        if event == "replan":
            data = {"plan": None}
        if event == "cancel" and self.robot is not None and self.robot.client is not None:
            self.robot.submit(self.robot.client.stop())
        case, ev = self.workflow.apply(case_id, event, payload, actor=actor, data=data,
                                       expected_version=expected_version)
        self._emit("phase", case_id=case_id, phase=case["phase"])
        return case
