"""``ctbot design optimize``: search rod layouts with CMA-ES for the best worst-case accuracy.

The layout: ``N`` straight rods of one diameter from the bottom face (z = 0) of a plastic
block ``X x Y x Z`` mm to its top face (z = Z); the 4 N unknowns are each rod's (x, y) at
both faces, every rod axis at least ``face_clearance_mm`` inside every side face (the
bounds of the search). Criterion (the one ``benchmarks/design_study.py`` chose
``ctbot-facecube`` by, for any block and number of rods):

- **objective**: the worst Cramér–Rao error (RMS) of a target 80 mm from the block centre,
  worst of ±x, ±y, ±z (:mod:`ctbot.study.crb`), over slices at heights 15-85 % of Z and
  tilts 0-20 deg in every direction, counting only full spots of a 1 mm slab, at
  0.03 mm isotropic centroid noise;
- **manufacturing and imaging constraints**: rods at least ``rod_clearance_mm`` apart
  (surface to surface, anywhere along them); at heights 10-90 % of Z and tilts up to
  20 deg, the cut spots at least ``min_spot_mm`` apart (beam-hardening streaks between
  close metal) and none within ``min_collinear_mm`` of the line through two others; no two
  rods within 10 deg of parallel; every rod tilted at most ``max_tilt_deg`` (default: the
  largest tilt whose spot in a 3 mm slab tilted a further 20 deg keeps 30 % of its peak,
  :func:`max_rod_tilt_deg`); at least the registration gate's fewest rods (5 of 6 or
  more, else 4) making full spots in every objective slice and cut at 30 deg of tilt
  about the block's x axis;
- **ambiguity margin**: the ``ctbot design check`` margin (the nearest rival
  interpretation of the spots, in centroid sigmas) of the best candidates; a candidate
  must pass the check (margin >= 5 sigma, no symmetry), and the winner is the candidate
  with the smallest ``worst TRE x (1 + max(0, 10 - margin_sigma) / 10)``: below 10 sigma
  of margin, accuracy is traded for it.

The search: ``restarts`` independent CMA-ES runs (the ``cma`` package, seeded), each with
its share of the ``budget`` of objective evaluations, on a soft maximum of the TRE plus
weighted squared constraint violations (with safety margins) on coarse slice grids; the
best of each run and the best distinct points met on the way are rounded to 0.5 mm (a
machinable drawing), verified on fine grids and checked.
"""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ctbot.errors import InputError
from ctbot.study import crb

log = logging.getLogger(__name__)

__all__ = ["Constraints", "OptimizeResult", "optimize_design", "max_rod_tilt_deg", "layout_figures", "judge",
           "judge_table"]

SIGMA_MM = 0.03
TARGET_MM = 80.0
MAX_SLICE_TILT = 20.0
CHECK_TILT = 30.0
CHECK_AZIMUTHS = (90.0, 270.0)


def max_rod_tilt_deg(rod_d: float = 1.0, slab_mm: float = 3.0, slice_tilt_deg: float = MAX_SLICE_TILT,
                     pixel_mm: float = 0.5, keep: float = 0.3) -> float:
    """Largest rod tilt whose spot in a ``slab_mm`` slab tilted a further ``slice_tilt_deg``
    keeps ``keep`` of its peak (``rod_peak_fraction``), degrees, within 10-40."""
    from ctbot.imaging.detect import rod_peak_fraction

    lo, hi = 10.0, 40.0
    if rod_peak_fraction(rod_d, slab_mm, hi + slice_tilt_deg, pixel_mm) >= keep:
        return hi
    for _ in range(30):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if rod_peak_fraction(rod_d, slab_mm, mid + slice_tilt_deg, pixel_mm) >= keep else (lo, mid)
    return lo


@dataclass(frozen=True)
class Constraints:
    """The manufacturing and imaging constraints of a layout (see the module docstring)."""

    face_clearance_mm: float = 1.5
    rod_clearance_mm: float = 1.0
    min_spot_mm: float = 8.0
    min_collinear_mm: float = 2.0
    min_rod_angle_deg: float = 10.0
    max_tilt_deg: float | None = None  # None: max_rod_tilt_deg(rod diameter)
    min_full: int | None = None  # None: the gate's fewest rods (5 for >= 6 rods, else 4)


class _Problem:
    """Grids, bounds and the vectorised figures of layouts in one block."""

    def __init__(self, n_rods: int, block, rod_d: float, cons: Constraints, fine: bool = False):
        from ctbot.registration.result import QualityGate

        self.m, self.block, self.rod_d = n_rods, np.asarray(block, float), rod_d
        self.c = cons
        self.tmax = cons.max_tilt_deg if cons.max_tilt_deg is not None else max_rod_tilt_deg(rod_d)
        self.min_full = cons.min_full if cons.min_full is not None else QualityGate().rods_needed(n_rods)
        self.centre = self.block / 2
        Z = self.block[2]
        self.lo = np.tile([cons.face_clearance_mm] * 2, 2 * n_rods)
        self.hi = np.tile(self.block[:2] - cons.face_clearance_mm, 2 * n_rods)
        if np.any(self.hi <= self.lo):
            raise InputError(f"--block {self.block.tolist()}: too small for rods {cons.face_clearance_mm} mm inside "
                             "every side face")
        if fine:
            azi, tilts, dh = np.arange(0, 360, 15.0), np.arange(0, MAX_SLICE_TILT + 0.1, 5.0), 1.0
        else:
            azi, tilts, dh = np.arange(0, 360, 30.0), (0.0, 10.0, 20.0), max(Z / 10, 2.0)
        G = lambda h, t, a: crb.Grid(h, t, a, centre=self.centre, target_mm=TARGET_MM)  # noqa: E731
        self.obj = G(np.arange(0.15 * Z, 0.85 * Z + 1e-6, dh), tilts, azi)
        self.geo = G(np.arange(0.10 * Z, 0.90 * Z + 1e-6, dh / 2 if not fine else dh), tilts, azi)
        self.steep = G(np.arange(0.15 * Z, 0.85 * Z + 1e-6, dh if fine else 1.75 * dh), (CHECK_TILT,), CHECK_AZIMUTHS)
        self.zs = np.linspace(0.0, 1.0, 41)

    def rods(self, x):
        """Layouts x ((B,) 4 M) -> starts on z = 0, ends on z = Z ((B,) M, 3)."""
        x = np.asarray(x, float)
        x = x.reshape(x.shape[:-1] + (self.m, 4))
        z = np.zeros(x.shape[:-1])
        return np.stack([x[..., 0], x[..., 1], z], -1), np.stack([x[..., 2], x[..., 3], z + self.block[2]], -1)

    def rod_gap(self, S, E):
        """Smallest surface-to-surface distance between two rods, mm, (B,): 41 points along each."""
        P = S[..., None, :] + self.zs[:, None] * (E - S)[..., None, :]  # (B, M, 41, 3)
        iu = np.triu_indices(self.m, 1)
        D = np.linalg.norm(P[:, iu[0], :, None, :] - P[:, iu[1], None, :, :], axis=-1)
        return D.min((-1, -2)) - self.rod_d  # (B, pairs)

    def figures(self, x):
        """dict of arrays (B,) (floats for one layout): worst / median TRE, fewest full spots,
        cover (the min_full-th best full-spot slack, worst slice), steep, dmin, cmin, amin, tmax, gap."""
        one = np.ndim(x) == 1
        S, E = self.rods(np.atleast_2d(x))
        r = crb.evaluate(S, E, self.obj, SIGMA_MM, rod_d=self.rod_d)
        q, inside, _, _ = crb.crossings(S, E, self.geo, rod_d=self.rod_d)
        dmin, cmin = crb.spot_geometry(q, inside)
        amin, tmax = crb.rod_angles(S, E)
        k = self.min_full
        out = dict(worst=r["tre"].max(-1), median=np.median(r["tre"], -1), full_min=r["ncut"].min(-1),
                   cover=np.sort(r["slack"], -1)[..., -k].min(-1),
                   steep=np.sort(crb.cut_slack(S, E, self.steep), -1)[..., -k].min(-1),
                   dmin=dmin.min(-1), cmin=cmin.min(-1), amin=amin, tmax=tmax, gap=self.rod_gap(S, E).min(-1))
        return {k: float(v[0]) for k, v in out.items()} if one else out

    def feasible(self, t) -> bool:
        c = self.c
        return bool(t["dmin"] >= c.min_spot_mm and t["cmin"] >= c.min_collinear_mm and t["amin"] >= c.min_rod_angle_deg
                    and t["tmax"] <= self.tmax and t["cover"] >= 0 and t["steep"] >= 0
                    and t["gap"] >= c.rod_clearance_mm and np.isfinite(t["worst"]))

    def penalised(self, X, weight: float = 100.0, tau: float = 0.02):
        """The search's function of layouts X (B, 4 M): soft maximum of the TRE over the
        objective slices + weight x squared violations (with margins) in every slice."""
        c = self.c
        S, E = self.rods(X)
        r = crb.evaluate(S, E, self.obj, SIGMA_MM, rod_d=self.rod_d)
        tre = np.minimum(r["tre"], 20.0)
        top = tre.max(-1, keepdims=True)
        soft = top[:, 0] + tau * np.log(np.exp((tre - top) / tau).sum(-1))
        q, inside, _, _ = crb.crossings(S, E, self.geo, rod_d=self.rod_d)
        iu, s = crb.pair_tables(self.m)
        dx = q[..., iu[0], 0] - q[..., iu[1], 0]
        dy = q[..., iu[0], 1] - q[..., iu[1], 1]
        dist = np.sqrt(dx * dx + dy * dy)
        both = inside[..., iu[0]] & inside[..., iu[1]]
        p_spot = (np.where(both, np.maximum(0, c.min_spot_mm + 0.3 - dist), 0) ** 2).sum((-1, -2))
        area2 = np.abs(dx[..., s[:, 0]] * dy[..., s[:, 1]] - dy[..., s[:, 0]] * dx[..., s[:, 1]])
        longest = np.maximum(np.maximum(dist[..., s[:, 0]], dist[..., s[:, 1]]), dist[..., s[:, 2]])
        col = area2 / np.maximum(longest, 1e-9)
        allin = both[..., s[:, 0]] & both[..., s[:, 2]]
        p_col = 4 * (np.where(allin, np.maximum(0, c.min_collinear_mm + 0.2 - col), 0) ** 2).sum((-1, -2))
        Y = (E - S) / np.linalg.norm(E - S, axis=-1, keepdims=True)
        cosang = np.abs(np.matmul(Y, np.swapaxes(Y, -1, -2)))[..., iu[0], iu[1]]
        ang = np.degrees(np.arccos(np.clip(cosang, 0, 1)))
        p_ang = (np.maximum(0, c.min_rod_angle_deg + 0.3 - ang) ** 2).sum(-1) / 4
        tilt = np.degrees(np.arccos(np.abs(Y[..., 2])))
        p_tilt = (np.maximum(0, tilt - (self.tmax - 0.5)) ** 2).sum(-1) / 4
        p_cover = 4 * (np.maximum(0, 0.3 - np.sort(r["slack"], -1)[..., -self.min_full]) ** 2).sum(-1)
        p_steep = 4 * (np.maximum(0, 0.3 - np.sort(crb.cut_slack(S, E, self.steep), -1)[..., -self.min_full]) ** 2).sum(-1)
        p_gap = 4 * (np.maximum(0, c.rod_clearance_mm + 0.3 - self.rod_gap(S, E)) ** 2).sum(-1)
        return soft + weight * (p_spot + p_col + p_ang + p_tilt + p_cover + p_steep + p_gap)

    def start(self, rng) -> np.ndarray:
        """A rough irregular hyperboloid: rods round the axis, one twist sense (as design_study's starts)."""
        m = self.m
        r = 0.4 * float(self.block[:2].min())
        phi = rng.uniform(0, 2 * np.pi) + np.arange(m) * 2 * np.pi / m + rng.normal(0, 0.15, m)
        tw = rng.uniform(np.radians(70), np.radians(130)) * rng.choice([-1, 1]) + rng.normal(0, 0.15, m)
        rb, rt = r * rng.uniform(0.75, 1.05, m), r * rng.uniform(0.75, 1.05, m)
        c = self.centre[:2]
        b = c + np.column_stack([rb * np.cos(phi), rb * np.sin(phi)])
        t = c + np.column_stack([rt * np.cos(phi + tw), rt * np.sin(phi + tw)])
        return np.clip(np.column_stack([b, t]).ravel(), self.lo, self.hi)


def _design(name: str, p: _Problem, x, description: str | None = None, base_T_fid=None):
    from ctbot.fiducial import design_from_dict

    S, E = p.rods(np.asarray(x, float))
    ids = [chr(ord("a") + i) if p.m <= 26 else f"r{i}" for i in range(p.m)]
    data = {"name": name}
    if description:
        data["description"] = description
    data["rods"] = [{"id": rid, "start": [round(float(v), 3) for v in s], "end": [round(float(v), 3) for v in e],
                     "diameter": p.rod_d} for rid, s, e in zip(ids, S, E)]
    data["body"] = {"origin": [0.0, 0.0, 0.0], "size": p.block.tolist()}
    data["base_T_fid"] = (np.eye(4) if base_T_fid is None else np.asarray(base_T_fid)).tolist()
    return design_from_dict(data, source=name)


@dataclass
class OptimizeResult:
    design: object  # the winner (a Design)
    figures: dict  # its figures on the fine grids
    check: dict  # its design check (DesignReport.to_dict() without the slices)
    check_passed: bool
    candidates: list[dict] = field(default_factory=list)  # every candidate checked
    evaluations: int = 0
    seconds: float = 0.0
    settings: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {"design": self.design.to_dict(), "figures": self.figures, "check_passed": self.check_passed,
                "check": self.check, "candidates": self.candidates, "evaluations": self.evaluations,
                "seconds": round(self.seconds, 1), "settings": self.settings}

    def write(self, path) -> Path:
        """Write the design file (CONVENTIONS.md's format; a description with the figures)."""
        path = Path(path)
        data = self.design.to_dict()
        data = {"name": data["name"], "description": _describe(self), **{k: v for k, v in data.items() if k != "name"}}
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps(data, indent=1) + "\n")
        except OSError as e:
            raise InputError(f"--out {path}: cannot write the design file ({e.strerror or e})") from None
        return path

    def text(self) -> str:
        f, s = self.figures, self.settings
        lines = [f"design {self.design.name}: {len(self.design.rods)} rods in a {' x '.join(f'{v:g}' for v in s['block'])} "
                 f"mm block; {'PASS' if self.check_passed else 'FAIL'} ({self.evaluations} evaluations, "
                 f"{self.seconds:.0f} s)",
                 f"  worst CRB TRE80 {f['worst']:.3f} mm (median {f['median']:.3f}) at {SIGMA_MM} mm centroid noise; "
                 f"ambiguity margin {self.check.get('ambiguity_margin_sigma') or 0:.1f} sigma",
                 f"  spots >= {f['dmin']:.1f} mm apart, >= {f['cmin']:.2f} mm off lines through two others; rods >= "
                 f"{f['amin']:.1f} deg from parallel, <= {f['tmax']:.1f} deg tilted, >= {f['gap']:.1f} mm apart"]
        for r in self.check.get("reasons", []):
            lines.append(f"  - {r}")
        for rod in self.design.rods:
            lines.append(f"    {rod.id}: {rod.start.tolist()} -> {rod.end.tolist()}")
        return "\n".join(lines)


def _describe(res: OptimizeResult) -> str:
    f, s = res.figures, res.settings
    m = res.check.get("ambiguity_margin_sigma")
    start = f", from {s['start']}" if s.get("start") else ""
    return (f"{len(res.design.rods)} straight {s['rod_diameter']:g} mm rods from the bottom face to the top face of a "
            f"{' x '.join(f'{v:g}' for v in s['block'])} mm block, found by `ctbot design optimize` (CMA-ES, seed "
            f"{s['seed']}, {res.evaluations} evaluations{start}): worst Cramer-Rao error (RMS) of a target 80 mm from the block "
            f"centre over slice heights 15-85 % and tilts 0-20 deg {f['worst']:.3f} mm (median {f['median']:.3f}) at "
            f"{SIGMA_MM} mm centroid noise; spots >= {f['dmin']:.1f} mm apart and >= {f['cmin']:.1f} mm off any line "
            f"through two others (heights 10-90 %, tilts <= 20 deg); rods >= {f['amin']:.0f} deg from parallel, <= "
            f"{f['tmax']:.1f} deg from the z axis, >= {f['gap']:.1f} mm apart; ambiguity margin "
            f"{'-' if m is None else f'{m:.1f}'} sigma. End points on a 0.5 mm grid.")


def layout_figures(design, constraints: Constraints | None = None) -> dict:
    """The optimiser's figures (fine grids) of any design, turned upright and measured in its
    own body box: how a built-in design fares by the same criterion."""
    from ctbot.study.cases import upright

    d, _ = upright(design)
    lo, size = d.body_box()
    p = _Problem(len(d.rods), size, float(np.max(d.diameters)), constraints or Constraints(), fine=True)
    S, E = d.starts - lo, d.ends - lo
    r = crb.evaluate(S[None], E[None], p.obj, SIGMA_MM, rod_d=d.diameters)
    q, inside, _, _ = crb.crossings(S[None], E[None], p.geo, rod_d=d.diameters)
    dmin, cmin = crb.spot_geometry(q, inside)
    amin, tmax = crb.rod_angles(S, E)
    full = np.isfinite(r["tre"][0])
    return {"worst": float(r["tre"][0][full].max()) if full.any() else float("inf"),
            "median": float(np.median(r["tre"][0])), "unobservable_share": float(1 - full.mean()),
            "full_min": int(r["ncut"][0].min()), "dmin": float(dmin.min()), "cmin": float(cmin.min()),
            "amin": float(amin), "tmax": float(tmax), "gap": float(p.rod_gap(S[None], E[None]).min())}


def _check(design) -> dict:
    import warnings

    from ctbot.registration.design_check import check_design

    with warnings.catch_warnings(), np.errstate(all="ignore"):
        warnings.simplefilter("ignore", RuntimeWarning)
        rep = check_design(design)
    d = rep.to_dict()
    d.pop("slices", None)
    return d


def judge(names=None) -> list[dict]:
    """The optimiser's figures and the design check of designs (names, paths or Designs;
    default: every built-in)."""
    from ctbot.fiducial import builtin_names, load_design

    out = []
    for n in names or builtin_names():
        d = load_design(n)
        chk = _check(d)
        out.append({"design": d.name, "rods": len(d.rods), **layout_figures(d), "check_passed": chk["passed"],
                    "margin_sigma": chk["ambiguity_margin_sigma"], "reasons": chk["reasons"]})
    return out


def judge_table(rows: list[dict]) -> str:
    """:func:`judge`'s rows as a Markdown table."""
    out = ["| design | rods | worst CRB TRE80 (mm) | median (mm) | slices without a pose | spots min apart (mm) | "
           "off lines min (mm) | rods min angle (deg) | max rod tilt (deg) | rods min gap (mm) | ambiguity margin "
           "(sigma) | design check |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        m = r["margin_sigma"]
        worst = f"{r['worst']:.3f}" if r["worst"] < 100 else "> 100"  # unobservable slices (the Z-frame's)
        out.append(f"| {r['design']} | {r['rods']} | {worst} | {r['median']:.3f} | "
                   f"{100 * r['unobservable_share']:.0f} % | {r['dmin']:.1f} | {r['cmin']:.2f} | {r['amin']:.1f} | "
                   f"{r['tmax']:.1f} | {r['gap']:.1f} | {'-' if m is None else f'{m:.1f}'} | "
                   f"{'PASS' if r['check_passed'] else 'FAIL: ' + '; '.join(x.split(':')[0] for x in r['reasons'])} |")
    return "\n".join(out)


def start_from(design, n_rods: int, block) -> np.ndarray:
    """The layout vector of an existing design whose rods run from the bottom face (z = 0) to
    the top face (z = Z) of the block, to start the search from (its base_T_fid is kept)."""
    from ctbot.fiducial import load_design

    d = load_design(design)
    S, E = d.starts.copy(), d.ends.copy()
    swap = S[:, 2] > E[:, 2]
    S[swap], E[swap] = d.ends[swap], d.starts[swap]
    Z = float(np.asarray(block, float)[2])
    if len(d.rods) != n_rods or not (np.allclose(S[:, 2], 0.0, atol=1e-6) and np.allclose(E[:, 2], Z, atol=1e-6)):
        raise InputError(f"--start {d.name}: its rods must be {n_rods} (--rods) and run from z = 0 to z = {Z:g} "
                         f"(--block's Z); it has {len(d.rods)} rods from z = {S[:, 2].min():g} to {E[:, 2].max():g}")
    return np.column_stack([S[:, :2], E[:, :2]]).ravel()


def optimize_design(n_rods: int, block, *, budget: int = 6000, seed: int = 1, restarts: int = 4, name: str = "optimized",
                    rod_diameter: float = 1.0, constraints: Constraints | None = None, n_check: int = 4,
                    base_T_fid=None, start=None) -> OptimizeResult:
    """Search the best layout of ``n_rods`` rods in ``block`` (X, Y, Z mm); see the module docstring.

    ``start``: a design (name, path or Design) to start every run from (with a step of
    1 mm instead of 15 % of the block) instead of seeded rough hyperboloids; the start
    itself is one of the candidates, so the result is never worse than it by the criterion.

    Raises
    ------
    InputError
        A bad argument (rods outside 4-12, a block too small, a budget below one generation).
    """
    import cma

    if isinstance(n_rods, bool) or not isinstance(n_rods, (int, np.integer)) or not 4 <= n_rods <= 12:
        raise InputError(f"--rods must be a whole number from 4 to 12, got {n_rods!r}")
    b = np.asarray(block, float).reshape(-1)
    if b.shape != (3,) or not np.all(np.isfinite(b)) or np.any(b < 5) or np.any(b > 500):
        raise InputError(f"--block must be 3 sizes X Y Z in mm between 5 and 500, got {np.asarray(block).tolist()}")
    if not (isinstance(rod_diameter, (int, float)) and 0.1 <= rod_diameter <= 10):
        raise InputError(f"--rod-diameter must be between 0.1 and 10 mm, got {rod_diameter!r}")
    if restarts < 1:
        raise InputError(f"--restarts must be >= 1, got {restarts}")
    cons = constraints or Constraints()
    p = _Problem(int(n_rods), b, float(rod_diameter), cons)
    pop = 4 + int(3 * math.log(4 * n_rods))
    if budget < pop * restarts:
        raise InputError(f"--budget must be at least {pop * restarts} evaluations (one generation of {pop} per "
                         f"restart), got {budget}")
    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    pool: list[tuple[float, np.ndarray]] = []
    evals = 0
    xs = None if start is None else np.clip(start_from(start, int(n_rods), b), p.lo, p.hi)
    if xs is not None:
        pool.append((float(p.penalised(xs[None])[0]), xs))
        if base_T_fid is None:
            from ctbot.fiducial import load_design

            base_T_fid = load_design(start).base_T_fid
    for k in range(restarts):
        x0 = p.start(rng) if xs is None else xs
        step = 0.15 * float(b[:2].min()) if xs is None else 1.0
        es = cma.CMAEvolutionStrategy(x0, step, {
            "bounds": [p.lo.tolist(), p.hi.tolist()], "popsize": pop, "seed": int(rng.integers(1, 2**31 - 1)),
            "maxfevals": budget // restarts, "verbose": -9, "tolfun": 1e-6})
        while not es.stop():
            X = np.array(es.ask())
            v = p.penalised(X)
            es.tell(list(X), v.tolist())
            evals += len(X)
            i = int(np.argmin(v))
            pool.append((float(v[i]), X[i].copy()))
        pool.append((float(es.result.fbest), np.asarray(es.result.xbest, float)))
        log.info("restart %d: best %.4f after %d evaluations", k, es.result.fbest, es.result.evaluations)
    # candidates: distinct rounded layouts, best first; verified on the fine grids, then checked
    fine = _Problem(int(n_rods), b, float(rod_diameter), cons, fine=True)
    seen, cands = set(), []
    for v, x in sorted(pool, key=lambda t: t[0]):
        xr = np.clip(np.round(x * 2) / 2, p.lo, p.hi)
        key = tuple(xr.tolist())
        if key in seen:
            continue
        seen.add(key)
        t = fine.figures(xr)
        cands.append((not fine.feasible(t), t["worst"], xr, t))
        if len(cands) >= 40:
            break
    cands.sort(key=lambda c: (c[0], c[1]))
    chosen = cands[:max(1, n_check)]
    if xs is not None:  # the start is always checked: the result is never worse than it
        k0 = tuple(np.clip(np.round(xs * 2) / 2, p.lo, p.hi).tolist())
        chosen += [c for c in cands[len(chosen):] if tuple(c[2].tolist()) == k0]
    checked = []
    for infeasible, _, xr, t in chosen:
        d = _design(name, p, xr, base_T_fid=base_T_fid)
        chk = _check(d)
        m = chk.get("ambiguity_margin_sigma") or 0.0
        ok = chk["passed"] and not infeasible
        score = t["worst"] * (1 + max(0.0, 10.0 - m) / 10.0)
        checked.append(dict(design=d, figures=t, check=chk, ok=ok, score=score, feasible=not infeasible))
    best = min(checked, key=lambda c: (not c["ok"], c["score"]))
    settings = {"rods": int(n_rods), "block": b.tolist(), "rod_diameter": float(rod_diameter), "seed": int(seed),
                "start": None if start is None else str(getattr(start, "name", start)),
                "budget": int(budget), "restarts": int(restarts), "max_tilt_deg": p.tmax, "min_full": p.min_full,
                "constraints": {k: v for k, v in cons.__dict__.items()}}
    return OptimizeResult(best["design"], best["figures"], best["check"], best["ok"],
                          [{"worst": c["figures"]["worst"], "margin_sigma": c["check"].get("ambiguity_margin_sigma"),
                            "feasible": c["feasible"], "check_passed": c["check"]["passed"], "score": c["score"]}
                           for c in checked], evals, time.perf_counter() - t0, settings)
