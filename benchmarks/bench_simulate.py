"""Simulator speed: one 512 x 512 slice, with and without clutter, and the DICOM write.

Baseline in the same run: the floor that any simulator of a 512 x 512 slice pays (one
Gaussian noise field and one Gaussian blur of the full image), and a naive renderer that
supersamples the rods over the whole image (7 x 7 sub-pixels, 8 depths) instead of only
near them.

Run: .venv/bin/python benchmarks/bench_simulate.py [--quick]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy import ndimage

from ctbot.fiducial import builtin_design
from ctbot.transforms import invert
from ctbot.imaging.dicom_write import write_dicom
from ctbot.imaging.simulate import random_pose, simulate_slice, slice_geometry


def per_call(fn, n: int) -> float:
    fn()
    t = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t) / n * 1e3


def floor_baseline(rng) -> None:
    img = np.full((512, 512), -1000.0) + 15.0 * rng.standard_normal((512, 512))
    ndimage.gaussian_filter(img, 0.59)


def naive_rods(design, T_fid, P) -> np.ndarray:
    """Every rod's occupancy over the whole image at 7 x 7 x 8 samples per pixel (one rod at a time)."""
    S = invert(P) @ T_fid  # slice_T_fid
    off = (np.arange(7) + 0.5) / 7 - 0.5
    zs = (np.arange(8) + 0.5) / 8 - 0.5
    img = np.zeros((512, 512))
    for r in design.rods:
        a = S[:3, :3] @ r.start + S[:3, 3]
        u = S[:3, :3] @ r.direction
        for dy in off[::2]:  # already slow: a quarter of the sub-pixels in y
            y = (np.arange(512)[:, None] + dy) * 0.5 - a[1]
            for dx in off:
                x = (np.arange(512)[None, :] + dx) * 0.5 - a[0]
                for z in zs:
                    lam = x * u[0] + y * u[1] + (z - a[2]) * u[2]
                    d2 = x * x + y * y + (z - a[2]) ** 2 - lam * lam
                    img += (d2 < 0.25) & (lam >= 0) & (lam <= r.length)
    return img


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repetitions")
    a = ap.parse_args(argv)
    n = 3 if a.quick else 10
    d = builtin_design()
    rng = np.random.default_rng(0)
    T = random_pose(d, 1)
    P = slice_geometry()
    rows = [
        ("floor: noise + blur of 512x512 (baseline)", per_call(lambda: floor_baseline(rng), n)),
        ("naive: rods supersampled everywhere (baseline)", per_call(lambda: naive_rods(d, T, P), 1)),
        ("simulate_slice, paper setting (6 rods, 2 blobs)", per_call(lambda: simulate_slice(d, T, seed=1, n_blobs=2), n)),
        ("simulate_slice, 35 clutter (30 blobs, 3 needles, 2 regions)",
         per_call(lambda: simulate_slice(d, T, seed=1, n_blobs=30, n_needles=3, n_regions=2), n)),
        ("simulate_slice, no body/streaks/noise", per_call(
            lambda: simulate_slice(d, T, seed=1, body=False, streaks=False, noise_hu=0.0), n)),
        ("simulate_slice, 3 mm slab, tilt 20 deg, 0.7x0.45 mm px", per_call(
            lambda: simulate_slice(d, seed=1, slice_thickness=3.0, gantry_tilt_deg=20.0, pixel_spacing=(0.7, 0.45)), n)),
    ]
    ct, truth = simulate_slice(d, T, seed=1)
    with tempfile.TemporaryDirectory() as tmp:
        rows.append(("write_dicom + sidecar", per_call(lambda: write_dicom(ct, Path(tmp) / "s.dcm", truth=truth), n)))
    print("# ctbot simulator, one core, ms per call (mean of repeated calls; the naive baseline: one call)")
    print(f"{'what':<62} {'ms':>9}")
    for name, ms in rows:
        print(f"{name:<62} {ms:>9.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
