"""Joint registration: one pose from every spot of several slices and several fiducials.

A registration scan is usually a short series, and a robot base may carry several
fiducials (a *fiducial set*, :mod:`ctbot.fiducial.fiducial_set`). Each slice k has its
own geometry ``patient_T_slice_k``; each fiducial j its mounting ``base_T_fid_j``; the
rods of fiducial j cut slice k where ``slice_T_fid = inv(patient_T_slice_k) @
patient_T_base @ base_T_fid_j`` puts them. The one unknown ``patient_T_base`` (or
``patient_T_fid`` for a single design) is estimated by maximum likelihood from all the
spots together (:func:`ctbot.registration.refine.refine_joint`), with the joint
covariance: not an average of per-slice poses.

Steps:

1. **Seeds.** Every slice's spots are matched to every member's design on their own
   (:func:`ctbot.registration.match.match_spots`, the single-slice matcher and its
   guarantee); each of the best few interpretations gives a candidate base pose.
2. **Association.** For a candidate pose, every rod of every member is predicted in
   every slice, with its uncertainty (the candidate's covariance propagated to the
   crossing, plus the spot's noise); spots are assigned to predicted rods one-to-one
   inside a Mahalanobis gate (``gate_sigma``), the joint pose refined, and the
   association repeated until it no longer changes. A member never seen alone (too
   few rods in any one slice) is still matched once another member fixes the pose.
3. **Choice.** The pose explaining the most spots wins, ties broken by chi²; a
   *different* pose explaining as many spots within ``ambiguity_delta_chi2`` makes the
   result ``ambiguous`` (e.g. two identical cubes and only one of them seen).
4. **Slices that are off** (patient motion between slices, a bad slice): the deleted
   residual of each slice's block of spots (:func:`~ctbot.registration.refine.
   block_deleted_residuals`, χ² with 2 K_k degrees of freedom) is tested at
   ``SLICE_ALPHA`` (Bonferroni over slices); the worst failing slice is left out, the pose
   refitted, and the test repeated. Then single spots, as in the one-slice registration.
   A slice whose image shows nothing bright where the pose puts a whole rod is left out
   too. Every slice not used is in ``slices_rejected`` with its reason.
5. **Gate**: the one-slice :class:`~ctbot.registration.result.QualityGate` on the joint
   result (RMS misfit; the 99 % bound 80 mm from the centre of the fiducial, or of the
   set's rods).

Examples
--------
>>> import numpy as np
>>> from ctbot.fiducial import builtin_design
>>> from ctbot.registration.refine import predict_spots
>>> d = builtin_design()
>>> truth = np.eye(4); truth[:3, 3] = [-15.0, -15.0, -20.0]         # patient_T_fid
>>> views = []
>>> for k, z in enumerate((-3.0, 0.0, 3.0)):
...     P = np.eye(4); P[2, 3] = z                                     # axial slices 3 mm apart
...     xy, _, inside = predict_spots(d, np.linalg.inv(P) @ truth)
...     rc = (xy[inside] + [[100.0, 100.0]])[:, ::-1] / 0.5
...     P[:2, 3] = -100.0                                              # pixel (0, 0) at x = y = -100
...     views.append(View(f"slice{k}", rc, (0.5, 0.5), P, sigma_px=0.05))
>>> res = register_joint(views, d)
>>> res.status, res.n_rods, len(res.slices_used)
('ok', 18, 3)
>>> bool(np.allclose(res.patient_T_fid, truth, atol=1e-6))
True
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.stats import chi2 as chi2_dist

from ctbot.errors import InputError, RegistrationError
from ctbot.fiducial.fiducial_set import FiducialSet, as_fiducial_set
from ctbot.registration.api import (AMBIGUITY_DELTA_CHI2, MISSING_OK_HINT, MAX_SIGMA_PX, error_bounds, load_spots_json,
                                    make_prior, merge_spot_sigma, prepare_spots, unseen_in_image, unseen_in_spots)
from ctbot.registration.match import match_spots
from ctbot.registration.refine import (_crossings_and_jacobian, adjoint, block_deleted_residuals, predict_spots,
                                       refine_joint)
from ctbot.registration.result import AMBIGUOUS, FAILED, OK, QualityGate, RegistrationResult, _mat, _r
from ctbot.transforms import invert

__all__ = ["View", "JointResult", "register_joint", "views_from_files", "view_from_slice", "SLICE_ALPHA"]

log = logging.getLogger(__name__)

SEEDS_PER_SLICE = 3  # interpretations of each (slice, fiducial) tried as starting poses, beyond those as good as the best
SLICE_ALPHA = 1e-3  # false-alarm rate per registration of the slice consistency test
SPOT_ALPHA = 1e-3  # ... and of the single-spot test
MODEL_SIGMA_MM = 0.03  # design and geometry tolerance added to every predicted crossing
_MAX_ROUNDS = 6  # associate - refit rounds per seed


@dataclass
class View:
    """One slice's spots, as the joint registration takes them.

    Attributes
    ----------
    name : str
        The input it came from (a file; ``path#k`` for frame k of a multi-frame file).
    rc_img : (N, 2) spot centres (row, col), px.
    pixel_spacing : (row mm, col mm).
    patient_T_slice : (4, 4) the slice's geometry.
    sigma_px : None, a number, (N,) or (N, 2) [col, row] px (as ``register_spots``).
    slice_thickness : float, optional, mm.
    image : CTSlice, optional
        The image, for the check that no whole rod is where the image shows nothing.
    threshold : float, optional
        The spot threshold used on ``image``.
    max_sigma_px : float, optional
        Spots less precise than this are not rod cuts (ctbot's CT detector: ``MAX_SIGMA_PX``).
    check_unseen : bool
        Spots only: refuse a slice where the pose puts a rod with no spot near it.
    note : str, optional
        The detector's note (thick slab).
    spot_width_mm : (N,) optional
        The detector's measured spot widths: a re-measured centre's sigma keeps the sampling
        floor they imply (as one slice's does, :func:`ctbot.registration.api.respot_sigma`).

    Examples
    --------
    A view of the six exact spots an axial slice at fid z = 20 mm makes, registered alone:

    >>> from ctbot.fiducial import builtin_design
    >>> d = builtin_design()
    >>> F = np.eye(4); F[:3, 3] = [-60.0, -60.0, 20.0]                # fid_T_slice
    >>> xy, inside, _ = d.intersect_plane(F)
    >>> v = View("axial", xy[inside][:, ::-1] / 0.5, (0.5, 0.5), np.eye(4), sigma_px=0.05)
    >>> res = register_joint([v], d)
    >>> res.status, res.slices_used, bool(np.allclose(res.patient_T_fid, np.linalg.inv(F), atol=1e-6))
    ('ok', ['axial'], True)
    """

    name: str
    rc_img: Any
    pixel_spacing: Any
    patient_T_slice: Any
    sigma_px: Any = None
    slice_thickness: float | None = None
    image: Any = None
    threshold: float | None = None
    max_sigma_px: float | None = None
    check_unseen: bool = True
    note: str | None = None
    spot_width_mm: Any = None


@dataclass
class JointResult(RegistrationResult):
    """A :class:`~ctbot.registration.result.RegistrationResult` over several slices.

    ``patient_T_fid`` holds the pose of the design (a single fiducial) or of the base
    (a set: the JSON key is then ``patient_T_base``). Extra attributes: ``inputs`` (the
    slices' names), ``slices_used`` (names), ``slices_rejected`` (``{"input", "reason"}``),
    ``is_set``, ``joint`` (False: one input registered against a set, reported as one
    input), and per-slice ``views`` (``{"input", "n_rods", "rms_mm"}``).

    Attributes
    ----------
    inputs : list of str
        The slices' names.
    slices_used : list of str
        The slices the pose rests on.
    slices_rejected : list of dict
        ``{"input", "reason"}`` for each slice left out.
    views : list of dict
        Per slice: ``{"input", "n_rods", "rms_mm"}``.
    is_set : bool
        The fiducial is a set: the pose is ``patient_T_base``.
    joint : bool
        False when one input was registered against a set (``"input"`` is then a string).
    unmatched : list
        ``(input name, (row, col))`` of spots no rod explains.

    Examples
    --------
    >>> r = JointResult("failed", "no slice shows 4 rods", inputs=["a.dcm", "b.dcm"],
    ...                 slices_rejected=[{"input": "b.dcm", "reason": "3 spots"}])
    >>> d = r.to_dict()
    >>> d["input"], d["status"], d["slices_rejected"][0]["input"], r.patient_T_base
    (['a.dcm', 'b.dcm'], 'failed', 'b.dcm', None)
    """

    inputs: list[str] = field(default_factory=list)
    slices_used: list[str] = field(default_factory=list)
    slices_rejected: list[dict] = field(default_factory=list)
    views: list[dict] = field(default_factory=list)
    is_set: bool = False
    joint: bool = True
    unmatched: list = field(default_factory=list)  # (input name, (row, col)) of spots no rod explains

    @property
    def patient_T_base(self):
        return self.patient_T_fid if self.is_set else None

    def to_dict(self) -> dict[str, Any]:
        d = super().to_dict()
        d["input"] = list(self.inputs) if self.joint else (self.inputs[0] if self.inputs else self.input)
        d["matches"] = [{**m0, "input": m["input"], **({"fiducial": m["fiducial"]} if self.is_set else {})}
                        for m0, m in zip(d["matches"], self.matches)]
        d["unmatched_spots"] = [{"input": name, "col": round(float(c), 3), "row": round(float(r), 3)}
                                for name, (r, c) in self.unmatched]
        if self.is_set:
            d["patient_T_base"] = d.pop("patient_T_fid")
            if self.status == AMBIGUOUS:
                d["candidates"] = [_mat(T) for T in self.candidates]
        d.pop("fid_T_slice", None)  # one per slice: see "views"
        d["slices_used"] = list(self.slices_used)
        d["slices_rejected"] = [dict(x) for x in self.slices_rejected]
        d["views"] = [{"input": v["input"], "n_rods": v["n_rods"], "rms_mm": _r(v["rms_mm"])} for v in self.views]
        return d


@dataclass
class _Prepared:
    """A View validated and in the slice frame (candidate spots only in xy/sig)."""

    view: View
    rc: np.ndarray
    sp: np.ndarray
    P: np.ndarray
    Pinv: np.ndarray
    sig_px: np.ndarray
    cand: np.ndarray
    xy: np.ndarray
    sig: np.ndarray


@dataclass
class _Fit:
    """A joint pose and the association it was refined on."""

    pairs: list  # per slice: (union rod indices (K,), candidate spot indices (K,))
    ref: Any  # JointRefinement

    @property
    def n(self) -> int:
        return sum(len(r) for r, _ in self.pairs)

    @property
    def chi2(self) -> float:
        return self.ref.chi2

    @property
    def B(self) -> np.ndarray:
        return self.ref.patient_T_x

    def signature(self):
        return _signature(self.pairs)


def _signature(pairs) -> tuple:
    """An association as a hashable value (per slice: its rods and spots)."""
    return tuple((tuple(r.tolist()), tuple(s.tolist())) for r, s in pairs)


def _prepare(v: View) -> _Prepared:
    if not isinstance(v, View):
        raise InputError(f"a joint registration takes View objects, got {type(v).__name__}")
    rc, sp, P, sig_px, cand, xy, sig = prepare_spots(v.rc_img, v.pixel_spacing, v.patient_T_slice, v.sigma_px,
                                                     v.max_sigma_px)
    if v.spot_width_mm is not None and np.shape(v.spot_width_mm) != (len(rc),):
        raise InputError(f"view {v.name!r}: `spot_width_mm` must have one width per spot ({len(rc)}), "
                         f"got shape {np.shape(v.spot_width_mm)}")
    return _Prepared(v, rc.copy(), sp, P, invert(P), sig_px, cand, xy, sig)  # (re-measured centres go in rc)


def _refit(U, pvs, pairs, B0):
    slices = [(pv.P, r, pv.xy[s], pv.sig[s]) for pv, (r, s) in zip(pvs, pairs)]
    try:
        return _Fit(pairs, refine_joint(U, slices, B0))
    except (InputError, RegistrationError, np.linalg.LinAlgError):
        return None


def _associate(U, pvs, B, cov, gate_sigma: float) -> list:
    """Spots assigned one-to-one to the rods pose ``B`` (covariance ``cov``, patient frame)
    predicts in each slice, inside the Mahalanobis gate."""
    pairs = []
    empty = (np.zeros(0, int), np.zeros(0, int))
    for pv in pvs:
        if not len(pv.xy):
            pairs.append(empty)
            continue
        S = pv.Pinv @ B
        xy_pred, lam, _ = predict_spots(U, S)
        r_rod = U.diameters / 2
        d_z = np.abs((U.directions @ S[:3, :3].T)[:, 2])
        rods = np.flatnonzero(np.isfinite(lam) & (d_z > 1e-3) & (lam >= -r_rod) & (lam <= U.lengths + r_rod))
        if not len(rods):
            pairs.append(empty)
            continue
        _, J, _, _ = _crossings_and_jacobian(S, U.starts[rods], U.directions[rods], xy_pred[rods])
        Jp = J @ adjoint(pv.Pinv)  # ∂crossing / ∂ξ (patient-frame left perturbation)
        Sq = Jp @ cov @ Jp.transpose(0, 2, 1) if np.all(np.isfinite(cov)) else np.full((len(rods), 2, 2), 1e6)
        diff = xy_pred[rods][:, None, :] - pv.xy[None, :, :]  # (R, N, 2)
        a = Sq[:, None, 0, 0] + pv.sig[None, :, 0] ** 2 + MODEL_SIGMA_MM**2
        c = Sq[:, None, 1, 1] + pv.sig[None, :, 1] ** 2 + MODEL_SIGMA_MM**2
        b = np.broadcast_to(Sq[:, None, 0, 1], a.shape)
        det = a * c - b * b
        dx, dy = diff[..., 0], diff[..., 1]
        d2 = (c * dx * dx - 2 * b * dx * dy + a * dy * dy) / det
        g2 = gate_sigma**2
        cost = np.where(d2 <= g2, d2, 1e9)
        ri, si = linear_sum_assignment(cost)
        ok = cost[ri, si] <= g2
        order = np.argsort(rods[ri[ok]])
        pairs.append((rods[ri[ok]][order], si[ok][order]))
    return pairs


def _fit_from_seed(U, pvs, B, cov, gate_sigma):
    """Associate and refit from a starting pose until the association is stable."""
    fit, seen = None, None
    for _ in range(_MAX_ROUNDS):
        pairs = _associate(U, pvs, B, cov, gate_sigma)
        sig = _signature(pairs)
        if sig == seen:
            break
        if sum(len(r) for r, _ in pairs) < 4:
            return fit
        new = _refit(U, pvs, pairs, B)
        if new is None:
            return fit
        fit, seen = new, sig
        B, cov = fit.B, fit.ref.cov
    return fit


def _pose_distance(U, B1, B2) -> float:
    """The farthest two poses move the centre and six points 80 mm from it, mm."""
    c = U.centre()
    pts = c + 80.0 * np.vstack([np.eye(3), -np.eye(3), np.zeros((1, 3))])
    p1 = pts @ B1[:3, :3].T + B1[:3, 3]
    p2 = pts @ B2[:3, :3].T + B2[:3, 3]
    return float(np.max(np.linalg.norm(p1 - p2, axis=1)))


def _same_pose(U, B1, B2, tol_mm: float) -> bool:
    return _pose_distance(U, B1, B2) <= tol_mm


def _slice_blocks(pairs) -> np.ndarray:
    """Block label (slice order among slices with spots) of each whitened row."""
    return np.concatenate([np.full(2 * len(r), k) for k, (r, _) in enumerate([p for p in pairs if len(p[0])])] or
                          [np.zeros(0, int)]).astype(int)


def _without(pairs, k=None, spot=None):
    """``pairs`` without slice ``k``, or without the ``spot``-th matched spot overall."""
    out, i = [], 0
    for kk, (r, s) in enumerate(pairs):
        if kk == k:
            out.append((r[:0], s[:0]))
            continue
        if spot is not None and i <= spot < i + len(r):
            j = spot - i
            out.append((np.delete(r, j), np.delete(s, j)))
        else:
            out.append((r, s))
        i += len(r)
    return out


def _robust(U, pvs, fit, need: int, rejected: dict, dropped: list, rivals: list):
    """Leave out slices, then spots, the rest of the data disagrees with (see module)."""
    while fit is not None:
        used = [k for k, (r, _) in enumerate(fit.pairs) if len(r)]
        K = fit.n
        t_spot = block_deleted_residuals(fit.ref.jacobian, fit.ref.whitened, np.repeat(np.arange(K), 2))
        if len(used) >= 2:
            # each slice tested without its worst spot: one spot off (a blob touching it) is the
            # single-spot test's to leave out; a slice whose other spots disagree too is off itself
            labels = _slice_blocks(fit.pairs)
            start = 0
            for k in used:
                m = len(fit.pairs[k][0])
                if m > 1:
                    w = start + int(np.argmax(np.where(np.isfinite(t_spot[start:start + m]), t_spot[start:start + m], np.inf)))
                    labels[2 * w:2 * w + 2] = len(used)  # a block of its own, not tested
                start += m
            t = block_deleted_residuals(fit.ref.jacobian, fit.ref.whitened, labels)[:len(used)]
            dof = np.array([2 * max(len(fit.pairs[k][0]) - 1, 1) for k in used])
            p = np.where(np.isfinite(t), chi2_dist.sf(np.where(np.isfinite(t), t, 0.0), dof), 1.0)
            w = int(np.argmin(p))
            if p[w] < SLICE_ALPHA / len(used):
                k = used[w]
                rejected[k] = (f"its {len(fit.pairs[k][0])} spots are not where the other slices put the fiducial "
                               f"(chi2 {t[w]:.0f} for {dof[w]} degrees of freedom, p = {p[w]:.1e}): patient "
                               f"motion between slices, or a bad slice")
                log.info("joint registration: slice %s left out (%s)", pvs[k].view.name, rejected[k])
                new = _refit(U, pvs, _without(fit.pairs, k=k), fit.B)
                if new is None or new.n < need:
                    return new
                fit = new
                continue
        if K > 4 and fit.ref.dof > 2:
            # as in the one-slice registration (api._drop_inconsistent): of the spots that fail,
            # the one whose leaving out fits the rest best goes; when leaving out another instead
            # fits as well, passes the test and puts the fiducial more than 1 mm elsewhere,
            # which spot is off cannot be told (``rivals``: the caller says ambiguous)
            limit = 2.0 * math.log(K / SPOT_ALPHA)
            fail = np.flatnonzero(np.isfinite(t_spot) & (t_spot > limit))
            refits = {int(i): f for i in fail if (f := _refit(U, pvs, _without(fit.pairs, spot=int(i)), fit.B)) is not None}
            if refits:
                i = min(refits, key=lambda j: refits[j].chi2)
                new = refits[i]
                if new.n < need:
                    return fit
                spot = _spot_name(U, pvs, fit.pairs, i)
                dropped.append({**spot, "why": f"{math.sqrt(t_spot[i]):.0f} sigma from where the other rods put it"})
                for j, fj in refits.items():
                    if j == i or fj.chi2 > new.chi2 + AMBIGUITY_DELTA_CHI2 or _same_pose(U, fj.B, new.B, 1.0):
                        continue
                    tj = block_deleted_residuals(fj.ref.jacobian, fj.ref.whitened, np.repeat(np.arange(fj.n), 2))
                    if np.all(~np.isfinite(tj) | (tj <= 2.0 * math.log(fj.n / SPOT_ALPHA))):
                        rivals.append((_spot_name(U, pvs, fit.pairs, j), spot, fj))
                fit = new
                continue
        return fit
    return fit


def _spot_name(U, pvs, pairs, i: int) -> dict:
    """The ``i``-th matched spot overall as ``{"input", "rod"}``."""
    k, j = _locate(pairs, i)
    return {"input": pvs[k].view.name, "rod": U.rods[int(pairs[k][0][j])].id}


def _respot(U, pvs, fit, need: int, rejected: dict, dropped: list, rivals: list):
    """Each CT view's matched spots re-estimated with their surround modelled at the joint
    pose (as a single slice's are, :func:`ctbot.registration.api.footprint_respot`); spots
    cut by the image's edge or holding a rod's end left out; refitted and tested again.
    The views' ``xy``/``sig`` are updated in place (``pvs`` is this registration's own)."""
    from ctbot.registration.api import footprint_respot, respot_outcome, respot_sigma

    pairs, changed = [], False
    for pv, (r, s) in zip(pvs, fit.pairs):
        img = pv.view.image
        if not len(r) or img is None or not getattr(img, "is_hu", False):
            pairs.append((r, s))
            continue
        S = pv.Pinv @ fit.B
        f = footprint_respot(img, U, pv.rc, pv.view.threshold)(S, r, pv.cand[s])
        ok, bad, whys = respot_outcome(U, S, r, f, pv.view.slice_thickness)
        pv.xy[s[ok]] = f.rc[ok][:, ::-1] * np.array([pv.sp[1], pv.sp[0]])
        pv.rc[pv.cand[s[ok]]] = f.rc[ok]  # the matches report the centres used, as one slice's do
        width = None if pv.view.spot_width_mm is None else np.asarray(pv.view.spot_width_mm, float)[pv.cand[s[ok]]]
        pv.sig[s[ok]] = respot_sigma(U, pv.sig[s[ok]], f.misfit_sigma_px[ok], pv.sp, width)
        dropped += [{"input": pv.view.name, "rod": U.rods[int(r[i])].id, "why": w}
                    for i, w in zip(np.flatnonzero(bad), whys)]
        pairs.append((r[~bad], s[~bad]))
        changed = changed or bool(ok.any() or bad.any())
    if not changed:
        return fit
    new = _refit(U, pvs, pairs, fit.B) if sum(len(r) for r, _ in pairs) >= 4 else None
    if new is None or new.n < need:
        return new
    return _robust(U, pvs, new, need, rejected, dropped, rivals)


def _locate(pairs, i: int) -> tuple[int, int]:
    for k, (r, _) in enumerate(pairs):
        if i < len(r):
            return k, i
        i -= len(r)
    raise IndexError(i)


def _unseen(U, pv: _Prepared, B, matched_rods) -> list[str]:
    v = pv.view
    S = pv.Pinv @ B
    matched = {U.rods[i].id for i in matched_rods}
    if v.image is not None:
        return unseen_in_image(v.image, U, S, matched, float(v.threshold))
    if v.check_unseen:
        return unseen_in_spots(U, S, matched, pv.rc, pv.sp, pv.sig_px, v.slice_thickness)
    return []


def register_joint(views, fiducial=None, *, gate: QualityGate | None = None, gate_sigma: float = 4.0,
                   prior_z: Any = None, prior_z_angle_deg: float = 90.0, approx_patient_T_fid=None,
                   prior_tol_mm: float = 20.0, prior_tol_deg: float = 20.0,
                   ambiguity_delta_chi2: float = AMBIGUITY_DELTA_CHI2, joint: bool = True,
                   timing_ms: dict | None = None) -> JointResult:
    """One maximum-likelihood pose from the spots of several slices and fiducials.

    Parameters
    ----------
    views : list of View
        The slices (any geometry each: parallel, tilted, frames of one series).
    fiducial : Design, FiducialSet, path, built-in name or None
        A design (the result is ``patient_T_fid``) or a fiducial set (``patient_T_base``).
    gate : QualityGate, optional
        Applied to the joint result; ``min_rods`` counts spots over all slices.
    gate_sigma : float
        Mahalanobis gate of the association, standard deviations.
    prior_z, approx_patient_T_fid, ... :
        As :func:`ctbot.registration.api.make_prior`, on the pose reported
        (``patient_T_base`` for a set); ``prior_z="normal"`` is the first slice's normal.
    joint : bool
        False when one input is registered against a set (``ctbot register IMAGE
        --fiducial SET.json``): its JSON has ``"input"`` as a string.

    Returns
    -------
    JointResult
        Never raises for a registration that does not succeed: the status says it.

    Raises
    ------
    InputError, DesignError
        Malformed arguments.

    Examples
    --------
    Two simulated slices 8 mm apart: together they fix the pose better than either alone.

    >>> from ctbot.fiducial import builtin_design
    >>> from ctbot.imaging.simulate import simulate_slice
    >>> from ctbot.registration.api import register_slice
    >>> d = builtin_design()
    >>> cts = [simulate_slice(d, np.eye(4), seed=k, slice_z=z)[0] for k, z in enumerate((20.0, 12.0))]
    >>> views = [view_from_slice(ct, d)[0] for ct in cts]
    >>> res = register_joint(views, d)
    >>> res.status, len(res.slices_used), bool(np.abs(res.patient_T_fid - np.eye(4)).max() < 0.1)
    ('ok', 2, True)
    >>> bool(res.predicted_tre_mm < register_slice(cts[0], d).predicted_tre_mm)
    True
    """
    t0 = time.perf_counter()
    fs: FiducialSet = as_fiducial_set(fiducial)
    U = fs.union
    gate = gate or QualityGate()
    views = list(views)
    if not views:
        raise InputError("a joint registration needs at least one slice")
    pvs = [_prepare(v) for v in views]
    names = [v.name for v in views]
    timing = dict(timing_ms or {})
    n_design = max(len(d.rods) for d in fs.designs)
    need = gate.rods_needed(n_design)
    res = JointResult(FAILED, input=names[0] if len(names) == 1 else "", inputs=names, design_name=fs.name,
                      gate=gate, is_set=fs.is_set, joint=joint)
    all_sig = np.concatenate([pv.sig_px for pv in pvs]) if any(len(pv.sig_px) for pv in pvs) else np.zeros(0)
    res.sigma_px = float(np.median(all_sig)) if len(all_sig) else float("nan")
    prior = make_prior(pvs[0].P if isinstance(prior_z, str) else None, z_axis_patient=prior_z,
                       z_angle_deg=prior_z_angle_deg, approx_patient_T_fid=approx_patient_T_fid,
                       tol_mm=prior_tol_mm, tol_deg=prior_tol_deg)
    if prior is not None and isinstance(prior_z, str):  # "normal": make_prior tests P @ S; give it P⁻¹ B
        base_prior = prior
        prior = lambda B: base_prior(pvs[0].Pinv @ B)  # noqa: E731

    # 1. seeds: every slice matched to every member on its own
    t1 = time.perf_counter()
    seeds, incomplete = [], []
    keys = [repr(d.to_dict()["rods"]) for d in fs.designs]  # alike members (two cubes of one design)
    for pv in pvs:
        if len(pv.xy) < 4:
            continue
        matched: dict = {}  # ... are matched once per slice
        for (d, F), key in zip(fs.members, keys):
            if key not in matched:
                matched[key] = match_spots(d, pv.xy, pv.sig, min_rods=4, gate_sigma=gate_sigma)
            out = matched[key]
            if out.incomplete:
                incomplete.append(pv.view.name)
            top = out.best.n_rods if out.best is not None else 0
            # every interpretation that explains as many rods as the best (any of them may be the
            # winner's rival: alike fiducials, a symmetric design), and the next few
            for i, h in enumerate(out.hypotheses):
                if i >= SEEDS_PER_SLICE and h.n_rods < top:
                    break
                if h.refinement.rms_mm > gate.max_rms_mm or not np.all(np.isfinite(h.refinement.cov)):
                    continue
                Ad = adjoint(pv.P)
                seeds.append((h.n_rods, -h.chi2, pv.P @ h.slice_T_fid @ invert(F), Ad @ h.refinement.cov @ Ad.T))
    seeds.sort(key=lambda s: (s[0], s[1]), reverse=True)
    t2 = time.perf_counter()

    # 2. association and joint refinement from each distinct seed
    fits, signatures, rejected_by_prior = [], set(), 0
    for _, _, B0, C0 in seeds:
        if any(_same_pose(U, B0, f.B, 0.5) for f in fits):
            continue
        fit = _fit_from_seed(U, pvs, B0, C0, gate_sigma)
        if fit is None or fit.signature() in signatures:
            continue
        signatures.add(fit.signature())
        if prior is not None and not prior(fit.B):
            rejected_by_prior += 1
            continue
        if fit.ref.rms_mm <= gate.max_rms_mm:
            fits.append(fit)
    t3 = time.perf_counter()
    timing["match"] = (t2 - t1) * 1e3
    timing["refine"] = (t3 - t2) * 1e3
    res.stats = {"seeds": len(seeds), "fits": len(fits), "rejected_by_prior": rejected_by_prior}

    def finish(r):
        timing["total"] = timing.get("read", 0.0) + timing.get("detect", 0.0) + (time.perf_counter() - t0) * 1e3
        r.timing_ms = {k: timing.get(k, 0.0) for k in ("read", "detect", "match", "refine", "total")}
        if r.status != OK:
            r.patient_T_fid = None
        return r

    if not fits:
        res.slices_rejected = [{"input": n, "reason": "no interpretation of its spots fits the fiducial"}
                               for n in names]
        if rejected_by_prior:
            res.reason = f"Fiducial poses were found but none agrees with the prior given ({rejected_by_prior} rejected)."
        elif incomplete:
            res.reason = (f"Too many bright spots near the fiducial in {', '.join(incomplete)} to compare every "
                          f"interpretation in time; no pose is given.")
        else:
            res.reason = (f"No slice has 4 spots that match the fiducial '{fs.name}': the fiducial may not be in "
                          f"these slices, or the design file is not the one mounted.")
        return finish(res)
    # a pose that puts a whole rod where a slice shows nothing is refuted by that slice:
    # ranked after every pose that is not, and never a rival of one
    unseen = [sum(len(_unseen(U, pv, f.B, r)) for pv, (r, _) in zip(pvs, f.pairs) if len(r)) for f in fits]
    order = sorted(range(len(fits)), key=lambda i: (unseen[i] > 0, -fits[i].n, fits[i].chi2))
    fits = [fits[i] for i in order]
    unseen = [unseen[i] for i in order]
    best = fits[0]

    # 3. a different pose explaining as much as well: ambiguous
    distinct_mm = max(1.0, 3 * error_bounds(best.ref.cov, best.B, U, 80.0)[0])
    rivals = [f for f, u in zip(fits[1:], unseen[1:]) if (u > 0) == (unseen[0] > 0)
              and f.n == best.n and f.chi2 <= best.chi2 + ambiguity_delta_chi2
              and not _same_pose(U, f.B, best.B, distinct_mm)]
    if rivals:
        _describe(res, U, fs, pvs, best, gate)
        res.status = AMBIGUOUS
        res.candidates = [f.B for f in [best] + rivals]
        res.reason = (f"{len(rivals) + 1} different poses of '{fs.name}' explain the spots equally well "
                      f"({best.n} spots each)" + (": alike fiducials in the set, and the slices show too few of "
                                                  "them to tell which is which" if fs.is_set and len(fs.designs) > 1
                                                  else ": the design looks symmetric from these slices")
                      + ". Give a prior (expected direction of the z axis, or an approximate pose) to choose.")
        return finish(res)

    # 4. slices and spots that are off; slices where a whole rod is not seen
    rejected: dict[int, str] = {}
    dropped: list = []
    rivals: list = []  # (spot left out instead, spot left out, fit): which spot is off cannot be told
    fit = _robust(U, pvs, best, need, rejected, dropped, rivals)
    if fit is not None:
        fit = _respot(U, pvs, fit, need, rejected, dropped, rivals)
    while fit is not None:
        bad = {}
        for k, (r, _) in enumerate(fit.pairs):
            if len(r):
                u = _unseen(U, pvs[k], fit.B, r)
                if u:
                    bad[k] = u
        if not bad:
            break
        for k, u in bad.items():
            rejected[k] = (f"the pose puts rod(s) {', '.join(u)} across this slice where "
                           + ("the image shows nothing bright" if pvs[k].view.image is not None else
                              "no spot was found" + MISSING_OK_HINT))
        pairs = fit.pairs
        for k in bad:
            pairs = _without(pairs, k=k)
        fit = _refit(U, pvs, pairs, fit.B) if sum(len(r) for r, _ in pairs) >= 4 else None
        if fit is not None:
            fit = _robust(U, pvs, fit, need, rejected, dropped, rivals)
    if dropped:
        res.stats["dropped_spots"] = dropped
    if fit is not None and rivals:
        _describe(res, U, fs, pvs, fit, gate)
        res.status = AMBIGUOUS
        res.candidates = [fit.B] + [f.B for _, _, f in rivals]
        names_ = list(dict.fromkeys(f"rod {x['rod']} in {x['input']}" for a, b, _ in rivals for x in (b, a)))
        far = max(_pose_distance(U, f.B, fit.B) for _, _, f in rivals)
        res.reason = (f"One rod's spot disagrees with the others, but which cannot be told: leaving out the spot of "
                      f"{', '.join(names_[:-1])} or {names_[-1]} fits the other spots equally well, with the fiducial "
                      f"up to {far:.1f} mm apart. A spot on bone or merged with another bright object is the usual "
                      f"cause. Add slices through the fiducial, or rescan away from bone and other metal.")
        return finish(res)
    for k, pv in enumerate(pvs):
        if k in rejected:
            continue
        if fit is None or not len(fit.pairs[k][0]):
            if fit is not None:
                S = pv.Pinv @ fit.B
                _, _, inside = predict_spots(U, S)
                why = (f"no spot where the pose puts {int(inside.sum())} rod(s): patient motion, or the fiducial "
                       f"outside the image" if inside.any() else "no rod of the fiducial crosses it")
            else:
                why = "no consistent pose"
            rejected[k] = why
    res.slices_rejected = [{"input": names[k], "reason": rejected[k]} for k in sorted(rejected)]
    res.slices_used = [names[k] for k in range(len(pvs)) if k not in rejected]
    if fit is None or fit.n < need:
        n_ok = 0 if fit is None else fit.n
        res.reason = (f"Only {n_ok} rod spots in all the slices agree with one pose; at least {need} are required. "
                      + ("Slices left out: " + "; ".join(f"{x['input']}: {x['reason']}" for x in res.slices_rejected)
                         if res.slices_rejected else ""))
        if fit is not None:
            _describe(res, U, fs, pvs, fit, gate)
        return finish(res)
    _describe(res, U, fs, pvs, fit, gate)
    if res.rms_mm > gate.max_rms_mm or res.rms_px > gate.max_rms_px:
        res.reason = (f"The rods' spots do not sit where the fitted fiducial puts them (RMS misfit "
                      f"{res.rms_mm:.2f} mm = {res.rms_px:.2f} px, limit {gate.max_rms_mm} mm / {gate.max_rms_px} px).")
    elif (not np.isfinite(res.predicted_tre99_mm) or res.predicted_tre99_mm > gate.max_tre99_mm
          or res.predicted_tre_mm > gate.max_tre_mm):
        res.reason = (f"The pose is too uncertain: a target {gate.tre_distance_mm:.0f} mm from the fiducial could be "
                      f"off by {res.predicted_tre99_mm:.2f} mm (99 % bound; limit {gate.max_tre99_mm} mm) from "
                      f"{len(res.slices_used)} slice(s). Add slices through the fiducial, or rescan with a thinner slab.")
    else:
        res.status = OK
    return finish(res)


def _describe(res: JointResult, U, fs: FiducialSet, pvs, fit: _Fit, gate: QualityGate) -> None:
    ref = fit.ref
    res.patient_T_fid = fit.B
    res.pose_cov_patient = ref.cov
    res.n_rods = fit.n
    res.rms_mm = ref.rms_mm
    r_px = np.concatenate([r / np.array([pv.sp[1], pv.sp[0]]) for pv, r in zip(pvs, ref.residuals_mm)])
    res.rms_px = float(np.sqrt(np.mean(np.sum(r_px**2, axis=1)))) if len(r_px) else float("nan")
    res.matches, res.unmatched, res.views = [], [], []
    expected = 0
    unmatched_rc = []
    for pv, (rods, spots), r in zip(pvs, fit.pairs, ref.residuals_mm):
        idx = pv.cand[spots]
        _, _, inside = predict_spots(U, pv.Pinv @ fit.B)
        expected += int(inside.sum())
        for i in range(len(rods)):
            j, k = fs.member_of(int(rods[i])) if fs.is_set else (0, int(rods[i]))
            res.matches.append({"rod": fs.designs[j].rods[k].id, "fiducial": j + 1, "input": pv.view.name,
                                "row": float(pv.rc[idx[i], 0]), "col": float(pv.rc[idx[i], 1]),
                                "residual_mm": float(np.linalg.norm(r[i])),
                                "sigma_px": (pv.sig[spots[i]] / np.array([pv.sp[1], pv.sp[0]])).tolist()})
        free = np.ones(len(pv.rc), bool)
        free[idx] = False
        res.unmatched += [(pv.view.name, tuple(rc)) for rc in pv.rc[free]]
        unmatched_rc.append(pv.rc[free])
        res.views.append({"input": pv.view.name, "n_rods": int(len(rods)),
                          "rms_mm": float(np.sqrt(np.mean(np.sum(r**2, axis=1)))) if len(r) else float("nan")})
    res.unmatched_rc = np.vstack(unmatched_rc) if unmatched_rc else np.zeros((0, 2))
    res.rods_expected = expected
    res.predicted_tre_mm, res.predicted_tre99_mm = error_bounds(ref.cov, fit.B, U, gate.tre_distance_mm)
    notes = [pv.view.note for pv in pvs if pv.view.note]
    if notes:
        res.detection = {"note": notes[0]}


def view_from_slice(slc, fiducial=None, *, threshold: float | None = None, percentile: float | None = None,
                    name: str | None = None) -> tuple[View, float]:
    """Detect a CTSlice's spots (for a set: with the union of its rods) and make its View.

    Parameters
    ----------
    slc : CTSlice
        The slice (HU for CT).
    fiducial : Design, FiducialSet, path, built-in name or None
        The fiducial whose rods are looked for.
    threshold, percentile : float, optional
        As :func:`ctbot.imaging.detect.detect_spots`.
    name : str, optional
        The view's name (default the slice's ``source``).

    Returns
    -------
    view : View
        With the detector's spots (row, col px), their sigma and the image.
    detect_ms : float
        The detection time, ms.

    Examples
    --------
    >>> from ctbot.fiducial import builtin_design
    >>> from ctbot.imaging.simulate import simulate_slice
    >>> ct, truth = simulate_slice(builtin_design(), np.eye(4), seed=0, slice_z=20.0)
    >>> v, ms = view_from_slice(ct, name="axial")
    >>> v.name, len(v.rc_img), v.pixel_spacing, v.image is ct
    ('axial', 6, (0.5, 0.5), True)
    """
    from ctbot.imaging.detect import detect_spots

    U = as_fiducial_set(fiducial).union
    t0 = time.perf_counter()
    spots = detect_spots(slc, U, threshold=threshold, percentile=percentile)
    ms = (time.perf_counter() - t0) * 1e3
    return View(name or slc.source, spots.rc_img, slc.pixel_spacing, slc.patient_T_slice, sigma_px=spots.sigma_px,
                slice_thickness=slc.slice_thickness, image=slc, threshold=float(spots.threshold),
                max_sigma_px=MAX_SIGMA_PX, note=spots.note, spot_width_mm=spots.width_mm), ms


def views_from_files(paths, fiducial=None, *, spots: list | None = None, threshold: float | None = None,
                     percentile: float | None = None, sigma_px: float | None = None, allow_lossy: bool = False,
                     missing_ok: bool = False) -> tuple[list[View], list[dict], dict]:
    """Read DICOM files (every frame of a multi-frame file: ``path#k``), NRRD volumes (every
    slice: ``path#k``) and SPOTS.json files into Views.

    Parameters
    ----------
    paths : list of str or Path
        DICOM or NRRD files.
    fiducial : Design, FiducialSet, path, built-in name or None
        The fiducial whose rods are detected.
    spots : list of str or Path, optional
        SPOTS.json files.
    threshold, percentile : float, optional
        As :func:`ctbot.imaging.detect.detect_spots`.
    sigma_px : float, optional
        Overrides every spot's centroid sigma, px.
    allow_lossy : bool
        Accept lossy-compressed DICOM.
    missing_ok : bool
        Spots files: do not refuse a slice where a rod has no spot.

    Returns
    -------
    views : list of View
    unreadable : list of dict
        ``{"input", "reason"}`` for files that could not be read.
    timing_ms : dict
        ``{"read", "detect"}`` totals, ms.

    Examples
    --------
    >>> import json, tempfile, pathlib
    >>> d = pathlib.Path(tempfile.mkdtemp())
    >>> _ = (d / "s.json").write_text(json.dumps({"pixel_spacing": [0.5, 0.5], "spots": [{"col": 1, "row": 2}]}))
    >>> views, bad, ms = views_from_files([d / "missing.dcm"], spots=[d / "s.json"])
    >>> [v.rc_img.tolist() for v in views], bad[0]["input"].endswith("missing.dcm"), sorted(ms)
    ([[[2.0, 1.0]]], True, ['detect', 'read'])
    """
    from ctbot.errors import CtbotError
    from ctbot.imaging.dicom import read_slices

    views, bad = [], []
    read = detect = 0.0
    for path in spots or []:
        t0 = time.perf_counter()
        try:
            s = load_spots_json(path)
        except InputError as e:
            bad.append({"input": str(path), "reason": f"cannot read the spots file: {e}"})
            continue
        read += (time.perf_counter() - t0) * 1e3
        views.append(View(str(path), s["rc_img"], s["pixel_spacing"], s["patient_T_slice"],
                          sigma_px=merge_spot_sigma(s["sigma_px"], sigma_px), check_unseen=not missing_ok))
    for path in paths:
        t0 = time.perf_counter()
        try:
            if str(path).lower().endswith((".nrrd", ".nhdr")):
                from ctbot.imaging.nrrd import read_nrrd_slices

                slices = read_nrrd_slices(path)
            else:
                slices = read_slices(Path(path), allow_lossy=allow_lossy)
        except CtbotError as e:
            bad.append({"input": str(path), "reason": f"cannot read the image: {e}"})
            continue
        read += (time.perf_counter() - t0) * 1e3
        for k, slc in enumerate(slices):
            name = str(path) if len(slices) == 1 else f"{path}#{k}"
            try:
                v, ms = view_from_slice(slc, fiducial, threshold=threshold, percentile=percentile, name=name)
            except InputError as e:
                bad.append({"input": name, "reason": str(e)})
                continue
            if sigma_px is not None:
                v.sigma_px = sigma_px
            detect += ms
            views.append(v)
    return views, bad, {"read": read, "detect": detect}
