"""The Cramér–Rao bound of single-slice registration, vectorised over many slices and designs.

The inverse Fisher information of the pose from the rods' spot centroids (the model of
``ctbot.registration.refine``, checked against ``refine.crb`` + ``predicted_tre`` in the
tests and at the start of ``benchmarks/design_study.py``), mapped to the RMS 3-D error of
a target ``target_mm`` from a centre, worst of ±x, ±y, ±z ("TRE80" at 80 mm), for
isotropic centroid noise ``sigma`` (mm). Used by ``benchmarks/design_study.py`` (the
choice of ``ctbot-facecube``) and by ``ctbot design optimize``.

Slices: a plane through the centre line at height h (fid z), its normal tilted by t from
the fid z axis towards azimuth a (as ``design_check.sample_slices``).

Arrays: rods S -> E, shape (M, 3) for one design or (B, M, 3) for B designs at once, fid
frame, mm.

Examples
--------
>>> from ctbot.fiducial import builtin_design
>>> d = builtin_design("ctbot-cube")
>>> g = Grid([20.0], [0.0], [0.0], centre=d.centre())
>>> r = evaluate(d.starts, d.ends, g)
>>> int(r["ncut"][0]), bool(0.1 < r["tre"][0] < 5.0)
(6, True)
"""

from __future__ import annotations

import itertools

import numpy as np

from ctbot.registration.design_check import tilted_plane

__all__ = ["frames", "Grid", "crossings", "evaluate", "pair_tables", "spot_geometry", "rod_angles", "cut_slack"]


def frames(heights, tilts, azimuths, centre):
    """fid_T_slice (K, 4, 4) and (h, t, a) per slice; the frame origin is on the centre line."""
    Ts, meta = [], []
    for h in heights:
        for t in tilts:
            for a in (azimuths if t else (0.0,)):
                Ts.append(tilted_plane([centre[0], centre[1], h], t, a))
                meta.append((h, t, a))
    return np.array(Ts), np.array(meta)


class Grid:
    """A set of slices, with the per-slice rotation and translation and the targets'
    Jacobians precomputed; ``centre`` (fid mm) is the centre line's (x, y) and the targets'
    centre, ``target_mm`` their distance."""

    def __init__(self, heights, tilts, azimuths, centre, target_mm: float = 80.0):
        centre = np.asarray(centre, float)
        self.F, self.meta = frames(heights, tilts, azimuths, centre)
        self.R = np.swapaxes(self.F[:, :3, :3], 1, 2)  # slice_R_fid
        self.t = -np.einsum("kij,kj->ki", self.R, self.F[:, :3, 3])
        X = centre + target_mm * np.vstack([np.eye(3), -np.eye(3)])
        P = np.einsum("kij,pj->kpi", self.R, X) + self.t[:, None, :]
        Jp = np.zeros(P.shape[:2] + (3, 6))  # dp/dxi = [-[p]x, I]
        Jp[..., 0, 1], Jp[..., 0, 2] = P[..., 2], -P[..., 1]
        Jp[..., 1, 0], Jp[..., 1, 2] = -P[..., 2], P[..., 0]
        Jp[..., 2, 0], Jp[..., 2, 1] = P[..., 1], -P[..., 0]
        Jp[..., 0, 3] = Jp[..., 1, 4] = Jp[..., 2, 5] = 1.0
        self.Jp = Jp

    def __len__(self):
        return len(self.F)


def crossings(S, E, grid: Grid, slab_mm: float = 1.0, rod_d=1.0):
    """Where rods S->E ((B,) M, 3) cross every slice: spots q (B, K, M, 2), cut mask, the
    full-spot slack (mm along the rod by which the whole cylinder lies in the slab; >= 0 for a
    full spot, as the simulator's 'full' status), the rods' slice-frame directions (B, K, M, 3).
    ``rod_d``: the rods' diameter, mm (one number or (M,))."""
    S, E = np.asarray(S, float), np.asarray(E, float)
    L = np.linalg.norm(E - S, axis=-1)
    Y = (E - S) / L[..., None]
    Rt = np.swapaxes(grid.R, -1, -2)[None]  # (1, K, 3, 3)
    p = np.matmul(S.reshape(-1, 1, *S.shape[-2:]), Rt) + grid.t[None, :, None, :]
    d = np.matmul(Y.reshape(-1, 1, *Y.shape[-2:]), Rt)
    L = L.reshape(-1, 1, S.shape[-2])
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = -p[..., 2] / d[..., 2]
    q = p[..., :2] + lam[..., None] * d[..., :2]
    inside = (lam >= 0) & (lam <= L)
    # a full spot: the whole cylinder crosses a slab_mm slab (as the simulator's 'full' status)
    uz = np.abs(d[..., 2])
    with np.errstate(divide="ignore", invalid="ignore"):
        reach = (slab_mm / 2 + np.asarray(rod_d, float) / 2 * np.sqrt(np.maximum(0.0, 1 - uz * uz))) / uz
    slack = np.minimum(lam - reach, L - reach - lam)  # >= 0: a full spot; mm along the rod
    return q, inside, np.where(np.isfinite(slack), slack, -1e3), d


def evaluate(S, E, grid: Grid, sigma=0.03, with_cov=False, spots="full", slab_mm: float = 1.0, rod_d=1.0):
    """Spots, cut masks and the CRB TRE (worst of the 6 targets) of rods S->E in every slice.

    S, E: (M, 3) or (B, M, 3) for B designs at once (results then have a leading B axis).
    ``spots="full"`` counts only full spots (:func:`crossings`), otherwise every cut one.
    The Jacobian is that of ``refine._crossings_and_jacobian`` (left perturbation in the
    slice frame), for all slices at once. A slice with fewer than 3 spots: ``tre`` inf.
    """
    batch = np.ndim(S) == 3
    q, inside, slack, d = crossings(S, E, grid, slab_mm, rod_d)
    full = slack >= 0
    use = full if spots == "full" else inside
    with np.errstate(divide="ignore", invalid="ignore"):
        ab = d[..., :2] / d[..., 2:3]
    ab = np.where(np.isfinite(ab), ab, 0.0)
    qx, qy = np.nan_to_num(q[..., 0]), np.nan_to_num(q[..., 1])
    B, K, M = qx.shape
    J = np.zeros((B, K, M, 2, 6))
    J[..., 0] = -ab * qy[..., None]
    J[..., 1] = ab * qx[..., None]
    J[..., 0, 2], J[..., 1, 2] = -qy, qx
    J[..., 0, 3] = J[..., 1, 4] = 1.0
    J[..., 5] = -ab
    Jw = (J * (use[..., None, None] / sigma)).reshape(B, K, 2 * M, 6)
    Fi = np.matmul(np.swapaxes(Jw, -1, -2), Jw)
    ncut = use.sum(-1)
    ok = ncut >= 3
    Fi[~ok] = np.eye(6)
    C = np.linalg.inv(Fi + 1e-9 * np.eye(6))  # an unobservable pose: a huge, finite bound
    Jp = grid.Jp.reshape(1, K, -1, 6)
    var = (np.matmul(Jp, C) * Jp).sum(-1).reshape(B, K, -1, 3).sum(-1)
    tre = np.sqrt(np.maximum(var, 0.0)).max(-1)
    tre[~ok] = np.inf
    out = dict(tre=tre, ncut=ncut, spots=q, inside=inside, full=full, slack=slack)
    if with_cov:
        out["cov"] = C
    if not batch:
        out = {k: v[0] for k, v in out.items()}
    return out


def pair_tables(m: int):
    """Index tables for ``m`` rods: the pairs (``np.triu_indices(m, 1)``) and, per triple
    (i, j, k), the pair indices of its sides ij, ik, jk, shape (C(m, 3), 3)."""
    iu = np.triu_indices(m, 1)
    pair = {(int(i), int(j)): n for n, (i, j) in enumerate(zip(*iu))}
    sides = np.array([[pair[(i, j)], pair[(i, k)], pair[(j, k)]] for i, j, k in itertools.combinations(range(m), 3)])
    return iu, sides.reshape(-1, 3)


def spot_geometry(q, inside):
    """Per slice: smallest distance between cut spots, smallest distance of a cut spot from
    the line through two others (2 x area / longest side of each triangle), mm.
    q: (..., M, 2), inside: (..., M)."""
    iu, s = pair_tables(q.shape[-2])
    dx = q[..., iu[0], 0] - q[..., iu[1], 0]
    dy = q[..., iu[0], 1] - q[..., iu[1], 1]
    dist = np.sqrt(dx * dx + dy * dy)  # (..., M (M - 1) / 2)
    both = inside[..., iu[0]] & inside[..., iu[1]]
    dmin = np.where(both, dist, np.inf).min(-1)
    area2 = np.abs(dx[..., s[:, 0]] * dy[..., s[:, 1]] - dy[..., s[:, 0]] * dx[..., s[:, 1]])
    longest = np.maximum(np.maximum(dist[..., s[:, 0]], dist[..., s[:, 1]]), dist[..., s[:, 2]])
    allin = both[..., s[:, 0]] & both[..., s[:, 2]]
    with np.errstate(invalid="ignore"):
        cmin = np.where(allin, area2 / np.maximum(longest, 1e-9), np.inf).min(-1)
    return dmin, cmin


def rod_angles(S, E):
    """Smallest angle between two rods and the largest rod tilt from z, degrees ((B,) designs)."""
    V = np.asarray(E, float) - np.asarray(S, float)
    Y = V / np.linalg.norm(V, axis=-1, keepdims=True)
    iu = np.triu_indices(Y.shape[-2], 1)
    c = np.abs(np.matmul(Y, np.swapaxes(Y, -1, -2)))[..., iu[0], iu[1]]
    amin = np.degrees(np.arccos(np.clip(c.max(-1), -1, 1)))
    tmax = np.degrees(np.arccos(np.abs(Y[..., 2]).min(-1)))
    return amin, tmax


def cut_slack(S, E, grid: Grid):
    """mm along each rod by which its crossing lies inside the rod (< 0: not cut), (B, K, M)."""
    S, E = np.asarray(S, float), np.asarray(E, float)
    m = S.shape[-2]
    S, E = S.reshape(-1, m, 3), E.reshape(-1, m, 3)
    L = np.linalg.norm(E - S, axis=-1)[:, None, :]
    Y = (E - S) / L.transpose(0, 2, 1)
    Rt = np.swapaxes(grid.R, -1, -2)[None]
    p = np.matmul(S[:, None], Rt) + grid.t[None, :, None, :]
    d = np.matmul(Y[:, None], Rt)
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = -p[..., 2] / d[..., 2]
    s = np.minimum(lam, L - lam)
    return np.where(np.isfinite(s), s, -1e3)
