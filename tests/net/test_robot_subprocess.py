"""The simulator as a real separate process (``python -m ctbot robot-sim --port 0``)."""

import asyncio
import os
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from ctbot.net.brp import Code, Sub
from ctbot.net.robot_client import RobotClient, RobotRefused
from ctbot.robot import guide_frame



@pytest.fixture
def sim_process():
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    p = subprocess.Popen([sys.executable, "-m", "ctbot", "robot-sim", "--port", "0", "--watchdog-ms", "200"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    line = p.stdout.readline()
    m = re.match(r"ctbot robot-sim listening on 127\.0\.0\.1:(\d+)", line)
    assert m, f"unexpected first line {line!r}; stderr: {p.stderr.read() if p.poll() is not None else ''}"
    yield p, int(m.group(1))
    if p.poll() is None:
        p.send_signal(signal.SIGTERM)
        try:
            p.wait(5)
        except subprocess.TimeoutExpired:  # pragma: no cover
            p.kill()
            p.wait()


def test_session_and_emergency_stop_against_a_separate_process(sim_process, patient_T_base):
    proc, port = sim_process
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
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(5) == 0


def test_cli_refuses_a_taken_port(sim_process):
    _, port = sim_process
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
