"""Navigation-side client of a BRP robot (the simulator or a real one): asyncio API.

One :class:`RobotClient` per robot connection. Every command method sends the BRP
message, waits for the robot's ``ACK_<id>`` and its STATUS for that phase, and returns
the STATUS when its code is 1 (ok). Anything else raises: :class:`RobotRefused` (a
:class:`~ctbot.errors.RobotFault` carrying ``code``, ``subcode`` and the robot's own
message), :class:`~ctbot.errors.UnreachableError` for an unreachable target, and
:class:`~ctbot.errors.RobotFault` when the link is lost or the robot does not answer in
time. The client sends a keepalive (GET_STATUS ``KEEPALIVE``) every ``keepalive_s`` so
that the robot's watchdog stays quiet while navigation is alive, and watches the
robot's answers the same way; the robot's answer to it is kept as :attr:`RobotClient.state`
(its overall state, 20 times a second).

Transforms go on the wire in RAS (``wire_frame``, see :mod:`ctbot.net.brp`); the API takes
and returns LPS patient coordinates. A ``guard`` (see :meth:`RobotClient.guarded`) is
called immediately before every command, calibration or target is written to the socket
(with no suspension point in between) and may raise to stop it: the navigator uses it to
check its emergency-stop epoch. STOP and EMERGENCY are never guarded.

Typical session::

    async with await RobotClient.connect("127.0.0.1", 18944) as robot:
        await robot.start_up()
        await robot.calibrate(patient_T_base)          # or calibrate_from_registration(...)
        reach = await robot.set_target(patient_T_target)
        await robot.move_to_target()                   # streams CURRENT_POSITION meanwhile
        print(robot.position)                          # latest patient_T_guide

:class:`SyncRobotClient` wraps the same API for synchronous code (a background event
loop thread).
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import logging
import threading
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from ctbot.errors import InputError, RobotFault, UnreachableError
from ctbot.net import brp
from ctbot.net.brp import Code, Command
from ctbot.net.igtl import (ConnectionClosed, Connection, FatalProtocolError, Message, QueryMessage, StatusMessage,
                            StringMessage, TransformMessage)
from ctbot.transforms import invert

__all__ = ["RobotRefused", "Target", "RobotClient", "SyncRobotClient"]

log = logging.getLogger(__name__)

KEEPALIVE = "KEEPALIVE"


class RobotRefused(RobotFault):
    """The robot answered a command with a STATUS other than OK."""

    def __init__(self, status: StatusMessage, what: str):
        self.status = status
        self.code = status.code
        self.subcode = status.subcode
        try:
            cname = Code(status.code).name
        except ValueError:
            cname = str(status.code)
        super().__init__(f"{what}: robot answered {cname} ({status.code}): {status.status_string}")


@dataclass(frozen=True)
class Target:
    """A target the robot accepted."""

    patient_T_reachable: np.ndarray  #: the target as the robot will reach it (4x4, patient LPS)
    status: StatusMessage


def _check_matrix(M, name: str) -> np.ndarray:
    A = np.asarray(M, float)
    if A.shape != (4, 4):
        raise InputError(f"`{name}` must have shape (4, 4), got {A.shape}")
    why = brp.rigid_error(A)
    if why:
        raise InputError(f"`{name}` {why}")
    return A


class RobotClient:
    """asyncio client of a BRP robot. Create with :meth:`connect`."""

    def __init__(self, conn: Connection, *, timeout_s: float = 5.0, keepalive_s: float = 0.05,
                 link_timeout_s: float = 1.0, wire_frame: str = "RAS", header_version: int = 1):
        from ctbot.transforms import check_wire_frame

        self.conn = conn
        self.wire_frame = check_wire_frame(wire_frame)
        if header_version not in (1, 2):
            raise InputError(f"`header_version` must be 1 or 2, got {header_version!r}")
        self.header_version = header_version
        self.guard: Callable[[str], None] | None = None
        self.state: StatusMessage | None = None  #: the robot's latest answer to the keepalive
        self.timeout_s = timeout_s
        self.keepalive_s = keepalive_s
        self.link_timeout_s = link_timeout_s
        self._ids = itertools.count(1)
        self._acks: dict[str, asyncio.Future] = {}
        self._status: dict[str, asyncio.Queue] = {}
        self._transforms: dict[str, asyncio.Queue] = {}
        self._subscribers: list[asyncio.Queue] = []
        self._pos_waiters: list[asyncio.Future] = []
        self._lock = asyncio.Lock()
        self.position: np.ndarray | None = None  #: latest patient_T_guide (CURRENT_POSITION)
        self.position_time: float | None = None  #: its timestamp (robot clock, s)
        self.joints: dict | None = None  #: latest JOINT_STATE
        self.last_rx = time.monotonic()
        self.failure: RobotFault | None = None
        self._reader = asyncio.create_task(self._read_loop(), name="robot-client-reader")
        self._keepalive = asyncio.create_task(self._keepalive_loop(), name="robot-client-keepalive")

    @classmethod
    async def connect(cls, host: str = "127.0.0.1", port: int = 18944, *, connect_timeout_s: float = 5.0,
                      **kw) -> "RobotClient":
        try:
            conn = await Connection.open(host, port, timeout=connect_timeout_s)
        except ConnectionClosed as e:
            raise RobotFault(str(e)) from None
        return cls(conn, **kw)

    async def __aenter__(self) -> "RobotClient":
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()

    async def close(self) -> None:
        for t in (self._keepalive, self._reader):
            t.cancel()
        for t in (self._keepalive, self._reader):
            try:
                await t
            except (asyncio.CancelledError, Exception):  # noqa: BLE001 - shutting down
                pass
        await self.conn.close()
        self._fail(RobotFault("client closed"))

    # ---------------------------------------------------------------- background

    def _fail(self, err: RobotFault) -> None:
        if self.failure is None:
            self.failure = err
        for f in list(self._acks.values()) + self._pos_waiters:
            if not f.done():
                f.set_exception(self.failure)
        for q in list(self._status.values()) + list(self._transforms.values()):
            q.put_nowait(self.failure)

    async def _read_loop(self) -> None:
        try:
            while True:
                msg = await self.conn.recv()
                self.last_rx = time.monotonic()
                self._on_message(msg)
        except (ConnectionClosed, FatalProtocolError) as e:
            self._fail(RobotFault(f"link to the robot lost: {e}"))
        except asyncio.CancelledError:
            raise

    def _on_message(self, msg: Message) -> None:
        if isinstance(msg, (StringMessage, TransformMessage)):
            qid = brp.prefixed_id(msg.device_name, brp.ACK)
            if qid is not None:
                f = self._acks.get(qid)
                if f is not None and not f.done():
                    f.set_result(msg)
                return
        if isinstance(msg, StatusMessage):
            if msg.device_name == KEEPALIVE:
                self.state = msg
                return
            if msg.device_name == brp.CURRENT_POSITION:  # "no data" answer to GET_TRANS CURRENT_POSITION
                for f in self._pos_waiters:
                    if not f.done():
                        f.set_result(None)
                return
            if msg.code in (Code.TIME_OUT, Code.PANIC, Code.HARDWARE_FAILURE) and msg.device_name == brp.CURRENT_STATUS:
                log.warning("robot: %s", msg.status_string)
            self._queue(self._status, msg.device_name).put_nowait(msg)
            return
        if isinstance(msg, TransformMessage):
            if msg.device_name == brp.CURRENT_POSITION:
                T = brp.patient_transform(msg, self.wire_frame)
                for f in self._pos_waiters:
                    if not f.done():
                        f.set_result(T)
                if T is None:
                    return
                self.position, self.position_time = T, msg.timestamp
                for q in self._subscribers:
                    if q.full():
                        q.get_nowait()
                    q.put_nowait((msg.timestamp, T))
                return
            self._queue(self._transforms, msg.device_name).put_nowait(msg)
            return
        if isinstance(msg, StringMessage) and msg.device_name == brp.JOINT_STATE:
            try:
                self.joints = brp.parse_joint_state(msg)
            except (ValueError, KeyError):
                log.warning("malformed JOINT_STATE: %.80s", msg.text)
            return
        log.debug("client ignoring %s '%s'", msg.type, msg.device_name)

    async def _keepalive_loop(self) -> None:
        while True:
            await asyncio.sleep(self.keepalive_s)
            if self.failure:
                return
            if time.monotonic() - self.last_rx > self.link_timeout_s:
                self._fail(RobotFault(f"the robot has not answered for {self.link_timeout_s:.1f} s"))
                self.conn.abort()
                return
            try:
                self.conn.send_nowait(self._v(brp.get_status(KEEPALIVE)))
            except ConnectionClosed:
                return

    @staticmethod
    def _queue(d: dict, key: str) -> asyncio.Queue:
        if key not in d:
            d[key] = asyncio.Queue()
        return d[key]

    async def _next(self, d: dict, key: str, timeout: float | None):
        if self.failure and self._queue(d, key).empty():
            raise self.failure
        try:
            item = await asyncio.wait_for(self._queue(d, key).get(), timeout)
        except asyncio.TimeoutError:
            raise RobotFault(f"no {key} answer from the robot within {timeout:.1f} s") from None
        if isinstance(item, BaseException):
            raise item
        return item

    def _new_id(self) -> str:
        return f"{next(self._ids):04d}"

    def _v(self, msg: Message) -> Message:
        """``msg`` in this client's header version (v2: with a message id)."""
        if self.header_version == 2:
            msg.header_version = 2
            msg.message_id = next(self._ids)
        return msg

    @contextlib.contextmanager
    def guarded(self, guard: Callable[[str], None]):
        """Run a block with ``guard(what)`` checked right before every guarded write."""
        old, self.guard = self.guard, guard
        try:
            yield self
        finally:
            self.guard = old

    async def _send(self, msg: Message) -> None:
        if self.failure:
            raise self.failure
        self._v(msg)
        try:
            await self.conn.send(msg)
        except ConnectionClosed as e:
            self._fail(RobotFault(f"link to the robot lost: {e}"))
            raise self.failure from None

    async def _ack(self, qid: str, msg: Message, *, guarded: bool = True) -> Message:
        f = asyncio.get_running_loop().create_future()
        self._acks[qid] = f
        try:
            if guarded and self.guard is not None:
                self.guard(f"{msg.device_name} {getattr(msg, 'text', '')}".strip())  # may raise: nothing is sent
            await self._send(msg)  # no suspension point between the guard and the write
            return await asyncio.wait_for(f, self.timeout_s)
        except asyncio.TimeoutError:
            raise RobotFault(f"no ACK_{qid} from the robot within {self.timeout_s:.1f} s") from None
        finally:
            self._acks.pop(qid, None)

    def _drain(self, device: str) -> None:
        q = self._queue(self._status, device)
        while not q.empty():
            item = q.get_nowait()
            if not isinstance(item, BaseException):
                log.debug("discarding stale STATUS %s %d", device, item.code)

    async def _command(self, c: Command, *, wait_status: bool = True, timeout: float | None = None) -> StatusMessage | None:
        qid = self._new_id()
        self._drain(c.value)
        await self._ack(qid, brp.command_message(qid, c), guarded=c not in (Command.STOP, Command.EMERGENCY))
        if not wait_status:
            return None
        st = await self._next(self._status, c.value, timeout or self.timeout_s)
        if st.code != Code.OK:
            raise RobotRefused(st, c.value)
        return st

    # ---------------------------------------------------------------- public API

    async def start_up(self) -> StatusMessage:
        """START_UP: initialise the robot; also clears a latched emergency stop or fault."""
        async with self._lock:
            return await self._command(Command.START_UP)

    async def planning(self) -> StatusMessage:
        async with self._lock:
            return await self._command(Command.PLANNING)

    async def manual(self) -> StatusMessage:
        async with self._lock:
            return await self._command(Command.MANUAL)

    async def calibrate(self, patient_T_base) -> StatusMessage:
        """CALIBRATION with the registration ``patient_T_base`` (4x4, mm).

        Raises
        ------
        InputError
            If the matrix is not rigid (checked before anything is sent).
        RobotRefused
            If the robot refuses it (code 10 configuration error, 13 not ready...).
        """
        M = _check_matrix(patient_T_base, "patient_T_base")
        async with self._lock:
            await self._command(Command.CALIBRATION)
            qid = self._new_id()
            self._drain(brp.CALIBRATION_STATUS)
            await self._ack(qid, brp.transform_message(brp.CLB + qid, M, frame=self.wire_frame))
            st = await self._next(self._status, brp.CALIBRATION_STATUS, self.timeout_s)
            if st.code != Code.OK:
                raise RobotRefused(st, "CALIBRATION")
            return st

    async def calibrate_from_registration(self, patient_T_fid, base_T_fid) -> StatusMessage:
        """:meth:`calibrate` with ``patient_T_base = patient_T_fid @ inv(base_T_fid)``.

        ``patient_T_fid`` is the registration (``ctbot register``); ``base_T_fid`` is
        where the fiducial is mounted on the robot (``Design.base_T_fid``).
        """
        P = _check_matrix(patient_T_fid, "patient_T_fid")
        B = _check_matrix(base_T_fid, "base_T_fid")
        return await self.calibrate(P @ invert(B))

    async def set_target(self, patient_T_target, *, enter_targeting: bool = True) -> Target:
        """TARGETING with a target: origin = where the needle tip must go, z = needle direction.

        Returns the target as the robot will reach it (TRANSFORM ``REACHABLE_TARGET``).

        Raises
        ------
        UnreachableError
            The robot cannot reach it; the message is the robot's reason.
        RobotRefused
            Not calibrated (code 13) or another refusal.
        """
        M = _check_matrix(patient_T_target, "patient_T_target")
        async with self._lock:
            if enter_targeting:
                await self._command(Command.TARGETING)
            qid = self._new_id()
            self._drain(brp.TARGET)
            self._queue(self._transforms, brp.REACHABLE_TARGET)
            while not self._transforms[brp.REACHABLE_TARGET].empty():
                self._transforms[brp.REACHABLE_TARGET].get_nowait()
            await self._ack(qid, brp.transform_message(brp.TGT + qid, M, frame=self.wire_frame))
            st = await self._next(self._status, brp.TARGET, self.timeout_s)
            if st.code == Code.OVERFLOW:
                err = UnreachableError(st.status_string)
                err.status = st
                raise err
            if st.code != Code.OK:
                raise RobotRefused(st, "TARGET")
            tm = await self._next(self._transforms, brp.REACHABLE_TARGET, self.timeout_s)
            return Target(brp.patient_transform(tm, self.wire_frame), st)

    async def move_to_target(self, *, timeout_s: float = 60.0) -> StatusMessage:
        """MOVE_TO_TARGET and wait until the robot reports the target reached.

        Raises
        ------
        RobotRefused
            Refused (not ready, 13; path not safe, 8) or interrupted (2, subcode says
            STOP / EMERGENCY / WATCHDOG / LINK_LOST / FAULT).
        """
        async with self._lock:
            return await self._command(Command.MOVE_TO_TARGET, timeout=timeout_s)

    async def retract_needle(self, *, timeout_s: float = 60.0) -> StatusMessage:
        async with self._lock:
            return await self._command(Command.RETRACT_NEEDLE, timeout=timeout_s)

    async def stop(self) -> StatusMessage:
        """STOP: halt now (not latched). Does not wait for a running command's lock."""
        return await self._command(Command.STOP)

    async def emergency(self) -> StatusMessage:
        """EMERGENCY: halt now and latch until :meth:`start_up`. Bypasses the command lock."""
        return await self._command(Command.EMERGENCY)

    async def status(self) -> StatusMessage:
        """GET_STATUS ``CURRENT_STATUS``: the robot's overall state (code, phase, text)."""
        self._drain(brp.CURRENT_STATUS)
        await self._send(brp.get_status(brp.CURRENT_STATUS))
        return await self._next(self._status, brp.CURRENT_STATUS, self.timeout_s)

    async def get_position(self) -> np.ndarray | None:
        """GET_TRANS ``CURRENT_POSITION``: ``patient_T_guide`` now (None if not calibrated: STATUS 4)."""
        f = asyncio.get_running_loop().create_future()
        self._pos_waiters.append(f)
        try:
            await self._send(brp.get_transform(brp.CURRENT_POSITION))
            return await asyncio.wait_for(f, self.timeout_s)
        except asyncio.TimeoutError:
            raise RobotFault(f"no CURRENT_POSITION from the robot within {self.timeout_s:.1f} s") from None
        finally:
            if f in self._pos_waiters:
                self._pos_waiters.remove(f)

    def subscribe(self, maxsize: int = 1000) -> asyncio.Queue:
        """A queue receiving ``(timestamp, patient_T_guide)`` for every CURRENT_POSITION."""
        q: asyncio.Queue = asyncio.Queue(maxsize)
        self._subscribers.append(q)
        return q

    def unsubscribe(self, q: asyncio.Queue) -> None:
        if q in self._subscribers:
            self._subscribers.remove(q)

    async def start_streaming(self, resolution_ms: int = 50) -> None:
        """STT_TRANS: stream CURRENT_POSITION even when idle."""
        await self._send(QueryMessage(prefix="STT_", data_type="TRANSFORM", device_name=brp.CURRENT_POSITION,
                                      resolution_ms=resolution_ms))

    async def stop_streaming(self) -> None:
        await self._send(QueryMessage(prefix="STP_", data_type="TRANSFORM", device_name=brp.CURRENT_POSITION))


class SyncRobotClient:
    """Blocking wrapper: the same methods as :class:`RobotClient`, run on a private loop.

    >>> # with SyncRobotClient("127.0.0.1", 18944) as robot: robot.start_up()
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 18944, **kw):
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, name="robot-client-loop", daemon=True)
        self._thread.start()
        try:
            self._client: RobotClient = self._run(RobotClient.connect(host, port, **kw))
        except BaseException:
            self._stop_loop()
            raise

    def _run(self, coro, timeout: float | None = None):
        return asyncio.run_coroutine_threadsafe(coro, self._loop).result(timeout)

    def __getattr__(self, name):
        attr = getattr(self._client, name)
        if asyncio.iscoroutinefunction(attr):
            return lambda *a, **k: self._run(attr(*a, **k))
        return attr

    def close(self) -> None:
        try:
            self._run(self._client.close(), 5.0)
        finally:
            self._stop_loop()

    def _stop_loop(self) -> None:
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(5.0)
        self._loop.close()

    def __enter__(self) -> "SyncRobotClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
