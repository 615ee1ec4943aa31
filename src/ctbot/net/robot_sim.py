"""The robot simulator: a controller process speaking BRP over OpenIGTLink.

It behaves like the robot's controller, not like a mock:

- joint state (5 positioner joints, needle depth, needle spin) integrated in time along
  synchronised trapezoidal profiles within the geometry file's velocity and acceleration
  limits; the joint-space path is checked against limits and singularities before any
  motion starts;
- while moving it streams TRANSFORM ``CURRENT_POSITION`` (``patient_T_guide``) and STRING
  ``JOINT_STATE`` at ``stream_hz``;
- intrinsic safety as in the CT-Bot paper ("if a critical failure occurs, the system stops
  with no motion"): on EMERGENCY, a fault, a lost link (TCP closed) or navigation silence
  for ``watchdog_ms`` while moving, the joints freeze where they are at that instant
  (piezo motors hold their position unpowered: there is no coasting to model) and the stop
  is latched: nothing moves until a new START_UP;
- it refuses motion unless it is started, calibrated (given ``patient_T_base``), has a
  reachable target, the needle is retracted and no stop is latched;
- it is safe on its own, whatever the navigation does: a new connection starts unarmed
  (not started, not calibrated, no target: no motion without its own START_UP, CLB_ and
  TGT_); any refused CLB_ or TGT_ disarms (the previous target is void); a value that is
  not a finite rigid transform is refused with STATUS 10, never a traceback; a message
  begun must be complete within ``message_timeout_s`` or the connection is dropped.

It binds 127.0.0.1 by default and serves one navigation connection at a time; a second
connection gets STATUS 6 (busy) and is closed, unless the first one has been silent for
``takeover_s`` while the robot is still (then the silent one is dropped and the new one
served, unarmed). Transforms on the wire are RAS by default (``wire_frame``; see
:mod:`ctbot.net.brp`). A peer that speaks header version 2 is answered in version 2 with
the message id of the message answered.

Examples
--------
>>> import asyncio
>>> async def demo():
...     sim = RobotSimServer(port=0)
...     await sim.start()
...     port = sim.port
...     await sim.close()
...     return port > 0
>>> asyncio.run(demo())
True
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from ctbot.errors import UnreachableError
from ctbot.net import brp
from ctbot.net.brp import Code, Command, Sub
from ctbot.net.igtl import (DEFAULT_MAX_BODY_SIZE, ConnectionClosed, Connection, FatalProtocolError, Message,
                            QueryMessage, StringMessage, TransformMessage)
from ctbot.robot.geometry import RobotGeometry, load_geometry
from ctbot.robot.kinematics import fk, guide_frame, home_joints, ik
from ctbot.robot.motion import TrapezoidProfile, check_path, plan_trapezoid
from ctbot.robot.workspace import insertion_depth_problem, nearest_reachable
from ctbot.transforms import check_wire_frame, invert

__all__ = ["HaltEvent", "SimulatedRobot", "RobotSimServer", "run_simulator"]

log = logging.getLogger(__name__)

NEEDLE_RETRACTED_MM = 0.5


@dataclass(frozen=True)
class HaltEvent:
    """One stop of the simulated robot."""

    t_event: float  #: wall clock (time.time()) when the stop was commanded or detected
    t_halted: float  #: wall clock of the frozen joint sample (== t_event: no coasting)
    reason: Sub
    q: np.ndarray  #: (7,) joints where the robot stopped
    was_moving: bool


class SimulatedRobot:
    """Controller state of the simulated robot: joints, motion, calibration, target, latch.

    Joints ``q`` (7,): the 5 positioner joints (rad x4, mm), needle depth (mm), needle
    spin (rad). All times are wall-clock seconds (``time.time()``) so that they compare
    with OpenIGTLink timestamps and with the test's own clock.
    """

    def __init__(self, geom: RobotGeometry):
        self.geom = geom
        n = geom.needle
        self.q = np.r_[home_joints(geom), n.depth_range[0] if n.depth_range[0] > 0 else 0.0, 0.0]
        self.qd = np.zeros(7)
        self.vmax = np.r_[geom.velocity_limits, n.depth_velocity, n.spin_velocity]
        self.amax = np.r_[geom.acceleration_limits, n.depth_acceleration, n.spin_acceleration]
        self.started = False
        self.phase = "UNDEFINED"
        self.patient_T_base: np.ndarray | None = None
        self.target: dict | None = None
        self.latched: Sub | None = None
        self.latched_message = ""
        self.profile: TrapezoidProfile | None = None
        self.motion_command: str | None = None
        self.t0 = 0.0
        self.halts: list[HaltEvent] = []
        self.history: deque = deque(maxlen=20000)  # (t, q) samples, for inspection

    # ---------------------------------------------------------------- state

    @property
    def moving(self) -> bool:
        return self.profile is not None

    def sample(self, now: float) -> tuple[np.ndarray, np.ndarray]:
        if self.profile is None:
            return self.q.copy(), np.zeros(7)
        return self.profile.sample(now - self.t0)

    def base_T_guide(self, q=None) -> np.ndarray:
        q = self.q if q is None else q
        entry, d = fk(self.geom, q[:5])
        return guide_frame(entry, d)

    def patient_T_guide(self, q=None) -> np.ndarray | None:
        if self.patient_T_base is None:
            return None
        return self.patient_T_base @ self.base_T_guide(q)

    # ---------------------------------------------------------------- motion

    def start_motion(self, q_goal: np.ndarray, command: str, now: float) -> None:
        self.profile = plan_trapezoid(self.q, q_goal, self.vmax, self.amax)
        self.motion_command = command
        self.t0 = now
        log.info("%s: moving for %.3f s", command, self.profile.duration)

    def step(self, now: float) -> bool:
        """Advance to ``now``; True when a motion has just completed."""
        if self.profile is None:
            return False
        self.q, self.qd = self.profile.sample(now - self.t0)
        self.history.append((now, self.q.copy()))
        if now - self.t0 >= self.profile.duration:
            self.q, self.qd = self.profile.q1.copy(), np.zeros(7)
            self.profile = None
            return True
        return False

    def halt(self, reason: Sub, now: float, *, latch: bool) -> HaltEvent:
        """Stop at once: freeze the joints at their position at ``now``."""
        was = self.moving
        if was:
            self.q, _ = self.profile.sample(now - self.t0)
            self.history.append((now, self.q.copy()))
        self.profile = None
        self.qd = np.zeros(7)
        if latch:
            self.latched = reason
        ev = HaltEvent(now, now, reason, self.q.copy(), was)
        self.halts.append(ev)
        if was or latch:
            log.warning("robot halted (%s)%s", reason.name, ", latched until START_UP" if latch else "")
        return ev

    def disarm(self, *, unstart: bool = False) -> None:
        """Forget the target (and, for a new connection, the start and the calibration too)."""
        self.target = None
        if unstart:
            self.started = False
            self.patient_T_base = None
            self.phase = "UNDEFINED"

    # ---------------------------------------------------------------- targets

    def plan_target(self, patient_T_target: np.ndarray) -> dict:
        """Guide pose and joints for a target; raises UnreachableError with the reason."""
        geom = self.geom
        base_T_target = invert(self.patient_T_base) @ patient_T_target
        t, d = base_T_target[:3, 3], base_T_target[:3, 2] / np.linalg.norm(base_T_target[:3, 2])
        if d[2] <= 1e-6:
            raise UnreachableError("the target direction does not point into the patient (base z <= 0)")
        depth = (t[2] - geom.guide_exit_z) / d[2]
        why = insertion_depth_problem(geom, depth)  # the planner's rule, from the same geometry file
        if why:
            raise UnreachableError(why)
        entry = t - depth * d
        try:
            q5 = ik(geom, entry, d)
        except UnreachableError as e:
            try:
                n = nearest_reachable(geom, entry, d)
                hint = (f"; nearest reachable guide pose: exit point moved {n.distance_mm:.1f} mm, "
                        f"direction turned {n.angle_deg:.1f} deg")
            except UnreachableError:
                hint = ""
            raise UnreachableError(f"{e}{hint}") from None
        reach_T = self.patient_T_base @ guide_frame(entry + depth * d, d)
        return {"patient_T_target": patient_T_target, "q": q5, "depth": depth, "entry": entry,
                "direction": d, "patient_T_reachable": reach_T}


class _Session:
    def __init__(self, conn: Connection):
        self.conn = conn
        self.last_rx = time.monotonic()
        self.stream_period: float | None = None  # STT_TRANS streaming while idle
        self.last_stream = 0.0
        self.header_version = 1  #: of the peer's latest message: answers use it
        self.answer_id = 0  #: message id of the message being answered (header version 2)


class RobotSimServer:
    """asyncio OpenIGTLink server around a :class:`SimulatedRobot`.

    Parameters
    ----------
    geometry : RobotGeometry | path | None
    host, port : bind address (port 0 picks a free port; see :attr:`port`)
    watchdog_ms : navigation silence while moving that halts the robot
    stream_hz : rate of CURRENT_POSITION / JOINT_STATE while moving
    tick_s : control period
    wire_frame : {"RAS", "LPS"}
        Frame of the transforms on the wire (default RAS, as 3D Slicer).
    message_timeout_s : a message begun must be complete within this, or the link is dropped
    takeover_s : a new connection replaces one silent this long while the robot is still
    """

    def __init__(self, geometry=None, *, host: str = "127.0.0.1", port: int = 18944, watchdog_ms: float = 250.0,
                 stream_hz: float = 50.0, tick_s: float = 0.005, max_body_size: int = DEFAULT_MAX_BODY_SIZE,
                 wire_frame: str = "RAS", message_timeout_s: float = 2.0, takeover_s: float = 5.0):
        self.wire_frame = check_wire_frame(wire_frame)
        self.message_timeout_s = message_timeout_s
        self.takeover_s = takeover_s
        self._motion_answer = (1, 0)
        self.geom = load_geometry(geometry)
        self.robot = SimulatedRobot(self.geom)
        self.host, self.requested_port = host, port
        self.watchdog_s = watchdog_ms / 1000.0
        self.stream_period = 1.0 / stream_hz
        self.tick_s = tick_s
        self.max_body_size = max_body_size
        self.session: _Session | None = None
        self._server: asyncio.base_events.Server | None = None
        self._loop_task: asyncio.Task | None = None
        self._last_stream = 0.0
        self.port: int | None = None

    # ---------------------------------------------------------------- lifecycle

    async def start(self) -> None:
        self._server = await asyncio.start_server(self._on_connect, self.host, self.requested_port)
        self.port = self._server.sockets[0].getsockname()[1]
        self._loop_task = asyncio.create_task(self._control_loop(), name="robot-sim-control")
        log.info("robot simulator listening on %s:%d (geometry %s, watchdog %.0f ms)",
                 self.host, self.port, self.geom.source, self.watchdog_s * 1000)

    async def serve_forever(self) -> None:
        assert self._server is not None, "call start() first"
        await self._server.serve_forever()

    async def close(self) -> None:
        if self.robot.moving:
            self.robot.halt(Sub.FAULT, time.time(), latch=True)
        if self._loop_task:
            self._loop_task.cancel()
            try:
                await self._loop_task
            except asyncio.CancelledError:
                pass
        if self.session:
            await self.session.conn.close()
        if self._server:
            self._server.close()
            await self._server.wait_closed()

    # ---------------------------------------------------------------- sending

    def _send(self, msg: Message, answer: tuple[int, int] | None = None) -> None:
        """Send to navigation, in its header version; ``answer`` = (version, id) of what is answered."""
        s = self.session
        if s is None or s.conn.closed:
            return
        version, mid = answer if answer is not None else (s.header_version, s.answer_id)
        if version == 2 and msg.header_version == 1:
            msg.header_version = 2
        if msg.header_version == 2:
            msg.message_id = mid
        try:
            s.conn.send_nowait(msg)
        except (ConnectionClosed, ConnectionError, RuntimeError):
            pass

    def _status(self, device: str, code: int, message: str = "", sub: Sub = Sub.NONE,
                answer: tuple[int, int] | None = None) -> None:
        if code != Code.OK:
            log.info("STATUS %s %s(%d) sub %s: %s", device, Code(code).name, code, sub.name, message)
        self._send(brp.status_message(device, code, message, subcode=sub), answer)

    def _stream(self, now: float) -> None:
        r = self.robot
        s = self.session
        if s is None or s.conn.closed:
            return
        transport = s.conn.writer.transport
        if transport is not None and transport.get_write_buffer_size() > 256 * 1024:
            return  # a slow reader must not make the robot buffer without bound
        T = r.patient_T_guide()
        if T is not None:
            self._send(brp.transform_message(brp.CURRENT_POSITION, T, frame=self.wire_frame, timestamp=now),
                       (s.header_version, 0))
        self._send(brp.joint_state_message(r.q, r.qd, moving=r.moving, phase=r.phase, timestamp=now),
                   (s.header_version, 0))

    # ---------------------------------------------------------------- control loop

    async def _control_loop(self) -> None:
        r = self.robot
        while True:
            await asyncio.sleep(self.tick_s)
            now = time.time()
            s = self.session
            if r.moving and s is not None and time.monotonic() - s.last_rx > self.watchdog_s:
                self._interrupt(Sub.WATCHDOG, now, f"no message from navigation for {self.watchdog_s * 1000:.0f} ms")
                continue
            if r.moving:
                cmd = r.motion_command
                done = r.step(now)
                if done or now - self._last_stream >= self.stream_period:
                    self._last_stream = now
                    self._stream(now)
                if done:
                    self._motion_done(cmd)
            elif s is not None and s.stream_period and now - s.last_stream >= s.stream_period:
                s.last_stream = now
                self._stream(now)

    def _motion_done(self, cmd: str) -> None:
        r = self.robot
        if cmd == Command.MOVE_TO_TARGET.value and r.target is not None:
            entry, d = fk(self.geom, r.q[:5])
            err = float(np.linalg.norm(entry - r.target["entry"]))
            ang = math.degrees(math.acos(min(1.0, float(d @ r.target["direction"]))))
            self._status(cmd, Code.OK, f"target reached: guide exit {err:.3f} mm and {ang:.3f} deg from the plan; "
                                       f"insertion depth to the target {r.target['depth']:.1f} mm",
                         answer=self._motion_answer)
        else:
            self._status(cmd, Code.OK, "done", answer=self._motion_answer)

    def _interrupt(self, why: Sub, now: float, text: str) -> None:
        """Halt because of an event; tell navigation (if still there)."""
        r = self.robot
        cmd = r.motion_command if r.moving else None
        latch = why != Sub.STOPPED
        ev = r.halt(why, now, latch=latch)
        if latch:
            r.latched_message = text
        if cmd is not None:
            self._stream(now)
            self._status(cmd, Code.UNKNOWN_ERROR, f"interrupted: {text}; halted at the current position", why,
                         answer=self._motion_answer)
        if why in (Sub.WATCHDOG, Sub.LINK_LOST):
            self._status(brp.CURRENT_STATUS, Code.TIME_OUT, f"{text}; motion halted and latched: send START_UP", why)
        return ev

    # ---------------------------------------------------------------- connections

    async def _on_connect(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        conn = Connection(reader, writer, max_body_size=self.max_body_size, message_timeout_s=self.message_timeout_s)
        old = self.session
        if (old is not None and not old.conn.closed and not self.robot.moving
                and time.monotonic() - old.last_rx > self.takeover_s):
            log.warning("navigation %s silent for %.1f s: dropped for the new connection from %s",
                        old.conn.peer, time.monotonic() - old.last_rx, conn.peer)
            old.conn.abort()
            self.session = None
        if self.session is not None and not self.session.conn.closed:
            log.warning("refusing a second navigation connection from %s", conn.peer)
            try:
                await conn.send(brp.status_message(brp.CURRENT_STATUS, Code.BUSY,
                                                   "another navigation client is connected"))
            except ConnectionClosed:
                pass
            await conn.close()
            return
        s = self.session = _Session(conn)
        self.robot.disarm(unstart=True)  # a new navigation arms the robot itself: START_UP, CLB_, TGT_
        log.info("navigation connected from %s (robot unarmed until START_UP, CLB_ and TGT_)", conn.peer)
        try:
            while True:
                msg = await conn.recv()
                s.last_rx = time.monotonic()
                s.header_version, s.answer_id = msg.header_version, msg.message_id
                try:
                    self._dispatch(msg)
                except Exception:  # noqa: BLE001 - the protocol edge: log once, answer, keep running
                    log.exception("error handling %s '%s'", msg.type, msg.device_name)
                    if self.robot.moving:
                        self._interrupt(Sub.FAULT, time.time(), "internal error in the controller")
                    self.robot.disarm()
                    self._status(brp.CURRENT_STATUS, Code.UNKNOWN_ERROR, "internal error; see the robot log")
                finally:
                    s.answer_id = 0
        except (ConnectionClosed, FatalProtocolError) as e:
            now = time.time()
            if self.robot.moving:
                self._interrupt(Sub.LINK_LOST, now, f"link to navigation lost ({e})")
            log.info("navigation disconnected: %s", e)
        finally:
            await conn.close()
            if self.session is s:
                self.session = None

    # ---------------------------------------------------------------- protocol

    def _dispatch(self, msg: Message) -> None:
        cmd = brp.parse_command(msg)
        if cmd is not None:
            qid, c = cmd
            self._send(brp.ack_message(qid, c.value if isinstance(c, Command) else c))
            if isinstance(c, Command):
                self._command(c)
            else:
                self._status(brp.CURRENT_STATUS, Code.UNKNOWN_INSTRUCTION, f"unknown command {c!r}")
            return
        if isinstance(msg, TransformMessage):
            for prefix, handler in ((brp.CLB, self._calibration), (brp.TGT, self._target)):
                qid = brp.prefixed_id(msg.device_name, prefix)
                if qid is not None:
                    why = brp.rigid_error(msg.matrix)
                    if msg.matrix is not None and np.all(np.isfinite(msg.matrix)):
                        self._send(TransformMessage(device_name=brp.ACK + qid, matrix=msg.matrix))  # verbatim echo
                    else:  # nothing to echo: acknowledge the receipt, refuse the content below
                        self._send(brp.ack_message(qid, f"{prefix} refused: the matrix {why}"))
                    if why:
                        handler(None, f"the matrix {why}")
                    else:
                        handler(brp.patient_transform(msg, self.wire_frame), None)
                    return
        if isinstance(msg, QueryMessage):
            self._query(msg)
            return
        log.debug("ignoring %s '%s'", msg.type, msg.device_name)

    def _command(self, c: Command) -> None:
        r = self.robot
        now = time.time()
        if c is Command.EMERGENCY:
            self._interrupt(Sub.EMERGENCY, now, "emergency stop")
            r.latched_message = "emergency stop"
            r.phase = c.value
            self._status(c.value, Code.OK, "emergency stop: motion halted and latched; send START_UP to reset")
            return
        if c is Command.STOP:
            if r.moving:
                self._interrupt(Sub.STOPPED, now, "STOP")
            r.phase = c.value
            self._status(c.value, Code.OK, "stopped")
            return
        if r.moving:
            self._status(c.value, Code.BUSY, f"the robot is executing {r.motion_command}: send STOP first")
            return
        if c is Command.START_UP:  # a fresh start: releases a latched stop, and nothing armed before survives it
            r.disarm(unstart=True)
            r.started, r.latched, r.latched_message = True, None, ""
            r.phase = c.value
            self._status(c.value, Code.OK, f"robot '{self.geom.name}' ready")
            return
        if r.latched is not None and c in (Command.MOVE_TO_TARGET, Command.RETRACT_NEEDLE):
            self._status(c.value, Code.NOT_READY, f"{r.latched_message} is latched: only START_UP (the operator's "
                                                  "reset) releases it", Sub.LATCHED)
            return
        if not r.started:
            self._status(c.value, Code.NOT_READY, "the robot is not started: send START_UP first", Sub.NOT_STARTED)
            return
        if c is Command.PLANNING or c is Command.MANUAL or c is Command.CALIBRATION:
            r.phase = c.value
            self._status(c.value, Code.OK, {"CALIBRATION": "send the registration as TRANSFORM CLB_<id>"}.get(c.value, ""))
            return
        if c is Command.TARGETING:
            if r.patient_T_base is None:
                self._status(c.value, Code.NOT_READY, "not calibrated: send the registration in CALIBRATION first",
                             Sub.NOT_CALIBRATED)
                return
            r.phase = c.value
            self._status(c.value, Code.OK, "send the target as TRANSFORM TGT_<id>")
            return
        if c is Command.MOVE_TO_TARGET:
            self._move_to_target(now)
            return
        if c is Command.RETRACT_NEEDLE:  # (a latched stop was refused above)
            r.phase = c.value
            goal = r.q.copy()
            goal[5] = max(0.0, self.geom.needle.depth_range[0])
            if abs(goal[5] - r.q[5]) < 1e-9:
                self._status(c.value, Code.OK, "the needle is retracted")
                return
            self._start_motion(goal, c.value, now)

    def _move_to_target(self, now: float) -> None:
        r = self.robot
        name = Command.MOVE_TO_TARGET.value  # (a latched stop was refused in _command)
        if r.patient_T_base is None:
            self._status(name, Code.NOT_READY, "not calibrated", Sub.NOT_CALIBRATED)
            return
        if r.target is None:
            self._status(name, Code.NOT_READY, "no reachable target: send one in TARGETING first", Sub.NO_TARGET)
            return
        if r.q[5] > NEEDLE_RETRACTED_MM:
            self._status(name, Code.NOT_READY, f"the needle is inserted {r.q[5]:.1f} mm: RETRACT_NEEDLE first",
                         Sub.NEEDLE_INSERTED)
            return
        goal = r.q.copy()
        goal[:5] = r.target["q"]
        why = check_path(self.geom, r.q[:5], goal[:5])
        if why:
            self._status(name, Code.OVERFLOW, f"refused: {why}", Sub.PATH)
            return
        r.phase = name
        self._start_motion(goal, name, now)

    def _start_motion(self, goal: np.ndarray, command: str, now: float) -> None:
        """Start a motion; its final STATUS will answer the message that commanded it (version, id)."""
        self.robot.start_motion(goal, command, now)
        s = self.session
        self._motion_answer = (s.header_version, s.answer_id) if s is not None else (1, 0)

    def _calibration(self, M, why: str | None) -> None:
        """CLB_: ``M`` = patient_T_base (LPS) or None with ``why`` it was refused. Any refusal disarms."""
        r = self.robot
        dev = brp.CALIBRATION_STATUS
        r.target = None  # a target planned with the old registration is void, whatever happens next
        if r.phase != Command.CALIBRATION.value:
            self._status(dev, Code.NOT_READY, f"CLB_ received in phase {r.phase}: send CMD CALIBRATION first",
                         Sub.WRONG_PHASE)
            return
        if why:
            r.patient_T_base = None
            self._status(dev, Code.CONFIG_ERROR, f"registration refused: {why}; the robot is not calibrated",
                         Sub.BAD_MATRIX)
            return
        r.patient_T_base = np.asarray(M, float).copy()
        self._status(dev, Code.OK, "registration received (patient_T_base)")

    def _target(self, M, why: str | None) -> None:
        """TGT_: ``M`` = patient_T_target (LPS) or None with ``why``. Any refusal disarms: no old target stays."""
        r = self.robot
        dev = brp.TARGET
        r.target = None
        if r.patient_T_base is None:
            self._status(dev, Code.NOT_READY, "not calibrated: send the registration in CALIBRATION first",
                         Sub.NOT_CALIBRATED)
            return
        if r.phase != Command.TARGETING.value:
            self._status(dev, Code.NOT_READY, f"TGT_ received in phase {r.phase}: send CMD TARGETING first",
                         Sub.WRONG_PHASE)
            return
        if why:
            self._status(dev, Code.CONFIG_ERROR, f"target refused: {why}; no target is set", Sub.BAD_MATRIX)
            return
        try:
            plan = r.plan_target(np.asarray(M, float))
        except UnreachableError as e:
            r.target = None
            self._status(dev, Code.OVERFLOW, f"target not reachable: {e}", Sub.UNREACHABLE)
            return
        r.target = plan
        self._status(dev, Code.OK, f"target reachable: insertion depth {plan['depth']:.1f} mm")
        self._send(brp.transform_message(brp.REACHABLE_TARGET, plan["patient_T_reachable"], frame=self.wire_frame))

    def _query(self, msg: QueryMessage) -> None:
        r = self.robot
        s = self.session
        if msg.prefix == "GET_" and msg.data_type == "STATUS":
            if r.latched is not None:
                code = Code.PANIC if r.latched == Sub.EMERGENCY else Code.TIME_OUT if r.latched in (
                    Sub.WATCHDOG, Sub.LINK_LOST) else Code.HARDWARE_FAILURE
                text = f"{r.latched_message}: latched, send START_UP"
            elif not r.started:
                code, text = Code.NOT_READY, "not started"
            else:
                code, text = Code.OK, ("moving" if r.moving else "idle") + (
                    ", calibrated" if r.patient_T_base is not None else ", not calibrated") + (
                    ", target set" if r.target is not None else "")
            self._send(brp.status_message(msg.device_name, code, text, subcode=r.latched or Sub.NONE,
                                          error_name=r.phase[:20]))
        elif msg.prefix == "GET_" and msg.data_type == "TRANSFORM":
            dev = msg.device_name or brp.CURRENT_POSITION
            sources = {brp.CURRENT_POSITION: (lambda: r.patient_T_guide(r.sample(time.time())[0]),
                                              "no position: the robot is not calibrated"),
                       brp.REACHABLE_TARGET: (lambda: r.target["patient_T_reachable"] if r.target else None,
                                              "no target is set"),
                       brp.CALIBRATION_STATUS: (lambda: r.patient_T_base, "the robot is not calibrated")}
            get, none_why = sources.get(dev, (lambda: None, f"no transform named {dev!r}; this robot has "
                                                            f"{', '.join(sources)}"))
            M = get()
            # never an empty TRANSFORM: the reference library unpacks it as uninitialised memory
            self._send(brp.transform_message(dev, M, frame=self.wire_frame) if M is not None
                       else brp.no_data_status(dev, none_why))
        elif msg.prefix == "GET_" and msg.data_type == "STRING" and msg.device_name == brp.JOINT_STATE:
            q, qd = r.sample(time.time())
            self._send(brp.joint_state_message(q, qd, moving=r.moving, phase=r.phase))
        elif msg.prefix in ("STT_", "STP_") and msg.data_type == "TRANSFORM":
            if s is not None:
                s.stream_period = (max(msg.resolution_ms or 50, 5) / 1000.0) if msg.prefix == "STT_" else None
            self._send(QueryMessage(prefix="RTS_", data_type="TRANSFORM", device_name=msg.device_name, status=0))
        elif msg.prefix == "GET_":
            self._send(brp.status_message(msg.device_name, Code.UNKNOWN_INSTRUCTION,
                                          f"GET_{msg.data_type} is not supported by this robot"))
        elif msg.prefix in ("STT_", "STP_"):
            self._send(QueryMessage(prefix="RTS_", data_type=msg.data_type, device_name=msg.device_name, status=1))


async def run_simulator(geometry=None, *, ready=None, **kw) -> None:
    """Run a simulator until cancelled; ``ready(server)`` is called once it listens.

    ``kw``: the keyword arguments of :class:`RobotSimServer` (host, port, watchdog_ms,
    stream_hz, wire_frame, message_timeout_s, takeover_s...).
    """
    sim = RobotSimServer(geometry, **kw)
    await sim.start()
    if ready is not None:
        ready(sim)
    try:
        await sim.serve_forever()
    finally:
        await sim.close()
