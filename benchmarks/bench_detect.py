"""Spot detection benchmark: sub-pixel accuracy and speed, beside baselines, in one run.

Accuracy: RMS distance between detected and true spot centres on simulated slices in
the paper's setting (512 x 512, 0.5 mm pixels, 1 mm slab, six 1 mm rods, 15 HU noise),
for ctbot's clip-level weighted centroid, a Gaussian model fit and the plain binary
threshold centroid (the paper's). Speed: detection per 512 x 512 slice on one core,
beside the obvious baseline (scipy.ndimage.label + center_of_mass on the whole image).

    .venv/bin/python benchmarks/bench_detect.py [--slices N] [--quick]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from scipy import ndimage

from ctbot.fiducial import builtin_design
from ctbot.imaging.detect import detect_spots
from ctbot.imaging.simulate import simulate_slice


def baseline_detect(pixels: np.ndarray, threshold: float = 2000.0) -> np.ndarray:
    """The plain method: label the thresholded image, centre of mass of each component."""
    mask = pixels > threshold
    lab, n = ndimage.label(mask, structure=np.ones((3, 3)))
    if n == 0:
        return np.zeros((0, 2))
    return np.array(ndimage.center_of_mass(mask, lab, range(1, n + 1)))


def match_truth(found: np.ndarray, truth: np.ndarray, tol_px: float = 2.0) -> np.ndarray:
    """Error vectors of the detected spots nearest each truth spot (NaN when missed)."""
    out = np.full(truth.shape, np.nan)
    if len(found) == 0:
        return out
    d = np.linalg.norm(truth[:, None] - found[None], axis=-1)
    j = d.argmin(axis=1)
    ok = d[np.arange(len(truth)), j] < tol_px
    out[ok] = found[j[ok]] - truth[ok]
    return out


def time_per_call(fn, repeat: int = 5, number: int = 20) -> float:
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(number):
            fn()
        best = min(best, (time.perf_counter() - t0) / number)
    return best * 1e3


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--slices", type=int, default=60)
    ap.add_argument("--quick", action="store_true", help="fewer slices (CI smoke run)")
    a = ap.parse_args(argv)
    n = 8 if a.quick else a.slices
    design = builtin_design()
    errs = {"weighted": [], "fit": [], "binary": [], "baseline": []}
    missed = {k: 0 for k in errs}
    n_spots = 0
    slices = []
    for seed in range(n):
        ct, truth = simulate_slice(design, seed=seed, noise_hu=15.0, slice_thickness=1.0, n_blobs=2)
        slices.append(ct)
        full = [i for i, s in enumerate(truth.spots) if not s.get("partial")]
        tr = truth.spots_rc[full]
        n_spots += len(tr)
        for m in ("weighted", "fit", "binary"):
            if m == "fit" and seed >= max(4, n // 3):
                continue  # the fit is slow; a third of the slices is plenty
            e = match_truth(detect_spots(ct, design, method=m).rc_img, tr)
            missed[m] += int(np.isnan(e[:, 0]).sum())
            errs[m].append(e[~np.isnan(e[:, 0])])
        e = match_truth(baseline_detect(ct.pixels), tr)
        missed["baseline"] += int(np.isnan(e[:, 0]).sum())
        errs["baseline"].append(e[~np.isnan(e[:, 0])])

    print(f"# Spot detection, paper setting: {n} slices 512x512, 0.5 mm px, 1 mm slab, 15 HU noise, "
          f"six 1 mm rods + 2 blobs; {n_spots} true spots")
    print(f"{'estimator':<36} {'RMS err px':>10} {'max px':>8} {'missed':>7}")
    labels = {
        "weighted": "ctbot weighted (clip-level) centroid",
        "fit": f"Gaussian fit, first {min(n, max(4, n // 3))} slices only",
        "binary": "binary threshold centroid (paper)",
        "baseline": "ndimage.label + center_of_mass",
    }
    for m, lab in labels.items():
        e = np.concatenate(errs[m]) if errs[m] else np.zeros((0, 2))
        rms = float(np.sqrt(np.mean(np.sum(e**2, axis=1)))) if len(e) else float("nan")
        mx = float(np.max(np.linalg.norm(e, axis=1))) if len(e) else float("nan")
        print(f"{lab:<36} {rms:>10.4f} {mx:>8.3f} {missed[m]:>7d}")

    ct = slices[0]
    t_ctbot = np.median([time_per_call(lambda s=s: detect_spots(s, design)) for s in slices[:5]])
    t_bin = np.median([time_per_call(lambda s=s: detect_spots(s, design, method="binary")) for s in slices[:5]])
    t_base = np.median([time_per_call(lambda s=s: baseline_detect(s.pixels)) for s in slices[:5]])
    print("\n# Speed per 512x512 slice, one core (median over 5 slices, best of 5x20 calls)")
    print(f"{'ctbot detect_spots (weighted)':<36} {t_ctbot:>8.3f} ms")
    print(f"{'ctbot detect_spots (binary)':<36} {t_bin:>8.3f} ms")
    print(f"{'baseline ndimage label+com':<36} {t_base:>8.3f} ms")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
