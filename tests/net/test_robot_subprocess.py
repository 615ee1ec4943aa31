"""The simulator as a real separate process (``python -m ctbot robot-sim --port 0``)."""

import asyncio
import subprocess
import sys
import time

import numpy as np
import pytest

from ctbot.net.brp import Code, Sub
from ctbot.net.robot_client import RobotClient, RobotRefused
from ctbot.robot import guide_frame



def test_session_and_emergency_stop_against_a_separate_process(robot_sim, patient_T_base):
    proc, port = robot_sim("--watchdog-ms", "200")
    d = np.array([-0.2, 0.1, 1.0])
    T = patient_T_base @ guide_frame(np.array([-5.0, 8.0, 70.0]), d / np.linalg.norm(d))

    async def main():
        async with await RobotClient.connect("127.0.0.1", port) as r:
            await r.start_up()
            await r.calibrate(patient_T_base)
            reach = await r.set_target(T)
            assert (await r.move_to_target()).code == Code.OK
            assert np.allclose(r.position[:3, 2], reach.patient_T_reachable[:3, 2], atol=1e-5)
            # back home and, mid-move, an emergency stop
            home = patient_T_base @ guide_frame(np.array([0.0, 0.0, 60.0]), np.array([0.0, 0.0, 1.0]))
            await r.set_target(home)
            stream = r.subscribe()
            move = asyncio.create_task(r.move_to_target())
            await asyncio.sleep(0.3)
            t_send = time.time()
            await r.emergency()
            t_ack = time.time()
            with pytest.raises(RobotRefused) as e:
                await move
            assert e.value.subcode == Sub.EMERGENCY
            await asyncio.sleep(0.3)
            samples = []
            while not stream.empty():
                samples.append(stream.get_nowait())
            before = [m for t, m in samples if t < t_send]
            after = [m for t, m in samples if t > t_ack]
            assert len(before) >= 5 and not np.array_equal(before[0], before[-1])  # it was moving
            # the robot's last pose change is stamped before its answer came back; nothing moved afterwards
            # (the stop latency across processes is a figure of benchmarks/bench_robot.py)
            moving_times = [t2 for (t, m), (t2, m2) in zip(samples, samples[1:]) if not np.array_equal(m, m2)]
            assert max(moving_times) <= t_ack
            assert all(np.array_equal(after[0] if after else samples[-1][1], m) for m in after)
            now = await r.get_position()
            assert np.allclose(now, samples[-1][1], atol=1e-4)
            assert (await r.status()).code == Code.PANIC
    asyncio.run(asyncio.wait_for(main(), 30))
    assert proc.stop() == 0  # SIGTERM: a clean exit


def test_cli_refuses_a_taken_port(robot_sim):
    _, port = robot_sim()
    p = subprocess.run([sys.executable, "-m", "ctbot", "robot-sim", "--port", str(port)], capture_output=True,
                       text=True, timeout=20)
    assert p.returncode == 2 and f"cannot listen on 127.0.0.1:{port}" in p.stderr


def test_cli_robot_ik():
    ok = subprocess.run([sys.executable, "-m", "ctbot", "robot-ik", "--entry", "0", "0", "-5", "--json"],
                        capture_output=True, text=True, timeout=20)
    assert ok.returncode == 0 and '"reachable": true' in ok.stdout
    bad = subprocess.run([sys.executable, "-m", "ctbot", "robot-ik", "--entry", "0", "0", "-5", "--direction", "1", "0",
                          "0.5", "--nearest"], capture_output=True, text=True, timeout=20)
    assert bad.returncode == 1 and "unreachable: direction is tilted 63.4 deg" in bad.stdout
    assert "nearest reachable" in bad.stdout
