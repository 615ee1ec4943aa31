"""``ctbot design check``: is a fiducial design fit for single-slice registration?

Three questions, each over the slices the design is meant to be cut by: heights from
15 % to 85 % of the body's extent along the slicing normal, tilts of the slice from
that normal of 0-30° in four directions. The normal is the design's natural one (the
direction its rods cross most: z for the cubes and the Z-frame, y for the fCal N-wire
phantom) unless one is given.

1. **Degeneracy.** Fewer than 4 rods, parallel rods, coplanar triples (their spots
   are always collinear) and, decisively, whether the slices leave enough minimal rod
   sets that determine a pose (the conditioning test of the linear solver). A minimal
   set has 4 rods, or 5 when every rod is perpendicular to one direction (N-wire
   layers: each spot then gives one equation in three of the nine unknowns, and 4
   spots leave two free parameters).
2. **Ambiguity.** A rigid motion or reflection mapping the rods onto themselves
   (:func:`ctbot.fiducial.analysis.symmetries`) makes poses ambiguous outright. Beyond
   exact symmetry, the *ambiguity margin* is how far apart the spots of the nearest
   rival interpretation fall: for each sampled slice, the exact spots are matched with
   a loose tolerance and the best rival assignment (another pose explaining as many
   rods) is refined; its RMS misfit is that slice's margin. The design's margin is the
   smallest over the slices. A margin of a few centroid standard deviations is not
   enough: noise could swap the interpretations.
3. **Predicted accuracy.** The Cramér–Rao bound on the error of a target 80 mm from
   the fiducial's centre (RMS 3-D, worst of ±x, ±y, ±z), for a stated centroid noise
   (default 0.05 px of 0.5 mm: 0.025 mm, about twice what ctbot's detector achieves
   on simulated CT), per slice.

The design passes when it is not degenerate, not symmetric, its margin is at least
``min_margin_sigma`` (5) centroid standard deviations and the bound stays under ``max_tre_mm`` (the registration
gate's default, 1.5 mm) in at least 90 % of the sampled slices that cut 5 rods.

This module sits in :mod:`ctbot.fiducial` but uses the registration's solver, matcher
and bound (imported inside the functions).

Examples
--------
>>> from ctbot.fiducial import builtin_design
>>> rep = check_design(builtin_design("zframe"), n_heights=3, tilts_deg=(0, 20))
>>> rep.passed, rep.reasons[0][:40]
(False, 'symmetric: a rotation or reflection maps')
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ctbot.errors import InputError
from ctbot.fiducial.analysis import coplanar_triples, height_range, natural_normal, normal_frame, parallel_pairs, symmetries
from ctbot.fiducial.design import Design
from ctbot.transforms import invert
from ctbot.registration.linear import family_normal, minimal_set_size
from ctbot.registration.match import design_tables, match_spots
from ctbot.registration.refine import crb, predicted_tre

__all__ = ["DesignReport", "check_design", "sample_slices", "slicing_normal", "tilted_plane"]


@dataclass
class DesignReport:
    """Outcome of :func:`check_design`; ``passed`` and ``reasons`` say it all.

    Attributes
    ----------
    design : str
        The design's name.
    n_rods : int
        Its rods.
    passed : bool
        Every check passed.
    reasons : list of str
        Why not, one sentence each.
    parallel, coplanar : list
        Parallel rod pairs and coplanar rod triples (:mod:`ctbot.fiducial.analysis`).
    symmetries : int
        Non-trivial symmetries of the rod set.
    well_conditioned_quads, quads : int
        Rod 4-sets that fix a pose well, of all 4-sets.
    seed_size : int
        Rods in a minimal set: 4, or 5 for rods all perpendicular to one direction.
    normal : list of float
        The slicing direction, ``fid`` frame.
    margin_mm, margin_sigma : float
        Smallest RMS distance between the truth's spots and a rival's, mm and in σ.
    margin_where : dict or None
        The sampled slice where that margin occurs.
    sigma_mm : float
        Centroid noise assumed, mm.
    target_mm : float
        Distance of the reference target from the fiducial's centre, mm.
    rows : list of dict
        One per sampled slice.
    family_normal : list of float or None
        The direction every rod is perpendicular to (planar family), if any.

    Examples
    --------
    >>> from ctbot.fiducial import builtin_design
    >>> rep = check_design(builtin_design("ctbot-cube"), n_heights=2, tilts_deg=(0,))
    >>> d = rep.to_dict()
    >>> d["passed"], d["reasons"], d["symmetries"], d["n_rods"]
    (True, [], 0, 6)
    """

    design: str
    n_rods: int
    passed: bool
    reasons: list[str]
    parallel: list
    coplanar: list
    symmetries: int
    well_conditioned_quads: int
    quads: int
    seed_size: int  # rods in a minimal set: 4, or 5 for rods all perpendicular to one direction
    normal: list  # the slicing direction, fid frame
    margin_mm: float
    margin_where: dict | None
    margin_sigma: float
    sigma_mm: float
    target_mm: float
    rows: list[dict] = field(default_factory=list)  # per sampled slice
    family_normal: list | None = None  # the direction every rod is perpendicular to (planar family), if any

    def to_dict(self) -> dict[str, Any]:
        def f(x):
            return None if x is None or not np.isfinite(x) else round(float(x), 4)

        return {
            "design": self.design, "n_rods": self.n_rods, "passed": self.passed, "reasons": self.reasons,
            "parallel_pairs": [list(p[:2]) + [round(p[2], 2)] for p in self.parallel],
            "coplanar_triples": [list(t) for t in self.coplanar], "symmetries": self.symmetries,
            "well_conditioned_quads": self.well_conditioned_quads, "quads": self.quads,
            "minimal_set_size": self.seed_size, "slicing_normal": [round(float(v), 6) for v in self.normal],
            "family_normal": None if self.family_normal is None else [round(float(v), 6) for v in self.family_normal],
            "ambiguity_margin_mm": f(self.margin_mm), "ambiguity_margin_at": self.margin_where,
            "ambiguity_margin_sigma": f(self.margin_mm / self.sigma_mm), "min_margin_sigma": self.margin_sigma,
            "sigma_mm": self.sigma_mm, "target_mm": self.target_mm,
            "slices": [{k: (f(v) if isinstance(v, float) else v) for k, v in r.items()} for r in self.rows],
        }


def tilted_plane(origin, tilt_deg: float, azimuth_deg: float, normal=None) -> np.ndarray:
    """``fid_T_slice`` of a plane through ``origin`` (fid mm) whose normal is tilted
    ``tilt_deg`` from ``normal`` (default fid +z) towards azimuth ``azimuth_deg``
    (measured in :func:`~ctbot.fiducial.analysis.normal_frame`); x, y in the plane.

    Parameters
    ----------
    origin : array_like, shape (3,)
        A point of the plane, the slice frame's origin, ``fid`` mm.
    tilt_deg : float
        Angle of the plane's normal from ``normal``, degrees.
    azimuth_deg : float
        Direction of the tilt about ``normal``, degrees.
    normal : array_like, shape (3,), optional
        The untilted normal, ``fid`` (default +z).

    Returns
    -------
    ndarray, shape (4, 4)
        ``fid_T_slice``, rigid.

    Examples
    --------
    >>> T = tilted_plane([1.0, 2.0, 3.0], 0.0, 0.0)
    >>> T[:3, 2].tolist(), T[:3, 3].tolist()
    ([0.0, 0.0, 1.0], [1.0, 2.0, 3.0])
    >>> tilted_plane([0, 0, 0], 0.0, 0.0, normal=[0, 1, 0])[:3, 2].tolist()
    [0.0, 1.0, 0.0]
    >>> round(float(np.degrees(np.arccos(tilted_plane([0, 0, 0], 25.0, 70.0)[2, 2]))), 9)
    25.0
    """
    t, a = math.radians(tilt_deg), math.radians(azimuth_deg)
    n = np.array([math.sin(t) * math.cos(a), math.sin(t) * math.sin(a), math.cos(t)])
    x = np.cross([0.0, 1.0, 0.0] if abs(n[1]) < 0.9 else [1.0, 0, 0], n)
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, np.cross(n, x), n])
    if normal is not None:
        T[:3, :3] = normal_frame(normal) @ T[:3, :3]
    T[:3, 3] = np.asarray(origin, float)
    return T


def slicing_normal(design: Design, normal=None) -> np.ndarray:
    """The unit slicing direction: ``normal`` if given (validated), else the design's
    :func:`~ctbot.fiducial.analysis.natural_normal`.

    Parameters
    ----------
    design : Design
        The fiducial design.
    normal : array_like, shape (3,), optional
        A slicing direction, ``fid`` (normalised here).

    Returns
    -------
    ndarray, shape (3,)
        Unit, ``fid``.

    Raises
    ------
    InputError
        A normal that is not 3 finite numbers, or zero.

    Examples
    --------
    >>> from ctbot.fiducial import builtin_design
    >>> d = builtin_design("ctbot-cube")
    >>> slicing_normal(d).tolist(), slicing_normal(d, [0, 3.0, 4.0]).tolist()
    ([0.0, 0.0, 1.0], [0.0, 0.6, 0.8])
    >>> slicing_normal(d, [0, 0, 0])
    Traceback (most recent call last):
    ...
    ctbot.errors.InputError: the slicing normal must be 3 finite numbers, not all zero; got [0.0, 0.0, 0.0]
    """
    if normal is None:
        return natural_normal(design)
    n = np.asarray(normal, float).reshape(-1)
    if n.shape != (3,) or not np.all(np.isfinite(n)) or np.linalg.norm(n) < 1e-9:
        raise InputError(f"the slicing normal must be 3 finite numbers, not all zero; got {n.tolist()}")
    return n / np.linalg.norm(n)


def sample_slices(design: Design, n_heights: int = 9, tilts_deg=(0, 10, 20, 30), azimuths_deg=(0, 90, 180, 270),
                  normal=None, fracs=None):
    """Slice planes through the design: list of (height_mm, tilt_deg, azimuth_deg, fid_T_slice).

    Heights run along the slicing ``normal`` (default: the design's natural one) from
    15 % to 85 % of the body's extent (or at the given fractions ``fracs``); tilts are
    measured from that normal. The slice frame's origin is on the plane at the body's
    centre line, moved ~100 mm in-plane so that the fiducial lies away from pixel (0, 0).

    Parameters
    ----------
    design : Design
        The fiducial design.
    n_heights : int
        Heights sampled (when ``fracs`` is not given).
    tilts_deg, azimuths_deg : sequence of float
        Tilts from the normal and their azimuths, degrees (an untilted plane once).
    normal : array_like, shape (3,), optional
        Slicing direction, ``fid``.
    fracs : sequence of float, optional
        Heights as fractions of the body's extent along the normal.

    Returns
    -------
    list of (float, float, float, ndarray (4, 4))
        Height (mm along the normal), tilt, azimuth, ``fid_T_slice``.

    Examples
    --------
    >>> from ctbot.fiducial import builtin_design
    >>> s = sample_slices(builtin_design("ctbot-cube"), n_heights=3, tilts_deg=(0, 10), azimuths_deg=(0, 90))
    >>> len(s), [(t, a) for _, t, a, _ in s[:3]]
    (9, [(0.0, 0.0), (10.0, 0.0), (10.0, 90.0)])
    """
    n = slicing_normal(design, normal)
    h0, h1 = height_range(design, n)
    c = design.centre()
    out = []
    for frac in (np.linspace(0.15, 0.85, n_heights) if fracs is None else fracs):
        h = h0 + (h1 - h0) * frac
        for tilt in tilts_deg:
            for az in (azimuths_deg if tilt else (0,)):
                T = tilted_plane(c + (h - c @ n) * n, tilt, az, normal=n)
                # put the fiducial ~100 mm from pixel (0, 0), as in a real image
                T[:3, 3] -= 100.0 * (T[:3, 0] + T[:3, 1])
                out.append((float(h), float(tilt), float(az), T))
    return out


def check_design(
    design: Design,
    *,
    sigma_px: float = 0.05,
    pixel_mm: float = 0.5,
    target_mm: float = 80.0,
    max_tre_mm: float = 1.5,
    min_margin_sigma: float = 5.0,
    n_heights: int = 9,
    tilts_deg=(0, 10, 20, 30),
    normal=None,
) -> DesignReport:
    """Check a design for single-slice registration (see the module docstring).

    Parameters
    ----------
    design : Design
    sigma_px, pixel_mm : float
        The stated centroid noise, px, and the pixel size, mm (σ = product).
    target_mm : float
        Distance of the reference target from the fiducial's centre.
    max_tre_mm : float
        Pass threshold for the bound.
    min_margin_sigma : float
        Pass threshold for the ambiguity margin, in centroid standard deviations: a
        rival whose spots fall 5σ RMS away has a chi² ~25 per spot above the truth's.
    normal : array_like (3,), optional
        Slicing direction (fid frame); default the design's natural one, the direction
        its rods cross most (:func:`~ctbot.fiducial.analysis.natural_normal`). Heights
        and tilts are measured along and from it.

    Returns
    -------
    DesignReport
        ``passed`` with the ``reasons`` when not.

    Examples
    --------
    The default design passes; four parallel rods at a square's corners do not:

    >>> from ctbot.fiducial import builtin_design, design_from_dict
    >>> check_design(builtin_design(), n_heights=2, tilts_deg=(0, 20)).passed
    True
    >>> sq = design_from_dict({"name": "square", "rods": [{"id": k, "start": [x, y, 0], "end": [x, y, 40]}
    ...                        for k, x, y in [("a", 0, 0), ("b", 10, 0), ("c", 10, 10), ("d", 0, 10)]]})
    >>> rep = check_design(sq, n_heights=2, tilts_deg=(0,))
    >>> rep.passed, len(rep.parallel), rep.symmetries > 0
    (False, 6, True)
    """

    for name, v in (("sigma_px", sigma_px), ("pixel_mm", pixel_mm), ("target_mm", target_mm),
                    ("max_tre_mm", max_tre_mm), ("min_margin_sigma", min_margin_sigma)):
        if not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
            raise InputError(f"`{name}` must be a positive number, got {v!r}")
    if int(n_heights) < 1:
        raise InputError(f"`n_heights` must be at least 1, got {n_heights}")
    m = len(design.rods)
    n = slicing_normal(design, normal)
    sigma = sigma_px * pixel_mm
    reasons: list[str] = []
    par = parallel_pairs(design)
    cop = coplanar_triples(design)
    sym = symmetries(design, tol_mm=0.05)
    tab = design_tables(design)
    seed = tab.seed_size
    n_quads = math.comb(m, seed)
    good_quads = sum(1 for sc, _ in tab.quads if sc > 1e-3)
    if sym:
        pairs = ", ".join(f"{a}->{b}" for a, b, _ in sym[0] if a != b) or "each rod onto itself, flipped"
        reasons.append(f"symmetric: a rotation or reflection maps the rods onto themselves ({pairs}); "
                       f"two poses explain every slice equally well, registration needs a prior")
    if minimal_set_size(design.directions) == 0:
        reasons.append("degenerate: all rods are parallel; no number of spots determines a pose")
    elif good_quads == 0:
        reasons.append(f"degenerate: no {seed} rods determine a pose in the design's slices "
                       f"(parallel or coplanar rods)")
    c = design.centre()
    targets = c + target_mm * np.vstack([np.eye(3), -np.eye(3)])
    rows = []
    margin, where = np.inf, None
    for h, tilt, az, F in sample_slices(design, n_heights, tilts_deg, normal=n):
        S = invert(F)
        xy, inside, _ = design.intersect_plane(F)
        k = int(inside.sum())
        row: dict[str, Any] = {"height_mm": round(h, 2), "tilt_deg": tilt, "azimuth_deg": az, "rods_cut": k}
        if k >= 3:
            C = crb(design, S, sigma)
            tre = float(np.max(predicted_tre(C, S, targets))) if np.all(np.isfinite(C)) else float("inf")
        else:
            tre = float("inf")
        row["crb_tre_mm"] = tre
        # ambiguity: loose matching of the exact spots, nearest rival interpretation
        rival = float("inf")
        if k >= max(4, seed):
            pts = xy[inside]
            out = match_spots(design, pts, np.full((k, 2), 0.25), model_sigma_mm=0.0)
            for hyp in out.hypotheses:
                same = np.array_equal(np.sort(hyp.rods), np.flatnonzero(inside)) and np.allclose(
                    hyp.slice_T_fid, S, atol=1e-3)
                if not same and hyp.n_rods >= k:
                    rival = min(rival, hyp.refinement.rms_mm)
        row["rival_rms_mm"] = rival
        if rival < margin:
            margin, where = rival, {"height_mm": round(h, 2), "tilt_deg": tilt, "azimuth_deg": az}
        rows.append(row)
    need = min(max(5, seed), m)
    full = [r for r in rows if r["rods_cut"] >= need]
    if not full:
        reasons.append(f"no sampled slice cuts {need} rods: the rods do not span the body's height along "
                       f"the slicing normal {np.round(n, 3).tolist()}; try another --normal")
    else:
        good = sum(r["crb_tre_mm"] <= max_tre_mm for r in full)
        if good < 0.9 * len(full):
            worst = max(r["crb_tre_mm"] for r in full)
            reasons.append(
                f"inaccurate: the predicted error of a target {target_mm:.0f} mm away exceeds {max_tre_mm} mm in "
                f"{len(full) - good} of {len(full)} slices (worst {worst:.2f} mm at {sigma:.3f} mm centroid noise)")
    if not sym and margin < min_margin_sigma * sigma:
        reasons.append(
            f"ambiguous: in some slices another interpretation of the spots fits within {margin:.3f} mm RMS "
            f"(at height {where['height_mm']} mm, tilt {where['tilt_deg']} deg); at least {min_margin_sigma:g} "
            f"centroid sigmas ({min_margin_sigma * sigma:.3f} mm) needed")
    return DesignReport(
        design=design.name, n_rods=m, passed=not reasons, reasons=reasons, parallel=par, coplanar=cop,
        symmetries=len(sym), well_conditioned_quads=good_quads, quads=n_quads, seed_size=seed, normal=n.tolist(),
        family_normal=None if family_normal(design.directions) is None else family_normal(design.directions).tolist(),
        margin_mm=float(margin),
        margin_where=where, margin_sigma=min_margin_sigma, sigma_mm=sigma, target_mm=target_mm, rows=rows,
    )
