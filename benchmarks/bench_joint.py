"""Joint registration: the gain of more slices and more fiducials, against truth, on both image chains.

For each case a fiducial pose is drawn (all rods cut by the central slice), slices are
rendered at table offsets ``(k - (n-1)/2) * spacing`` (fast chain: ctbot's analytic
renderer; physics chain: spectrum, polychromatic projection, Poisson noise, FBP), and

- **joint**: ``register_joint`` on the central n slices (n = 1, 3, 5, 9);
- **baseline**: the mean of the poses of those slices registered one by one (``ok`` ones;
  rotation by the chordal mean), what 3D Slicer's Z-frame module does with several slices.

Errors are the largest of the 6 target points 80 mm from the centre of the first
fiducial (±x, ±y, ±z of its frame): "TRE80". The predicted error is the joint result's
RMS prediction at those points; "inside 95 %" counts cases whose true error at every
target point lies within the 95 % radial bound of that point's covariance.

Fiducial sets: 1, 2 or 3 ``ctbot-facecube`` cubes on one base, 55 mm apart, registered
from 1 and 3 slices; TRE80 again from the first cube's centre (the same targets for every
set, so the gain is what the extra cubes add there).

Usage::

    .venv/bin/python benchmarks/bench_joint.py [--fast 30] [--physics 6] [--out docs/joint.md]
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from ctbot.fiducial import builtin_design
from ctbot.fiducial.fiducial_set import fiducial_set_from_dict
from ctbot.imaging.simulate import random_pose, simulate_slice, slice_geometry
from ctbot.registration.api import register_slice
from ctbot.registration.joint import register_joint, view_from_slice
from ctbot.registration.refine import point_covariance
from ctbot.stats import radial_quantile

SHAPE = (320, 320)
SPACING_MM = 2.0  # table increment between slices
NS = (1, 3, 5, 9)


def _targets(design) -> np.ndarray:
    return design.centre() + 80.0 * np.vstack([np.eye(3), -np.eye(3)])


def _errors(T, truth, pts) -> np.ndarray:
    a = pts @ T[:3, :3].T + T[:3, 3]
    b = pts @ truth[:3, :3].T + truth[:3, 3]
    return np.linalg.norm(a - b, axis=1)


def _mean_pose(poses) -> np.ndarray:
    """Chordal mean: the rotation nearest the mean of the rotation matrices; mean translation."""
    R = np.mean([P[:3, :3] for P in poses], axis=0)
    U, _, Vt = np.linalg.svd(R)
    out = np.eye(4)
    out[:3, :3] = U @ np.diag([1, 1, np.sign(np.linalg.det(U @ Vt))]) @ Vt
    out[:3, 3] = np.mean([P[:3, 3] for P in poses], axis=0)
    return out


def _render(chain: str, design, T, P, seed: int, shape=SHAPE):
    if chain == "fast":
        return simulate_slice(design, T, seed=seed, shape=shape, patient_T_slice=P)[0]
    from ctbot.imaging.simulate.physics import physics_slice

    return physics_slice(design, T, seed=seed, shape=shape, patient_T_slice=P)[0]


def _planes(P0, n: int) -> list[np.ndarray]:
    out = []
    for k in range(n):
        P = P0.copy()
        P[2, 3] += (k - (n - 1) / 2) * SPACING_MM
        out.append(P)
    return out


def _score(res, truth, pts_x, rows: list, base_err=None) -> None:
    row = {"ok": res.ok, "ms": res.timing_ms.get("total", np.nan)}
    if res.patient_T_fid is not None and res.pose_cov_patient is not None:
        e = _errors(res.patient_T_fid, truth, pts_x)
        C = point_covariance(res.pose_cov_patient, res.patient_T_fid, pts_x)
        pred = np.sqrt(np.trace(C, axis1=1, axis2=2))
        b95 = np.array([radial_quantile(c, 0.95) for c in C])
        row.update(err=float(e.max()), pred=float(pred.max()), inside=bool(np.all(e <= b95)))
    if base_err is not None:
        row["base"] = base_err
    rows.append(row)


def slices_study(chain: str, n_cases: int, seed0: int) -> dict[int, list]:
    d = builtin_design()
    pts = _targets(d)
    P0 = slice_geometry(SHAPE, (0.5, 0.5))
    out: dict[int, list] = {n: [] for n in NS}
    for c in range(n_cases):
        gen = np.random.default_rng(seed0 + c)
        T = random_pose(d, gen, patient_T_slice=P0, shape=SHAPE, pixel_spacing=(0.5, 0.5), slice_thickness=1.0)
        planes = _planes(P0, max(NS))
        cts = [_render(chain, d, T, P, seed0 * 1000 + c * 16 + k) for k, P in enumerate(planes)]
        singles = [register_slice(ct, d) for ct in cts]
        views = [view_from_slice(ct, d, name=f"s{k}")[0] for k, ct in enumerate(cts)]
        mid = max(NS) // 2
        for n in NS:
            sel = list(range(mid - n // 2, mid + n // 2 + 1))
            ok = [singles[k].patient_T_fid for k in sel if singles[k].ok]
            base = float(_errors(_mean_pose(ok), T, pts).max()) if ok else None
            _score(register_joint([views[k] for k in sel], d), T, pts, out[n], base)
        print(f"  {chain} case {c + 1}/{n_cases}", file=sys.stderr, flush=True)
    return out


def _set(n_cubes: int):
    m = [np.eye(4), np.eye(4), np.eye(4)]
    m[1][:3, 3] = [55.0, 0.0, 0.0]
    m[2][:3, 3] = [0.0, 55.0, 0.0]
    return fiducial_set_from_dict({"name": f"{n_cubes}-cubes", "fiducials": [
        {"design": "ctbot-facecube", "base_T_fid": m[j].tolist()} for j in range(n_cubes)]})


def cubes_study(chain: str, n_cases: int, seed0: int, n_slices: int) -> dict[int, list]:
    d = builtin_design()
    pts = _targets(d)  # the first cube's targets: base frame = its frame
    shape = (400, 400)
    P0 = slice_geometry(shape, (0.5, 0.5))
    out: dict[int, list] = {k: [] for k in (1, 2, 3)}
    for c in range(n_cases):
        gen = np.random.default_rng(seed0 + c)
        T = random_pose(d, gen, patient_T_slice=P0, shape=(200, 200), pixel_spacing=(0.5, 0.5), slice_thickness=1.0)
        # the set's centre near the image centre: shift the base so the three cubes fit
        T[:3, 3] -= T[:3, :3] @ np.array([27.5, 27.5, 0.0])
        planes = _planes(P0, n_slices)
        for k in (1, 2, 3):
            fs = _set(k)
            # the same pose, slices and noise seeds for every set; the image holds the set's cubes
            cts = [_render(chain, fs.union, T, P, seed0 * 1000 + c * 16 + i, shape) for i, P in enumerate(planes)]
            views = [view_from_slice(ct, fs, name=f"s{i}")[0] for i, ct in enumerate(cts)]
            _score(register_joint(views, fs), T, pts, out[k])
        print(f"  {chain} cubes case {c + 1}/{n_cases}", file=sys.stderr, flush=True)
    return out


def _row(label: str, rows: list) -> str:
    ok = [r for r in rows if r["ok"]]
    got = [r for r in rows if "err" in r]
    med = lambda k, rr: float(np.median([r[k] for r in rr])) if rr else float("nan")  # noqa: E731
    base = [r["base"] for r in rows if r.get("base") is not None]
    cover = 100.0 * np.mean([r["inside"] for r in got]) if got else float("nan")
    ratio = float(np.sqrt(np.mean([r["err"] ** 2 for r in got]) / np.mean([r["pred"] ** 2 for r in got]))) if got else np.nan
    return (f"| {label} | {len(rows)} | {100.0 * len(ok) / len(rows):.0f} % | {med('err', got):.3f} | "
            f"{med('pred', got):.3f} | {ratio:.2f} | {cover:.0f} % | "
            f"{f'{np.median(base):.3f}' if base else '—'} | {med('ms', rows):.0f} |")


HEADER = ("| setting | cases | ok | TRE80 median, mm | predicted (RMS) median, mm | RMS true / predicted | "
          "inside 95 % bound | baseline: mean of per-slice poses, TRE80 median | ms per registration |\n"
          "|---|---|---|---|---|---|---|---|---|")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--fast", type=int, default=30, help="cases on the fast chain")
    ap.add_argument("--physics", type=int, default=6, help="cases on the physics chain (about 1 s per slice)")
    ap.add_argument("--cubes", type=int, default=12, help="cases of the 1/2/3-cube study per chain (fast)")
    ap.add_argument("--out", default=None, help="also write the tables (Markdown) here")
    a = ap.parse_args(argv)
    t0 = time.perf_counter()
    lines = ["## More slices (ctbot-facecube, 0.5 mm pixels, 1 mm slab, slices 2 mm apart)", "", HEADER]
    for chain, n in (("fast", a.fast), ("physics", a.physics)):
        if n <= 0:
            continue
        res = slices_study(chain, n, 100 if chain == "fast" else 200)
        for k in NS:
            lines.append(_row(f"{chain}, {k} slice{'s' if k > 1 else ''}", res[k]))
    lines += ["", "## More fiducials (1-3 ctbot-facecube on one base, 55 mm apart; TRE80 from the first cube)", "",
              HEADER]
    for chain, n, ns in (("fast", a.cubes, 1), ("fast", a.cubes, 3), ("physics", min(a.cubes, a.physics), 1)):
        if n <= 0:
            continue
        res = cubes_study(chain, n, 300 + ns, ns)
        for k in (1, 2, 3):
            lines.append(_row(f"{chain}, {ns} slice{'s' if ns > 1 else ''}, {k} cube{'s' if k > 1 else ''}", res[k]))
    lines += ["", f"(run in {time.perf_counter() - t0:.0f} s; `benchmarks/bench_joint.py --fast {a.fast} "
                  f"--physics {a.physics} --cubes {a.cubes}`)"]
    text = "\n".join(lines)
    print(text)
    if a.out:
        with open(a.out, "w") as f:
            f.write("# Joint registration: measured gain\n\n" + __doc__.split("Usage::")[0].strip() + "\n\n" + text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
