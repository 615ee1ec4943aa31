"""Fiducial design study (issue 11, item 7): why ``ctbot-cube`` is inaccurate far away, and its replacement.

    .venv/bin/python benchmarks/design_study.py              # why + search + table (~2 min on 2 cores)
    .venv/bin/python benchmarks/design_study.py --simulate   # ... + 40 fast-simulator slices per design (~1 min)
    .venv/bin/python benchmarks/design_study.py --write      # ... and (re)write ctbot-facecube.json

Every accuracy figure is the Cramér–Rao bound (CRB) of single-slice registration: the
inverse Fisher information of the pose from the rods' spot centroids (the model of
``ctbot.registration.refine``, vectorised here over many slices and checked against
``refine.crb`` + ``predicted_tre`` at start-up), mapped to the RMS 3-D error of a target
80 mm from the block centre, worst of ±x, ±y, ±z ("TRE80"), for isotropic centroid noise
σ = 0.03 mm (0.06 px of 0.5 mm). The numbers scale with σ; the ranking does not. A
calibrated noise model (centroid bias near streaks, anisotropy) may change them.

Slices: a plane through the block's centre line at height h (fid z), its normal tilted
by t from the block's z axis towards azimuth a (as ``design_check.sample_slices``).

**Criterion.** Minimise the worst CRB TRE80 over h = 6..34 mm and t = 0..20 deg (every
azimuth), counting only *full* spots (the whole rod cylinder crosses a 1 mm slab, the
simulator's "full"), subject to

- the block, body and mounting of ``ctbot-cube`` (30 x 30 x 40 mm, same ``base_T_fid``);
  six 1 mm steel rods from the bottom face (z = 0) to the top face (z = 40), every rod
  axis at least 1.5 mm inside every side face (x, y in [1.5, 28.5]);
- at least 5 full spots (the registration gate's minimum) in every objective slice;
  a rod near a side face ends outside a slab that is both low (h < 10) and tilted
  towards that face by ~20 deg, so 6 everywhere would force the compact layout back;
- at least 5 rods cut at 30 deg of tilt about the block's x axis (the gantry's tilt
  axis for the mounted block; ``ctbot design check`` samples 30 deg, and 4-spot slices
  admit rival interpretations there);
- at every height 4..36 mm and tilt 0..20 deg: the cut spots at least 8 mm apart (beam
  hardening streaks between close metal) and none within 2 mm of the line through two
  others;
- no two rods within 10 deg of parallel; every rod at most T_max from the z axis, T_max
  the largest tilt with ``rod_peak_fraction(1.0, 3.0, T_max + 20, 0.5) >= 0.3`` (32.3 deg:
  the spots of a 3 mm slab tilted 20 deg stay bright and compact);
- no rotation/reflection symmetry and ``ctbot design check`` PASS, unambiguous (checked
  on the rounded result; the best start that passes is taken).

Search: seeded starts (rough irregular hyperboloids), each minimised with L-BFGS-B
(forward-difference gradients, all 25 designs of a gradient in one vectorised batch) on
a soft maximum of the TRE plus squared constraint violations in every slice, the penalty
weight raised 3 -> 30 -> 300, on coarse slice grids with small safety margins; end points
rounded to 0.5 mm (a machinable drawing); everything re-verified on fine grids (heights
every 1 mm, tilts every 5 deg, azimuths every 15 deg). Of 16 starts of seed 5, start 1
gave the best feasible design (worst 0.577 mm, next 0.590 mm, which fails the design check
at 1.4 sigma); the default 4 starts include it.
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):  # 6x6 algebra: threads only contend
    os.environ.setdefault(_v, "1")

import argparse
import functools
import json
import math
import sys
import time
import warnings
from pathlib import Path

import numpy as np

from ctbot.fiducial import builtin_design, design_from_dict
from ctbot.imaging.detect import rod_peak_fraction
from ctbot.registration.design_check import check_design, tilted_plane
from ctbot.registration.refine import crb as refine_crb
from ctbot.registration.refine import predicted_tre
from ctbot.study import crb
from ctbot.study.crb import crossings, cut_slack, evaluate, rod_angles, spot_geometry
from ctbot.study.optimize import max_rod_tilt_deg  # largest rod tilt a 3 mm slab tilted 20 deg more still shows
from ctbot.transforms import invert

ROOT = Path(__file__).resolve().parents[1]
OUT_JSON = ROOT / "src" / "ctbot" / "fiducial" / "builtin" / "ctbot-facecube.json"

SIGMA_MM = 0.03  # isotropic centroid noise of the study
TARGET_MM = 80.0
BODY = np.array([30.0, 30.0, 40.0])
CENTRE = BODY / 2
ROD_D = 1.0
FACE_CLEARANCE_MM = 1.5  # rod axis to every side face (1 mm of plastic over a 1 mm rod)
LO_XY, HI_XY = FACE_CLEARANCE_MM, BODY[0] - FACE_CLEARANCE_MM  # 1.5 .. 28.5
SLAB_MM = 1.0  # a spot is 'full' when the whole cylinder crosses a slab this thick
MIN_FULL = 5  # full spots required in every objective slice (the registration gate's minimum)
CHECK_TILT = 30.0  # ``ctbot design check`` also samples 30 deg of tilt, where 4 spots admit rival poses:
CHECK_AZIMUTHS = (90.0, 270.0)  # MIN_FULL rods cut there, tilted about the block x axis (the gantry axis)
MIN_SPOT_MM = 8.0
MIN_COLLINEAR_MM = 2.0
MIN_ROD_ANGLE_DEG = 10.0
OBJ_HEIGHTS = (6.0, 34.0)
GEO_HEIGHTS = (4.0, 36.0)
MAX_SLICE_TILT = 20.0
CHECK_ALL = False  # run the design check on every feasible start, not only until one passes


# --------------------------------------------------------------------------- slices and the bound (ctbot.study.crb)

Grid = functools.partial(crb.Grid, centre=CENTRE, target_mm=TARGET_MM)  # the block's centre, 80 mm targets
_IU, _TRI_SIDES = crb.pair_tables(6)



# --------------------------------------------------------------------------- designs

def old_design():
    return builtin_design("ctbot-cube")


def plain_facecube():
    """A conventional face-rod cube: an X of two diagonals on each of the faces x = 2, y = 2, x = 28."""
    S = [[2, 4, 0], [2, 26, 0], [4, 2, 0], [26, 2, 0], [28, 4, 0], [28, 26, 0]]
    E = [[2, 26, 40], [2, 4, 40], [26, 2, 40], [4, 2, 40], [28, 26, 40], [28, 4, 40]]
    return make_design("plain-facecube", np.array(S, float), np.array(E, float))


def make_design(name, S, E, description=None):
    ref = old_design().to_dict()
    data = {"name": name}
    if description:
        data["description"] = description
    data["rods"] = [{"id": rid, "start": [float(v) for v in s], "end": [float(v) for v in e], "diameter": ROD_D}
                    for rid, s, e in zip("abcdef", S, E)]
    data["body"] = {"origin": [0, 0, 0], "size": [30, 30, 40]}
    data["base_T_fid"] = ref["base_T_fid"]
    return design_from_dict(data, source=name)


def x_to_rods(x):
    """End points (x_b, y_b, x_t, y_t per rod) -> starts on z = 0 and ends on z = 40, ((B,) 6, 3)."""
    x = np.asarray(x, float)
    x = x.reshape(x.shape[:-1] + (6, 4))
    z = np.zeros(x.shape[:-1])
    S = np.stack([x[..., 0], x[..., 1], z], -1)
    E = np.stack([x[..., 2], x[..., 3], z + BODY[2]], -1)
    return S, E


# --------------------------------------------------------------------------- the criterion

def figures(S, E, obj: Grid, geo: Grid, steep: Grid):
    """The criterion's figures of designs S, E ((B,) 6, 3): dict of arrays (B,), or floats for one.

    worst / median: CRB TRE80 over the objective slices (full spots only); full_min: fewest full
    spots there; cover: the MIN_FULL-th best full-spot slack, worst slice (mm along the rod, < 0:
    fewer than MIN_FULL full spots somewhere); dmin / cmin: nearest spots and smallest
    collinearity margin over the geometry slices (every cut spot); amin / tmax: rod angles.
    """
    one = np.ndim(S) == 2
    S, E = np.asarray(S, float).reshape(-1, 6, 3), np.asarray(E, float).reshape(-1, 6, 3)
    r = evaluate(S, E, obj)
    q, inside, _, _ = crossings(S, E, geo)
    dmin, cmin = spot_geometry(q, inside)
    amin, tmax = rod_angles(S, E)
    out = dict(worst=r["tre"].max(-1), median=np.median(r["tre"], -1), full_min=r["ncut"].min(-1),
               full6=(r["ncut"] == 6).mean(-1), cover=np.sort(r["slack"], -1)[..., -MIN_FULL].min(-1),
               steep=np.sort(cut_slack(S, E, steep), -1)[..., -MIN_FULL].min(-1),
               dmin=dmin.min(-1), cmin=cmin.min(-1), amin=amin, tmax=tmax)
    return {k: float(v[0]) for k, v in out.items()} if one else out


def feasible(t, tmax):
    return (t["dmin"] >= MIN_SPOT_MM and t["cmin"] >= MIN_COLLINEAR_MM and t["amin"] >= MIN_ROD_ANGLE_DEG
            and t["tmax"] <= tmax and t["cover"] >= 0 and t["steep"] >= 0)


class Penalised:
    """The optimiser's function: a soft maximum of the TRE over the objective slices plus
    weighted squared violations of every constraint in every slice (with safety margins, so that
    the optimum stays feasible between grid points and after rounding)."""

    def __init__(self, obj: Grid, geo: Grid, steep: Grid, tmax: float, weight: float, tau: float = 0.02,
                 margins=(0.3, 0.2, 0.3, 0.5, 0.3)):
        self.obj, self.geo, self.steep, self.tmax, self.w, self.tau = obj, geo, steep, tmax, weight, tau
        self.m_spot, self.m_col, self.m_ang, self.m_tilt, self.m_cover = margins

    def batch(self, X):
        """Values for designs X (B, 24)."""
        S, E = x_to_rods(X)
        r = evaluate(S, E, self.obj)
        tre = np.minimum(r["tre"], 20.0)
        top = tre.max(-1, keepdims=True)
        soft = top[:, 0] + self.tau * np.log(np.exp((tre - top) / self.tau).sum(-1))
        q, inside, _, _ = crossings(S, E, self.geo)
        dx = q[..., _IU[0], 0] - q[..., _IU[1], 0]
        dy = q[..., _IU[0], 1] - q[..., _IU[1], 1]
        dist = np.sqrt(dx * dx + dy * dy)
        both = inside[..., _IU[0]] & inside[..., _IU[1]]
        p_spot = (np.where(both, np.maximum(0, MIN_SPOT_MM + self.m_spot - dist), 0) ** 2).sum((-1, -2))
        s = _TRI_SIDES
        area2 = np.abs(dx[..., s[:, 0]] * dy[..., s[:, 1]] - dy[..., s[:, 0]] * dx[..., s[:, 1]])
        longest = np.maximum(np.maximum(dist[..., s[:, 0]], dist[..., s[:, 1]]), dist[..., s[:, 2]])
        col = area2 / np.maximum(longest, 1e-9)
        allin = both[..., s[:, 0]] & both[..., s[:, 2]]
        p_col = 4 * (np.where(allin, np.maximum(0, MIN_COLLINEAR_MM + self.m_col - col), 0) ** 2).sum((-1, -2))
        V = E - S
        Y = V / np.linalg.norm(V, axis=-1, keepdims=True)
        cosang = np.abs(np.matmul(Y, np.swapaxes(Y, -1, -2)))[..., _IU[0], _IU[1]]
        ang = np.degrees(np.arccos(np.clip(cosang, 0, 1)))
        p_ang = (np.maximum(0, MIN_ROD_ANGLE_DEG + self.m_ang - ang) ** 2).sum(-1) / 4
        tilt = np.degrees(np.arccos(np.abs(Y[..., 2])))
        p_tilt = (np.maximum(0, tilt - (self.tmax - self.m_tilt)) ** 2).sum(-1) / 4
        cover = np.sort(r["slack"], -1)[..., -MIN_FULL]
        p_cover = 4 * (np.maximum(0, self.m_cover - cover) ** 2).sum(-1)
        steep = np.sort(cut_slack(S, E, self.steep), -1)[..., -MIN_FULL]
        p_steep = 4 * (np.maximum(0, self.m_cover - steep) ** 2).sum(-1)
        return soft + self.w * (p_spot + p_col + p_ang + p_tilt + p_cover + p_steep)

    def value_and_grad(self, x, h=1e-3):
        """Value and forward-difference gradient, all 25 designs in one batch."""
        v = self.batch(np.vstack([x, x + h * np.eye(24)]))
        return v[0], (v[1:] - v[0]) / h


def coarse_grids():
    obj = Grid(np.arange(OBJ_HEIGHTS[0], OBJ_HEIGHTS[1] + 0.1, 4.0), (0.0, 10.0, 20.0), np.arange(0, 360, 30.0))
    geo = Grid(np.arange(GEO_HEIGHTS[0], GEO_HEIGHTS[1] + 0.1, 2.0), (0.0, 10.0, 20.0), np.arange(0, 360, 30.0))
    steep = Grid(np.arange(OBJ_HEIGHTS[0], OBJ_HEIGHTS[1] + 0.1, 7.0), (CHECK_TILT,), CHECK_AZIMUTHS)
    return obj, geo, steep


def fine_grids():
    azi = np.arange(0, 360, 15.0)
    tilts = np.arange(0, MAX_SLICE_TILT + 0.1, 5.0)
    obj = Grid(np.arange(OBJ_HEIGHTS[0], OBJ_HEIGHTS[1] + 0.1, 1.0), tilts, azi)
    geo = Grid(np.arange(GEO_HEIGHTS[0], GEO_HEIGHTS[1] + 0.1, 1.0), tilts, azi)
    steep = Grid(np.arange(OBJ_HEIGHTS[0], OBJ_HEIGHTS[1] + 0.1, 1.0), (CHECK_TILT,), CHECK_AZIMUTHS)
    return obj, geo, steep


def start_points(seed: int, n: int) -> np.ndarray:
    """Seeded starts: six rods round the axis (60 deg apart +- noise), end radii 10-14 mm, one twist
    sense, twists 70-130 deg +- noise (a rough, irregular hyperboloid; the optimiser takes it from there)."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        phi = rng.uniform(0, 2 * np.pi) + np.arange(6) * np.pi / 3 + rng.normal(0, 0.15, 6)
        tw = rng.uniform(np.radians(70), np.radians(130)) * rng.choice([-1, 1]) + rng.normal(0, 0.15, 6)
        rb, rt = rng.uniform(10, 14, 6), rng.uniform(10, 14, 6)
        b = CENTRE[:2] + np.column_stack([rb * np.cos(phi), rb * np.sin(phi)])
        t = CENTRE[:2] + np.column_stack([rt * np.cos(phi + tw), rt * np.sin(phi + tw)])
        out.append(np.clip(np.column_stack([b, t]), LO_XY, HI_XY).ravel())
    return np.array(out)


def optimise(x0, tmax, weights=(3.0, 30.0, 300.0), maxiter=120):
    """Penalty continuation: L-BFGS-B on the coarse grids, the weight raised 10x each round."""
    from scipy.optimize import minimize

    grids = coarse_grids()
    x = np.asarray(x0, float)
    for w in weights:
        f = Penalised(*grids, tmax, w)
        x = minimize(f.value_and_grad, x, jac=True, method="L-BFGS-B", bounds=[(LO_XY, HI_XY)] * 24,
                     options=dict(maxiter=maxiter)).x
    return x


def _optimise_start(args):
    x0, tmax = args
    return optimise(x0, tmax)


def search(seed: int, n_starts: int, tmax: float, workers: int, log=print):
    """Optimise every start; round the results to 0.5 mm; verify on the fine grids; run
    ``check_design`` on the feasible ones, best first; return the best that passes it."""
    from concurrent.futures import ProcessPoolExecutor

    starts = start_points(seed, n_starts)
    t0 = time.perf_counter()
    if workers > 1:
        with ProcessPoolExecutor(workers) as ex:
            xs = list(ex.map(_optimise_start, [(x, tmax) for x in starts]))
    else:
        xs = [optimise(x, tmax) for x in starts]
    log(f"  {n_starts} starts optimised in {time.perf_counter() - t0:.0f} s ({workers} processes)")
    fine = fine_grids()
    cands = []
    for i, x in enumerate(xs):
        xr = np.clip(np.round(x * 2) / 2, LO_XY, HI_XY)
        t = figures(*x_to_rods(xr), *fine)
        cands.append((i, xr, t))
    cands.sort(key=lambda c: (not feasible(c[2], tmax), c[2]["worst"]))
    log(f"  {'start':>5}{'worst':>7}{'median':>7}{'spot':>6}{'colin':>6}{'angle':>6}{'tilt':>6}{'cover':>6}  check")
    best = None
    for i, xr, t in cands:
        verdict = "-"
        if feasible(t, tmax) and (best is None or CHECK_ALL):
            rep = check_design(make_design(f"start{i}", *x_to_rods(xr)))
            ok = rep.passed and rep.symmetries == 0
            verdict = f"{'PASS' if ok else 'FAIL'} (margin {rep.margin_mm / rep.sigma_mm:.1f} sigma)"
            if ok and best is None:
                best = (i, xr, t)
        elif not feasible(t, tmax):
            verdict = "infeasible"
        log(f"  {i:>5}{t['worst']:>7.3f}{t['median']:>7.3f}{t['dmin']:>6.1f}{t['cmin']:>6.2f}{t['amin']:>6.1f}"
            f"{t['tmax']:>6.1f}{t['cover']:>6.2f}  {verdict}")
    if best is None:
        raise SystemExit("no start gave a feasible design that passes the design check: use more starts")
    return best


# --------------------------------------------------------------------------- report

def check_against_refine(design):
    """The vectorised bound equals ``refine.crb`` + ``predicted_tre`` (a few slices)."""
    g = Grid((8.0, 20.0, 31.0), (0.0, 20.0), (0.0, 135.0))
    r = evaluate(design.starts, design.ends, g)
    X = design.centre() + TARGET_MM * np.vstack([np.eye(3), -np.eye(3)])
    for k in range(len(g)):
        S = invert(g.F[k])
        ref = float(predicted_tre(refine_crb(design, S, SIGMA_MM), S, X).max())
        assert abs(ref - r["tre"][k]) < 1e-6 * ref, (ref, r["tre"][k])


def _conditional_tre(C, grid, known):
    """Worst TRE80 when the pose parameters ``known`` (indices into xi) are known exactly."""
    F = np.linalg.inv(C)
    u = [i for i in range(6) if i not in known]
    Cu = np.zeros((6, 6))
    Cu[np.ix_(u, u)] = np.linalg.inv(F[np.ix_(u, u)])
    Jp = grid.Jp[0]
    return float(np.sqrt(np.einsum("pai,ij,paj->p", Jp, Cu, Jp)).max())


def why(designs, title="\n== 1. Why =="):
    heights = np.arange(4.0, 36.1, 2.0)
    azi = np.arange(0, 360, 15.0)
    print(title)
    print(f"  CRB TRE80 (mm RMS, worst of +-x, +-y, +-z and of 24 tilt directions; sigma {SIGMA_MM} mm); "
          "* = fewer than six full spots in some direction, - = fewer than three")
    print("  height mm      " + "".join(f"{h:>6.0f}" for h in heights))
    for d in designs:
        for tilt in (0.0, 10.0, 20.0):
            g = Grid(heights, (tilt,), azi)
            r = evaluate(d.starts, d.ends, g)
            n = len(g) // len(heights)
            tre = r["tre"].reshape(len(heights), n).max(1)
            nfull = r["ncut"].reshape(len(heights), n).min(1)
            cells = "".join(f"{v:>6.2f}" if c == 6 else f"{v:>5.2f}*" if np.isfinite(v) else f"{'-':>6}"
                            for v, c in zip(tre, nfull))
            print(f"  {d.name[:12]:<12} t{tilt:>2.0f} {cells}")
    print("\n  Nearest-neighbour spot distance, mm (min over 24 tilt directions) -- the streak part:")
    print("  height mm      " + "".join(f"{h:>6.0f}" for h in heights))
    for d in designs:
        for tilt in (0.0, 20.0):
            g = Grid(heights, (tilt,), azi)
            q, inside, _, _ = crossings(d.starts, d.ends, g)
            dmin, _ = spot_geometry(q[0], inside[0])
            n = len(g) // len(heights)
            print(f"  {d.name[:12]:<12} t{tilt:>2.0f} " + "".join(f"{v:>6.1f}" for v in dmin.reshape(len(heights), n).min(1)))
    print("\n  Leverage, axial slices (slice frame on the block axis: wx, wy tilt the slice, wz turns it about its"
          " normal, vz is the height):")
    print(f"  {'design':<16}{'h':>4}{'rms r':>7}{'tan':>6}{'sd wx':>7}{'sd wy':>7}{'sd wz':>7}{'sd vz':>7}"
          f"{'corr':>7}{'TRE80':>7}{'wx,wy':>7}{'wz,vz':>7}")
    print(f"  {'':<16}{'mm':>4}{'mm':>7}{'tilt':>6}{'deg':>7}{'deg':>7}{'deg':>7}{'um':>7}{'wz,vz':>7}{'mm':>7}"
          f"{'known':>7}{'known':>7}")
    for d in designs:
        for h in (6.0, 20.0, 34.0):
            g = Grid((h,), (0.0,), (0.0,))
            r = evaluate(d.starts, d.ends, g, with_cov=True)
            C = r["cov"][0]
            sd = np.sqrt(np.diag(C))
            rr = np.sqrt(np.mean(np.sum(r["spots"][0] ** 2, axis=-1)))
            tn = np.mean(np.tan(np.arccos(np.abs(d.directions[:, 2]))))
            print(f"  {d.name[:16]:<16}{h:>4.0f}{rr:>7.1f}{tn:>6.2f}{math.degrees(sd[0]):>7.3f}"
                  f"{math.degrees(sd[1]):>7.3f}{math.degrees(sd[2]):>7.3f}{sd[5] * 1e3:>7.0f}"
                  f"{C[2, 5] / (sd[2] * sd[5]):>7.3f}{r['tre'][0]:>7.2f}{_conditional_tre(C, g, (0, 1)):>7.2f}"
                  f"{_conditional_tre(C, g, (2, 5)):>7.2f}")
    print("  (rms r: spots' distance from the block axis; tan tilt: mean tan of the rods' tilt; the last two"
          " columns: TRE80 if the slice tilt, or the turn about the normal and the height, were known)")


def summary_row(d, fine, tmax):
    t = figures(d.starts, d.ends, *fine)
    tilts = [math.degrees(math.acos(abs(float(y[2])))) for y in d.directions]
    t["peak"] = min(rod_peak_fraction(ROD_D, 3.0, tl + MAX_SLICE_TILT, 0.5) for tl in tilts)
    with warnings.catch_warnings(), np.errstate(all="ignore"):  # the plain cube's degenerate 4-sets
        warnings.simplefilter("ignore", RuntimeWarning)
        rep = check_design(d)
    unamb = rep.symmetries == 0 and rep.margin_mm >= rep.margin_sigma * rep.sigma_mm
    t.update(design=d.name, feasible=feasible(t, tmax), reasons=rep.reasons, margin_sigma=rep.margin_mm / rep.sigma_mm,
             check=f"{'PASS' if rep.passed else 'FAIL'}, {'unambiguous' if unamb else 'AMBIGUOUS'}")
    return t


def print_table(rows):
    print(f"\n== 3. Designs: CRB at sigma = {SIGMA_MM} mm, TRE80 over h 6-34 mm x tilt 0-20 deg (full spots), "
          "geometry over h 4-36 mm x tilt 0-20 deg (every cut spot); heights every 1 mm, tilts every 5 deg, "
          "azimuths every 15 deg ==")
    print(f"  {'design':<16}{'worst':>7}{'median':>7}{'spot':>6}{'colin':>6}{'rod':>6}{'max':>6}{'peak':>6}"
          f"{'full':>6}{'six':>6}  {'design check':<22}{'margin':>7}")
    print(f"  {'':<16}{'TRE80':>7}{'TRE80':>7}{'min':>6}{'min':>6}{'angle':>6}{'tilt':>6}{'frac':>6}"
          f"{'min':>6}{'full':>6}  {'':<22}{'sigma':>7}")
    print(f"  {'':<16}{'mm':>7}{'mm':>7}{'mm':>6}{'mm':>6}{'deg':>6}{'deg':>6}{'':>6}{'':>6}{'%':>6}")
    for r in rows:
        print(f"  {r['design']:<16}{r['worst']:>7.3f}{r['median']:>7.3f}{r['dmin']:>6.1f}{r['cmin']:>6.2f}"
              f"{r['amin']:>6.1f}{r['tmax']:>6.1f}{r['peak']:>6.2f}{r['full_min']:>6.0f}{100 * r['full6']:>6.1f}"
              f"  {r['check']:<22}{r['margin_sigma']:>7.1f}")
    print("  spot min: nearest two spots; colin min: smallest distance of a spot from the line through two others;\n"
          "  peak frac: rod_peak_fraction(1 mm, 3 mm slab, tilt + 20 deg, 0.5 mm) of the most tilted rod;\n"
          "  full min / six full: fewest full spots (1 mm slab) in a slice of the envelope / share of slices with six;\n"
          "  margin: the design check's ambiguity margin in centroid sigmas (its default 0.025 mm; >= 5 needed)")
    for r in rows:
        for reason in r["reasons"]:
            print(f"  {r['design']}: {reason[:160]}")


def description(t, tmax):
    return (
        "30 x 30 x 40 mm plastic block (the body and mounting of ctbot-cube), six 1 mm steel rods from the bottom "
        "face to the top face that run close to the side faces (axes >= 1.5 mm inside them), tilted "
        f"{t['tilt_lo']:.0f}-{t['tmax']:.0f} deg to the block's z axis, all turning the same way round it like a "
        "square pinwheel. Chosen by benchmarks/design_study.py: the end points that minimise the worst Cramer-Rao "
        "error (RMS) of a target 80 mm from the block centre (worst of +-x, +-y, +-z) over slice heights 6-34 mm "
        f"and tilts 0-20 deg at 0.03 mm isotropic centroid noise ({t['worst']:.2f} mm; ctbot-cube "
        f"{t['ref_worst']:.2f} mm), subject to: at least 5 full spots (1 mm slab) in every such slice, 6 at tilts "
        "up to 10 deg, and at least 5 rods cut at 30 deg of tilt about the block's x axis (the gantry axis); at "
        f"heights 4-36 mm and tilts up to 20 deg spots >= 8 mm apart (min {t['dmin']:.1f}) and >= 2 mm off any "
        f"line through two others (min {t['cmin']:.1f}); rods >= 10 deg from parallel (min {t['amin']:.0f}); rods "
        f"<= {tmax:.1f} deg from the z axis, so a 3 mm slab tilted 20 deg keeps 30 % of a spot's peak; no "
        "rotation or reflection maps the rods onto themselves. End points on a 0.5 mm grid.")


# --------------------------------------------------------------------------- simulator check

def simulate_check(designs, n=40, seed0=7000, fid_tilt_deg=10.0, gantry_deg=20.0, log=print):
    """Render n seeded slices per design with the fast simulator, register, compare with the truth.

    256 x 256, 0.5 mm, 1 mm slab; gantry tilt uniform in +-gantry_deg (``slice_geometry``); the
    block's axis within fid_tilt_deg of the patient z axis (``random_pose``, all rods cut). The
    true error is that of the block centre +- 80 mm along fid x, y, z (six points per slice).
    The same seeds for every design: the same gantry tilts and random streams.
    """
    from ctbot.imaging.simulate import random_pose, simulate_slice, slice_geometry
    from ctbot.registration import register_slice

    shape, px = (256, 256), (0.5, 0.5)
    log(f"\n== 4. Fast simulator: {n} slices per design, 256 x 256, 0.5 mm, 1 mm slab, gantry tilt "
        f"+-{gantry_deg:.0f} deg, block axis within {fid_tilt_deg:.0f} deg of patient z ==")
    log(f"  {'design':<16}{'ok':>6}{'median':>8}{'p95':>8}{'max':>8}{'pred. TRE':>10}{'pred. 99%':>10}  statuses / reasons")
    log(f"  {'':<16}{'':>6}{'err80':>8}{'err80':>8}{'err80':>8}{'median':>10}{'median':>10}")
    out = {}
    for d in designs:
        c = d.centre()
        X = np.c_[c + TARGET_MM * np.vstack([np.eye(3), -np.eye(3)]), np.ones(6)]
        errs, oks, reasons, pred, pred99, rel = [], 0, {}, [], [], []
        for i in range(n):
            rng = np.random.default_rng(seed0 + i)
            P = slice_geometry(shape, px, gantry_tilt_deg=float(rng.uniform(-gantry_deg, gantry_deg)))
            T = random_pose(d, rng, patient_T_slice=P, shape=shape, pixel_spacing=px, slice_thickness=1.0,
                            tilt_deg_max=fid_tilt_deg)
            ct, truth = simulate_slice(d, T, seed=seed0 + i, shape=shape, pixel_spacing=px, slice_thickness=1.0,
                                       patient_T_slice=P)
            res = register_slice(ct, d)
            rel.append(math.degrees(math.acos(min(1.0, abs(float(T[:3, 2] @ P[:3, 2]))))))
            if res.status == "ok":
                oks += 1
                e = np.linalg.norm(((res.patient_T_fid - truth.patient_T_fid) @ X.T)[:3], axis=0)
                errs.extend(e.tolist())
                pred.append(res.predicted_tre_mm)
                pred99.append(res.predicted_tre99_mm)
            else:
                key = f"{res.status}: {(res.reason or '').split('.')[0][:70]}"
                reasons[key] = reasons.get(key, 0) + 1
        e = np.array(errs) if errs else np.array([np.nan])
        log(f"  {d.name:<16}{oks:>3}/{n:<2}{np.median(e):>8.3f}{np.percentile(e, 95):>8.3f}{e.max():>8.3f}"
            f"{np.median(pred) if pred else float('nan'):>10.3f}{np.median(pred99) if pred99 else float('nan'):>10.3f}"
            f"  {'; '.join(f'{v}x {k}' for k, v in reasons.items()) or 'all ok'}")
        out[d.name] = dict(ok=oks, n=n, errors=e, reasons=reasons, rel_tilt=np.array(rel))
    r = out[designs[0].name]["rel_tilt"]
    log(f"  (slice tilt relative to the block axis: median {np.median(r):.0f}, max {r.max():.0f} deg; "
        "err80: |estimated - true| position of the six points, mm, pooled over the ok slices)")
    return out



def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=5, help="seed of the start points")
    ap.add_argument("--starts", type=int, default=4, help="number of seeded starts (16 found no better design that passes the check)")
    ap.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1), help="processes for the starts")
    ap.add_argument("--simulate", action="store_true", help="also register 40 fast-simulator slices per design")
    ap.add_argument("--write", action="store_true", help=f"write the chosen design to {OUT_JSON.name}")
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    old, plain = old_design(), plain_facecube()
    check_against_refine(old)
    tmax = max_rod_tilt_deg()
    print(f"centroid noise sigma = {SIGMA_MM} mm isotropic (0.06 px of 0.5 mm); target {TARGET_MM:.0f} mm from the "
          f"block centre; max rod tilt {tmax:.1f} deg (rod_peak_fraction(1, 3, tilt + 20, 0.5) >= 0.3)")
    why([old, plain])

    print(f"\n== 2. Search: {args.starts} seeded starts (seed {args.seed}), L-BFGS-B with penalty continuation; "
          "rounded to 0.5 mm, verified on the fine grids, best feasible design that passes the design check ==")
    _, x, t = search(args.seed, args.starts, tmax, args.workers)
    S, E = x_to_rods(x)
    chosen = make_design("ctbot-facecube", S, E)
    print("  chosen rods (start on z = 0 -> end on z = 40, mm):")
    for r in chosen.rods:
        tilt = math.degrees(math.acos(abs(r.direction[2])))
        az = math.degrees(math.atan2(r.direction[1], r.direction[0]))
        print(f"    {r.id}: {r.start[:2].tolist()} -> {r.end[:2].tolist()}  tilt {tilt:4.1f} deg towards {az:6.1f} deg")
    why([chosen], title="\n  The chosen design, as in section 1:")

    fine = fine_grids()
    rows = [summary_row(d, fine, tmax) for d in (old, plain, chosen)]
    print_table(rows)
    print(f"\n  worst CRB TRE80: ctbot-cube / ctbot-facecube = {rows[0]['worst'] / rows[2]['worst']:.2f}x; "
          f"median {rows[0]['median'] / rows[2]['median']:.2f}x")

    t = dict(rows[2], ref_worst=rows[0]["worst"],
             tilt_lo=min(math.degrees(math.acos(abs(float(y[2])))) for y in chosen.directions))
    data = chosen.to_dict()
    data = {"name": data["name"], "description": description(t, tmax), **{k: v for k, v in data.items() if k != "name"}}
    data["base_T_fid_note"] = json.loads((OUT_JSON.parent / "ctbot-cube.json").read_text())["base_T_fid_note"]
    if args.write:
        OUT_JSON.write_text(format_json(data))
        print(f"\n  wrote {OUT_JSON.relative_to(ROOT)}")
    elif OUT_JSON.exists():
        cur = json.loads(OUT_JSON.read_text())
        same = all(np.allclose(c["start"], r["start"]) and np.allclose(c["end"], r["end"])
                   for c, r in zip(cur["rods"], data["rods"])) and len(cur["rods"]) == len(data["rods"])
        print(f"\n  {OUT_JSON.relative_to(ROOT)}: {'the same rods as this run' if same else 'DIFFERENT rods from this run'}")
    if args.simulate:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            simulate_check([old, chosen], fid_tilt_deg=10.0)  # slice tilt mostly within the 20 deg envelope
            simulate_check([old, chosen], fid_tilt_deg=30.0)  # random_pose's default: beyond it
    print(f"\n  total {time.perf_counter() - t_start:.0f} s")
    return 0


def format_json(data) -> str:
    """ctbot-cube.json's layout: one rod per line."""
    def num(v):
        return str(int(v)) if float(v).is_integer() else str(v)

    def vec(v):
        return "[" + ", ".join(num(x) for x in v) + "]"

    lines = ["{", f'  "name": {json.dumps(data["name"])},', f'  "description": {json.dumps(data["description"])},',
             '  "rods": [']
    def coords(v):
        return "[" + ", ".join(f"{float(x):.1f}" for x in v) + "]"

    rods = [f'    {{"id": "{r["id"]}", "start": {coords(r["start"])}, "end": {coords(r["end"])}, '
            f'"diameter": {float(r["diameter"]):.1f}}}' for r in data["rods"]]
    lines.append(",\n".join(rods))
    lines.append("  ],")
    lines.append(f'  "body": {{"origin": {vec(data["body"]["origin"])}, "size": {vec(data["body"]["size"])}}},')
    lines.append('  "base_T_fid": [' + ", ".join(vec(row) for row in data["base_T_fid"]) + "],")
    lines.append(f'  "base_T_fid_note": {json.dumps(data["base_T_fid_note"])}')
    lines.append("}")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
