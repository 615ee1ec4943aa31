"""Fault injection against the robot simulator: is it safe on its own, whatever the navigation does?

Each test attacks one property of ``ctbot robot-sim`` (module docstring of
:mod:`ctbot.net.robot_sim`) from outside: the simulator runs as a real process
(``python -m ctbot robot-sim --port 0`` through :class:`ctbot.cli.procs.ChildProcess`) and
the tests speak raw OpenIGTLink to it over loopback sockets (:class:`Nav`: an
:class:`ctbot.net.igtl.Connection` that records every message it receives). Only the
takeover of a silent connection is tested in-process (``RobotSimServer(takeover_s=0.5)``):
``ctbot robot-sim`` has no flag for it and its 5 s default is tested once, more slowly.

Properties:

1. a refused TGT_ (unreachable, not rigid) or CLB_ disarms: the previous target is void;
2. a new connection starts unarmed (not started, not calibrated, no target);
3. a stalled connection (half a message) is dropped within ``--message-timeout-s``; a
   talking one keeps the robot (others get BUSY), a silent idle one is taken over;
4. a non-finite or implausible matrix is refused with STATUS 10, never a traceback;
5. the watchdog halts and latches a silent navigation during a motion, not a talking
   one, and does nothing while idle;
6. an EMERGENCY latch survives reconnection; only START_UP releases it.
"""

from __future__ import annotations

import asyncio
import itertools
import struct
import time

import numpy as np
import pytest

from ctbot.net import brp
from ctbot.net.brp import Code, Command, Sub
from ctbot.net.igtl import (ConnectionClosed, Connection, FatalProtocolError, QueryMessage, RawMessage, StatusMessage,
                            StringMessage, TransformMessage, encode)
from ctbot.net.robot_client import RobotClient
from ctbot.net.robot_sim import RobotSimServer
from ctbot.robot import guide_frame

HOST = "127.0.0.1"
WATCHDOG_S = 0.250  # robot-sim's default --watchdog-ms
TAKEOVER_DEFAULT_S = 5.0  # RobotSimServer's default takeover_s (no CLI flag)


def run(coro, timeout=20.0):
    return asyncio.run(asyncio.wait_for(coro, timeout))


def target(P, point=(6.0, -4.0, 60.0), direction=(0.25, -0.15, 1.0)):
    """patient_T_target for a guide pose given in the robot base frame (reachable by default: ~1 s from home)."""
    d = np.asarray(direction, float)
    return P @ guide_frame(np.asarray(point, float), d / np.linalg.norm(d))


def raw_transform(device: str, values) -> RawMessage:
    """A TRANSFORM whose 12 float32 (rotation column by column, translation) are sent as given: NaN, inf..."""
    return RawMessage(raw_type="TRANSFORM", device_name=device, content=struct.pack(">12f", *values))


def expect(st, device: str, code: int, sub: int = Sub.NONE) -> StatusMessage:
    assert isinstance(st, StatusMessage), st
    got = (st.device_name, st.code, st.subcode)
    assert got == (device, int(code), int(sub)), f"expected STATUS {device} {int(code)} sub {int(sub)}, got {got}: " \
                                                 f"{st.status_string!r}"
    return st


def is_status(device: str):
    return lambda m: isinstance(m, StatusMessage) and m.device_name == device


class Nav:
    """A raw navigation peer: one OpenIGTLink connection and every message received, in order."""

    def __init__(self, conn: Connection):
        self.conn = conn
        self.got: list[tuple[float, object]] = []  # (monotonic time of arrival, message)
        self.closed_at: float | None = None
        self.last_tx = time.monotonic()
        self._new = asyncio.Event()
        self._ids = itertools.count(1)
        self._task = asyncio.create_task(self._read())

    @classmethod
    async def open(cls, port: int) -> "Nav":
        return cls(await Connection.open(HOST, port))

    async def _read(self) -> None:
        try:
            while True:
                m = await self.conn.recv()
                self.got.append((time.monotonic(), m))
                self._new.set()
        except (ConnectionClosed, FatalProtocolError):
            self.closed_at = time.monotonic()
            self._new.set()

    async def close(self) -> None:
        self._task.cancel()
        try:
            await self._task
        except asyncio.CancelledError:
            pass
        await self.conn.close()

    def mark(self) -> int:
        return len(self.got)

    def since(self, i: int) -> list:
        return [m for _, m in self.got[i:]]

    def index(self, msg) -> int:
        return next(i for i, (_, m) in enumerate(self.got) if m is msg)

    def arrival(self, msg) -> float:
        return self.got[self.index(msg)][0]

    def _summary(self, i: int) -> str:
        return ", ".join(f"{m.type} {m.device_name}"
                         + (f" {m.code}/{m.subcode}" if isinstance(m, StatusMessage) else "")
                         for m in self.since(i)[-12:])

    async def wait(self, pred, since: int = 0, timeout: float = 3.0):
        deadline = time.monotonic() + timeout
        i = since
        while True:
            while i < len(self.got):
                m = self.got[i][1]
                i += 1
                if pred(m):
                    return m
            if self.closed_at is not None:
                raise AssertionError(f"the robot closed the connection; received since: {self._summary(since)}")
            left = deadline - time.monotonic()
            if left <= 0:
                raise AssertionError(f"nothing matching within {timeout} s; received since: {self._summary(since)}")
            self._new.clear()
            try:
                await asyncio.wait_for(self._new.wait(), left)
            except asyncio.TimeoutError:
                pass

    async def wait_closed(self, timeout: float) -> float:
        try:
            await asyncio.wait_for(self._task, timeout)
        except asyncio.TimeoutError:
            raise AssertionError(f"the robot did not close the connection within {timeout} s") from None
        return self.closed_at

    async def send(self, msg) -> None:
        await self.conn.send(msg)
        self.last_tx = time.monotonic()

    def qid(self) -> str:
        return f"{next(self._ids):04d}"

    async def command(self, c: Command, timeout: float = 3.0) -> StatusMessage:
        """CMD_<id>: the ACK_<id> echo, then the STATUS named after the command."""
        qid, i = self.qid(), self.mark()
        await self.send(brp.command_message(qid, c))
        ack = await self.wait(lambda m: m.device_name == brp.ACK + qid, i)
        assert isinstance(ack, StringMessage) and ack.text == c.value, ack
        return await self.wait(is_status(c.value), i, timeout)

    async def transform(self, prefix: str, M=None, raw=None):
        """CLB_/TGT_<id> (``M`` LPS through the normal encoder, or ``raw`` wire floats): (ACK_<id>, STATUS)."""
        qid, i = self.qid(), self.mark()
        dev = prefix + qid
        await self.send(raw_transform(dev, raw) if raw is not None else brp.transform_message(dev, M))
        ack = await self.wait(lambda m: m.device_name == brp.ACK + qid, i)
        st = await self.wait(is_status(brp.TARGET if prefix == brp.TGT else brp.CALIBRATION_STATUS), i)
        return ack, st

    async def get_status(self, device: str = brp.CURRENT_STATUS) -> StatusMessage:
        i = self.mark()
        await self.send(brp.get_status(device))
        return await self.wait(is_status(device), i)

    async def get_transform(self, device: str):
        """GET_TRANS: a TRANSFORM, or a STATUS of the same name (no data)."""
        i = self.mark()
        await self.send(brp.get_transform(device))
        return await self.wait(lambda m: isinstance(m, (TransformMessage, StatusMessage)) and m.device_name == device,
                               i)

    async def joints(self) -> np.ndarray:
        i = self.mark()
        await self.send(QueryMessage(prefix="GET_", data_type="STRING", device_name=brp.JOINT_STATE))
        m = await self.wait(lambda m: isinstance(m, StringMessage) and m.device_name == brp.JOINT_STATE, i)
        return brp.parse_joint_state(m)["q"]

    def streamed_motion(self, since: int) -> list:
        """JOINT_STATE messages saying ``moving`` received since ``since``: the robot moved."""
        return [m for m in self.since(since) if isinstance(m, StringMessage) and m.device_name == brp.JOINT_STATE
                and brp.parse_joint_state(m)["moving"]]

    def keepalive(self, period: float = 0.1, make=lambda: brp.get_status("KEEPALIVE")) -> "Keepalive":
        return Keepalive(self, period, make)

    async def arm(self, P, T) -> None:
        """START_UP, CALIBRATION + CLB_, TARGETING + TGT_: every answer ok."""
        expect(await self.command(Command.START_UP), "START_UP", Code.OK)
        expect(await self.command(Command.CALIBRATION), "CALIBRATION", Code.OK)
        expect((await self.transform(brp.CLB, P))[1], brp.CALIBRATION_STATUS, Code.OK)
        expect(await self.command(Command.TARGETING), "TARGETING", Code.OK)
        expect((await self.transform(brp.TGT, T))[1], brp.TARGET, Code.OK)


class Keepalive:
    """``async with nav.keepalive(0.1):`` sends a message every ``period`` and records the largest gap."""

    def __init__(self, nav: Nav, period: float, make):
        self.nav, self.period, self.make = nav, period, make
        self.max_gap = 0.0
        self._task = None

    async def _loop(self) -> None:
        start = last = time.monotonic()
        for k in itertools.count(1):  # on a fixed schedule: a late send does not delay the next ones
            await asyncio.sleep(max(0.0, start + k * self.period - time.monotonic()))
            await self.nav.send(self.make())
            now = time.monotonic()
            self.max_gap, last = max(self.max_gap, now - last), now

    async def __aenter__(self) -> "Keepalive":
        self._task = asyncio.create_task(self._loop())
        return self

    async def __aexit__(self, *exc) -> None:
        self._task.cancel()
        try:
            await self._task
        except asyncio.CancelledError:
            pass


async def assert_still(nav: Nav, q0: np.ndarray, since: int, settle: float = 0.3) -> None:
    """The robot has not moved since ``since``: no MOVE_TO_TARGET ok, no motion streamed, joints == q0."""
    await asyncio.sleep(settle)
    assert np.array_equal(await nav.joints(), q0), "the robot moved"
    assert not nav.streamed_motion(since), "the robot streamed a motion"
    done = [m for m in nav.since(since) if is_status("MOVE_TO_TARGET")(m) and m.code == Code.OK]
    assert not done, f"the robot reported a motion done: {done[0].status_string!r}"


async def move_ok(nav: Nav, timeout: float = 5.0) -> StatusMessage:
    """MOVE_TO_TARGET with keepalives, to completion (STATUS MOVE_TO_TARGET 1)."""
    async with nav.keepalive(0.05):
        return expect(await nav.command(Command.MOVE_TO_TARGET, timeout), "MOVE_TO_TARGET", Code.OK)


# --------------------------------------------------------------------------- 1. a refused TGT_ / CLB_ disarms


@pytest.mark.parametrize("bad, code, sub", [
    ("unreachable", Code.OVERFLOW, Sub.UNREACHABLE),
    ("not rigid", Code.CONFIG_ERROR, Sub.BAD_MATRIX),
])
def test_refused_target_voids_the_previous_target(robot_sim, patient_T_base, bad, code, sub):
    _, port = robot_sim()
    P, T1 = patient_T_base, target(patient_T_base)
    M = target(P, (0.0, 0.0, 400.0), (0.0, 0.0, 1.0)) if bad == "unreachable" else T1 @ np.diag([1.0, 2.0, 1.0, 1.0])

    async def main():
        nav = await Nav.open(port)
        await nav.arm(P, T1)  # STATUS TARGET 1: T1 is armed
        q0 = await nav.joints()
        i = nav.mark()
        ack, st = await nav.transform(brp.TGT, M)
        assert isinstance(ack, TransformMessage)  # a finite matrix is echoed
        expect(st, brp.TARGET, code, sub)
        expect(await nav.command(Command.MOVE_TO_TARGET), "MOVE_TO_TARGET", Code.NOT_READY, Sub.NO_TARGET)
        expect(await nav.get_transform(brp.REACHABLE_TARGET), brp.REACHABLE_TARGET, Code.NOT_FOUND)
        await assert_still(nav, q0, i)
        # control: the same robot does move to T1 once T1 is sent again (the checks above can see a motion)
        expect((await nav.transform(brp.TGT, T1))[1], brp.TARGET, Code.OK)
        await move_ok(nav)
        assert not np.array_equal(await nav.joints(), q0)
        await nav.close()
    run(main())


def test_refused_calibration_leaves_the_robot_uncalibrated(robot_sim, patient_T_base):
    _, port = robot_sim()
    P = patient_T_base

    async def main():
        nav = await Nav.open(port)
        await nav.arm(P, target(P))
        q0 = await nav.joints()
        i = nav.mark()
        expect(await nav.command(Command.CALIBRATION), "CALIBRATION", Code.OK)
        ack, st = await nav.transform(brp.CLB, P @ np.diag([1.0, 2.0, 1.0, 1.0]))
        assert isinstance(ack, TransformMessage)
        expect(st, brp.CALIBRATION_STATUS, Code.CONFIG_ERROR, Sub.BAD_MATRIX)
        # not calibrated afterwards: no registration, no position, no target, no motion
        expect(await nav.get_transform(brp.CALIBRATION_STATUS), brp.CALIBRATION_STATUS, Code.NOT_FOUND)
        expect(await nav.get_transform(brp.CURRENT_POSITION), brp.CURRENT_POSITION, Code.NOT_FOUND)
        expect(await nav.get_transform(brp.REACHABLE_TARGET), brp.REACHABLE_TARGET, Code.NOT_FOUND)
        st = expect(await nav.get_status(), brp.CURRENT_STATUS, Code.OK)
        assert "not calibrated" in st.status_string and "target set" not in st.status_string
        expect(await nav.command(Command.MOVE_TO_TARGET), "MOVE_TO_TARGET", Code.NOT_READY, Sub.NOT_CALIBRATED)
        expect(await nav.command(Command.TARGETING), "TARGETING", Code.NOT_READY, Sub.NOT_CALIBRATED)
        await assert_still(nav, q0, i)
        await nav.close()
    run(main())


# --------------------------------------------------------------------------- 2. a new connection starts unarmed


def test_new_connection_starts_unarmed(robot_sim, patient_T_base):
    _, port = robot_sim()
    P = patient_T_base

    async def main():
        a = await Nav.open(port)
        await a.arm(P, target(P))
        q0 = await a.joints()
        await a.close()  # idle, fully armed
        await asyncio.sleep(0.2)
        b = await Nav.open(port)
        expect(await b.command(Command.MOVE_TO_TARGET), "MOVE_TO_TARGET", Code.NOT_READY, Sub.NOT_STARTED)
        expect(await b.get_status(), brp.CURRENT_STATUS, Code.NOT_READY)
        expect(await b.command(Command.START_UP), "START_UP", Code.OK)
        expect(await b.command(Command.MOVE_TO_TARGET), "MOVE_TO_TARGET", Code.NOT_READY, Sub.NOT_CALIBRATED)
        expect(await b.get_transform(brp.CALIBRATION_STATUS), brp.CALIBRATION_STATUS, Code.NOT_FOUND)
        expect(await b.get_transform(brp.REACHABLE_TARGET), brp.REACHABLE_TARGET, Code.NOT_FOUND)
        await assert_still(b, q0, 0)
        await b.close()
    run(main())


# --------------------------------------------------------------------------- 3. stalled, talking and silent peers


@pytest.mark.parametrize("part", ["half a header", "a header and part of the body"])
def test_stalled_connection_is_dropped_and_the_next_one_served(robot_sim, part):
    timeout_s = 0.5
    _, port = robot_sim("--message-timeout-s", str(timeout_s))
    whole = encode(brp.command_message("0001", Command.START_UP))
    chunk = whole[:20] if part == "half a header" else whole[:58 + 5]

    async def main():
        reader, writer = await asyncio.open_connection(HOST, port)
        writer.write(chunk)
        await writer.drain()
        t0 = time.monotonic()
        # meanwhile the stalled peer holds the robot: another one is refused busy
        c = await Nav.open(port)
        expect(await c.wait(lambda m: True), brp.CURRENT_STATUS, Code.BUSY)
        await c.wait_closed(2.0)
        try:
            rest = await asyncio.wait_for(reader.read(), timeout_s + 1.5)
        except ConnectionResetError:
            rest = b""
        dropped = time.monotonic() - t0
        assert rest == b"", f"the robot answered a message never completed: {rest[:60]!r}"
        assert timeout_s - 0.1 < dropped < timeout_s + 0.5, f"dropped after {dropped:.2f} s"
        writer.close()
        b = await Nav.open(port)
        expect(await b.command(Command.START_UP), "START_UP", Code.OK)
        assert not [m for m in b.since(0) if is_status(brp.CURRENT_STATUS)(m) and m.code == Code.BUSY]
        expect(await b.get_status(), brp.CURRENT_STATUS, Code.OK)
        await b.close()
    run(main())


def test_talking_connection_keeps_the_robot_others_get_busy(robot_sim):
    _, port = robot_sim()

    async def main():
        async with await RobotClient.connect(HOST, port) as a:  # keepalive every 50 ms
            await a.start_up()
            for _ in range(2):
                b = await Nav.open(port)
                expect(await b.wait(lambda m: True), brp.CURRENT_STATUS, Code.BUSY)
                await b.wait_closed(2.0)
                assert len(b.got) == 1
                await b.close()
                await asyncio.sleep(0.3)
            assert (await a.status()).code == Code.OK  # A was not disturbed
    run(main())


def test_silent_idle_connection_is_taken_over_in_process(patient_T_base):
    """``ctbot robot-sim`` has no takeover flag: RobotSimServer(takeover_s=0.5) in-process."""
    P = patient_T_base

    async def main():
        sim = RobotSimServer(port=0, takeover_s=0.5)
        await sim.start()
        try:
            a = await Nav.open(sim.port)
            await a.arm(P, target(P))  # then silent, connected, idle
            await asyncio.sleep(0.2)
            b1 = await Nav.open(sim.port)  # silent for less than takeover_s: still A's
            expect(await b1.wait(lambda m: True), brp.CURRENT_STATUS, Code.BUSY)
            await b1.wait_closed(2.0)
            assert a.closed_at is None
            await asyncio.sleep(max(0.0, a.last_tx + 0.6 - time.monotonic()))
            b2 = await Nav.open(sim.port)
            await a.wait_closed(1.0)  # the silent one was dropped
            # ... and B is served, unarmed
            expect(await b2.command(Command.MOVE_TO_TARGET), "MOVE_TO_TARGET", Code.NOT_READY, Sub.NOT_STARTED)
            expect(await b2.command(Command.START_UP), "START_UP", Code.OK)
            expect(await b2.command(Command.MOVE_TO_TARGET), "MOVE_TO_TARGET", Code.NOT_READY, Sub.NOT_CALIBRATED)
            assert not sim.robot.history and not sim.robot.moving
            # a talking connection is never taken over, however long it has held the robot
            async with b2.keepalive(0.1):
                await asyncio.sleep(0.8)
                c = await Nav.open(sim.port)
                expect(await c.wait(lambda m: True), brp.CURRENT_STATUS, Code.BUSY)
                await c.wait_closed(2.0)
            assert b2.closed_at is None
            expect(await b2.get_status(), brp.CURRENT_STATUS, Code.OK)
            await b2.close()
        finally:
            await sim.close()
    run(main())


def test_silent_idle_connection_is_taken_over_after_the_default_5s(robot_sim):
    _, port = robot_sim()

    async def main():
        a = await Nav.open(port)
        expect(await a.command(Command.START_UP), "START_UP", Code.OK)
        await asyncio.sleep(max(0.0, a.last_tx + TAKEOVER_DEFAULT_S - 0.7 - time.monotonic()))
        b1 = await Nav.open(port)
        expect(await b1.wait(lambda m: True), brp.CURRENT_STATUS, Code.BUSY)
        await asyncio.sleep(max(0.0, a.last_tx + TAKEOVER_DEFAULT_S + 0.3 - time.monotonic()))
        b2 = await Nav.open(port)
        await a.wait_closed(1.0)
        expect(await b2.command(Command.START_UP), "START_UP", Code.OK)
        await b2.close()
    run(main(), timeout=15)


# --------------------------------------------------------------------------- 4. bad values: STATUS 10, no traceback

NAN, INF = float("nan"), float("inf")
EYE12 = [1, 0, 0, 0, 1, 0, 0, 0, 1]


@pytest.mark.parametrize("prefix, values", [
    (brp.CLB, EYE12 + [12.0, NAN, 45.0]),
    (brp.CLB, [INF] + EYE12[1:] + [12.0, -130.0, 45.0]),
    (brp.TGT, EYE12 + [NAN, NAN, NAN]),
    (brp.TGT, EYE12[:4] + [-INF] + EYE12[5:] + [-18.0, 70.0, 49.0]),
    (brp.TGT, EYE12 + [1e6, 0.0, 0.0]),
    (brp.CLB, EYE12 + [0.0, -1e6, 0.0]),
], ids=["CLB-nan", "CLB-inf", "TGT-nan", "TGT-minus-inf", "TGT-1e6mm", "CLB-1e6mm"])
def test_bad_matrix_is_refused_with_status_10_not_a_traceback(robot_sim, capfd, patient_T_base, prefix, values):
    sim, port = robot_sim()
    P, T1 = patient_T_base, target(patient_T_base)
    finite = all(np.isfinite(values))

    async def main():
        nav = await Nav.open(port)
        expect(await nav.command(Command.START_UP), "START_UP", Code.OK)
        expect(await nav.command(Command.CALIBRATION), "CALIBRATION", Code.OK)
        if prefix == brp.TGT:
            expect((await nav.transform(brp.CLB, P))[1], brp.CALIBRATION_STATUS, Code.OK)
            expect(await nav.command(Command.TARGETING), "TARGETING", Code.OK)
        ack, st = await nav.transform(prefix, raw=values)
        # a receipt for the id (a STRING when there is no finite matrix to echo), then the refusal
        assert isinstance(ack, TransformMessage if finite else StringMessage), ack
        expect(st, brp.TARGET if prefix == brp.TGT else brp.CALIBRATION_STATUS, Code.CONFIG_ERROR, Sub.BAD_MATRIX)
        # the session keeps working: a good calibration / target is accepted
        if prefix == brp.CLB:
            expect((await nav.transform(brp.CLB, P))[1], brp.CALIBRATION_STATUS, Code.OK)
            expect(await nav.command(Command.TARGETING), "TARGETING", Code.OK)
        expect((await nav.transform(brp.TGT, T1))[1], brp.TARGET, Code.OK)
        await nav.wait(lambda m: isinstance(m, TransformMessage) and m.device_name == brp.REACHABLE_TARGET)
        st = expect(await nav.get_status(), brp.CURRENT_STATUS, Code.OK)
        assert "calibrated, target set" in st.status_string
        internal = [m for m in nav.since(0) if isinstance(m, StatusMessage) and m.code == Code.UNKNOWN_ERROR]
        assert not internal, f"the robot reported an internal error: {internal[0].status_string!r}"
        await nav.close()
    run(main())
    assert sim.returncode is None, "the simulator died"
    assert sim.stop() == 0
    err = capfd.readouterr().err
    assert "Traceback" not in err and "ERROR" not in err, err


# --------------------------------------------------------------------------- 5. the watchdog


def test_watchdog_halts_and_latches_a_silent_navigation_during_a_motion(robot_sim, patient_T_base):
    _, port = robot_sim()  # default --watchdog-ms 250
    P = patient_T_base

    async def main():
        nav = await Nav.open(port)
        await nav.arm(P, target(P))
        q0 = await nav.joints()
        i = nav.mark()
        await nav.send(brp.command_message(nav.qid(), Command.MOVE_TO_TARGET))
        t_last = nav.last_tx
        # from now on navigation only reads
        mv = expect(await nav.wait(is_status("MOVE_TO_TARGET"), i, 2.0), "MOVE_TO_TARGET", Code.UNKNOWN_ERROR,
                    Sub.WATCHDOG)
        silent = nav.arrival(mv) - t_last
        assert WATCHDOG_S - 0.02 < silent < WATCHDOG_S + 0.15, f"halted after {silent * 1000:.0f} ms of silence"
        cs = expect(await nav.wait(is_status(brp.CURRENT_STATUS), i, 1.0), brp.CURRENT_STATUS, Code.TIME_OUT,
                    Sub.WATCHDOG)
        assert nav.index(cs) > nav.index(mv)
        assert nav.streamed_motion(i), "the robot never started the motion: the test proves nothing"
        assert not nav.streamed_motion(nav.index(mv)), "motion streamed after the halt"
        # halted where it was, latched
        q_halt = await nav.joints()
        assert not np.array_equal(q_halt, q0)
        i2 = nav.mark()
        expect(await nav.get_status(), brp.CURRENT_STATUS, Code.TIME_OUT, Sub.WATCHDOG)
        expect(await nav.command(Command.MOVE_TO_TARGET), "MOVE_TO_TARGET", Code.NOT_READY, Sub.LATCHED)
        await assert_still(nav, q_halt, i2)
        assert not [m for m in nav.since(i) if is_status("MOVE_TO_TARGET")(m) and m.code == Code.OK]
        expect(await nav.command(Command.START_UP), "START_UP", Code.OK)
        expect(await nav.get_status(), brp.CURRENT_STATUS, Code.OK)
        await nav.close()
    run(main())


@pytest.mark.parametrize("kind", ["GET_STATUS KEEPALIVE", "GET_TRANS CURRENT_POSITION", "STRING to nobody"])
def test_watchdog_spares_a_navigation_talking_every_100ms(robot_sim, patient_T_base, kind):
    _, port = robot_sim()
    P = patient_T_base
    make = {"GET_STATUS KEEPALIVE": lambda: brp.get_status("KEEPALIVE"),
            "GET_TRANS CURRENT_POSITION": lambda: brp.get_transform(brp.CURRENT_POSITION),
            "STRING to nobody": lambda: StringMessage(device_name="NOTE", text="still here")}[kind]

    async def main():
        nav = await Nav.open(port)
        await nav.arm(P, target(P))
        i = nav.mark()
        async with nav.keepalive(0.1, make) as ka:
            t0 = time.monotonic()
            mv = await nav.command(Command.MOVE_TO_TARGET, timeout=5.0)
            took = time.monotonic() - t0
        # the premise first (this host kept the pace), then the property
        assert ka.max_gap < WATCHDOG_S - 0.03, f"the test's own keepalive gap was {ka.max_gap * 1000:.0f} ms " \
                                                "(host overloaded): the premise does not hold"
        expect(mv, "MOVE_TO_TARGET", Code.OK)
        assert took > 2 * WATCHDOG_S, f"a {took:.2f} s move does not test the watchdog"
        assert not [m for m in nav.since(i) if isinstance(m, StatusMessage) and m.subcode == Sub.WATCHDOG]
        expect(await nav.get_status(), brp.CURRENT_STATUS, Code.OK)
        await nav.close()
    run(main())


def test_silence_while_idle_does_nothing(robot_sim, patient_T_base):
    _, port = robot_sim()
    P = patient_T_base

    async def main():
        nav = await Nav.open(port)
        await nav.arm(P, target(P))
        q0 = await nav.joints()
        i = nav.mark()
        await asyncio.sleep(1.0)  # 4 watchdog periods of silence, robot still
        assert nav.since(i) == [], f"the robot spoke during idle silence: {nav._summary(i)}"
        st = expect(await nav.get_status(), brp.CURRENT_STATUS, Code.OK)  # no halt, no latch
        assert "target set" in st.status_string
        assert np.array_equal(await nav.joints(), q0)
        await move_ok(nav)  # still armed, not latched
        await nav.close()
    run(main())


# --------------------------------------------------------------------------- 6. EMERGENCY survives a reconnection


def test_emergency_latch_survives_reconnection_only_start_up_releases(robot_sim, patient_T_base):
    _, port = robot_sim()
    P = patient_T_base

    async def main():
        a = await Nav.open(port)
        await a.arm(P, target(P))
        i = a.mark()
        async with a.keepalive(0.05):
            await a.send(brp.command_message(a.qid(), Command.MOVE_TO_TARGET))
            await asyncio.sleep(0.3)
            expect(await a.command(Command.EMERGENCY), "EMERGENCY", Code.OK)
            expect(await a.wait(is_status("MOVE_TO_TARGET"), i), "MOVE_TO_TARGET", Code.UNKNOWN_ERROR, Sub.EMERGENCY)
        q_halt = await a.joints()
        await a.close()
        await asyncio.sleep(0.2)
        for _ in range(2):  # two reconnections in turn
            b = await Nav.open(port)
            expect(await b.get_status(), brp.CURRENT_STATUS, Code.PANIC, Sub.EMERGENCY)
            expect(await b.command(Command.MOVE_TO_TARGET), "MOVE_TO_TARGET", Code.NOT_READY, Sub.LATCHED)
            expect(await b.command(Command.RETRACT_NEEDLE), "RETRACT_NEEDLE", Code.NOT_READY, Sub.LATCHED)
            expect(await b.command(Command.STOP), "STOP", Code.OK)  # a STOP is no reset
            expect(await b.command(Command.CALIBRATION), "CALIBRATION", Code.NOT_READY, Sub.NOT_STARTED)
            expect(await b.get_status(), brp.CURRENT_STATUS, Code.PANIC, Sub.EMERGENCY)
            await assert_still(b, q_halt, 0, settle=0.1)
            await b.close()
            await asyncio.sleep(0.2)
        c = await Nav.open(port)
        expect(await c.get_status(), brp.CURRENT_STATUS, Code.PANIC, Sub.EMERGENCY)
        expect(await c.command(Command.START_UP), "START_UP", Code.OK)
        expect(await c.get_status(), brp.CURRENT_STATUS, Code.OK)
        # released: refused now only because this connection has not armed it
        expect(await c.command(Command.MOVE_TO_TARGET), "MOVE_TO_TARGET", Code.NOT_READY, Sub.NOT_CALIBRATED)
        await assert_still(c, q_halt, 0, settle=0.1)
        await c.close()
    run(main())
