"""The simulator and the client over real loopback TCP sockets (in-process server on port 0)."""

import asyncio
import time

import numpy as np
import pytest

from ctbot.errors import InputError, RobotFault, UnreachableError
from ctbot.net import brp
from ctbot.net.brp import Code, Command, Sub
from ctbot.net.igtl import Connection, StatusMessage, StringMessage, TransformMessage
from ctbot.net.robot_client import RobotClient, RobotRefused, SyncRobotClient
from ctbot.net.robot_sim import RobotSimServer
from ctbot.robot import guide_frame

# Timing claims (stop latency, stream rate) are figures of benchmarks/bench_robot.py; these tests
# check what does not depend on the machine's load: the order of events (the robot froze on
# receipt, before it answered) and that nothing moved after the halt it recorded.


def run(coro, timeout=30):
    return asyncio.run(asyncio.wait_for(coro, timeout))


def target(patient_T_base, point_base=(6.0, -4.0, 60.0), direction_base=(0.25, -0.15, 1.0)):
    d = np.asarray(direction_base, float)
    return patient_T_base @ guide_frame(np.asarray(point_base, float), d / np.linalg.norm(d))


async def started_sim(**kw):
    sim = RobotSimServer(port=0, **kw)
    await sim.start()
    return sim


async def ready_client(sim, patient_T_base, tgt=None):
    r = await RobotClient.connect("127.0.0.1", sim.port)
    await r.start_up()
    await r.calibrate(patient_T_base)
    await r.set_target(tgt if tgt is not None else target(patient_T_base))
    return r


def test_whole_session(patient_T_base):
    async def main():
        sim = await started_sim(watchdog_ms=1000.0)  # a whole session, not the watchdog (tested on its own): robust to a loaded machine
        T = target(patient_T_base)
        async with await RobotClient.connect("127.0.0.1", sim.port) as r:
            assert (await r.start_up()).code == Code.OK
            assert (await r.planning()).code == Code.OK
            assert (await r.calibrate(patient_T_base)).code == Code.OK
            assert np.allclose(sim.robot.patient_T_base, patient_T_base, atol=1e-4)
            reach = await r.set_target(T)
            assert "insertion depth" in reach.status.status_string
            assert np.allclose(reach.patient_T_reachable[:3, 3], T[:3, 3], atol=1e-3)
            assert np.allclose(reach.patient_T_reachable[:3, 2], T[:3, 2], atol=1e-5)
            stream = r.subscribe()
            st = await r.move_to_target()
            assert st.code == Code.OK and "target reached" in st.status_string
            samples = []
            while not stream.empty():
                samples.append(stream.get_nowait())
            # streamed while moving, time-ordered, never faster than the configured 50 Hz (rate: the benchmark)
            assert len(samples) >= 3
            ts = [s[0] for s in samples]
            assert all(b - a >= 0.9 / 50 for a, b in zip(ts[:-2], ts[1:-1]))  # the last one may be the arrival
            # the final guide pose puts the needle line through the target
            final = samples[-1][1]
            z, o = final[:3, 2], final[:3, 3]
            assert np.allclose(z, T[:3, 2], atol=1e-5)
            depth = float((T[:3, 3] - o) @ z)
            assert np.allclose(o + depth * z, T[:3, 3], atol=1e-3)
            assert np.allclose(await r.get_position(), final, atol=1e-4)
            assert r.joints is not None and not r.joints["moving"]
            # velocity limits respected along the whole recorded motion
            hist = list(sim.robot.history)
            t = np.array([h[0] for h in hist])
            q = np.array([h[1] for h in hist])
            v = np.abs(np.diff(q, axis=0)) / np.diff(t)[:, None]
            assert np.all(v <= sim.robot.vmax * 1.02 + 1e-9)
            assert (await r.status()).code == Code.OK
        await sim.close()
    run(main())


def test_target_before_calibration_is_not_ready(patient_T_base):
    async def main():
        sim = await started_sim()
        async with await RobotClient.connect("127.0.0.1", sim.port) as r:
            await r.start_up()
            with pytest.raises(RobotRefused, match=r"TARGETING: robot answered NOT_READY \(13\): not calibrated") as e:
                await r.set_target(target(patient_T_base))
            assert e.value.code == 13 and e.value.subcode == Sub.NOT_CALIBRATED
            # a TGT_ sent without the TARGETING command is refused the same way
            with pytest.raises(RobotRefused, match=r"TARGET: robot answered NOT_READY \(13\)") as e:
                await r.set_target(target(patient_T_base), enter_targeting=False)
            assert e.value.subcode == Sub.NOT_CALIBRATED
            with pytest.raises(RobotRefused, match=r"MOVE_TO_TARGET: robot answered NOT_READY \(13\): not calibrated"):
                await r.move_to_target()
            assert sim.robot.halts == [] and not sim.robot.history  # nothing ever moved
        await sim.close()
    run(main())


def test_commands_before_start_up_are_refused(patient_T_base):
    async def main():
        sim = await started_sim()
        async with await RobotClient.connect("127.0.0.1", sim.port) as r:
            with pytest.raises(RobotRefused, match="not started: send START_UP first"):
                await r.calibrate(patient_T_base)
            assert (await r.status()).code == Code.NOT_READY
        await sim.close()
    run(main())


@pytest.mark.parametrize("point, direction, match", [
    ((0, 0, 60), (1.0, 0, 1.0), r"tilted 45.0 deg"),
    ((0, 0, 400), (0, 0, 1.0), r"insertion depth 405.0 mm is outside the needle driver.s stroke \[0, 150\] mm"),
    ((0, 0, -50), (0, 0, 1.0), r"above the guide exit plane"),
    ((95, 0, 60), (0, 0, 1.0), r"out of reach of the left arm.*nearest reachable guide pose: exit point moved"),
])
def test_unreachable_target_is_refused_with_reason(patient_T_base, point, direction, match):
    async def main():
        sim = await started_sim()
        async with await RobotClient.connect("127.0.0.1", sim.port) as r:
            await r.start_up()
            await r.calibrate(patient_T_base)
            with pytest.raises(UnreachableError, match=match) as e:
                await r.set_target(target(patient_T_base, point, direction))
            assert e.value.status.code == Code.OVERFLOW and e.value.status.subcode == Sub.UNREACHABLE
            with pytest.raises(RobotRefused, match=r"NOT_READY \(13\): no reachable target") as e2:
                await r.move_to_target()
            assert e2.value.subcode == Sub.NO_TARGET
            assert not sim.robot.history
        await sim.close()
    run(main())


def test_bad_registration_is_configuration_error(patient_T_base):
    async def main():
        sim = await started_sim()
        async with await RobotClient.connect("127.0.0.1", sim.port) as r:
            await r.start_up()
            with pytest.raises(InputError, match="`patient_T_base` must be a rigid transform"):
                await r.calibrate(np.diag([1.0, 2.0, 1.0, 1.0]))
        # bypass the client's check: the robot checks too
        conn = await Connection.open("127.0.0.1", sim.port)
        await conn.send(brp.command_message("1", Command.START_UP))
        await conn.send(brp.command_message("2", Command.CALIBRATION))
        await conn.send(brp.transform_message("CLB_3", np.diag([1.0, 2.0, 1.0, 1.0])))
        got = []
        while not (got and isinstance(got[-1], StatusMessage) and got[-1].device_name == "CALIBRATION"
                   and got[-1].code != Code.OK):
            got.append(await conn.recv())
        assert got[-1].code == Code.CONFIG_ERROR and "not orthonormal" in got[-1].status_string
        assert any(isinstance(m, TransformMessage) and m.device_name == "ACK_3" for m in got)
        assert sim.robot.patient_T_base is None
        await conn.close()
        await sim.close()
    run(main())


def _stopped_after(history, t_limit):
    """Joint samples recorded after t_limit are all identical."""
    after = [q for t, q in history if t > t_limit]
    return all(np.array_equal(after[0], q) for q in after) if after else True


def test_emergency_stop_mid_move_freezes_on_receipt_and_latches(patient_T_base):
    async def main():
        sim = await started_sim()
        r = await ready_client(sim, patient_T_base)
        stream = r.subscribe()
        move = asyncio.create_task(r.move_to_target())
        while sim.robot.profile is None or time.time() - sim.robot.t0 < 0.2:  # well into the move
            await asyncio.sleep(0.01)
        t_send = time.time()
        st = await r.emergency()
        t_ack = time.time()
        assert st.code == Code.OK and "latched" in st.status_string
        with pytest.raises(RobotRefused, match=r"UNKNOWN_ERROR \(2\): interrupted: emergency stop") as e:
            await move
        assert e.value.subcode == Sub.EMERGENCY
        halt = sim.robot.halts[-1]
        assert halt.reason == Sub.EMERGENCY and halt.was_moving
        # frozen on receipt: after the stop was sent, before the robot answered, no coasting
        assert t_send <= halt.t_event == halt.t_halted <= t_ack
        q_halt = sim.robot.q.copy()
        await asyncio.sleep(0.3)
        assert np.array_equal(sim.robot.q, q_halt) and not sim.robot.moving
        assert _stopped_after(sim.robot.history, halt.t_halted)
        # over the wire: every CURRENT_POSITION stamped from the halt on is the same pose
        samples = []
        while not stream.empty():
            samples.append(stream.get_nowait())
        late = [m for t, m in samples if t >= halt.t_halted]
        assert late and all(np.array_equal(late[0], m) for m in late)
        assert np.allclose(await r.get_position(), sim.robot.patient_T_guide(), atol=1e-4)
        # latched: no motion until START_UP
        assert (await r.status()).code == Code.PANIC
        with pytest.raises(RobotRefused, match=r"NOT_READY \(13\): emergency stop is latched") as e:
            await r.move_to_target()
        assert e.value.subcode == Sub.LATCHED
        assert np.array_equal(sim.robot.q, q_halt)
        await r.start_up()
        # START_UP releases the latch and starts afresh: nothing armed before the stop survives it
        with pytest.raises(RobotRefused, match="not calibrated"):
            await r.move_to_target()
        await r.calibrate(patient_T_base)
        await r.set_target(target(patient_T_base))
        assert (await r.move_to_target()).code == Code.OK
        await r.close()
        await sim.close()
    run(main())


def test_stop_mid_move_is_not_latched(patient_T_base):
    async def main():
        sim = await started_sim()
        r = await ready_client(sim, patient_T_base)
        move = asyncio.create_task(r.move_to_target())
        await asyncio.sleep(0.25)
        t_send = time.time()
        await r.stop()
        t_ack = time.time()
        with pytest.raises(RobotRefused) as e:
            await move
        assert e.value.subcode == Sub.STOPPED
        assert t_send <= sim.robot.halts[-1].t_halted <= t_ack  # halted on receipt, before answering
        assert sim.robot.latched is None
        assert (await r.move_to_target()).code == Code.OK  # resumes without START_UP
        await r.close()
        await sim.close()
    run(main())


def test_link_loss_mid_move_halts_and_latches(patient_T_base):
    async def main():
        sim = await started_sim()
        r = await ready_client(sim, patient_T_base)
        qid = "9"
        await r.conn.send(brp.command_message(qid, Command.MOVE_TO_TARGET))
        await asyncio.sleep(0.3)
        assert sim.robot.moving
        t_cut = time.time()
        r.conn.abort()  # the cable is pulled: TCP reset, no goodbye
        while not sim.robot.halts:  # the robot notices the loss (the latency: the benchmark)
            await asyncio.sleep(0.005)
        halt = sim.robot.halts[-1]
        assert halt.reason == Sub.LINK_LOST and halt.was_moving and t_cut <= halt.t_halted
        await asyncio.sleep(0.2)
        assert not sim.robot.moving and _stopped_after(sim.robot.history, halt.t_halted)
        await r.close()
        # a new navigation connection finds the stop latched
        async with await RobotClient.connect("127.0.0.1", sim.port) as r2:
            st = await r2.status()
            assert st.code == Code.TIME_OUT and "link to navigation lost" in st.status_string
            with pytest.raises(RobotRefused, match="latched"):
                await r2.move_to_target()
            await r2.start_up()
            # a new connection starts unarmed: the old calibration and target are void
            with pytest.raises(RobotRefused, match="not calibrated"):
                await r2.move_to_target()
        await sim.close()
    run(main())


def test_watchdog_halts_when_navigation_falls_silent(patient_T_base):
    async def main():
        sim = await started_sim(watchdog_ms=150)
        # a raw navigation that stops talking (no keepalive) right after MOVE_TO_TARGET
        conn = await Connection.open("127.0.0.1", sim.port)
        P = patient_T_base
        for i, m in enumerate([brp.command_message("1", Command.START_UP), brp.command_message("2", Command.CALIBRATION),
                               brp.transform_message("CLB_3", P), brp.command_message("4", Command.TARGETING),
                               brp.transform_message("TGT_5", target(P))]):
            await conn.send(m)
        await asyncio.sleep(0.2)
        await conn.send(brp.command_message("6", Command.MOVE_TO_TARGET))
        t_last = time.time()
        statuses = []
        deadline = time.time() + 2.0
        while time.time() < deadline and not any(s.device_name == "MOVE_TO_TARGET" for s in statuses):
            m = await asyncio.wait_for(conn.recv(), 2.0)  # reading is not talking: the robot hears nothing
            if isinstance(m, StatusMessage):
                statuses.append(m)
        mv = [s for s in statuses if s.device_name == "MOVE_TO_TARGET"][0]
        assert mv.code == Code.UNKNOWN_ERROR and mv.subcode == Sub.WATCHDOG
        halt = sim.robot.halts[-1]
        assert halt.reason == Sub.WATCHDOG
        # not before the watchdog expired (how soon after: the benchmark's figure)
        assert halt.t_halted >= t_last + 0.150 - 0.01
        assert _stopped_after(sim.robot.history, halt.t_halted)
        await conn.close()
        await sim.close()
    run(main())


def test_client_keepalive_keeps_a_long_move_alive(patient_T_base):
    async def main():
        sim = await started_sim(watchdog_ms=150)  # a fifth of the move
        r = await ready_client(sim, patient_T_base)
        assert (await r.move_to_target()).code == Code.OK
        assert all(h.reason != Sub.WATCHDOG for h in sim.robot.halts)
        await r.close()
        await sim.close()
    run(main())


def test_second_navigation_connection_is_refused_busy(patient_T_base):
    async def main():
        sim = await started_sim()
        async with await RobotClient.connect("127.0.0.1", sim.port) as r:
            await r.start_up()
            c2 = await Connection.open("127.0.0.1", sim.port)
            m = await c2.recv()
            assert isinstance(m, StatusMessage) and m.code == Code.BUSY
            await c2.close()
            assert (await r.status()).code == Code.OK
        await sim.close()
    run(main())


def test_garbage_from_navigation_does_not_hurt_the_robot(patient_T_base):
    async def main():
        sim = await started_sim()
        reader, writer = await asyncio.open_connection("127.0.0.1", sim.port)
        writer.write(b"\x00\x01GET_STATUS\x00\x00" + b"\xff" * 200)  # a header declaring an absurd body
        await writer.drain()
        assert await reader.read() == b""  # the robot closed the connection
        writer.close()
        async with await RobotClient.connect("127.0.0.1", sim.port) as r:
            await r.start_up()
            await r.calibrate(patient_T_base)
            await r.set_target(target(patient_T_base))
            assert (await r.move_to_target()).code == Code.OK
        await sim.close()
    run(main())


def test_commands_while_moving_are_busy_and_needle_interlock(patient_T_base):
    async def main():
        sim = await started_sim()
        r = await ready_client(sim, patient_T_base)
        move = asyncio.create_task(r.move_to_target())
        await asyncio.sleep(0.15)
        # bypass the client's lock to send a phase change mid-move
        with pytest.raises(RobotRefused, match=r"BUSY \(6\)"):
            await r._command(Command.TARGETING)
        assert (await move).code == Code.OK
        # needle inserted: the positioner must not move
        sim.robot.q[5] = 3.0
        with pytest.raises(RobotRefused, match="the needle is inserted 3.0 mm: RETRACT_NEEDLE first"):
            await r.move_to_target()
        assert (await r.retract_needle()).code == Code.OK
        assert sim.robot.q[5] == pytest.approx(0.0)
        await r.close()
        await sim.close()
    run(main())


def test_get_position_before_calibration_is_empty_and_unknown_command(patient_T_base):
    async def main():
        sim = await started_sim()
        async with await RobotClient.connect("127.0.0.1", sim.port) as r:
            assert await r.get_position() is None
            await r._send(StringMessage(device_name="CMD_77", text="DANCE"))
            st = await r._next(r._status, brp.CURRENT_STATUS, 2.0)
            assert st.code == Code.UNKNOWN_INSTRUCTION and "DANCE" in st.status_string
        await sim.close()
    run(main())


def test_client_reports_a_dead_robot():
    async def main():
        # a "robot" that accepts and then never answers anything
        async def handle(reader, writer):
            await asyncio.sleep(3)
        server = await asyncio.start_server(handle, "127.0.0.1", 0)
        async with server:
            r = await RobotClient.connect("127.0.0.1", server.sockets[0].getsockname()[1], timeout_s=2.0,
                                          link_timeout_s=0.3)
            with pytest.raises(RobotFault, match="has not answered for 0.3 s"):  # not the 2 s ACK timeout
                await r.start_up()
            await r.close()
    run(main())


def test_sync_client(patient_T_base):
    import threading

    loop = asyncio.new_event_loop()
    sim_box = {}

    async def serve():
        sim_box["sim"] = sim = await started_sim()
        sim_box["ready"].set()
        while not sim_box.get("stop"):
            await asyncio.sleep(0.02)
        await sim.close()

    sim_box["ready"] = threading.Event()
    th = threading.Thread(target=lambda: loop.run_until_complete(serve()), daemon=True)
    th.start()
    assert sim_box["ready"].wait(5)
    try:
        with SyncRobotClient("127.0.0.1", sim_box["sim"].port) as r:
            assert r.start_up().code == Code.OK
            r.calibrate(patient_T_base)
            reach = r.set_target(target(patient_T_base))
            assert r.move_to_target().code == Code.OK
            assert np.allclose(r.position[:3, 2], reach.patient_T_reachable[:3, 2], atol=1e-5)
    finally:
        sim_box["stop"] = True
        th.join(5)
        loop.close()
