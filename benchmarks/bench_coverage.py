"""Does the error bound ctbot shows hold on images it has never seen?  (issue 11)

    .venv/bin/python benchmarks/bench_coverage.py                 # full: 2000 fast, 500 physics, real
    .venv/bin/python benchmarks/bench_coverage.py --quick         # a few minutes
    .venv/bin/python benchmarks/bench_coverage.py --wrong 10000   # + the silent-wrong count
    .venv/bin/python benchmarks/bench_coverage.py --plot docs/img/coverage.png

For every built-in design, at 0.5 and 0.8 mm pixels, 1-5 mm slabs and gantry tilt up to
25 degrees, on three image chains (``ctbot.study.cases``): the share of accepted
registrations whose true error at a target 80 mm away lies inside the 95 % bound (goal
93-98 %) and the 99 % bound; ``predicted_tre_mm`` (an RMS) against the RMS of the true
error at its own points (goal ratio 0.85-1.2); the share of slices accepted; the
silent-wrong count (``ok`` with an error above 2 mm at 80 mm, goal 0); and the
centroid's error against the truth (bias and spread, px) by chain, slab and pixel size.
Physics slices are cached (``--cache``, default ``~/.cache/ctbot/coverage``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from collections import defaultdict
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from ctbot.study.cases import Setting, available_backgrounds, score, thick_slab, touching  # noqa: E402

DESIGNS = ("ctbot-facecube", "ctbot-cube", "zframe")
_DESIGN_BLOCK = {"ctbot-cube": 0, "zframe": 1, "ctbot-facecube": 2}
PIXELS = (0.5, 0.8)
SLABS = (1.0, 2.0, 3.0, 5.0)
_CACHE = None


def settings(chain: str, n: int, seed0: int, designs=DESIGNS, backgrounds=()) -> list[Setting]:
    """``n`` cases per chain, split evenly over the designs; each design draws from its own
    seed block, so adding a design leaves the others' cases (and cached slices) as they were."""
    out = []
    per = [n // len(designs) + (i < n % len(designs)) for i in range(len(designs))]
    for i, (d, m) in enumerate(zip(designs, per)):
        base = seed0 + 10_000 * _DESIGN_BLOCK.get(d, 9)
        rng = np.random.default_rng(base)
        for k in range(m):
            slab = float(SLABS[rng.integers(len(SLABS))])
            if chain == "real":
                bg = backgrounds[k % len(backgrounds)]
                out.append(Setting("real", d, 0.0, slab, 0.0, base + k, background=bg))
                continue
            px = float(PIXELS[rng.integers(len(PIXELS))])
            tilt = float(np.round(rng.uniform(0, 25), 1))
            # physics: 320 px at 0.5 mm = 160 mm field (a zoomed reconstruction), 200 at 0.8 mm
            shape = 256 if chain == "fast" else (320 if px <= 0.5 else 200)
            out.append(Setting(chain, d, px, slab, tilt, base + k, shape=shape))
    return out


def _run(s: Setting, fn=None) -> dict:
    try:
        return (fn or score)(s, _CACHE)
    except Exception as e:  # noqa: BLE001 - a case that cannot be rendered is counted and said
        return {"setting": s.__dict__, "status": "error", "reason": f"{type(e).__name__}: {e}"}


def _run_thick(s: Setting) -> dict:
    return _run(s, thick_slab)


def _run_touching(s: Setting) -> dict:
    return _run(s, touching)


def touching_table(res: list[dict]) -> None:
    print("\n### Touching spots: a blob 1-2 mm from one rod's spot, 30 blobs and 3 needle-like objects around\n")
    print("| design | slices | ok | failed | ambiguous | ok with err80 > 2 mm | err80 median / max (ok) | touched spot left out (ok) |")
    print("|---|---|---|---|---|---|---|---|")
    groups = defaultdict(list)
    for r in res:
        groups[r["setting"]["design"]].append(r)
    for dname in sorted(groups):
        g = groups[dname]
        ok = [r for r in g if r["status"] == "ok"]
        e = [r["err6_max_mm"] for r in ok]
        left = sum(not r.get("touched_matched", True) for r in ok)
        print(f"| {dname} | {len(g)} | {len(ok)} | {sum(r['status'] == 'failed' for r in g)} | "
              f"{sum(r['status'] == 'ambiguous' for r in g)} | **{sum(x > 2.0 for x in e)}** | "
              + (f"{np.median(e):.2f} / {max(e):.2f}" if e else "-") + f" | {left} |")


_SIGMA_SCALE = None  # --centre-sigma-scale: the calibration re-run with another factor


def _set_scale(scale) -> None:
    if scale is not None:
        import ctbot.imaging.footprint as fp

        fp.CENTRE_SIGMA_SCALE = float(scale)


def run(cases: list[Setting], workers: int, fn=_run) -> list[dict]:
    _set_scale(_SIGMA_SCALE)
    if workers <= 1:
        return [fn(s) for s in cases]
    with ProcessPoolExecutor(max_workers=workers, initializer=_set_scale, initargs=(_SIGMA_SCALE,)) as ex:
        return list(ex.map(fn, cases, chunksize=4))


def thick_table(res: list[dict]) -> None:
    print("\n### Thick slabs: rod crossings found, fixed +2000 HU vs the design-derived threshold\n")
    print("| chain | design | slab | cases | crossings | found (fixed) | found (derived) | median threshold | "
          "false spots per slice (fixed / derived) | registered ok (fixed / derived) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    groups = defaultdict(list)
    for r in res:
        if "fixed" in r:
            groups[(r["setting"]["chain"], r["setting"]["design"], r["setting"]["slab_mm"])].append(r)
    for key in sorted(groups):
        g = groups[key]
        n = sum(r["n_truth"] for r in g)
        f = sum(r["fixed"]["found"] for r in g)
        dd = sum(r["derived"]["found"] for r in g)
        thr = np.median([r["derived"]["threshold"] for r in g])
        fs = np.mean([r["fixed"]["false_spots"] for r in g]), np.mean([r["derived"]["false_spots"] for r in g])
        ok = sum(r["fixed"]["status"] == "ok" for r in g), sum(r["derived"]["status"] == "ok" for r in g)
        print(f"| {key[0]} | {key[1]} | {key[2]:g} mm | {len(g)} | {n} | {_pct(f, n)} | {_pct(dd, n)} | {thr:.0f} HU | "
              f"{fs[0]:.1f} / {fs[1]:.1f} | {ok[0]} / {ok[1]} |")


def _pct(a, b):
    return "-" if b == 0 else f"{100 * a / b:.1f} %"


def coverage_table(res: list[dict], title: str) -> None:
    print(f"\n### {title}\n")
    print("| chain | design | pixel | slab | cases | ok | in 95 % bound | in 99 % bound | RMS(err/predicted_tre) "
          "| err80 median / max (mm) | ok with err80 > 2 mm |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    groups = defaultdict(list)
    for r in res:
        s = r["setting"]
        px = s["pixel_mm"] if s["chain"] != "real" else "real"
        groups[(s["chain"], s["design"], px, s["slab_mm"])].append(r)
    tot = defaultdict(lambda: [0, 0, 0, 0, 0])
    for key in sorted(groups, key=str):
        g = groups[key]
        ok = [r for r in g if r["status"] == "ok"]
        in95 = sum(r["err_mm"] <= r["bound95_mm"] for r in ok)
        in99 = sum(r["err_mm"] <= r["bound99_mm"] for r in ok)
        ratio = math.sqrt(np.mean([(r["err_at_pred_mm"] / r["predicted_tre_mm"]) ** 2 for r in ok])) if ok else float("nan")
        e6 = [r["err6_max_mm"] for r in ok]
        bad = sum(e > 2.0 for e in e6)
        t = tot[key[0]]
        t[0] += len(g); t[1] += len(ok); t[2] += in95; t[3] += in99; t[4] += bad
        print(f"| {key[0]} | {key[1]} | {key[2]} | {key[3]:g} | {len(g)} | {_pct(len(ok), len(g))} | "
              f"{_pct(in95, len(ok))} | {_pct(in99, len(ok))} | {ratio:.2f} | "
              + (f"{np.median(e6):.2f} / {max(e6):.2f}" if e6 else "-") + f" | {bad} |")
    for chain, t in tot.items():
        print(f"| **{chain}, all** | | | | {t[0]} | {_pct(t[1], t[0])} | **{_pct(t[2], t[1])}** | "
              f"{_pct(t[3], t[1])} | | | **{t[4]}** |")


def failure_table(res: list[dict]) -> None:
    print("\n### Why slices were not accepted (by chain and slab)\n")
    groups = defaultdict(lambda: defaultdict(int))
    for r in res:
        if r["status"] == "ok":
            continue
        s = r["setting"]
        why = (r.get("reason") or "").split(":")[0].split("(")[0].strip()[:70]
        groups[(s["chain"], s["slab_mm"])][why] += 1
    for key in sorted(groups):
        print(f"- {key[0]}, {key[1]:g} mm: " + "; ".join(f"{v}× {k}" for k, v in sorted(groups[key].items(), key=lambda kv: -kv[1])))


def centroid_table(res: list[dict]) -> None:
    print("\n### Centroid error against the true crossing (matched spots of accepted or rejected fits)\n")
    print("The detector's centres (every spot within 1.5 px of a true crossing, with the detector's sigma), and "
          "the centres the registration used (the matched spots of `ok` results, re-measured once the pose is "
          "known; their sigma is the result's median `sigma_px`). RMS per axis.\n")
    print("| chain | design | pixel | slab | spots | bias row / col (px) | RMS (px) | p95 (px) | median sigma_px given "
          "| RMS / sigma_px | registration's centres: spots | RMS (px) | RMS / sigma_px |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    groups = defaultdict(list)
    final = defaultdict(list)
    for r in res:
        s = r["setting"]
        px = s["pixel_mm"] if s["chain"] != "real" else "real"
        key = (s["chain"], s["design"], px, s["slab_mm"])
        groups[key] += r.get("spots", [])
        if r["status"] == "ok" and r.get("sigma_px") is not None and math.isfinite(r["sigma_px"]):
            final[key] += [(q["d_row"], q["d_col"], r["sigma_px"]) for q in r.get("final_spots", [])]
    for key in sorted(groups, key=str):
        sp = [q for q in groups[key] if q["sigma_px"] is not None]
        if not sp:
            continue
        d = np.array([[q["d_row"], q["d_col"]] for q in sp])
        rad = np.linalg.norm(d, axis=1)
        rms = math.sqrt(np.mean(d**2))
        sig = np.array([q["sigma_px"] for q in sp])
        z = math.sqrt(np.mean((d / sig[:, None]) ** 2))
        f = np.array(final[key]).reshape(-1, 3)
        fcol = (f"{len(f)} | {math.sqrt(np.mean(f[:, :2] ** 2)):.3f} | "
                f"{math.sqrt(np.mean((f[:, :2] / f[:, 2:]) ** 2)):.2f}") if len(f) else "0 | - | -"
        print(f"| {key[0]} | {key[1]} | {key[2]} | {key[3]:g} | {len(sp)} | {d[:, 0].mean():+.3f} / {d[:, 1].mean():+.3f} | "
              f"{rms:.3f} | {np.percentile(rad, 95):.3f} | {np.median(sig):.3f} | {z:.2f} | {fcol} |")


def tails_table(res: list[dict]) -> None:
    """What the fits' residuals, the centres' tails and the refused slices say about the bound."""
    print("\n### What sets the bound: residuals, tails, refused slices (by chain and design)\n")
    print("Accepted fits: their reduced chi2 (1 if the centres' sigmas were right and their errors independent), "
          "the registration's centres against their own sigma (`sigma_px` of each match; share beyond 2.5 and "
          "3.5 sigma on either axis: 2.5 % and 0.09 % for Gaussian errors), the true error at 80 mm over its 95 % "
          "bound (median; 0.55 for a Gaussian error). Slices refused as too uncertain: the same ratio, and the "
          "share inside their own 95 % bound.\n")
    print("| chain | design | ok | reduced chi2 median / mean | centres | RMS(err/sigma) | beyond 2.5 / 3.5 sigma "
          "| err / 95 % bound, median | refused as too uncertain | their err / bound, median | inside |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    groups = defaultdict(list)
    for r in res:
        groups[(r["setting"]["chain"], r["setting"]["design"])].append(r)
    for key in sorted(groups, key=str):
        rs = groups[key]
        ok = [r for r in rs if r["status"] == "ok"]
        if not ok:
            continue
        red = np.array([r["chi2"] / r["dof"] for r in ok if r.get("dof")])
        z = np.array([[q["d_col"] / q["sigma_col"], q["d_row"] / q["sigma_row"]]
                      for r in ok for q in r.get("final_spots", []) if math.isfinite(q.get("sigma_col", math.nan))])
        zmax = np.abs(z).max(axis=1) if len(z) else np.zeros(0)
        q_ok = np.median([r["err_mm"] / r["bound95_mm"] for r in ok])
        unc = [r["refused"] for r in rs if r.get("refused") and "too uncertain" in (r.get("reason") or "")]
        ucol = (f"{len(unc)} | {np.median([u['err_mm'] / u['bound95_mm'] for u in unc]):.2f} | "
                f"{100 * np.mean([u['err_mm'] <= u['bound95_mm'] for u in unc]):.1f} %") if unc else "0 | - | -"
        zcol = (f"{len(z)} | {math.sqrt(np.mean(z**2)):.2f} | {100 * np.mean(zmax > 2.5):.1f} / {100 * np.mean(zmax > 3.5):.2f} %"
                if len(z) else "0 | - | -")
        print(f"| {key[0]} | {key[1]} | {len(ok)} | {np.median(red):.2f} / {red.mean():.2f} | {zcol} | {q_ok:.2f} | {ucol} |")


def plot(res: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 4.2), sharex=False)
    for ax, chain in zip(axes, ("fast", "physics", "real")):
        ok = [r for r in res if r["status"] == "ok" and r["setting"]["chain"] == chain]
        if not ok:
            ax.set_visible(False)
            continue
        for slab, mk in zip(SLABS, "o^sD"):
            sel = [r for r in ok if r["setting"]["slab_mm"] == slab]
            if sel:
                ax.scatter([r["bound95_mm"] for r in sel], [r["err_mm"] for r in sel], s=8, marker=mk,
                           alpha=0.5, label=f"{slab:g} mm slab")
        m = max(max(r["bound95_mm"] for r in ok), max(r["err_mm"] for r in ok))
        ax.plot([0, m], [0, m], "k-", lw=1, label="error = 95 % bound")
        in95 = np.mean([r["err_mm"] <= r["bound95_mm"] for r in ok])
        ax.set_title(f"{chain} chain: {100 * in95:.1f} % inside ({len(ok)} ok)")
        ax.set_xlabel("95 % bound at 80 mm (mm)")
        ax.set_ylabel("true error at 80 mm (mm)")
        ax.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    print(f"\nplot: {path}")


def main(argv=None) -> int:
    global _CACHE, _SIGMA_SCALE
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--fast", type=int, default=2000)
    ap.add_argument("--physics", type=int, default=500)
    ap.add_argument("--real", type=int, default=400)
    ap.add_argument("--thick", type=int, default=0, help="cases per chain for the thick-slab detection table")
    ap.add_argument("--touching", type=int, default=0, help="fast-chain cases with a blob touching a rod's spot")
    ap.add_argument("--wrong", type=int, default=0, help="extra fast + real cases for the silent-wrong count")
    ap.add_argument("--quick", action="store_true", help="200 fast, 32 physics, 80 real")
    ap.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    ap.add_argument("--cache", type=Path, default=Path.home() / ".cache" / "ctbot" / "coverage")
    ap.add_argument("--plot", type=Path)
    ap.add_argument("--save", type=Path, help="write every case's score as JSON Lines")
    ap.add_argument("--centre-sigma-scale", type=float,
                    help="a re-measured centre's sigma as this times the detector's (default: "
                         "ctbot.imaging.footprint.CENTRE_SIGMA_SCALE): to re-check the calibration")
    a = ap.parse_args(argv)
    _SIGMA_SCALE = a.centre_sigma_scale
    if a.quick:
        a.fast, a.physics, a.real = 200, 32, 80
    _CACHE = a.cache
    bgs = available_backgrounds()
    import ctbot.imaging.footprint as fp

    print(f"# Coverage of the error bound (issue 11)\n\nreal backgrounds: {', '.join(bgs) or 'none (install pydicom-data)'}; "
          f"a re-measured centre's sigma: {_SIGMA_SCALE or fp.CENTRE_SIGMA_SCALE} x the detector's (+) its misfit")
    cases = settings("fast", a.fast, 100_000) + settings("physics", a.physics, 200_000)
    if bgs:
        cases += settings("real", a.real, 300_000, backgrounds=bgs)
    t0 = time.perf_counter()
    res = run(cases, a.workers)
    print(f"\n{len(res)} cases in {time.perf_counter() - t0:.0f} s "
          f"({sum(r['status'] == 'error' for r in res)} could not be rendered)")
    for r in res:
        if r["status"] == "error":
            print(f"- render error: {r['reason']}")
            break
    coverage_table(res, "Coverage by setting")
    failure_table(res)
    centroid_table(res)
    tails_table(res)
    if a.thick:
        tc = settings("fast", a.thick, 600_000) + (settings("real", a.thick, 700_000, backgrounds=bgs) if bgs else [])
        tc += settings("physics", max(a.thick // 4, 8), 200_000)  # the coverage run's physics slices (cached)
        thick_table(run(tc, a.workers, _run_thick))
    if a.touching:
        tc = settings("fast", a.touching, 800_000)
        touching_table(run(tc, a.workers, _run_touching))
    wr = []
    if a.wrong:
        w = settings("fast", a.wrong // 2, 400_000) + (settings("real", a.wrong - a.wrong // 2, 500_000, backgrounds=bgs) if bgs else [])
        t0 = time.perf_counter()
        wr = run(w, a.workers)
        ok = [r for r in wr if r["status"] == "ok"] + [r for r in res if r["status"] == "ok"]
        bad = [r for r in ok if r["err6_max_mm"] > 2.0]
        n_all = len(wr) + len(res)
        print(f"\n### Silent wrong: {n_all} cases ({len(wr)} more, {time.perf_counter() - t0:.0f} s)\n\n"
              f"ok: {len(ok)}; ok with error > 2 mm at 80 mm: **{len(bad)}**; largest error among ok: "
              f"{max(r['err6_max_mm'] for r in ok):.2f} mm")
        by = defaultdict(lambda: [0, 0])
        for r in ok:
            b = by[(r["setting"]["chain"], r["setting"]["design"])]
            b[0] += 1
            b[1] += r["err6_max_mm"] > 2.0
        print("\n" + "; ".join(f"{c} {d}: {v[1]} of {v[0]} ok" for (c, d), v in sorted(by.items())))
        for r in bad[:10]:
            print(f"- {r['setting']}: {r['err6_max_mm']:.2f} mm, predicted {r['predicted_tre_mm']:.2f}")
    if a.plot:
        plot(res, a.plot)
    if a.save:
        a.save.write_text("".join(json.dumps(r) + "\n" for r in res + wr))
    return 0


if __name__ == "__main__":
    sys.exit(main())
