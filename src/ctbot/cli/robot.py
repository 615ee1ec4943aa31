"""``ctbot robot-sim`` (the simulated robot controller) and ``ctbot robot-ik`` (kinematics queries)."""

from __future__ import annotations

import argparse
import json
import sys


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "robot-sim", help="run the simulated 5-DOF robot (BRP over OpenIGTLink)",
        description="Simulated robot controller speaking the BRP protocol over OpenIGTLink. Prints "
                    "'ctbot robot-sim listening on HOST:PORT' on stdout once it accepts connections "
                    "(use --port 0 for a free port).")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1: this machine only)")
    p.add_argument("--port", type=int, default=18944, help="TCP port (default 18944, Slicer's; 0 = any free port)")
    p.add_argument("--geometry", default=None, help="robot geometry JSON (default: built-in ctbot-5dof)")
    p.add_argument("--watchdog-ms", type=float, default=250.0,
                   help="halt and latch when navigation is silent this long while moving (default 250)")
    p.add_argument("--stream-hz", type=float, default=50.0, help="CURRENT_POSITION rate while moving (default 50)")
    p.add_argument("--wire-frame", choices=("RAS", "LPS"), default="RAS",
                   help="frame of the transforms on the wire (default RAS, as 3D Slicer; LPS messages say so "
                        "in header-v2 metadata coordinate_frame)")
    p.add_argument("--message-timeout-s", type=float, default=2.0,
                   help="a message begun must be complete within this, or the connection is dropped (default 2)")
    p.set_defaults(func=_run_sim)

    q = subparsers.add_parser(
        "robot-ik", help="inverse kinematics and workspace queries for a guide pose",
        description="Joints for a guide exit point and needle direction in the robot base frame (mm); "
                    "exit status 1 and the reason when unreachable.")
    q.add_argument("--entry", type=float, nargs=3, required=True, metavar=("X", "Y", "Z"), help="guide exit point, mm")
    q.add_argument("--direction", type=float, nargs=3, default=[0.0, 0.0, 1.0], metavar=("DX", "DY", "DZ"))
    q.add_argument("--geometry", default=None, help="robot geometry JSON (default: built-in ctbot-5dof)")
    q.add_argument("--cone", action="store_true", help="also report the cone of reachable directions at the entry")
    q.add_argument("--nearest", action="store_true", help="when unreachable, report the nearest reachable pose")
    q.add_argument("--json", action="store_true", help="one JSON object on stdout")
    q.set_defaults(func=_run_ik)


def _run_sim(args: argparse.Namespace) -> int:
    import asyncio
    import signal

    from ctbot.net.robot_sim import RobotSimServer

    if args.watchdog_ms <= 0 or args.stream_hz <= 0 or args.message_timeout_s <= 0:
        print("ctbot robot-sim: error: --watchdog-ms, --stream-hz and --message-timeout-s must be > 0", file=sys.stderr)
        return 2

    async def main() -> None:
        sim = RobotSimServer(args.geometry, host=args.host, port=args.port, watchdog_ms=args.watchdog_ms,
                             stream_hz=args.stream_hz, wire_frame=args.wire_frame,
                             message_timeout_s=args.message_timeout_s)
        await sim.start()
        loop = asyncio.get_running_loop()
        done = asyncio.Event()
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                loop.add_signal_handler(sig, done.set)
            except (NotImplementedError, RuntimeError):  # pragma: no cover - non-Unix
                pass
        # ready only once a SIGTERM would be handled (a parent may stop it right after this line)
        print(f"ctbot robot-sim listening on {args.host}:{sim.port}", flush=True)
        try:
            await done.wait()
        finally:
            await sim.close()

    try:
        asyncio.run(main())
    except OSError as e:
        print(f"ctbot robot-sim: error: cannot listen on {args.host}:{args.port}: {e.strerror or e}", file=sys.stderr)
        return 2
    return 0


def _run_ik(args: argparse.Namespace) -> int:
    import numpy as np

    from ctbot.robot import direction_cone, ik_batch, load_geometry, nearest_reachable, singularity_measure

    geom = load_geometry(args.geometry)
    res = ik_batch(geom, args.entry, args.direction)
    out: dict = {"entry_mm": args.entry, "direction": (np.asarray(args.direction) / np.linalg.norm(args.direction)).tolist(),
                 "reachable": bool(res.ok[0]), "reason": res.reasons[0]}
    if res.ok[0]:
        q = res.q[0]
        out["joints"] = {"lower_deg": np.degrees(q[:2]).round(4).tolist(), "upper_deg": np.degrees(q[2:4]).round(4).tolist(),
                         "extension_mm": round(float(q[4]), 4)}
        out["inverse_condition"] = round(float(singularity_measure(geom, q)), 4)
    elif args.nearest:
        n = nearest_reachable(geom, args.entry, args.direction)
        out["nearest"] = {"entry_mm": n.entry.round(3).tolist(), "direction": n.direction.round(6).tolist(),
                          "moved_mm": round(n.distance_mm, 3), "turned_deg": round(n.angle_deg, 3)}
    if args.cone:
        c = direction_cone(geom, args.entry)
        out["cone"] = {"half_angle_deg": None if not c else round(c.half_angle_deg, 2), "reason": c.reason,
                       "max_tilt_deg": None if not c else np.degrees(c.max_tilt).round(2).tolist()}
    if args.json:
        print(json.dumps(out))
    else:
        if out["reachable"]:
            j = out["joints"]
            print(f"reachable: lower {j['lower_deg']} deg, upper {j['upper_deg']} deg, extension {j['extension_mm']} mm, "
                  f"inverse condition {out['inverse_condition']}")
        else:
            print(f"unreachable: {out['reason']}")
            if "nearest" in out:
                n = out["nearest"]
                print(f"nearest reachable: entry {n['entry_mm']} mm, direction {n['direction']} "
                      f"(moved {n['moved_mm']} mm, turned {n['turned_deg']} deg)")
        if "cone" in out:
            c = out["cone"]
            print(f"direction cone at the entry: half angle {c['half_angle_deg']} deg" if c["half_angle_deg"] is not None
                  else f"direction cone at the entry: empty ({c['reason']})")
    return 0 if out["reachable"] else 1
