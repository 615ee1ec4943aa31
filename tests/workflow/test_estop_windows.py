"""The emergency stop in every window of a move, against the real robot simulator process.

A TCP proxy between the navigator and ``ctbot robot-sim`` records every message
navigation sends and can hold the robot's answers (a peer that stalls) or everything (a
link that hangs), so that the emergency stop can be pressed exactly:

- after the move was confirmed and before its first command (the robot's answer to the
  move's GET_STATUS is held);
- between CALIBRATION and MOVE_TO_TARGET (held on CMD TARGETING);
- when the robot never acknowledges it (the link hangs): it is sent again, first, on the
  next connection, and nothing but the operator's release sends START_UP.

The property checked each time: once EMERGENCY has left, navigation sends no command
that arms or moves the robot (START_UP, CALIBRATION/CLB_, TARGETING/TGT_, MOVE_TO_TARGET).
"""

import asyncio
import itertools
import threading
import time

import pytest

from ctbot.cli.procs import ChildProcess
from ctbot.errors import RobotFault
from ctbot.net.igtl import MessageReader, StringMessage, TransformMessage, QueryMessage
from ctbot.workflow.navigator import Navigator
from ctbot.workflow.store import CaseStore

ARMING = {"START_UP", "CALIBRATION", "TARGETING", "MOVE_TO_TARGET", "RETRACT_NEEDLE"}


class StallingProxy:
    """navigation <-> proxy <-> robot: records navigation's messages; can hold either direction."""

    def __init__(self, upstream_port: int):
        self.upstream_port = upstream_port
        self.sent: list[tuple[int, str, str, str]] = []  # (connection, type, device, text)
        self.pause_on = None  # predicate(msg): hold the robot's answers from this message on
        self.paused = threading.Event()
        self._conns = itertools.count(1)
        self.loop = asyncio.new_event_loop()
        threading.Thread(target=self.loop.run_forever, daemon=True).start()
        self.port = asyncio.run_coroutine_threadsafe(self._start(), self.loop).result(5)

    async def _start(self) -> int:
        self.down_gate, self.up_gate = asyncio.Event(), asyncio.Event()
        self.down_gate.set()
        self.up_gate.set()
        self.server = await asyncio.start_server(self._client, "127.0.0.1", 0)
        return self.server.sockets[0].getsockname()[1]

    def _call(self, fn) -> None:
        self.loop.call_soon_threadsafe(fn)

    def resume(self) -> None:
        self._call(self.down_gate.set)
        self._call(self.up_gate.set)

    def hang(self) -> None:
        """Hold both directions (the link hangs: nothing in, nothing out)."""
        self._call(self.down_gate.clear)
        self._call(self.up_gate.clear)

    def commands_after(self, index: int) -> list[str]:
        return [f"{t} {d} {x}".strip() for (_, t, d, x) in self.sent[index:]
                if (t == "STRING" and d.startswith("CMD_") and x in ARMING) or (t == "TRANSFORM" and d[:4] in ("CLB_", "TGT_"))]

    def index_of(self, text: str, conn: int | None = None) -> int | None:
        for i, (c, t, d, x) in enumerate(self.sent):
            if x == text and d.startswith("CMD_") and (conn is None or c == conn):
                return i
        return None

    async def _client(self, r, w) -> None:
        n = next(self._conns)
        ur, uw = await asyncio.open_connection("127.0.0.1", self.upstream_port)
        reader = MessageReader()

        async def up() -> None:  # navigation -> robot
            try:
                while data := await r.read(65536):
                    await self.up_gate.wait()
                    for m in reader.feed(data):
                        if isinstance(m, Exception):
                            continue
                        text = m.text if isinstance(m, StringMessage) else ""
                        self.sent.append((n, m.type, m.device_name, text))
                        if self.pause_on is not None and self.pause_on(m):
                            self.pause_on = None
                            self.down_gate.clear()
                            self.paused.set()
                    uw.write(data)
                    await uw.drain()
            except ConnectionError:
                pass
            finally:
                uw.close()

        async def down() -> None:  # robot -> navigation
            try:
                while data := await ur.read(65536):
                    await self.down_gate.wait()
                    w.write(data)
                    await w.drain()
            except ConnectionError:
                pass
            finally:
                w.close()

        await asyncio.gather(up(), down(), return_exceptions=True)

    def close(self) -> None:
        async def _close():
            self.server.close()

        asyncio.run_coroutine_threadsafe(_close(), self.loop).result(5)
        self.loop.call_soon_threadsafe(self.loop.stop)


@pytest.fixture
def rig(tmp_path, wf):
    """robot-sim (a real process) behind a proxy, a navigator on a registered case with a reachable plan."""
    sim = ChildProcess(["robot-sim", "--port", "0"], r"listening on ([\d.]+):(\d+)")
    proxy = StallingProxy(int(sim.match.group(2)))

    async def connect():
        from ctbot.net.robot_client import RobotClient

        return await RobotClient.connect("127.0.0.1", proxy.port, connect_timeout_s=2.0)

    store = CaseStore(tmp_path / "st")
    sc, files = wf.series(tmp_path, 3, n=1)
    nav = Navigator(store, sc["design"], robot_connect=connect, robot_backoff_s=(0.1, 0.5)).start()
    try:
        wf.receive(nav, files[0])
        assert nav.wait_idle(30)
        cid = nav.active_case()["id"]
        plan = nav.plan(cid, *wf.plan_points(sc)[:2])
        assert plan["status"] == "ok", plan["reason"]
        assert nav.robot.wait_connected(10)
        yield nav, proxy, cid, plan
    finally:
        nav.close()
        store.close()
        proxy.close()
        sim.stop()


def _estop_in_thread(nav, cid):
    out = {}
    t = threading.Thread(target=lambda: out.update(nav.emergency_stop(cid)))
    t.start()
    return t, out


def _wait(cond, timeout=10.0, what="condition"):
    end = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < end, f"timed out waiting for {what}"
        time.sleep(0.01)


def _alarms(nav, cid):
    return [e["payload"] for e in nav.store.events(cid) if e["kind"] == "alarm"]


def test_estop_after_confirm_before_the_first_command(rig):
    nav, proxy, cid, plan = rig
    proxy.pause_on = lambda m: isinstance(m, QueryMessage) and m.device_name == "CURRENT_STATUS"  # the move's GET_STATUS
    fut = nav.confirm_move(cid, plan["digest"], nav.confirm_epoch(cid))
    assert proxy.paused.wait(5)
    t, out = _estop_in_thread(nav, cid)
    _wait(lambda: proxy.index_of("EMERGENCY") is not None, what="EMERGENCY on the wire")
    i = proxy.index_of("EMERGENCY")
    proxy.resume()
    t.join(10)
    res = fut.result(10)
    assert not res["ok"] and "emergency stop" in res["reason"]
    assert proxy.commands_after(i) == []  # nothing armed or moved the robot after the stop
    assert out["phase"] == "emergency_stop" and out["robot"]["code"] == 1
    assert any(a["what"] == "move aborted before a command left" for a in _alarms(nav, cid))
    assert nav.store.case(cid)["phase"] == "emergency_stop"


def test_estop_between_calibration_and_move(rig):
    nav, proxy, cid, plan = rig
    proxy.pause_on = lambda m: isinstance(m, StringMessage) and m.text == "TARGETING"
    fut = nav.confirm_move(cid, plan["digest"], nav.confirm_epoch(cid))
    assert proxy.paused.wait(5)
    assert proxy.index_of("CALIBRATION") is not None  # the stop comes after CLB_, before TGT_
    t, out = _estop_in_thread(nav, cid)
    _wait(lambda: proxy.index_of("EMERGENCY") is not None, what="EMERGENCY on the wire")
    i = proxy.index_of("EMERGENCY")
    proxy.resume()
    t.join(10)
    assert not fut.result(10)["ok"]
    assert proxy.commands_after(i) == []
    assert not any(d.startswith("TGT_") for (_, _, d, _) in proxy.sent)
    # the robot reports the latch; nothing but the operator's release clears it
    _wait(lambda: nav.robot_status()["state"] == "latched", what="the latched state")
    blocked = nav.motion_view(nav.store.case(cid))["blocked"]
    assert any("emergency stop is latched" in b for b in blocked) and any("latched stop" in b for b in blocked)
    assert "START_UP" not in [x for (_, _, _, x) in proxy.sent[i:]]
    nav.operator_event(cid, "reset")  # the explicit, logged release: START_UP
    assert [x for (_, _, _, x) in proxy.sent[i:] if x == "START_UP"] == ["START_UP"]
    assert any(e["kind"] == "robot_released" for e in nav.store.events(cid))
    _wait(lambda: nav.robot_status()["state"] != "latched", what="the release")


def test_estop_not_acknowledged_is_sent_again_first_and_nothing_restarts_the_robot(rig):
    nav, proxy, cid, plan = rig
    proxy.hang()  # the link hangs: EMERGENCY does not get through, nothing comes back
    n_before = len(proxy.sent)
    out = nav.emergency_stop(cid)
    assert "robot_error" in out and out["phase"] == "emergency_stop"
    assert any(a["what"] == "emergency stop not acknowledged by the robot" for a in _alarms(nav, cid))
    assert nav.robot_status()["estop_unacknowledged"]
    # the operator cannot release what the robot never acknowledged
    with pytest.raises(RobotFault, match="not acknowledged"):
        nav.release_robot(case_id=cid)
    _wait(lambda: not nav.robot.connected, what="the link timeout")
    proxy.resume()  # the network comes back: the link reconnects by itself
    _wait(lambda: nav.robot.connected and not nav.robot_status()["estop_unacknowledged"], what="reconnection")
    conns = sorted({c for (c, *_rest) in proxy.sent[n_before:]})
    new = conns[-1]
    first_cmd = next(x for (c, t, d, x) in proxy.sent if c == new and d.startswith("CMD_"))
    assert first_cmd == "EMERGENCY"
    assert any(e["kind"] == "robot_status" and e["payload"].get("resent_on_reconnect")
               for e in nav.store.events(cid))
    _wait(lambda: nav.robot_status()["state"] == "latched", what="the robot latched")
    assert "START_UP" not in [x for (c, _, _, x) in proxy.sent if c == new]
    # motion stays blocked until the operator resets
    assert any("latched" in b for b in nav.motion_view(nav.store.case(cid))["blocked"])


def test_an_estop_from_another_window_or_with_a_bad_case_id_stops_the_moving_case(rig):
    """Whatever case the window names (another one, a malformed or unknown id), the moving case is stopped."""
    nav, proxy, cid, plan = rig
    proxy.pause_on = lambda m: isinstance(m, StringMessage) and m.text == "TARGETING"
    fut = nav.confirm_move(cid, plan["digest"], nav.confirm_epoch(cid))
    assert proxy.paused.wait(5)
    other = nav.new_case("opened in another window during the move")["id"]
    t, out = _estop_in_thread(nav, other)
    _wait(lambda: proxy.index_of("EMERGENCY") is not None, what="EMERGENCY on the wire")
    proxy.resume()
    t.join(10)
    assert not fut.result(10)["ok"]
    assert out["cases"] == {other: "emergency_stop", cid: "emergency_stop"}
    assert nav.store.case(cid)["phase"] == "emergency_stop"  # not back to planning until the operator resets
    # a malformed and an unknown case id: the stop is sent and acknowledged, the id problem reported
    nav.operator_event(cid, "reset")
    for bad in ("../../etc", "c20240101-000000-abcdef"):
        out = nav.emergency_stop(bad)
        assert out["robot"]["code"] == 1 and "case_error" in out, out
        assert not nav.robot_status()["estop_unacknowledged"]


def test_release_is_refused_during_an_emergency_stop_and_voids_every_confirmation(rig):
    nav, proxy, cid, plan = rig
    from ctbot.errors import NotFoundError, StateError

    nav.emergency_stop(cid)
    with pytest.raises(StateError, match="is in emergency stop: Reset it"):
        nav.release_robot(case_id=cid)  # there the release is the case's reset
    nav.operator_event(cid, "reset")
    with pytest.raises(NotFoundError):
        nav.release_robot(case_id="c20240101-000000-abcdef")  # an unknown case: refused, nothing sent
    # a latched robot outside an emergency stop (the hardware stop, a watchdog halt): release voids confirmations
    other = nav.new_case("planning")["id"]
    e0 = nav.confirm_epoch(other)
    nav.workflow.apply(other, "registered", actor="test")  # -> planning, to hold a confirmation epoch
    before = nav.confirm_epoch(other)
    n_start = sum(1 for (_, _, _, x) in proxy.sent if x == "START_UP")
    out = nav.release_robot(case_id=other)
    assert out["robot"]["code"] == 1 and nav.confirm_epoch(other) > max(e0, before)
    assert sum(1 for (_, _, _, x) in proxy.sent if x == "START_UP") == n_start + 1
    # the joints shown are what the robot said last on this link, not a stale moving sample
    st = nav.robot_status()
    assert st["joints"] is None or st["joints"]["moving"] is False


def test_an_estop_mid_move_keeps_the_registration_and_plan_and_voids_only_the_confirmation(rig):
    """Issue 14.10: the stop destroys no data. After the stop and the operator's Reset the case
    is back in planning with the same registration, plan and record; the confirmation given
    before the stop is refused; a new confirmation of that same plan moves the robot."""
    from ctbot.errors import StateError

    nav, proxy, cid, plan = rig
    reg0 = nav.store.case(cid)["data"]["registration"]
    events0 = nav.store.events(cid)
    proxy.pause_on = lambda m: isinstance(m, StringMessage) and m.text == "TARGETING"
    epoch0 = nav.confirm_epoch(cid)
    fut = nav.confirm_move(cid, plan["digest"], epoch0)
    assert proxy.paused.wait(5)
    t, out = _estop_in_thread(nav, cid)
    _wait(lambda: proxy.index_of("EMERGENCY") is not None, what="EMERGENCY on the wire")
    proxy.resume()
    t.join(10)
    assert not fut.result(10)["ok"] and out["phase"] == "emergency_stop"
    proxy.pause_on = None
    nav.operator_event(cid, "reset")
    case = nav.store.case(cid)
    assert case["phase"] == "planning"
    assert case["data"]["registration"] == reg0
    assert case["data"]["plan"]["digest"] == plan["digest"]
    events = nav.store.events(cid)
    assert len(events) > len(events0) and events[:len(events0)] == events0  # the record only grows
    assert nav.store.verify_audit() == (True, None)
    # the confirmation of before the stop is void; the same plan, confirmed again, moves
    with pytest.raises(StateError):
        nav.confirm_move(cid, plan["digest"], epoch0)
    assert nav.store.case(cid)["phase"] == "planning"
    _wait(lambda: nav.motion_view(nav.store.case(cid))["confirmable"], what="the plan confirmable again")
    res = nav.confirm_move(cid, plan["digest"], nav.confirm_epoch(cid)).result(30)
    assert res["ok"], res
    assert nav.store.case(cid)["phase"] == "insertion"
