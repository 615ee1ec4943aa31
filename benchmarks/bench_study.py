"""How ``ctbot design study`` scales (issue 15): cases per second with 1 and 2 worker
processes, and each worker's memory over a long study.

    .venv/bin/python benchmarks/bench_study.py                 # 48 cases per run, 400 for memory (~6 min)
    .venv/bin/python benchmarks/bench_study.py --cases 24 --long 0   # quick: scaling only

Scaling: the same cases (design ``ctbot-facecube``, fast chain, seed 7, chunks of 4) on a
local cluster of 1, then 2, worker processes (one thread each). Each cluster is started
and warmed up (every worker imports ctbot and runs one case) before the clock starts, so
the figure is the study's own throughput, not the cluster's start-up; the study is then
run through ``--scheduler`` (the cluster's address), as a real cluster would be. The
baseline is 1 worker: the speed-up of 2 is printed beside the ideal 2.0 and the issue's
aim of 1.7, and beside a plain process pool running the same chunks (no Dask, no
Parquet): the machine's own limit for two processes. The machine's load average is printed before and after, and the median CPU
time per case beside its wall time: on a shared machine the 2-worker figure is only as
good as the second core is free; the CPU time shows whether a case costs the same work
in both runs (the loss is then waiting for a core, not the study's overhead).

Memory: a long study (``--long`` cases, 2 workers); every row records its worker's RSS
after the case. Per worker: the median RSS of the first, middle and last tenth of its
cases and the slope of a line fitted over the second half (MB per 100 cases): the
first ~100 cases of a worker grow it by ~15 MB (imports, caches of the design's tables,
the allocator's arenas), after that it should stay flat, within the allocator's
fluctuation of ~10 MB.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def _warm(design: str) -> int:
    from ctbot.study.run import run_chunk
    from ctbot.fiducial import load_design

    run_chunk(load_design(design).to_dict(), design, 10**6, [0], "fast")
    return os.getpid()


def timed_study(workers: int, cases: int, design: str, seed: int, chunk: int, out: Path) -> dict:
    import logging

    from distributed import Client, LocalCluster

    from ctbot.study.run import read_results, run_study

    logging.getLogger("distributed").setLevel(logging.WARNING)
    with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address="127.0.0.1:0", silence_logs=logging.ERROR) as cluster, Client(cluster) as c:
        pids = c.run(_warm, design)
        load0 = os.getloadavg()
        t0 = time.perf_counter()
        r = run_study(design, cases, out, scheduler=cluster.scheduler_address, seed=seed, chunk=chunk, progress=False)
        secs = time.perf_counter() - t0
        load1 = os.getloadavg()
    rows = read_results(out)
    return dict(workers=workers, pids=sorted(pids.values()), cases=r.ran, seconds=secs, cases_per_s=r.ran / secs,
                load_before=load0[0], load_after=load1[0], rows=rows,
                ok=sum(x["status"] == "ok" for x in rows), case_ms=float(np.median([x["total_ms"] for x in rows])),
                cpu_ms=float(np.median([x["cpu_ms"] for x in rows])))


def _outcome(rows):
    """What the cases gave, not when or where they ran (as text: NaN compares equal)."""
    return str([{k: v for k, v in x.items()
                 if k not in ("render_ms", "register_ms", "total_ms", "cpu_ms", "worker_rss_mb", "worker")} for x in rows])


def plain_pool(workers: int, cases: int, design: str, seed: int, chunk: int) -> dict:
    """The machine's own limit: the same chunks on a plain process pool (no Dask, no Parquet)."""
    from concurrent.futures import ProcessPoolExecutor

    from ctbot.fiducial import load_design
    from ctbot.study.run import run_chunk

    data = load_design(design).to_dict()
    chunks = [list(range(k, min(k + chunk, cases))) for k in range(0, cases, chunk)]
    with ProcessPoolExecutor(workers) as ex:
        list(ex.map(_warm, [design] * workers))
        t0 = time.perf_counter()
        rows = [r for rr in ex.map(run_chunk, [data] * len(chunks), [design] * len(chunks), [seed] * len(chunks),
                                   chunks, ["fast"] * len(chunks)) for r in rr]
        secs = time.perf_counter() - t0
    return dict(workers=workers, cases=cases, seconds=secs, cases_per_s=cases / secs,
                cpu_ms=float(np.median([x["cpu_ms"] for x in rows])))


def memory_table(rows: list[dict]) -> None:
    by = {}
    for r in sorted(rows, key=lambda r: r["case"]):
        by.setdefault(r["worker"], []).append(r["worker_rss_mb"])
    print("| worker | cases | RSS first tenth (MB, median) | RSS middle tenth | RSS last tenth | slope over the "
          "second half (MB per 100 cases) | max (MB) |")
    print("|---|---|---|---|---|---|---|")
    for w, v in sorted(by.items()):
        y = np.array(v, float)
        k, h = max(1, len(y) // 10), len(y) // 2
        slope = float(np.polyfit(np.arange(len(y) - h), y[h:], 1)[0] * 100) if len(y) - h > 2 else float("nan")
        print(f"| {w} | {len(y)} | {np.median(y[:k]):.0f} | {np.median(y[h - k // 2:h + k - k // 2]):.0f} | "
              f"{np.median(y[-k:]):.0f} | {slope:+.1f} | {y.max():.0f} |")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", type=int, default=48, help="cases per scaling run")
    ap.add_argument("--long", type=int, default=400, help="cases of the memory run (0: none)")
    ap.add_argument("--design", default="ctbot-facecube")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--chunk", type=int, default=4)
    ap.add_argument("--quick", action="store_true", help="24 cases per scaling run, no memory run")
    a = ap.parse_args(argv)
    if a.quick:
        a.cases, a.long = 24, 0
    print(f"# Study scaling (issue 15)\n\nmachine: {os.cpu_count()} cores; design {a.design}, fast chain, "
          f"{a.cases} cases per run, chunks of {a.chunk}\n")
    with tempfile.TemporaryDirectory(prefix="bench-study-") as tmp:
        res = [timed_study(w, a.cases, a.design, a.seed, a.chunk, Path(tmp) / f"w{w}") for w in (1, 2)]
        print("| workers | cases | seconds | cases/s | speed-up (baseline 1 worker; ideal 2.0, aim >= 1.7) | "
              "median time per case (ms) | median CPU time per case (ms) | ok | load average before / after |")
        print("|---|---|---|---|---|---|---|---|---|")
        for r in res:
            print(f"| {r['workers']} | {r['cases']} | {r['seconds']:.1f} | {r['cases_per_s']:.2f} | "
                  f"{r['cases_per_s'] / res[0]['cases_per_s']:.2f} | {r['case_ms']:.0f} | {r['cpu_ms']:.0f} | {r['ok']} | "
                  f"{r['load_before']:.2f} / {r['load_after']:.2f} |")
        pool = [plain_pool(w, a.cases, a.design, a.seed, a.chunk) for w in (1, 2)]
        print(f"| baseline: plain process pool, no Dask, 1 / 2 processes | {a.cases} | {pool[0]['seconds']:.1f} / "
              f"{pool[1]['seconds']:.1f} | {pool[0]['cases_per_s']:.2f} / {pool[1]['cases_per_s']:.2f} | "
              f"{pool[1]['cases_per_s'] / pool[0]['cases_per_s']:.2f} | | {pool[0]['cpu_ms']:.0f} / {pool[1]['cpu_ms']:.0f} "
              f"| | {os.getloadavg()[0]:.2f} |")
        same = [_outcome(r["rows"]) for r in res]
        print(f"\nthe two runs gave the same rows: {same[0] == same[1]}")
        if a.long:
            r = timed_study(2, a.long, a.design, a.seed + 1, a.chunk, Path(tmp) / "long")
            print(f"\n## Memory per worker over {a.long} cases (2 workers, {r['seconds']:.0f} s, "
                  f"{r['cases_per_s']:.2f} cases/s)\n")
            memory_table(r["rows"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
