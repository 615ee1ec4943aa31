"""N-wire patterns: the classic ratio solver, a second method beside the line fit.

An *N* is three coplanar wires: two parallel "outer" wires ``a`` and ``c`` and a
diagonal ``d`` between them. An image plane cuts them in three collinear points
``p_a, p_d, p_c``. Within the wires' plane, the cut line meets ``a``, ``d`` and ``c``
at fractions that do not depend on the line's slope: if ``D_a`` and ``D_c`` are where
the diagonal's line meets the lines of ``a`` and ``c``, the diagonal is cut at

    P_d = D_a + α (D_c − D_a),      α = (p_d − p_a)·(p_c − p_a) / |p_c − p_a|²

(similar triangles; Comeau et al., Med. Phys. 27(4), 2000; PLUS toolkit's
``vtkPlusProbeCalibrationAlgo``, which uses the distance ratio ``|p_d − p_a| / |p_c − p_a|``,
the same for collinear points). Each N thus gives one 3-D point ``P_d`` (``fid``) whose
image is ``p_d`` (slice); three or more non-collinear ones give the slice's pose by a
rigid least-squares fit (Horn / Kabsch). No search, no iteration — but only one point
per N is used, so it is noisier than the maximum-likelihood line fit
(:mod:`ctbot.registration.refine`) that uses every spot. ctbot refines from its pose as
one more start (so a better optimum it leads to is found, a tie flagged) and reports how
far it is from the answer (:func:`cross_check`).

Examples
--------
>>> import numpy as np
>>> from ctbot.fiducial import builtin_design
>>> from ctbot.registration.design_check import tilted_plane
>>> d = builtin_design("fcal-2.0")
>>> [tuple(d.ids[i] for i in p) for p in n_patterns(d)][0]
('7:G1_g1', '8:L1_h1', '9:M1_m1')
>>> T = tilted_plane([45.0, 15.0, 10.0], 8.0, 30.0, normal=[0, 1, 0])
>>> xy, inside, _ = d.intersect_plane(T)
>>> bool(np.allclose(solve_nwire(d, xy, np.arange(9)), T, atol=1e-9))
True
"""

from __future__ import annotations

import math

import numpy as np

from ctbot.errors import DegenerateError, InputError
from ctbot.fiducial.design import Design

__all__ = ["n_patterns", "middle_points", "solve_nwire", "cross_check"]

_PARALLEL_DEG = 1.0  # outer wires this close to parallel
_COPLANAR_MM = 0.05  # the diagonal's end points this close to the outer wires' plane
_CACHE: dict = {}
_LAST: dict = {}  # "design" -> (the design object used last, its patterns); "solve" -> the last solve_nwire


def _line_meet(p0, u, q0, v):
    """Where line p0 + s u meets line q0 + t v (coplanar, not parallel): least squares."""
    A = np.column_stack([u, -v])
    s, _ = np.linalg.lstsq(A, q0 - p0, rcond=None)[0]
    return p0 + s * u


def n_patterns(design: Design) -> list[tuple[int, int, int]]:
    """The design's N patterns as rod index triples (outer a, diagonal d, outer c).

    Found from the geometry: two parallel rods and a third, not parallel to them, in
    their plane. Cached per design.

    Parameters
    ----------
    design : Design
        The fiducial design (an N-wire phantom).

    Returns
    -------
    list of (int, int, int)
        Rod indices; empty for a design without N patterns.

    Examples
    --------
    >>> from ctbot.fiducial import builtin_design
    >>> d = builtin_design("fcal-2.0")
    >>> pats = n_patterns(d)
    >>> len(pats), all(len(set(p)) == 3 for p in pats), n_patterns(builtin_design("ctbot-cube"))
    (3, True, [])
    """
    return [p for p, _, _ in _patterns(design)]


def _patterns(design: Design) -> list:
    """(pattern, D_a, D_c) per N: the diagonal's line meets the outer wires' lines at D_a, D_c."""
    last = _LAST.get("design")
    if last is not None and last[0] is design:  # the same object as last time: skip hashing its arrays
        return last[1]
    key = (design.name, design.starts.tobytes(), design.ends.tobytes())
    if key in _CACHE:
        _LAST["design"] = (design, _CACHE[key])
        return _CACHE[key]
    S, Y = design.starts, design.directions
    m = len(S)
    out = []
    cos_par = math.cos(math.radians(_PARALLEL_DEG))
    for a in range(m):
        for c in range(a + 1, m):
            if abs(Y[a] @ Y[c]) < cos_par:
                continue
            w = np.cross(Y[a], S[c] - S[a])
            if np.linalg.norm(w) < 1e-6:  # collinear wires: no plane
                continue
            nrm = w / np.linalg.norm(w)
            for d in range(m):
                if d in (a, c) or abs(Y[d] @ Y[a]) >= cos_par:
                    continue
                if max(abs((design.starts[d] - S[a]) @ nrm), abs((design.ends[d] - S[a]) @ nrm)) <= _COPLANAR_MM:
                    out.append(((a, d, c), _line_meet(S[d], Y[d], S[a], Y[a]), _line_meet(S[d], Y[d], S[c], Y[c])))
    if len(_CACHE) > 32:
        _CACHE.clear()
    _CACHE[key] = out
    _LAST["design"] = (design, out)
    return out


def middle_points(design: Design, patterns, xy) -> np.ndarray:
    """The 3-D crossing of each pattern's diagonal, ``fid`` mm, from its three image points.

    The diagonal's spot divides the outer spots in the ratio it divides the diagonal
    between its meeting points with the outer wires.

    Parameters
    ----------
    design : Design
        The fiducial design.
    patterns : list of (a, d, c) rod indices
        From :func:`n_patterns`.
    xy : array_like, shape (M, 2)
        The spot of each rod, slice mm (rows for the patterns' rods are used).

    Returns
    -------
    ndarray, shape (len(patterns), 3)
        ``fid`` mm.

    Raises
    ------
    DegenerateError
        The outer wires of an N are cut at one point.

    Examples
    --------
    The middle points are where the slice really cuts the diagonals:

    >>> from ctbot.fiducial import builtin_design
    >>> from ctbot.registration.design_check import tilted_plane
    >>> d = builtin_design("fcal-2.0")
    >>> T = tilted_plane([45.0, 15.0, 10.0], 8.0, 30.0, normal=[0, 1, 0])
    >>> xy, _, lam = d.intersect_plane(T)
    >>> pats = n_patterns(d)
    >>> diag = [p[1] for p in pats]
    >>> bool(np.allclose(middle_points(d, pats, xy), d.starts[diag] + lam[diag, None] * d.directions[diag]))
    True
    """
    xy = np.asarray(xy, float)
    meets = {p: (Da, Dc) for p, Da, Dc in _patterns(design)}
    P = np.array([list(p) for p in patterns], int).reshape(-1, 3)
    ac = xy[P[:, 2]] - xy[P[:, 0]]
    den = np.sum(ac * ac, axis=1)
    if np.any(den < 1e-18):
        raise DegenerateError("the outer wires of an N are cut at one point: no ratio")
    alpha = np.sum((xy[P[:, 1]] - xy[P[:, 0]]) * ac, axis=1) / den
    Da = np.array([meets[tuple(p)][0] for p in P.tolist()]).reshape(-1, 3)
    Dc = np.array([meets[tuple(p)][1] for p in P.tolist()]).reshape(-1, 3)
    return Da + alpha[:, None] * (Dc - Da)


def _rigid_fit(src, dst) -> np.ndarray:
    """Least-squares rigid transform (4, 4) with dst ≈ R src + t (Kabsch / Horn)."""
    cs, cd = src.mean(axis=0), dst.mean(axis=0)
    H = (src - cs).T @ (dst - cd)
    U, sv, Vt = np.linalg.svd(H)
    if sv[1] < 1e-9 * max(sv[0], 1e-300):
        raise DegenerateError("the N patterns' middle points are collinear: the pose is not determined")
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0])
    R = Vt.T @ D @ U.T
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = cd - R @ cs
    return T


def solve_nwire(design: Design, xy, spot_of_rod) -> np.ndarray:
    """``fid_T_slice`` from the design's N patterns whose three wires all have a spot.

    Parameters
    ----------
    design : Design
        The fiducial design (an N-wire phantom).
    xy : array_like, shape (N, 2)
        Spot centres, slice mm.
    spot_of_rod : array_like of int, shape (M,)
        For each rod, the index of its spot in ``xy``, or -1.

    Returns
    -------
    ndarray, shape (4, 4)
        ``fid_T_slice``.

    Raises
    ------
    DegenerateError
        Fewer than 3 complete N patterns, or their middle points are collinear.

    Examples
    --------
    >>> from ctbot.fiducial import builtin_design
    >>> from ctbot.registration.design_check import tilted_plane
    >>> d = builtin_design("fcal-2.0")
    >>> T = tilted_plane([45.0, 15.0, 10.0], 8.0, 30.0, normal=[0, 1, 0])
    >>> xy, inside, _ = d.intersect_plane(T)
    >>> bool(np.allclose(solve_nwire(d, xy, np.arange(len(d.rods))), T, atol=1e-9))
    True
    >>> solve_nwire(d, xy, np.r_[np.arange(6), [-1] * (len(d.rods) - 6)])
    Traceback (most recent call last):
    ...
    ctbot.errors.DegenerateError: 2 complete N pattern(s) in the slice; the ratio method needs 3
    """
    xy = np.asarray(xy, float)
    assign = np.asarray(spot_of_rod, int).reshape(-1)
    if assign.shape != (len(design.rods),):
        raise InputError(f"`spot_of_rod` must have one entry per rod ({len(design.rods)}), got {assign.shape}")
    # the matcher (a start for the refinement) and then the result's cross-check ask for the
    # same labelling of the same spots: the last answer is kept
    key = (xy.tobytes(), assign.tobytes())
    last = _LAST.get("solve")
    if last is not None and last[0] is design and last[1] == key:
        return last[2].copy()
    T = _solve_nwire(design, xy, assign)
    _LAST["solve"] = (design, key, T)
    return T.copy()


def _solve_nwire(design: Design, xy, assign) -> np.ndarray:
    pats = [p for p in n_patterns(design) if all(assign[r] >= 0 for r in p)]
    if len(pats) < 3:
        raise DegenerateError(f"{len(pats)} complete N pattern(s) in the slice; the ratio method needs 3")
    rod_xy = np.full((len(design.rods), 2), np.nan)
    rod_xy[assign >= 0] = xy[assign[assign >= 0]]
    P = middle_points(design, pats, rod_xy)
    img = np.column_stack([rod_xy[[d for _, d, _ in pats]], np.zeros(len(pats))])
    return _rigid_fit(img, P)


def _log_so3(R) -> np.ndarray:
    """Rotation vector of a rotation matrix (angles below π)."""
    c = np.clip((np.trace(R) - 1) / 2, -1.0, 1.0)
    ang = math.acos(c)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    return w / 2 if ang < 1e-8 else w * (ang / (2 * math.sin(ang)))


def _twist(T_a, T_b) -> np.ndarray:
    """ξ = (ω, v) with slice_T_fid_a = [Exp(ω) R_b, Exp(ω) t_b + v] (refine's left perturbation)."""
    dR = T_a[:3, :3] @ T_b[:3, :3].T
    return np.concatenate([_log_so3(dR), T_a[:3, 3] - dR @ T_b[:3, 3]])


def cross_check(design: Design, xy, spot_of_rod, slice_T_fid) -> dict | None:
    """How far the ratio method's pose is from ``slice_T_fid`` (the line fit's), same labels.

    Parameters
    ----------
    design : Design
        The fiducial design (an N-wire phantom).
    xy : array_like, shape (N, 2)
        Spot centres, slice mm.
    spot_of_rod : array_like of int, shape (M,)
        For each rod, the index of its spot in ``xy``, or -1.
    slice_T_fid : array_like, shape (4, 4)
        The line fit's pose, mm.

    Returns
    -------
    dict or None
        ``{"method": "n-wire ratio", "patterns": k, "rotation_deg": ..., "difference_mm": ...}``
        — the rotation between the two poses and the largest displacement of a rod end
        point; None when fewer than 3 complete patterns are labelled. The ratio method
        uses one point per N: on thin phantoms its error is many times the line fit's,
        so this is a report, not a test (the matcher refines from the ratio pose instead:
        :func:`ctbot.registration.match.match_spots`).

    Examples
    --------
    Exact spots: both methods agree.

    >>> from ctbot.fiducial import builtin_design
    >>> from ctbot.registration.design_check import tilted_plane
    >>> from ctbot.transforms import invert
    >>> d = builtin_design("fcal-2.0")
    >>> T = tilted_plane([45.0, 15.0, 10.0], 8.0, 30.0, normal=[0, 1, 0])
    >>> xy, _, _ = d.intersect_plane(T)
    >>> c = cross_check(d, xy, np.arange(len(d.rods)), invert(T))
    >>> c["patterns"], c["difference_mm"] < 1e-6, c["rotation_deg"] < 1e-6
    (3, True, True)
    """
    from ctbot.transforms import invert

    assign = np.asarray(spot_of_rod, int)
    try:
        S_ratio = invert(solve_nwire(design, xy, assign))
    except DegenerateError:
        return None
    S = np.asarray(slice_T_fid, float)
    xi = _twist(S_ratio, S)
    P = np.column_stack([np.vstack([design.starts, design.ends]), np.ones(2 * len(design.rods))])
    diff = float(np.max(np.linalg.norm((S_ratio @ P.T - S @ P.T)[:3], axis=0)))
    n_pat = sum(1 for p in n_patterns(design) if all(assign[q] >= 0 for q in p))
    return {"method": "n-wire ratio", "patterns": n_pat, "rotation_deg": float(np.degrees(np.linalg.norm(xi[:3]))),
            "difference_mm": diff}
