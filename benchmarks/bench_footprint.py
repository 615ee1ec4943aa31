"""Spots measured again once the pose is known (ctbot.imaging.footprint), against the
detector's centroids, on the same cases of the three image chains (issue 11).

    .venv/bin/python benchmarks/bench_footprint.py              # 150 cases per chain (~4 min)
    .venv/bin/python benchmarks/bench_footprint.py --cases 40   # quick

Each case (the coverage benchmark's settings: every built-in CT design and the Z-frame,
0.5 / 0.8 mm pixels, 1-5 mm slabs, gantry tilt to 25 deg; rods in real CT slices; the
independent physics chain, cached) is registered twice, in one run: with the detector's
centroids only (``respot=None``, the baseline) and with each matched spot measured again
(the default). Printed per chain, design and pixel size, for each: slices ``ok``; ``ok``
slices more than 2 mm off 80 mm from the fiducial (silent wrongs); the share of ``ok``
slices whose error at a random target 80 mm away lies inside the 95 % bound; the RMS of
that error over its predicted RMS (1.0 is calibrated); the RMS distance of the matched centres
from the true crossings (ok or not, rods whose true spot is whole); and the CPU time per
registration.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import defaultdict
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_coverage import settings  # noqa: E402

from ctbot.study.cases import TARGET_MM, _prior, available_backgrounds, render  # noqa: E402

CACHE = Path.home() / ".cache" / "ctbot" / "coverage"
SEED0 = {"fast": 100_000, "physics": 200_000, "real": 300_000}


def one(s) -> dict:
    from ctbot.fiducial import load_design
    from ctbot.planning.uncertainty import radial_quantile, registration_point_cov
    from ctbot.registration import register

    ct, truth = render(s, CACHE)
    d = load_design(s.design)
    c = d.centre()
    six = np.column_stack([c + TARGET_MM * np.vstack([np.eye(3), -np.eye(3)]), np.ones(6)])
    tr = {t["rod"]: (t["row"], t["col"]) for t in truth.spots if not t.get("partial")}
    rng = np.random.default_rng(s.seed + 7919)
    u = rng.normal(size=3)
    p = np.append(c + TARGET_MM * u / np.linalg.norm(u), 1.0)
    out = {"setting": s.__dict__}
    for name, kw in (("detector", {"respot": None}), ("re-measured", {})):
        t0 = time.process_time()
        r = register(ct, d, **_prior(s.design), **kw)
        o = {"status": r.status, "cpu_ms": (time.process_time() - t0) * 1e3,
             "d": [(m["row"] - tr[m["rod"]][0], m["col"] - tr[m["rod"]][1]) for m in r.matches if m["rod"] in tr]}
        if r.patient_T_fid is not None:
            o["err6"] = float(np.linalg.norm(((r.patient_T_fid - truth.patient_T_fid) @ six.T)[:3], axis=0).max())
            C = registration_point_cov(r.pose_cov_patient, (r.patient_T_fid @ p)[:3])
            o["err"] = float(np.linalg.norm(((r.patient_T_fid - truth.patient_T_fid) @ p)[:3]))
            o["b95"] = radial_quantile(C, 0.95)
            o["rms_pred"] = float(np.sqrt(np.trace(C)))
        out[name] = o
    return out


def table(rows: list[dict]) -> None:
    g = defaultdict(list)
    for r in rows:
        s = r["setting"]
        g[(s["chain"], s["design"], s["pixel_mm"])].append(r)
    print("| chain | design | pixel | cases | method | ok | ok > 2 mm at 80 mm | in 95 % bound | "
          "RMS err / predicted RMS | centre RMS (px) | CPU ms median |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for (chain, design, px), v in sorted(g.items()):
        for name in ("detector", "re-measured"):
            o = [r[name] for r in v]
            ok = [x for x in o if x["status"] == "ok"]
            wrong = sum(x.get("err6", 0.0) > 2.0 for x in ok)
            cov = f"{100 * np.mean([x['err'] <= x['b95'] for x in ok]):.1f} %" if ok else "-"
            # the error against its predicted RMS (sqrt of the covariance's trace at the target): 1 when calibrated
            rat = f"{np.sqrt(np.mean([(x['err'] / x['rms_pred']) ** 2 for x in ok])):.2f}" if ok else "-"
            dd = np.array([d for x in o for d in x["d"]]).reshape(-1, 2)
            # centres matched to the wrong rod (a refused interpretation) are not centroid errors
            dd = dd[np.hypot(dd[:, 0], dd[:, 1]) < 3.0]
            crms = f"{np.sqrt(np.mean(np.sum(dd ** 2, axis=1))):.3f}" if len(dd) else "-"
            cpu = np.median([x["cpu_ms"] for x in o])
            print(f"| {chain} | {design} | {px if px else 'real'} | {len(v)} | {name} | {len(ok)} | {wrong} | {cov} | "
                  f"{rat} | {crms} | {cpu:.1f} |")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", type=int, default=150, help="cases per chain")
    ap.add_argument("--chains", default="fast,real,physics")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--save", type=Path)
    a = ap.parse_args(argv)
    bgs = available_backgrounds()
    cases = []
    for ch in a.chains.split(","):
        if ch == "real" and not bgs:
            print("real backgrounds: none (install pydicom-data)")
            continue
        cases += settings(ch, a.cases, SEED0[ch], backgrounds=bgs)
    t0 = time.perf_counter()
    with ProcessPoolExecutor(a.workers) as ex:
        rows = list(ex.map(one, cases, chunksize=4))
    print(f"# Spots measured again once the pose is known, against the detector's centroids\n\n"
          f"{len(rows)} cases in {time.perf_counter() - t0:.0f} s ({a.workers} workers)\n")
    table(rows)
    if a.save:
        a.save.write_text("".join(json.dumps(r) + "\n" for r in rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
