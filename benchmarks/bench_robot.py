"""Robot benchmark: IK speed and command latency over loopback, each beside a baseline.

1. Inverse kinematics of the 5-DOF positioner, solves per second on one core:
   closed-form vectorised batch (``ik_batch``), closed-form single call (``ik``), and the
   baseline a generic robot library would do: numeric IK (scipy ``least_squares`` on
   the forward kinematics, from the home pose), with its accuracy.
2. Round-trip latency over 127.0.0.1 against the simulator running as a separate
   process (``ctbot robot-sim``): GET_STATUS -> STATUS and a full BRP command
   (CMD_ -> ACK_ + STATUS), beside a raw TCP echo of the same bytes by a minimal asyncio
   echo server in its own process (the floor set by the OS and asyncio).
3. Stop latency: EMERGENCY sent mid-move -> joints frozen, over ``--stops`` moves, twice:
   with the simulator in this process (its halt record, same event loop: the floor), and
   with ``ctbot robot-sim`` in its own process (the halt instant is the time stamp of the
   CURRENT_POSITION the robot sends as it freezes, wall clock shared by both processes;
   and the round trip until STATUS EMERGENCY is back).

    .venv/bin/python benchmarks/bench_robot.py [--quick]
"""

from __future__ import annotations

import argparse
import asyncio
import math
import re
import subprocess
import sys
import time

import numpy as np
from scipy.optimize import least_squares

from ctbot.net import brp
from ctbot.net.igtl import Connection, StatusMessage, encode
from ctbot.net.robot_client import RobotClient
from ctbot.net.robot_sim import RobotSimServer
from ctbot.robot import builtin_geometry, fk, guide_frame, home_joints, ik, ik_batch, task_coordinates

ECHO_SERVER = r"""
import asyncio, sys
async def handle(r, w):
    try:
        while True:
            data = await r.read(65536)
            if not data:
                break
            w.write(data)
    finally:
        w.close()
async def main():
    s = await asyncio.start_server(handle, "127.0.0.1", 0)
    print(s.sockets[0].getsockname()[1], flush=True)
    await s.serve_forever()
asyncio.run(main())
"""


def workspace_poses(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    r = 20 * np.sqrt(rng.uniform(0, 1, n))
    a = rng.uniform(0, 2 * np.pi, n)
    p = np.c_[r * np.cos(a), r * np.sin(a), np.full(n, -5.0)]
    t = np.arccos(rng.uniform(math.cos(math.radians(30)), 1, n))
    az = rng.uniform(0, 2 * np.pi, n)
    d = np.c_[np.sin(t) * np.cos(az), np.sin(t) * np.sin(az), np.cos(t)]
    return p, d


def numeric_ik(geom, p, d, q0):
    x = task_coordinates(p, d)

    def residual(q):
        e, dd = fk(geom, q)
        if not np.all(np.isfinite(e)):  # a stage that cannot be assembled: push back
            return np.full(5, 1e3)
        return task_coordinates(e, dd) - x

    res = least_squares(residual, q0, xtol=1e-12, ftol=1e-12, gtol=1e-12)
    return res.x


def bench_ik(quick: bool) -> None:
    g = builtin_geometry()
    nb, ns, nn = (20000, 500, 50) if quick else (200000, 5000, 300)
    p, d = workspace_poses(nb)
    ik_batch(g, p[:10], d[:10])
    t = time.perf_counter()
    res = ik_batch(g, p, d)
    tb = time.perf_counter() - t
    ok = res.ok.mean()
    pr, dr, qr = p[res.ok], d[res.ok], res.q[res.ok]  # single calls and the baseline on reachable poses
    t = time.perf_counter()
    for i in range(ns):
        ik(g, pr[i], dr[i])
    tsg = time.perf_counter() - t
    q0 = home_joints(g)
    errs = []
    t = time.perf_counter()
    for i in range(nn):
        q = numeric_ik(g, pr[i], dr[i], q0)
        pe, de = fk(g, q)
        errs.append(np.linalg.norm(pe - pr[i]))
    tn = time.perf_counter() - t
    cf_err = float(np.max(np.linalg.norm(fk(g, qr)[0] - pr, axis=1)))
    print("IK of the 5-DOF positioner (entry within 20 mm of the axis, tilt <= 30 deg; one core)")
    print(f"  closed form, vectorised batch of {nb}:  {nb / tb:12,.0f} solves/s   ({ok:.1%} reachable, "
          f"max FK(IK) error {cf_err:.1e} mm)")
    print(f"  closed form, single calls ({ns}):      {ns / tsg:12,.0f} solves/s")
    print(f"  baseline: numeric least_squares ({nn}): {nn / tn:12,.0f} solves/s   (median FK error "
          f"{np.median(errs):.1e} mm, max {np.max(errs):.1e} mm)")


def _pct(x, q):
    return float(np.percentile(np.asarray(x) * 1e3, q))


async def _latency(port_sim: int, port_echo: int, n: int):
    # raw TCP echo of a 68-byte GET_STATUS-sized message
    payload = encode(brp.get_status("BENCH", timestamp=0.0))
    r, w = await asyncio.open_connection("127.0.0.1", port_echo)
    import socket
    w.get_extra_info("socket").setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    echo = []
    for _ in range(n):
        t = time.perf_counter()
        w.write(payload)
        await w.drain()
        await r.readexactly(len(payload))
        echo.append(time.perf_counter() - t)
    w.close()
    # GET_STATUS round trip with the real client stack
    c = await Connection.open("127.0.0.1", port_sim)
    status = []
    for _ in range(n):
        t = time.perf_counter()
        await c.send(brp.get_status("BENCH"))
        while True:
            m = await c.recv()
            if isinstance(m, StatusMessage) and m.device_name == "BENCH":
                break
        status.append(time.perf_counter() - t)
    await c.close()
    # full BRP command through RobotClient: CMD_ -> ACK_ + STATUS
    cmd = []
    async with await RobotClient.connect("127.0.0.1", port_sim) as robot:
        await robot.start_up()
        for _ in range(n):
            t = time.perf_counter()
            await robot.planning()
            cmd.append(time.perf_counter() - t)
    return echo, status, cmd


async def _stops(k: int, port: int | None = None):
    """Stop latencies (s): in-process (``port`` None) or against a robot-sim process on ``port``."""
    sim = None
    if port is None:
        sim = RobotSimServer(port=0)
        await sim.start()
        port = sim.port
    P = np.eye(4)
    lat, acks = [], []
    async with await RobotClient.connect("127.0.0.1", port) as r:
        for i in range(k):
            await r.start_up()  # also releases the previous stop; nothing armed before survives it
            await r.calibrate(P)
            x = 8.0 if i % 2 == 0 else -8.0
            d = np.array([0.3 * np.sign(x), 0.1, 1.0])
            await r.set_target(P @ guide_frame(np.array([x, 0.0, 60.0]), d / np.linalg.norm(d)))
            move = asyncio.create_task(r.move_to_target())
            await asyncio.sleep(0.2)
            t = time.time()
            await r.emergency()
            acks.append(time.time() - t)
            try:
                await move
            except Exception:  # noqa: BLE001 - interrupted, as intended
                pass
            # the robot streams CURRENT_POSITION stamped with the instant it froze, before its STATUS
            lat.append((sim.robot.halts[-1].t_halted if sim is not None else r.position_time) - t)
    if sim is not None:
        await sim.close()
    return lat, acks


def bench_latency(quick: bool, stops: int) -> None:
    n = 200 if quick else 1000
    sim = subprocess.Popen([sys.executable, "-m", "ctbot", "robot-sim", "--port", "0"], stdout=subprocess.PIPE, text=True)
    echo = subprocess.Popen([sys.executable, "-c", ECHO_SERVER], stdout=subprocess.PIPE, text=True)
    try:
        port_sim = int(re.search(r":(\d+)$", sim.stdout.readline().strip()).group(1))
        port_echo = int(echo.stdout.readline())
        e, s, c = asyncio.run(_latency(port_sim, port_echo, n))
        lat_x, ack_x = asyncio.run(_stops(stops, port_sim))
    finally:
        for p in (sim, echo):
            p.terminate()
            p.wait(5)
    print(f"Round trip over 127.0.0.1, simulator in its own process ({n} each; ms)")
    print(f"  baseline: raw TCP echo, asyncio server:  median {_pct(e, 50):6.3f}   p95 {_pct(e, 95):6.3f}")
    print(f"  GET_STATUS -> STATUS (codec + sim):       median {_pct(s, 50):6.3f}   p95 {_pct(s, 95):6.3f}")
    print(f"  BRP command CMD_ -> ACK_ + STATUS:        median {_pct(c, 50):6.3f}   p95 {_pct(c, 95):6.3f}")
    lat, _ = asyncio.run(_stops(stops))
    print(f"Stop latency, EMERGENCY sent mid-move -> joints frozen ({stops} moves; ms; budget 100)")
    print(f"  simulator in this process (floor):        median {_pct(lat, 50):6.3f}   p95 {_pct(lat, 95):6.3f}   "
          f"max {max(lat) * 1e3:6.3f}")
    print(f"  ctbot robot-sim in its own process:       median {_pct(lat_x, 50):6.3f}   p95 {_pct(lat_x, 95):6.3f}   "
          f"max {max(lat_x) * 1e3:6.3f}")
    print(f"  ... until STATUS EMERGENCY is back:       median {_pct(ack_x, 50):6.3f}   p95 {_pct(ack_x, 95):6.3f}   "
          f"max {max(ack_x) * 1e3:6.3f}")


def main() -> None:
    import logging

    logging.basicConfig(level=logging.ERROR)
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="fewer repetitions")
    ap.add_argument("--stops", type=int, default=20, help="emergency stops to time (default 20)")
    a = ap.parse_args()
    bench_ik(a.quick)
    bench_latency(a.quick, 5 if a.quick else a.stops)


if __name__ == "__main__":
    main()
