"""Register one slice: spots → matched rods → refined pose → quality gate → result.

Three entry points, from the most to the least processed input:

- :func:`register_spots` — spot centres (row, col) in px with the pixel spacing
  and the slice's ``patient_T_slice`` (e.g. from a SPOTS.json, :func:`load_spots_json`).
- :func:`register_slice` — a :class:`~ctbot.imaging.slice.CTSlice`: detects the
  spots, then as above.
- :func:`register` — a DICOM (or NRRD) file path, a CTSlice, or spots: the one
  function most callers need.

Centroid noise ``sigma_px``: the detector's per-spot estimate when there is one,
else ``DEFAULT_SIGMA_PX`` (0.15 px, typical of sub-pixel centroids of 1 mm rods
in CT); floored at ``SIGMA_FLOOR_PX`` (0.02 px: no detector is better than that on
real data; the covariance is further scaled up when the residuals say the noise
is larger). When the best fit's reduced chi² exceeds ``NOISE_RESCALE_CHI2`` (4,
with at least 4 degrees of freedom), the noise of the whole slice is scaled by
``sqrt(chi²/dof)`` (at most 20×) and the search repeated. It sets the match tolerances
(see :mod:`ctbot.registration.match`), the residual weights and the covariance.

Examples
--------
>>> import numpy as np
>>> from ctbot.fiducial import builtin_design
>>> d = builtin_design()
>>> fid_T_slice = np.eye(4); fid_T_slice[:3, 3] = [-90.0, -80.0, 20.0]
>>> xy, _, _ = d.intersect_plane(fid_T_slice)
>>> rc = np.vstack([xy, [[30.0, 40.0]]])[:, ::-1] / 0.5      # 0.5 mm pixels, one outlier
>>> res = register_spots(rc, (0.5, 0.5), d, sigma_px=0.02)
>>> res.status, res.n_rods, len(res.unmatched_rc)
('ok', 6, 1)
>>> bool(np.allclose(res.patient_T_fid, np.linalg.inv(fid_T_slice), atol=1e-6))
True
"""

from __future__ import annotations

import logging
import math
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ctbot.errors import InputError
from ctbot.fiducial.design import Design, load_design
from ctbot.schemas import SpotsFile, parse
from ctbot.transforms import invert, read_json
from ctbot.registration.match import _pose_distance_mm, match_spots
from ctbot.registration.refine import adjoint, point_covariance, predict_spots
from ctbot.registration.nwire import cross_check, n_patterns
from ctbot.stats import radial_quantiles
from ctbot.registration.result import AMBIGUOUS, FAILED, OK, QualityGate, RegistrationResult

__all__ = [
    "register",
    "register_frames",
    "register_spots",
    "register_slice",
    "make_prior",
    "load_spots_json",
    "DEFAULT_SIGMA_PX",
    "SIGMA_FLOOR_PX",
    "AMBIGUITY_DELTA_CHI2",
]

log = logging.getLogger(__name__)

DEFAULT_SIGMA_PX = 0.15
SIGMA_FLOOR_PX = 0.02
MAX_SIGMA_PX = 0.25  # spots less precise than this are not rod cuts (fragments of bone, streaks)
NOISE_RESCALE_CHI2 = 4.0  # reduced chi² above which the detector's sigma is rescaled from the data
NOISE_RESCALE_MAX = 20.0  # ... by at most this factor
AMBIGUITY_DELTA_CHI2 = 25.0  # a rival within this chi² of the best is "equally good" (5σ evidence otherwise)


def make_prior(
    patient_T_slice=None,
    *,
    z_axis_patient=None,
    z_angle_deg: float = 90.0,
    approx_patient_T_fid=None,
    tol_mm: float = 20.0,
    tol_deg: float = 20.0,
) -> Callable[[np.ndarray], bool] | None:
    """A prior on the pose, as a predicate on ``slice_T_fid`` for the matcher.

    Parameters
    ----------
    patient_T_slice : (4, 4), the slice's geometry (identity when omitted).
    z_axis_patient : (3,), optional
        Expected direction of the fiducial's +z axis in the patient frame; poses whose
        +z is more than ``z_angle_deg`` away are rejected. ``"normal"`` means the slice
        normal (e.g. "the frame's +z points along the slice normal within 90°").
    approx_patient_T_fid : (4, 4), optional
        An approximate pose: the fiducial's centre must lie within ``tol_mm`` and its
        rotation within ``tol_deg`` of it.

    Returns
    -------
    callable or None (no prior given)

    Examples
    --------
    A prior that the fiducial's +z points along patient +z within 30°:

    >>> prior = make_prior(z_axis_patient=[0, 0, 1.0], z_angle_deg=30.0)
    >>> prior(np.eye(4)), prior(np.diag([1.0, -1, -1, 1]))   # the second pose is flipped over
    (True, False)
    >>> make_prior() is None
    True
    """
    P = np.eye(4) if patient_T_slice is None else np.asarray(patient_T_slice, float)
    if P.shape != (4, 4):
        raise InputError(f"`patient_T_slice` must have shape (4, 4), got {P.shape}")
    tests = []
    if z_axis_patient is not None:
        if isinstance(z_axis_patient, str):
            if z_axis_patient != "normal":
                raise InputError(f"`z_axis_patient` must be 3 numbers or 'normal', got {z_axis_patient!r}")
            z = P[:3, 2].copy()
        else:
            z = np.asarray(z_axis_patient, float).reshape(-1)
            if z.shape != (3,) or not np.all(np.isfinite(z)) or np.linalg.norm(z) < 1e-9:
                raise InputError(f"`z_axis_patient` must be a non-zero 3-vector, got {z_axis_patient!r}")
        z = z / np.linalg.norm(z)
        if not 0 < z_angle_deg <= 180:
            raise InputError(f"`z_angle_deg` must be in (0, 180], got {z_angle_deg}")
        cos_max = np.cos(np.radians(z_angle_deg))

        def z_test(S):
            zf = (P[:3, :3] @ S[:3, :3])[:, 2]
            return float(zf @ z) > cos_max

        tests.append(z_test)
    if approx_patient_T_fid is not None:
        A = np.asarray(approx_patient_T_fid, float)
        if A.shape != (4, 4) or not np.all(np.isfinite(A)):
            raise InputError(f"`approx_patient_T_fid` must be a finite (4, 4) matrix, got shape {A.shape}")
        if tol_mm <= 0 or tol_deg <= 0:
            raise InputError(f"prior tolerances must be positive, got {tol_mm} mm, {tol_deg} deg")

        def pose_test(S):
            T = P @ S
            dR = A[:3, :3].T @ T[:3, :3]
            ang = np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1)))
            return ang <= tol_deg and np.linalg.norm(T[:3, 3] - A[:3, 3]) <= tol_mm

        tests.append(pose_test)
    if not tests:
        return None
    return lambda S: all(t(S) for t in tests)


def _as_rc(rc_img) -> np.ndarray:
    rc = np.asarray(rc_img, float)
    if rc.ndim == 1 and rc.size == 0:
        rc = rc.reshape(0, 2)
    if rc.ndim != 2 or rc.shape[1] != 2:
        raise InputError(f"`rc_img` must have shape (N, 2) (row, col), got {rc.shape}")
    if not np.all(np.isfinite(rc)):
        raise InputError("`rc_img` contains NaN or infinite values")
    return rc


def _sigma_colrow(sigma_px, n: int) -> np.ndarray:
    """Per-spot sigma (n, 2) [col, row] px from None, a number, (n,) or (n, 2); NaN -> default."""
    if sigma_px is None:
        return np.full((n, 2), DEFAULT_SIGMA_PX)
    try:
        s = np.asarray(sigma_px, float)
    except (TypeError, ValueError):
        raise InputError(f"`sigma_px` must be numbers, got {sigma_px!r}") from None
    if s.ndim == 0:
        s = np.full((n, 2), float(s))
    elif s.shape == (n,):
        s = np.repeat(s[:, None], 2, axis=1)
    elif s.shape != (n, 2):
        raise InputError(f"`sigma_px` must be one number, ({n},) or ({n}, 2) [col, row], got shape {s.shape}")
    s = np.where(np.isnan(s), DEFAULT_SIGMA_PX, s)
    if not np.all(np.isfinite(s)) or np.any(s < 0):
        raise InputError("`sigma_px` must be finite and non-negative")
    return np.maximum(s, SIGMA_FLOOR_PX)


def prepare_spots(rc_img, pixel_spacing, patient_T_slice=None, sigma_px=None, max_sigma_px=None):
    """Validate one slice's spots and put them in the slice frame.

    Returns
    -------
    rc : (N, 2) row, col px;  sp : (2,) [row mm, col mm];  patient_T_slice : (4, 4);
    sig_px : (N,) each spot's larger sigma, px;  cand : (K,) indices of the spots that may
    be rod cuts (``sig_px <= max_sigma_px``);  xy : (K, 2) their centres, slice mm;
    sig_xy : (K, 2) their sigma along slice x and y, mm.

    Raises
    ------
    InputError
        Naming the argument and what came.
    """
    rc = _as_rc(rc_img)
    sp = np.asarray(pixel_spacing, float).reshape(-1)
    if sp.shape != (2,) or not np.all(np.isfinite(sp)) or np.any(sp <= 0):
        raise InputError(f"`pixel_spacing` must be 2 positive numbers [row mm, col mm], got {sp.tolist()}")
    P = np.eye(4) if patient_T_slice is None else np.asarray(patient_T_slice, float)
    if P.shape != (4, 4) or not np.all(np.isfinite(P)):
        raise InputError(f"`patient_T_slice` must be a finite (4, 4) matrix, got shape {P.shape}")
    sig2 = _sigma_colrow(sigma_px, len(rc))  # (n, 2) px along col and row
    sig_px = sig2.max(axis=1)  # the larger axis, for the per-spot tests
    spacing_xy = np.array([sp[1], sp[0]])
    cand = np.flatnonzero(sig_px <= (np.inf if max_sigma_px is None else max_sigma_px))  # spots that may be rod cuts
    return rc, sp, P, sig_px, cand, rc[cand, ::-1] * spacing_xy, sig2[cand] * spacing_xy[None, :]


def register_spots(
    rc_img,
    pixel_spacing,
    design: Design | str | None = None,
    *,
    patient_T_slice=None,
    sigma_px=None,
    gate: QualityGate | None = None,
    prior: Callable | None = None,
    prior_z: Any = None,
    prior_z_angle_deg: float = 90.0,
    approx_patient_T_fid=None,
    prior_tol_mm: float = 20.0,
    prior_tol_deg: float = 20.0,
    gate_sigma: float = 4.0,
    slice_thickness: float | None = None,
    spot_extent_mm=None,
    check_unseen: bool = True,
    ambiguity_delta_chi2: float = AMBIGUITY_DELTA_CHI2,
    max_sigma_px: float | None = None,
    input_name: str = "",
    timing_ms: dict | None = None,
    respot: Callable | None = None,
) -> RegistrationResult:
    """Register from spot centres.

    Parameters
    ----------
    rc_img : array_like, shape (N, 2)
        Spot centres (row, col), px, ``img`` frame.
    pixel_spacing : (row_mm, col_mm)
    design : Design, path, built-in name or None (the default, ``ctbot-facecube``)
    patient_T_slice : (4, 4), optional (identity: results in the slice frame)
    sigma_px : float or array_like (N,) or (N, 2), optional
        Centroid standard deviation per spot, px: one number, one per spot, or
        ``[col, row]`` per spot (anisotropic); NaN entries take ``DEFAULT_SIGMA_PX``, as
        does ``None``. Floored at ``SIGMA_FLOOR_PX``.
    gate : QualityGate, optional
    prior : callable, optional
        A predicate on ``slice_T_fid`` (see :func:`make_prior`); or give
        ``prior_z`` (3-vector or ``"normal"``) / ``approx_patient_T_fid`` directly.
    gate_sigma : float
        Mahalanobis gate for a spot to explain a rod.
    slice_thickness : float, optional
        The slab (mm): the footprint check and the advice of a failure's reason.
    spot_extent_mm : array_like (N, 2), optional
        Each spot's measured length and width (mm, as the detector gives them): a matched
        spot much larger than its rod's predicted footprint (merged with a blob or with
        another rod) is left out.
    check_unseen : bool
        Refuse an ``ok`` pose that puts a rod across the slice, inside the spots' area, where
        no spot was given (a chance fit of clutter, or a broken rod). ``register_slice``
        makes this check on the image instead.
    ambiguity_delta_chi2 : float
        A rival with as many rods and a chi² within this of the best makes the result
        ``ambiguous``.
    max_sigma_px : float, optional
        Spots whose own centroid uncertainty exceeds this (px) are not considered as
        rod cuts; they are reported unmatched. :func:`register_slice` sets it to
        ``MAX_SIGMA_PX`` for ctbot's CT detector (a rod cut there is a compact,
        high-contrast spot: ~0.01-0.05 px; fragments of bone edges or streaks come at
        0.3-1 px). Spots given with their own sigma (ultrasound, MR, another detector)
        are all considered by default: what is precise depends on the modality.
    respot : callable, optional
        ``respot(slice_T_fid, rods, spot_indices) -> FootprintFit``: re-estimate the matched
        spots once a pose is fitted (:func:`register_slice` removes what the pose predicts
        around each rod from the image first, :mod:`ctbot.imaging.footprint`); the pose is
        refitted on the new centres, spots cut by the image edge or holding a rod's end are
        left out.

    Returns
    -------
    RegistrationResult
        Never raises for a registration that does not succeed: the status says it.

    Raises
    ------
    InputError, DesignError
        Malformed arguments.

    Examples
    --------
    The six spots an axial slice at fid z = 20 mm makes, 0.5 mm pixels: the pose comes back.

    >>> from ctbot.fiducial import builtin_design
    >>> d = builtin_design()
    >>> fid_T_slice = np.eye(4); fid_T_slice[:3, 3] = [-60.0, -60.0, 20.0]
    >>> xy, inside, _ = d.intersect_plane(fid_T_slice)
    >>> rc = xy[inside][:, ::-1] / 0.5                      # slice (x, y) mm -> (row, col) px
    >>> res = register_spots(rc, (0.5, 0.5), d, sigma_px=0.05)
    >>> res.status, res.n_rods, bool(np.allclose(res.patient_T_fid[:3, 3], [60.0, 60.0, -20.0], atol=1e-6))
    ('ok', 6, True)
    >>> register_spots(rc[:3], (0.5, 0.5), d).reason  # doctest: +ELLIPSIS
    'Only 3 bright spot(s) found in the slice; at least 4 rod cross-sections of the fiducial are needed...'
    """
    t0 = time.perf_counter()
    design = load_design(design)
    gate = gate or QualityGate()
    rc, sp, P, sig_px, cand, xy, sig_xy = prepare_spots(rc_img, pixel_spacing, patient_T_slice, sigma_px, max_sigma_px)
    n = len(rc)
    if prior is None:
        prior = make_prior(P, z_axis_patient=prior_z, z_angle_deg=prior_z_angle_deg,
                           approx_patient_T_fid=approx_patient_T_fid, tol_mm=prior_tol_mm, tol_deg=prior_tol_deg)
    m_rods = len(design.rods)
    need = gate.rods_needed(m_rods)
    timing = dict(timing_ms or {})
    res = RegistrationResult(FAILED, input=input_name, unmatched_rc=rc, design_name=design.name, gate=gate,
                             sigma_px=float(np.sort(sig_px)[(n - 1) // 2:n // 2 + 1].mean()) if n else float("nan"))  # the median

    t1 = time.perf_counter()
    outcome = match_spots(design, xy, sig_xy, min_rods=4, gate_sigma=gate_sigma, prior=prior)
    # The detector's sigma may be optimistic (MR, elongated spots, a design known less
    # well than its file says). When the best fit with enough redundancy says so, the
    # noise is rescaled by the square root of its reduced chi² and the search repeated,
    # so tolerances, weights and covariance follow the data. One scale for the whole
    # slice: a wrong hypothesis cannot widen its own gate.
    scale = 1.0
    b = outcome.best
    ext = None
    if spot_extent_mm is not None:
        ext = np.asarray(spot_extent_mm, float).reshape(-1, 2)
        if ext.shape != (n, 2):
            raise InputError(f"`spot_extent_mm` must have shape ({n}, 2), got {ext.shape}")
        ext = ext[cand]

    robust_done: dict = {}  # (hypothesis, noise scale) -> result: the rescale test's run is reused

    def robust(h, s):
        """The hypothesis without the spots its other rods disagree with, and those spots."""
        key = (id(h), s)
        if key not in robust_done:
            hr, dropped = h, []
            if ext is not None:
                hr, dropped = _drop_misshapen(design, hr, ext, xy, sig_xy * s, slice_thickness, sp, need)
            alts = []
            if hr.n_rods >= need:
                hr, more, alts = _drop_inconsistent(design, hr, xy, sig_xy * s, need)
                dropped = dropped + more
            robust_done[key] = (h, hr, dropped, alts)  # h kept alive so its id is not reused
        return robust_done[key][1:3]

    def drop_rivals(h, s):
        """Refits of ``robust(h, s)`` that left out another spot and fit as well."""
        robust(h, s)
        return robust_done[(id(h), s)][3]

    def misfit(h):
        return h.refinement.dof >= 4 and h.chi2 / h.refinement.dof > NOISE_RESCALE_CHI2

    # One bad spot (merged with a blob, on a streak) must not inflate every other spot's
    # noise: the data-driven rescale is only for a misfit the robust step cannot explain.
    def explained(h):
        # by one spot: two or more spots off in one slice say the noise model is (a merged
        # spot and a streak are rare together; centroids all biased by the same artefact are not)
        hr, out = robust(h, 1.0)
        return hr.n_rods >= need and not misfit(hr) and len(out) <= 1

    if b is not None and misfit(b) and not explained(b):
        scale = float(min(np.sqrt(b.chi2 / b.refinement.dof), NOISE_RESCALE_MAX))
        log.info("centroid noise rescaled x%.1f from the data (reduced chi2 %.1f)", scale, b.chi2 / b.refinement.dof)
        rescaled = match_spots(design, xy, sig_xy * scale, min_rods=4, gate_sigma=gate_sigma, prior=prior)
        rescaled.refine_s += outcome.refine_s
        outcome = rescaled
        res.sigma_px = res.sigma_px * scale
    t2 = time.perf_counter()
    # refinement is interleaved with the search: its share is timed there and split off
    timing["refine"] = outcome.refine_s * 1e3
    timing["match"] = (t2 - t1) * 1e3 - timing["refine"]
    res.stats = {"hypotheses": outcome.n_hypotheses, "refined": outcome.n_refined, "stages": outcome.stages,
                 "rejected_by_prior": outcome.rejected_by_prior, "noise_scale": scale}

    def finish(r):
        timing["total"] = timing.get("read", 0.0) + timing.get("detect", 0.0) + (time.perf_counter() - t0) * 1e3
        r.timing_ms = {k: timing.get(k, 0.0) for k in ("read", "detect", "match", "refine", "total")}
        return r

    best = outcome.best
    if outcome.incomplete:
        res.reason = (f"Too many bright spots near the fiducial ({len(cand)}) to compare every interpretation in "
                      f"time; no pose is given. Remove metal or contrast from the field, or give a prior.")
        return finish(res)
    if best is None:
        if outcome.rejected_by_prior:
            res.reason = (f"Fiducial poses were found but none agrees with the prior given "
                          f"({outcome.rejected_by_prior} rejected); check the prior.")
        elif len(cand) < 4:
            res.reason = (f"Only {len(cand)} bright spot(s) found in the slice; at least 4 rod cross-sections of the "
                          f"fiducial are needed. Is the fiducial in this slice?")
        else:
            res.reason = (f"The {n} bright spots found do not match the fiducial '{design.name}' "
                          f"(no 4 of its {m_rods} rods fit): the fiducial may not be in this slice, or the "
                          f"design file is not the one mounted.")
        return finish(res)

    # the chosen interpretation, described
    _describe(res, design, best, rc, cand, sp, P, gate, sig_xy * scale)
    if best.n_rods < need:  # too few rods is the reason, whether or not other too-few-rod fits tie with it
        res.reason = (f"Only {best.n_rods} of the fiducial's {m_rods} rods were found in the slice; at least "
                      f"{need} are required for a reliable pose. Rescan through the middle of the fiducial.")
        res.patient_T_fid = None
        return finish(res)
    # a spot the other rods disagree with (merged with a blob or another rod, biased by a
    # streak) is left out and the pose refitted from the rest
    hyp, dropped = robust(best, scale)
    if not dropped:
        rivals = [h for h in outcome.hypotheses[1:]
                  if h.n_rods == best.n_rods and h.chi2 <= best.chi2 + ambiguity_delta_chi2
                  and h.refinement.rms_mm <= gate.max_rms_mm]
    else:
        # the winner lost spots: every interpretation that explains as many rods as it now
        # does is a rival, judged as it was (each without its own inconsistent spots). A
        # wrong reading with one more rod and a bad spot must not beat, unchallenged, right
        # ones that fit the rest (the Z-frame's twin, 113 mm off, won so)
        rivals = []
        for h in outcome.hypotheses[1:]:
            if h.n_rods < hyp.n_rods:
                continue
            r = robust(h, scale)[0] if h.n_rods > hyp.n_rods else h
            if (r.n_rods >= hyp.n_rods and r.chi2 <= hyp.chi2 + ambiguity_delta_chi2
                    and r.refinement.rms_mm <= gate.max_rms_mm
                    and _pose_distance_mm(design, r.refinement.slice_T_fid, hyp.refinement.slice_T_fid) > 1.0):
                rivals.append(r)
    if not rivals and dropped:
        alts = drop_rivals(best, scale)
        if alts:
            return finish(_which_spot(res, design, hyp, alts, P))
    if rivals:
        res.status = AMBIGUOUS
        res.candidates = [P @ h.slice_T_fid for h in [best] + rivals]
        res.reason = (f"{len(rivals) + 1} different fiducial poses fit the spots equally well ({best.n_rods} rods "
                      f"each): the design looks symmetric from this slice. Give a prior (expected direction of "
                      f"the fiducial's z axis, or an approximate pose) to choose.")
        res.patient_T_fid = None
        return finish(res)
    if respot is not None and hyp.n_rods >= need:
        # the slice's noise scale stays as the search decided it: the spots are measured
        # again, the evidence that their sigma is optimistic is not undone by it
        hyp, rc, xy, sig_scaled, more, res.sigma_px, alts = _respot(design, hyp, respot, rc, cand, xy,
                                                                    sig_xy * scale, sp, slice_thickness, need,
                                                                    res.sigma_px, ext)
        sig_xy = sig_scaled / scale
        res.stats["respot"] = True
        dropped = dropped + more
        if alts:
            _describe(res, design, hyp, rc, cand, sp, P, gate, sig_xy * scale)
            return finish(_which_spot(res, design, hyp, alts, P))
        if not dropped:  # (with spots left out, described below)
            _describe(res, design, hyp, rc, cand, sp, P, gate, sig_xy * scale)
    elif hyp.n_rods >= need:
        res.stats["respot"] = False  # the re-measurement would run here: none was given
    if dropped:
        res.stats["dropped_spots"] = dropped
        _describe(res, design, hyp, rc, cand, sp, P, gate, sig_xy * scale)
        left = "; ".join(f"rod {d['rod']} ({d['why']})" for d in dropped)
        if hyp.n_rods < need:
            res.reason = (f"Only {hyp.n_rods} of the fiducial's {m_rods} rods have spots consistent with one pose; "
                          f"left out: {left}, probably touching another bright object. At least {need} are "
                          f"required. Rescan through the middle of the fiducial, away from other metal.")
            res.patient_T_fid = None
            return finish(res)
    # quality gate
    if res.rms_mm > gate.max_rms_mm or res.rms_px > gate.max_rms_px:
        res.reason = (f"The rods' spots do not sit where the fitted fiducial puts them (RMS misfit "
                      f"{res.rms_mm:.2f} mm = {res.rms_px:.2f} px, limit {gate.max_rms_mm} mm / "
                      f"{gate.max_rms_px} px): a bent rod, patient motion or a wrong design file.")
    elif (not np.isfinite(res.predicted_tre99_mm) or res.predicted_tre99_mm > gate.max_tre99_mm
          or res.predicted_tre_mm > gate.max_tre_mm):
        res.reason = (f"The pose is too uncertain: a target {gate.tre_distance_mm:.0f} mm from the fiducial "
                      f"could be off by {res.predicted_tre99_mm:.2f} mm (99 % bound; limit {gate.max_tre99_mm} mm). "
                      + _uncertainty_advice(res, m_rods, sp, slice_thickness))
    else:
        res.status = OK
        if check_unseen:
            _check_unseen_spots(design, res, rc, sp, sig_px, slice_thickness)
    if res.status == OK and n_patterns(design):
        _cross_check_nwire(design, res, hyp, xy)
    if res.status != OK:
        res.patient_T_fid = None
    return finish(res)


def _cross_check_nwire(design: Design, res: RegistrationResult, hyp, xy) -> None:
    """Report how far the N-wire ratio method's pose is from the line fit's, on the same labels.

    A report, not a gate: the ratio method uses one point per N and is far noisier
    (and, in thin phantoms, far from linear: its own error is often 5-30 mm 80 mm away
    where the fit's is 1-2 mm), so a disagreement mostly says the ratio method is off.
    What matters is done in the matcher: the ratio pose is refined as one more start,
    so a better optimum it leads to is found, and a tie is reported as ambiguous.
    """
    cc = cross_check(design, xy, hyp.assign, hyp.slice_T_fid)
    if cc is not None:
        res.cross_check = cc


DROP_ALPHA = 1e-3  # false-alarm rate per slice of the leave-one-out test


def _drop_inconsistent(design, hyp, xy, sig_xy, need: int, delta_chi2: float = AMBIGUITY_DELTA_CHI2):
    """Leave out, one at a time, matched spots whose deleted residual fails a χ²₂ test at
    ``DROP_ALPHA`` (Bonferroni over the spots), refitting after each; stops below
    ``need`` rods. Returns (hypothesis, [{"rod", "why"}...], rivals).

    Of the spots that fail the test, the one whose leaving out fits the rest best goes. A
    biased spot the pose rests on pulls the fit towards itself, and then good spots fail
    the test too: when leaving out another one instead fits as well (its refit passes the
    test, χ² within ``delta_chi2`` of the chosen) and puts the fiducial more than 1 mm
    elsewhere, which spot is wrong cannot be told. Those refits are the ``rivals``, each
    ``(rod left out instead, rod left out, hypothesis)`` (the caller says ``ambiguous``).
    Before, the best-fitting removal was taken: in a real CT slice a rod's spot merged with
    bone stayed, a good one went, and the result was ``ok`` 2.8 mm off 80 mm away.
    """
    from ctbot.registration.match import Hypothesis
    from ctbot.registration.refine import deleted_residuals, refine_pose

    dropped, rivals = [], []
    while hyp.n_rods > 4 and hyp.refinement.dof > 2:
        rods, spots = hyp.rods, hyp.spots
        S = hyp.refinement.slice_T_fid
        t = deleted_residuals(design, S, rods, xy[spots], sig_xy[spots])
        limit = 2.0 * math.log(len(rods) / DROP_ALPHA)  # χ²₂ quantile at 1 - alpha/K
        fail = np.flatnonzero(np.isfinite(t) & (t > limit))
        if not len(fail):
            break
        refits = {}
        for i in fail:
            keep = np.delete(np.arange(len(rods)), i)
            try:
                refits[i] = refine_pose(design, xy[spots[keep]], sig_xy[spots[keep]], rods[keep], S)
            except Exception:  # noqa: BLE001 - a refit that cannot be done is no way out
                pass
        if not refits:
            break
        i = min(refits, key=lambda j: refits[j].chi2)
        ref = refits[i]
        dropped.append({"rod": design.rods[rods[i]].id, "why": f"{math.sqrt(t[i]):.0f} sigma from where the other rods put it"})
        for j, rj in refits.items():
            if j == i or rj.chi2 > ref.chi2 + delta_chi2:
                continue
            kj = np.delete(np.arange(len(rods)), j)
            tj = deleted_residuals(design, rj.slice_T_fid, rods[kj], xy[spots[kj]], sig_xy[spots[kj]])
            if (np.all(~np.isfinite(tj) | (tj <= 2.0 * math.log(len(kj) / DROP_ALPHA)))
                    and _pose_distance_mm(design, rj.slice_T_fid, ref.slice_T_fid) > 1.0):
                a = hyp.assign.copy()
                a[rods[j]] = -1
                rivals.append((design.rods[rods[j]].id, design.rods[rods[i]].id, Hypothesis(a, rj)))
        assign = hyp.assign.copy()
        assign[rods[i]] = -1
        hyp = Hypothesis(assign, ref)
        if hyp.n_rods < need:
            break
    return hyp, dropped, rivals


FOOTPRINT_SLACK_MM = 1.5  # blur and threshold allowance on each of a spot's two extents


def _drop_misshapen(design, hyp, ext, xy, sig_xy, slice_thickness, sp, need: int):
    """Leave out matched spots much larger than the footprint their rod makes at the fitted
    pose (an ellipse of axes d and d/cos θ, smeared by T tan θ across the slab), refit.
    Returns (hypothesis, [{"rod", "why"}...])."""
    from ctbot.registration.match import Hypothesis
    from ctbot.registration.refine import refine_pose

    T = float(slice_thickness) if slice_thickness is not None and np.isfinite(slice_thickness) else 1.0
    S = hyp.refinement.slice_T_fid
    rods, spots = hyp.rods, hyp.spots
    d_s = design.directions[rods] @ S[:3, :3].T
    cz = np.clip(np.abs(d_s[:, 2]), 1e-3, 1.0)
    tan = np.sqrt(1 - cz**2) / cz
    diam = design.diameters[rods]
    slack = FOOTPRINT_SLACK_MM + 1.5 * max(sp)
    length_max = diam / cz + T * tan + slack
    width_max = diam + slack
    bad = (ext[spots, 0] > length_max) | (ext[spots, 1] > width_max)
    if not bad.any():
        return hyp, []
    dropped = [{"rod": design.rods[rods[i]].id,
                "why": f"its spot is {ext[spots[i], 0]:.1f} x {ext[spots[i], 1]:.1f} mm, the rod makes at most "
                       f"{length_max[i]:.1f} x {width_max[i]:.1f} mm"} for i in np.flatnonzero(bad)]
    assign = hyp.assign.copy()
    assign[rods[bad]] = -1
    keep = ~bad
    if keep.sum() < max(need, 4):
        return Hypothesis(assign, hyp.refinement), dropped
    ref = refine_pose(design, xy[spots[keep]], sig_xy[spots[keep]], rods[keep], S)
    return Hypothesis(assign, ref), dropped


def _slab_mm(slice_thickness) -> float:
    """The slab, mm: the slice thickness, or 1 mm when it is unknown or not positive."""
    t = slice_thickness
    return float(t) if t is not None and np.isfinite(t) and t > 0 else 1.0


def cut_ends(design, S, rods, slice_thickness) -> np.ndarray:
    """Mask of ``rods`` whose cylinder the slab does not cross whole at pose ``S`` (the
    slab holds a rod's end: its spot is a partial, biased footprint).

    Parameters
    ----------
    design : Design
    S : (4, 4) slice_T_fid
    rods : (K,) rod indices
    slice_thickness : float or None (1 mm when unknown)

    Returns
    -------
    ndarray of bool (K,)

    Examples
    --------
    >>> from ctbot.fiducial import builtin_design
    >>> d = builtin_design()                       # rods along z from 0 to 40 mm
    >>> S = np.eye(4); S[:3, 3] = [-15.0, -15.0, -20.0]   # the slice at fid z = 20
    >>> cut_ends(d, S, np.arange(6), 1.0).tolist()
    [False, False, False, False, False, False]
    >>> S[2, 3] = -0.3                             # at fid z = 0.3: every rod's end in the slab
    >>> bool(cut_ends(d, S, np.arange(6), 1.0).all())
    True
    """
    _, lam, _ = predict_spots(design, S)
    d_s = design.directions[rods] @ S[:3, :3].T
    cz = np.clip(np.abs(d_s[:, 2]), 1e-6, 1.0)
    reach = _slab_mm(slice_thickness) / 2 / cz + design.diameters[rods] / 2 * np.sqrt(1 - cz**2) / cz
    length = np.array([design.rods[i].length for i in rods])
    return ~((lam[rods] - reach >= 0) & (lam[rods] + reach <= length))


def respot_outcome(design, S, rods, fit, slice_thickness):
    """What a re-measurement of the spots of ``rods`` (a FootprintFit, at pose ``S``) gives the
    fit: ``(ok, bad, whys)`` — the spots with a new centre, those to leave out (cut by the
    image's edge, or holding their rod's end inside the slab: :func:`cut_ends`), and why
    each of those is left out. The single-slice and the joint registration use it.

    Parameters
    ----------
    design : Design
    S : (4, 4) slice_T_fid
    rods : (K,) rod indices
    fit : FootprintFit of the K spots
    slice_thickness : float or None

    Returns
    -------
    ok, bad : ndarray of bool (K,)
    whys : list of str, one per ``bad`` spot

    Examples
    --------
    >>> from ctbot.fiducial import builtin_design
    >>> from ctbot.imaging.footprint import FootprintFit
    >>> d = builtin_design()
    >>> S = np.eye(4); S[:3, 3] = [-15.0, -15.0, -20.0]
    >>> fit = FootprintFit(np.zeros((2, 2)), np.zeros((2, 2)), np.array([True, True]), np.array([False, True]),
    ...                    np.zeros(2))
    >>> ok, bad, whys = respot_outcome(d, S, np.array([0, 1]), fit, 1.0)
    >>> ok.tolist(), bad.tolist(), whys
    ([True, False], [False, True], ["its spot is cut by the image's edge"])
    """
    ok = fit.ok & ~fit.truncated
    bad = fit.truncated | cut_ends(design, S, rods, slice_thickness)
    whys = ["its spot is cut by the image's edge" if fit.truncated[i] else
            "the slab holds the rod's end: its spot is partial" for i in np.flatnonzero(bad)]
    return ok, bad, whys


def respot_sigma(design, sig_xy, misfit_rc_px, pixel_spacing, width_mm=None) -> np.ndarray:
    """The sigma of re-measured centres (slice x, y, mm), from the detector's (``sig_xy``,
    mm) and the footprint fit's misfit (``misfit_rc_px``, row/col px):
    :func:`ctbot.imaging.footprint.centre_sigma` with the detector's sampling and clipping
    floor kept whole and its large-spot floor under the misfit (both from the spots' measured
    widths ``width_mm``, :func:`ctbot.imaging.detect.sigma_floor_px`); without widths the
    whole of the detector's sigma is scaled. One rule for one slice and for a joint
    registration's views.

    Parameters
    ----------
    design : Design
    sig_xy : array_like (K, 2)
        The detector's sigma of each spot along slice x and y, mm.
    misfit_rc_px : array_like (K, 2)
        :attr:`ctbot.imaging.footprint.FootprintFit.misfit_sigma_px` (row, col px; NaN: 0).
    pixel_spacing : (row mm, col mm)
    width_mm : array_like (K,), optional
        The detector's measured spot widths.

    Returns
    -------
    ndarray (K, 2), mm

    Examples
    --------
    >>> from ctbot.fiducial import load_design
    >>> d = load_design("ctbot-cube")
    >>> s = respot_sigma(d, [[0.05, 0.05]], [[0.0, 0.0]], (0.5, 0.5), width_mm=[1.0])
    >>> bool(s[0, 0] < 0.05), bool(s[0, 0] > 0.6 * 0.05)     # the floor kept whole: above 0.6x
    (True, True)
    """
    from ctbot.imaging.detect import sigma_floor_px
    from ctbot.imaging.footprint import centre_sigma

    sp = np.asarray(pixel_spacing, float).reshape(2)
    spacing_xy = np.array([sp[1], sp[0]])
    sig_xy = np.asarray(sig_xy, float).reshape(-1, 2)
    misfit_xy = np.asarray(misfit_rc_px, float).reshape(-1, 2)[:, ::-1] * spacing_xy
    if width_mm is None:
        return centre_sigma(sig_xy, misfit_xy)
    w = np.asarray(width_mm, float).reshape(-1)
    # the sampling and clipping floors, which no re-measurement changes
    floor = sigma_floor_px(w, design, sp, True, base=False, large=False)[:, None] * spacing_xy
    # and the large-spot floor (what is asymmetric under a large spot), which the misfit measures
    whole = sigma_floor_px(w, design, sp, True, base=False)[:, None] * spacing_xy
    large = np.sqrt(np.maximum(whole**2 - floor**2, 0.0))
    return centre_sigma(sig_xy, misfit_xy, floor, large)


def _respot(design, hyp, respot, rc, cand, xy, sig_xy, sp, slice_thickness, need, sigma_px, ext=None):
    """Re-estimate the matched spots with their surround modelled (``respot``; the same
    estimator as the detector's; their sigma :func:`~ctbot.imaging.footprint.centre_sigma`),
    leave out the truncated ones and those holding a rod's end, refit, and run the
    leave-one-out test on the new centres.
    Returns (hypothesis, rc, xy, sig_xy, dropped, median sigma px, rivals of the
    leave-one-out test: :func:`_drop_inconsistent`)."""
    from ctbot.registration.match import Hypothesis
    from ctbot.registration.refine import refine_pose

    S = hyp.refinement.slice_T_fid
    rods, spots = hyp.rods, hyp.spots
    fit = respot(S, rods, cand[spots])
    rc, xy, sig_xy = rc.copy(), xy.copy(), sig_xy.copy()
    spacing_xy = np.array([sp[1], sp[0]])
    ok, bad, whys = respot_outcome(design, S, rods, fit, slice_thickness)
    rc[cand[spots[ok]]] = fit.rc[ok]
    xy[spots[ok]] = fit.rc[ok][:, ::-1] * spacing_xy
    sig_xy[spots[ok]] = respot_sigma(design, sig_xy[spots[ok]], fit.misfit_sigma_px[ok], sp,
                                     None if ext is None else ext[spots[ok], 1])
    dropped = [{"rod": design.rods[rods[i]].id, "why": w} for i, w in zip(np.flatnonzero(bad), whys)]
    assign = hyp.assign.copy()
    assign[rods[bad]] = -1
    keep = ~bad
    sig_med = float(np.median(np.max(sig_xy[spots[keep]] / spacing_xy, axis=1))) if keep.any() else sigma_px
    if keep.sum() < max(need, 4):
        return Hypothesis(assign, hyp.refinement), rc, xy, sig_xy, dropped, sig_med, []
    ref = refine_pose(design, xy[spots[keep]], sig_xy[spots[keep]], rods[keep], S)
    hyp = Hypothesis(assign, ref)
    hyp, more, alts = _drop_inconsistent(design, hyp, xy, sig_xy, need)
    return hyp, rc, xy, sig_xy, dropped + more, sig_med, alts


def _which_spot(res, design, hyp, alts, P):
    """``res`` made ``ambiguous``: leaving out one spot or another (``alts`` of
    :func:`_drop_inconsistent`) fits the rest as well, at poses more than 1 mm apart."""
    res.status = AMBIGUOUS
    res.candidates = [P @ hyp.refinement.slice_T_fid] + [P @ h.refinement.slice_T_fid for _, _, h in alts]
    ids = list(dict.fromkeys([c for _, c, _ in alts] + [a for a, _, _ in alts]))
    far = max(_pose_distance_mm(design, h.refinement.slice_T_fid, hyp.refinement.slice_T_fid) for _, _, h in alts)
    res.reason = (f"One rod's spot disagrees with the others, but which cannot be told: leaving out the spot of rod "
                  f"{', '.join(ids[:-1])} or {ids[-1]} fits the other rods equally well, with the fiducial up to "
                  f"{far:.1f} mm apart. A spot on bone or merged with another bright object is the usual cause. "
                  f"Rescan with a thinner slab, through the middle of the block, away from bone and other metal.")
    res.patient_T_fid = None
    return res


def _uncertainty_advice(res, m_rods: int, sp, slice_thickness) -> str:
    """What to change for a better registration scan, most effective first."""
    tips = []
    if slice_thickness is not None and np.isfinite(slice_thickness) and slice_thickness > 2.0:
        tips.append(f"a thinner slab (1-2 mm instead of {slice_thickness:g} mm)")
    if res.n_rods < m_rods:
        tips.append(f"a slice through the middle of the block ({res.n_rods} of its {m_rods} rods were found)")
    if max(sp) > 0.6:
        tips.append(f"a smaller field of view (pixels of {max(sp):.2f} mm; 0.5 mm or less is best)")
    if not tips:
        tips.append("a slice through the middle of the block, perpendicular to its rods")
    return "Rescan with " + "; or ".join(tips) + "."


def _describe(res, design, hyp, rc, cand, sp, P, gate, sig_xy=None) -> None:
    """Fill ``res`` from the hypothesis ``hyp`` (its pose, matches, residuals and bounds);
    ``sig_xy`` (mm, per spot of ``xy``, as fitted) gives each match its ``sigma_px``."""
    ref = hyp.refinement
    S = ref.slice_T_fid
    rods, spots = hyp.rods, cand[hyp.spots]  # spot indices into rc
    res.n_rods = hyp.n_rods
    _, _, inside = predict_spots(design, S)
    res.rods_expected = int(np.sum(inside))
    res.fid_T_slice = invert(S)
    res.patient_T_fid = P @ S
    r = ref.residuals_mm
    res.rms_mm = ref.rms_mm
    r_px = r / np.array([sp[1], sp[0]])
    res.rms_px = float(np.sqrt(np.mean(np.sum(r_px**2, axis=1))))
    order = np.argsort(rods)
    res.matches = [
        {"rod": design.rods[rods[i]].id, "row": float(rc[spots[i], 0]), "col": float(rc[spots[i], 1]),
         "residual_mm": float(np.linalg.norm(r[i]))}
        for i in order
    ]
    if sig_xy is not None:  # the centre's sigma the fit used, [col, row] px, as in SPOTS.json
        sig_px = np.asarray(sig_xy, float)[hyp.spots] / np.array([sp[1], sp[0]])
        for m, i in zip(res.matches, order):
            m["sigma_px"] = [float(sig_px[i, 0]), float(sig_px[i, 1])]
    unmatched = np.ones(len(rc), bool)
    unmatched[spots] = False
    res.unmatched_rc = rc[unmatched]
    Ad = adjoint(P)
    res.pose_cov_patient = Ad @ ref.cov @ Ad.T
    res.predicted_tre_mm, res.predicted_tre99_mm = error_bounds(ref.cov, S, design, gate.tre_distance_mm)
    res.stats.update(chi2=ref.chi2, dof=ref.dof)


def error_bounds(cov, x_T_fid, design: Design, distance_mm: float) -> tuple[float, float]:
    """The gate's two numbers for a pose and its covariance (both in frame ``x``): the RMS
    error predicted at the targets ``distance_mm`` from the design's centre along ±x, ±y,
    ±z of its frame, and the 99 % radial quantile, each the worst of the six (mm)."""
    pts = design.centre() + distance_mm * np.vstack([np.eye(3), -np.eye(3)])
    C = point_covariance(cov, x_T_fid, pts)
    rms = float(np.max(np.sqrt(np.maximum(np.trace(C, axis1=1, axis2=2), 0.0))))
    if not np.all(np.isfinite(C)):
        return rms, float(np.max(radial_quantiles(C, 0.99)))  # (raises the InputError it always did)
    # Only the worst radius is wanted: with λ the largest eigenvalue of a point's covariance,
    # its 99 % radius lies between sqrt(λ) z (one axis: z = 2.576) and sqrt(λ χ²₃) (χ²₃ = 11.34),
    # so a point whose upper bound is below another's lower bound cannot be the worst and
    # is skipped (the same maximum; 1 % margins cover the fixed sample's 0.3 % error)
    lam = np.maximum(np.linalg.eigvalsh((C + np.swapaxes(C, 1, 2)) / 2)[:, -1], 0.0)
    worst_low = 0.99 * np.sqrt(lam.max()) * 2.5758293035489004
    cand = 1.01 * np.sqrt(lam * 11.344866730144373) >= worst_low
    return rms, float(np.max(radial_quantiles(C[cand], 0.99)))


def merge_spot_sigma(from_file, default):
    """The sigma of a spots file's spots: a spot's own ``"sigma_px"`` wins, ``default``
    (a number or None) fills the others."""
    if from_file is None:
        return default
    if default is None:
        return from_file
    return np.where(np.isnan(from_file), float(default), from_file)


def load_spots_json(path) -> dict:
    """Read a SPOTS.json (CONVENTIONS.md) into ``register_spots`` arguments.

    Parameters
    ----------
    path : str or Path
        The SPOTS.json file.

    Returns
    -------
    dict
        ``rc_img`` (N, 2) px, ``pixel_spacing`` (row mm, col mm), ``patient_T_slice``
        (4, 4) from ``image_position``/``image_orientation``, and ``sigma_px``: (N, 2)
        [col, row] px, NaN for spots that give none, or None when no spot carries
        ``"sigma_px"``.

    Raises
    ------
    InputError
        The file is missing, not JSON, or not the format (:class:`~ctbot.schemas.SpotsFile`;
        naming the field, ``spots[3].row``).

    Examples
    --------
    >>> import json, tempfile, pathlib
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "spots.json"
    >>> _ = p.write_text(json.dumps({"pixel_spacing": [0.5, 0.6], "image_position": [10, 20, 30],
    ...                              "spots": [{"col": 201.4, "row": 388.0, "sigma_px": 0.1}, {"col": 88.9, "row": 214.9}]}))
    >>> s = load_spots_json(p)
    >>> s["rc_img"].tolist(), s["patient_T_slice"][:3, 3].tolist(), s["sigma_px"][0].tolist()
    ([[388.0, 201.4], [214.9, 88.9]], [10.0, 20.0, 30.0], [0.1, 0.1])
    >>> _ = p.write_text(json.dumps({"spots": []}))
    >>> load_spots_json(p)  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    ctbot.errors.InputError: ...spots.json: missing key 'pixel_spacing'
    >>> _ = p.write_text(json.dumps({"pixel_spacing": [0.5, 0.5], "spots": [{"col": 1, "row": 2, "sigma_px": -1}]}))
    >>> load_spots_json(p)  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    ctbot.errors.InputError: ...spots.json: spots[0].sigma_px: must be a positive number of pixels or [col, row], got -1
    """
    from ctbot.imaging.slice import patient_T_slice_from_dicom

    p = Path(path)
    m = parse(SpotsFile, read_json(p, "spots file"), str(p), what="a spots file")
    try:
        P = patient_T_slice_from_dicom(m.image_position, m.image_orientation)
    except InputError as e:  # the orientation's orthonormality, the position's range
        field = "image_position" if "ImagePositionPatient" in str(e) else "image_orientation"
        raise InputError(f"{p}: {field}: {e}") from None
    rc = np.array([(s.row, s.col) for s in m.spots], float).reshape(-1, 2)
    given = [s.sigma_px is not None for s in m.spots]
    sigma = (np.array([s.sigma_px if s.sigma_px is not None else (math.nan, math.nan) for s in m.spots], float)
             if any(given) else None)
    return {"rc_img": rc, "pixel_spacing": m.pixel_spacing, "patient_T_slice": P, "sigma_px": sigma}


def register_slice(slc, design: Design | str | None = None, *, threshold: float | None = None,
                   percentile: float | None = None, timing_ms: dict | None = None, **kwargs) -> RegistrationResult:
    """Detect the spots of a CTSlice and register (keyword arguments as :func:`register_spots`).

    Parameters
    ----------
    slc : CTSlice
        The slice (HU for CT).
    design : Design, path, built-in name or None
        The fiducial (default ``ctbot-facecube``).
    threshold : float, optional
        Spot threshold (HU for CT); default from the design and the image.
    percentile : float, optional
        Or a threshold at this percentile of the pixels.
    timing_ms : dict, optional
        Timings measured before (``read``), carried into the result.
    **kwargs
        As :func:`register_spots` (``gate``, ``prior_z``, ``sigma_px``, ...). ``respot=None``:
        the spots are not re-measured (the detector's centres: the server's provisional
        result); ``stats["respot_deferred"]`` then says whether that changed the result.

    Returns
    -------
    RegistrationResult
        With ``detection`` (the threshold used and a note).

    Raises
    ------
    InputError
        ``slc`` is not a CTSlice, or a bad argument.

    Examples
    --------
    A simulated axial CT slice through the default fiducial:

    >>> from ctbot.fiducial import builtin_design
    >>> from ctbot.imaging.simulate import simulate_slice
    >>> d = builtin_design()
    >>> ct, truth = simulate_slice(d, np.eye(4), seed=0, slice_z=20.0)
    >>> res = register_slice(ct, d)
    >>> res.status, res.n_rods, bool(np.abs(res.patient_T_fid - truth.patient_T_fid).max() < 0.1)
    ('ok', 6, True)
    >>> quick = register_slice(ct, d, respot=None)        # without the spot re-measurement
    >>> quick.status, quick.stats["respot_deferred"], res.stats["respot_deferred"]
    ('ok', True, False)
    """
    from ctbot.imaging.detect import detect_spots
    from ctbot.imaging.slice import CTSlice

    if not isinstance(slc, CTSlice):
        raise InputError(f"`slc` must be a CTSlice, got {type(slc).__name__}")
    design = load_design(design)
    timing = dict(timing_ms or {})
    t0 = time.perf_counter()
    spots = detect_spots(slc, design, threshold=threshold, percentile=percentile)
    timing["detect"] = (time.perf_counter() - t0) * 1e3
    kwargs.setdefault("input_name", slc.source)
    kwargs.setdefault("slice_thickness", slc.slice_thickness)
    sigma = kwargs.pop("sigma_px", None)  # an explicit value overrides the detector's estimate
    # ``respot=None`` given: the re-measurement deferred (the server's provisional result, see
    # ``stats["respot_deferred"]`` below); the result is then the detector's alone
    deferring = "respot" in kwargs and kwargs["respot"] is None and sigma is None and slc.is_hu
    kwargs.setdefault("spot_extent_mm", np.column_stack([spots.length_mm, spots.width_mm]))
    kwargs.setdefault("check_unseen", False)  # checked on the image below
    kwargs.setdefault("max_sigma_px", MAX_SIGMA_PX)  # the CT detector's own sigma: fragments are imprecise
    # CT in HU: each matched spot re-estimated with its rod's predicted footprint (a uniform
    # metal cylinder). Not for MR (fluid-filled tubes, coil shading) nor with an explicit
    # sigma (the caller's own centroid model, kept as given).
    if sigma is None and slc.is_hu and kwargs.get("respot", True) is not None:
        kwargs["respot"] = footprint_respot(slc, design, spots.rc_img, float(spots.threshold))
    else:
        kwargs.pop("respot", None)
    res = register_spots(spots.rc_img, slc.pixel_spacing, design, patient_T_slice=slc.patient_T_slice,
                         sigma_px=spots.sigma_px if sigma is None else sigma, timing_ms=timing, **kwargs)
    res.detection = {"threshold_hu": round(float(spots.threshold), 1), "note": spots.note}
    # whether the result would differ with the re-measurement (it reached the step that was left
    # out); False: it is exactly what the full registration gives
    res.stats["respot_deferred"] = bool(deferring and res.stats.get("respot") is False)
    if res.ok:
        _check_unseen_rods(slc, design, res, float(spots.threshold))
    if not res.ok and spots.note and res.n_rods < len(design.rods):
        res.reason = f"{res.reason} Note: {spots.note}."
    return res


def footprint_respot(slc, design: Design, rc_img, threshold: float):
    """The ``respot`` callback of :func:`register_spots` for an image: each matched spot's
    predicted footprint fitted to the pixels (:func:`ctbot.imaging.footprint.fit_footprints`),
    with every other rod the pose puts across the slab, and the plastic block's cut, modelled
    where they reach the spot's window.

    Parameters
    ----------
    slc : CTSlice
        The image the spots ``rc_img`` (row, col px) were detected in, at ``threshold``.
    design : Design
    rc_img : (N, 2)
    threshold : float

    Returns
    -------
    callable
        ``respot(slice_T_fid, rods, spot_indices) -> FootprintFit``.

    Examples
    --------
    >>> from ctbot.fiducial import builtin_design
    >>> from ctbot.imaging.detect import detect_spots
    >>> from ctbot.imaging.simulate import simulate_slice
    >>> d = builtin_design()
    >>> ct, truth = simulate_slice(d, np.eye(4), seed=0, slice_z=20.0)
    >>> sp = detect_spots(ct, d)
    >>> S = np.linalg.inv(truth.patient_T_slice) @ truth.patient_T_fid
    >>> near = [int(np.argmin(np.linalg.norm(sp.rc_img - t, axis=1))) for t in truth.spots_rc]  # rod k's spot
    >>> fit = footprint_respot(ct, d, sp.rc_img, sp.threshold)(S, np.arange(6), np.array(near))
    >>> bool(fit.ok.all()), bool(np.abs(fit.rc - truth.spots_rc).max() < 0.05)
    (True, True)
    """
    from ctbot.imaging.footprint import CEILING as HU_CEILING, OUTSIDE_FOV, fit_footprints

    def respot(S, rods, spot_idx):
        xy, _, inside = predict_spots(design, S)
        d_s = design.directions @ S[:3, :3].T
        sr, sc = slc.pixel_spacing
        others = np.setdiff1d(np.flatnonzero(inside & np.all(np.isfinite(xy), axis=1)), rods)
        orc = xy[others][:, ::-1] / np.array([sr, sc])
        return fit_footprints(slc.pixels, slc.pixel_spacing, np.asarray(rc_img)[spot_idx], d_s[rods],
                              design.diameters[rods], slab, others_rc=orc, others_dir=d_s[others],
                              others_diam=design.diameters[others], threshold=float(threshold),
                              ceiling=HU_CEILING if slc.is_hu else np.inf,
                              outside=OUTSIDE_FOV if slc.is_hu else -np.inf, nuisance=None if design.body_size is None else lambda k, *w: [_block_cut(S, *w)])

    slab = _slab_mm(slc.slice_thickness)
    lo, size = design.body_box()
    sub = np.array([-0.25, 0.25])
    depth = (np.arange(5) + 0.5) / 5 - 0.5

    def _block_cut(S, r0, c0, h, w):
        """Share of each window pixel's slab inside the plastic block at pose S."""
        sr, sc = slc.pixel_spacing
        rr = (np.arange(r0, r0 + h)[:, None] + sub[None, :]).reshape(-1) * sr
        cc = (np.arange(c0, c0 + w)[:, None] + sub[None, :]).reshape(-1) * sc
        fid_T_slice = invert(S)
        R, t = fid_T_slice[:3, :3], fid_T_slice[:3, 3]
        X, Y, Z = cc[None, :, None], rr[:, None, None], (depth * slab)[None, None, :]
        inside = np.ones((len(rr), len(cc), len(depth)), bool)
        for a in range(3):  # the sample points (rows x cols x depths) in the fiducial frame, axis by axis
            p = X * R[a, 0] + Y * R[a, 1] + Z * R[a, 2] + t[a]
            inside &= (p >= lo[a]) & (p <= lo[a] + size[a])
        return inside.reshape(h, 2, w, 2, len(depth)).mean(axis=(1, 3, 4))
    return respot


def _expected_unmatched(design: Design, slice_T_fid, matched, slice_thickness):
    """(rod index, slice xy mm) of every rod not in ``matched`` (ids) that the pose puts
    wholly across the slab (its whole cylinder, not only its axis, away from the rod's ends)."""
    S = np.asarray(slice_T_fid, float)
    xy, _, _ = predict_spots(design, S)
    whole = ~cut_ends(design, S, np.arange(len(design.rods)), slice_thickness)  # NaN crossings: cut
    return [(i, xy[i]) for i, rod in enumerate(design.rods) if rod.id not in matched and whole[i]]


def _refuse_unseen(res: RegistrationResult, unseen: list[str], where: str) -> None:
    res.status = FAILED
    res.patient_T_fid = None
    res.reason = (f"The fitted pose puts rod(s) {', '.join(unseen)} across the slice where {where}: the "
                  f"{res.n_rods} matched spots are probably not all the fiducial's (rod-like objects nearby), "
                  f"or a rod is broken. No pose is given; check the fiducial and rescan.")


MISSING_OK_HINT = (" If rods may lack a spot in these data (ultrasound dropout, another detector's misses), "
                   "say so: --missing-ok (check_unseen=False).")


def unseen_in_spots(design: Design, slice_T_fid, matched, rc, sp, sig_px, slice_thickness) -> list[str]:
    """Spots only: rods (``"id (row r, col c)"``) the pose puts across the slab, inside the
    area the spots cover, with no spot near them (``matched``: ids of the matched rods)."""
    if not len(rc):
        return []
    lo, hi = rc.min(axis=0) - 2.0, rc.max(axis=0) + 2.0
    unseen = []
    for i, xy in _expected_unmatched(design, slice_T_fid, matched, slice_thickness):
        q = np.array([xy[1] / sp[0], xy[0] / sp[1]])
        if np.any(q < lo) or np.any(q > hi):
            continue
        near = np.linalg.norm(rc - q, axis=1) <= design.rods[i].diameter / min(sp) + 4 * np.max(sig_px) + 1.0
        if not near.any():
            unseen.append(f"{design.rods[i].id} (row {q[0]:.0f}, col {q[1]:.0f})")
    return unseen


def unseen_in_image(slc, design: Design, slice_T_fid, matched, thr: float) -> list[str]:
    """Rods (``"id (row r, col c)"``) the pose puts across the slab, well inside the image,
    where the image shows nothing bright (below half the spot threshold ``thr``)."""
    sr, sc = slc.pixel_spacing
    H, W = slc.pixels.shape
    unseen = []
    for i, xy in _expected_unmatched(design, slice_T_fid, matched, slc.slice_thickness):
        rod = design.rods[i]
        r, c = xy[1] / sr, xy[0] / sc
        rad = rod.diameter / 2 / min(sr, sc) + 2
        if not (rad <= r < H - rad and rad <= c < W - rad):
            continue
        r0, r1, c0, c1 = int(r - rad), int(r + rad) + 1, int(c - rad), int(c + rad) + 1
        if float(slc.pixels[r0:r1, c0:c1].max()) < 0.5 * thr:
            unseen.append(f"{rod.id} (row {r:.0f}, col {c:.0f})")
    return unseen


def _check_unseen_spots(design: Design, res: RegistrationResult, rc, sp, sig_px, slice_thickness) -> None:
    """Spots only: an expected rod inside the area the spots cover with no spot near it."""
    unseen = unseen_in_spots(design, invert(res.fid_T_slice), {m["rod"] for m in res.matches}, rc, sp, sig_px,
                             slice_thickness)
    if unseen:
        _refuse_unseen(res, unseen, "no spot was found")
        res.reason += MISSING_OK_HINT


def _check_unseen_rods(slc, design: Design, res: RegistrationResult, thr: float) -> None:
    """Fail an ``ok`` result whose pose puts a rod across the slab, well inside the image,
    where the image shows nothing bright: a wrong match of clutter that fits (several
    rods' worth of rod-like blobs near the fiducial), or a broken or missing rod. Either way
    the pose is not trusted."""
    unseen = unseen_in_image(slc, design, invert(res.fid_T_slice), {m["rod"] for m in res.matches}, thr)
    if unseen:
        _refuse_unseen(res, unseen, "the image shows nothing bright")


def register(source, design: Design | str | None = None, **kwargs) -> RegistrationResult:
    """Register a DICOM (or NRRD) file path, a CTSlice, or a SPOTS.json path (``*.json``).

    Always one :class:`RegistrationResult`. A file with several frames (an Enhanced
    multi-frame image, a volume) is one scan: it is registered jointly over its frames
    (a :class:`~ctbot.registration.joint.JointResult`); :func:`register_frames` gives one
    result per frame instead.

    Parameters
    ----------
    source : str or Path or CTSlice
        The input.
    design : Design, path, built-in name or None
        The fiducial (default ``ctbot-facecube``).
    **kwargs
        As :func:`register_spots` / :func:`register_slice`.

    Returns
    -------
    RegistrationResult

    Examples
    --------
    >>> import json, tempfile, pathlib
    >>> from ctbot.fiducial import builtin_design
    >>> d = builtin_design()
    >>> F = np.eye(4); F[:3, 3] = [-60.0, -60.0, 20.0]
    >>> xy, inside, _ = d.intersect_plane(F)
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "spots.json"
    >>> _ = p.write_text(json.dumps({"pixel_spacing": [0.5, 0.5], "spots": [
    ...     {"col": x / 0.5, "row": y / 0.5, "sigma_px": 0.05} for x, y in xy[inside]]}))
    >>> res = register(p, d)
    >>> res.status, res.input == str(p), bool(np.allclose(res.patient_T_fid, np.linalg.inv(F), atol=1e-6))
    ('ok', True, True)
    """
    out = _register_each(source, design, kwargs, joint_frames=True)
    return out[0]


def register_frames(source, design: Design | str | None = None, **kwargs) -> list[RegistrationResult]:
    """One :class:`RegistrationResult` per frame of ``source`` (as :func:`register`).

    Parameters
    ----------
    source : str or Path or CTSlice
        The input.
    design : Design, path, built-in name or None
        The fiducial.
    **kwargs
        As :func:`register_spots` / :func:`register_slice`.

    Returns
    -------
    list of RegistrationResult
        One per frame (one for a single-frame file or a spots file).

    Examples
    --------
    >>> from ctbot.fiducial import builtin_design
    >>> from ctbot.imaging.simulate import simulate_slice
    >>> ct, _ = simulate_slice(builtin_design(), np.eye(4), seed=0, slice_z=20.0)
    >>> [r.status for r in register_frames(ct)]
    ['ok']
    """
    return _register_each(source, design, kwargs, joint_frames=False)


def _register_each(source, design, kwargs: dict, *, joint_frames: bool) -> list[RegistrationResult]:
    from ctbot.imaging.slice import CTSlice

    if isinstance(source, CTSlice):
        return [register_slice(source, design, **kwargs)]
    path = Path(source)
    if path.suffix.lower() == ".json":
        args = load_spots_json(path)
        kwargs["sigma_px"] = merge_spot_sigma(args["sigma_px"], kwargs.get("sigma_px"))
        kwargs.pop("threshold", None)
        kwargs.pop("percentile", None)
        return [register_spots(args["rc_img"], args["pixel_spacing"], design, patient_T_slice=args["patient_T_slice"],
                               input_name=str(path), **kwargs)]
    from ctbot.imaging.dicom import read_slices

    t0 = time.perf_counter()
    if path.suffix.lower() in (".nrrd", ".nhdr"):
        from ctbot.imaging.nrrd import read_nrrd_slices

        slices = read_nrrd_slices(path)
    else:
        slices = read_slices(path)
    read_ms = (time.perf_counter() - t0) * 1e3
    if joint_frames and len(slices) > 1:
        import inspect

        from ctbot.registration.joint import register_joint, view_from_slice

        kw = dict(kwargs)
        threshold, percentile, sigma = kw.pop("threshold", None), kw.pop("percentile", None), kw.pop("sigma_px", None)
        other = sorted(set(kw) - (set(inspect.signature(register_joint).parameters) - {"views", "fiducial", "joint"}))
        if other:  # named, not dropped: a caller must not believe an option was applied
            raise InputError(f"{', '.join(other)}: not an option of the joint registration a multi-frame image gets "
                             f"({path}, {len(slices)} frames); register_frames() registers each frame on its own")
        views, detect_ms = [], 0.0
        for k, s in enumerate(slices):
            v, ms = view_from_slice(s, design, threshold=threshold, percentile=percentile, name=f"{path}#{k}")
            if sigma is not None:  # an explicit value overrides the detector's estimate, as for one slice
                v.sigma_px = sigma
            views.append(v)
            detect_ms += ms
        return [register_joint(views, design, timing_ms={"read": read_ms, "detect": detect_ms}, **kw)]
    return [register_slice(s, design, timing_ms={"read": read_ms / len(slices)}, input_name=str(path), **kwargs)
            for s in slices]
