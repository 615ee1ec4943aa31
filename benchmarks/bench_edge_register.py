"""What the registration process of ``ctbot serve`` does per slice, alone: CPU time a slice.

The edge's burst (``bench_edge.py``) is bound by the registration process (one core): this
measures its work — ``Navigator._default_register`` (read, detect, match, refine, the spot
re-measurement) and ``series_order`` of each slice, as the child runs them — on the
rendered slices of the edge benchmark, for this checkout and, with ``--baseline REV``, for
another git revision (its ``src/``), alternating, each in a fresh process warmed up on the
first ``--warm`` slices; best of ``--repeat`` runs each (CPU time: a shared machine's other
work inflates it less than wall time).

    .venv/bin/python benchmarks/bench_edge_register.py [--baseline REV] [--repeat 3] [--slices DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

_CHILD = r"""
import glob, json, sys, time
from ctbot.fiducial import builtin_design
from ctbot.workflow.intake import series_order, warm_up
from ctbot.workflow.navigator import Navigator
paths, warm = sorted(glob.glob(sys.argv[1] + "/*.dcm")), int(sys.argv[2])
d = builtin_design()
warm_up(d)
for p in paths[:warm]:
    Navigator._default_register(p, d), series_order(p)
t0, w0 = time.process_time(), time.perf_counter()
ok = 0
for p in paths[warm:]:
    frames = Navigator._default_register(p, d)
    series_order(p)
    ok += sum(f.get("status") == "ok" for f in frames)
n = len(paths) - warm
print(json.dumps({"cpu_ms": (time.process_time() - t0) / n * 1e3, "wall_ms": (time.perf_counter() - w0) / n * 1e3,
                  "n": n, "ok": ok}))
"""


def main(argv=None) -> int:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_edge import _cached, _code

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--baseline", metavar="REV", default=None)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--burst", type=int, default=300, help="slices (the edge benchmark's burst series)")
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--warm", type=int, default=20, help="slices registered first, not timed")
    ap.add_argument("--slices", type=Path, default=None, metavar="DIR",
                    help="where bench_edge.py --slices keeps the rendered slices (reused)")
    a = ap.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="ctbot-edge-reg-"))
    where = a.slices if a.slices is not None else tmp
    series = where / f"burst-{a.burst}-{a.size}"
    _cached(series, a.burst, 2, a.size)
    codes = [("this checkout", None)]
    if a.baseline:
        codes.insert(0, (a.baseline, _code(a.baseline, tmp)))
    runs: dict[str, list[dict]] = {name: [] for name, _ in codes}
    for k in range(a.repeat):
        for name, code in codes:
            env = dict(os.environ)
            if code is not None:
                env["PYTHONPATH"] = code
            out = subprocess.run([sys.executable, "-c", _CHILD, str(series), str(a.warm)], env=env, check=True,
                                 capture_output=True, text=True).stdout
            r = json.loads(out.strip().splitlines()[-1])
            runs[name].append(r)
            print(f"run {k + 1}/{a.repeat} {name}: {r['cpu_ms']:.2f} ms CPU a slice ({r['ok']} of {r['n']} ok)",
                  file=sys.stderr, flush=True)
    best = {name: min(r["cpu_ms"] for r in rs) for name, rs in runs.items()}
    print("\n| code | registration process CPU, ms a slice (best of %d) | all runs | ok |" % a.repeat)
    print("|---|---|---|---|")
    for name, rs in runs.items():
        each = ", ".join(f"{r['cpu_ms']:.2f}" for r in rs)
        print(f"| {name} | **{best[name]:.2f}** | {each} | "
              f"{rs[0]['ok']} / {rs[0]['n']} |")
    if a.baseline:
        print(f"\n{a.baseline} / this checkout: {best[a.baseline] / best['this checkout']:.2f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
