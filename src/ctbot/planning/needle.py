"""Control scan: find the inserted needle, estimate its tip and axis, report the error.

A steel needle in CT is far brighter than anything but metal. In one slice it appears
either as a **bright line** (the needle lies in the slab) or as a **bright spot** with
streaks (it crosses the slab). The search is confined to a cylinder of radius
``roi_mm`` around the *planned* trajectory (the radiologist looks there too), which
keeps the fiducial's rods and other metal out.

Per slice (:func:`find_needle_in_slice`): pixels above ``threshold_hu`` form
8-connected components; a component near the planned line is a *line* when it is
elongated (length ≥ ``min_line_mm`` and length/width ≥ 3), else a *spot*. Weights are
``pixel - threshold`` (so partial-volume edges count less), positions the pixel centres
mapped to the patient frame.

Tip and axis:

- **Line (in-plane)**: axis by weighted principal axis of the line's pixels; the tip
  end is the one farther along the planned direction; the tip is the point where the
  intensity profile sampled along the axis (bilinear, 0.05 mm steps) falls half way
  from the needle's plateau to the background just beyond it (the 50 % edge of a blurred
  step). Depth along the slice normal is unknown within the slab: σ = T/√12.
- **Spots over a series**: one centroid per slice that shows the needle; the axis is the
  principal axis of the centroids (≥ 2 slices; with lines too, their pixels join the
  fit); the tip lies in the last slab along the axis that still shows it, at the slab's
  mid-plane crossing plus ``h (2ρ - 1)`` along the axis, where ``h = T / (2 cos φ)`` is
  half the axial length of the slab, φ the angle between axis and slice normal and ρ
  the last spot's integrated excess intensity relative to a full slab (clipped to
  [0, 1]); σ along the axis = 2h/√12.
- **One spot in one slice**: the needle crosses the slice but its tip is elsewhere;
  only the lateral offset of the crossing from the planned line is reported.

The error report (:func:`control_report`) compares the tip to the planned target:
total distance, *depth* (signed, along the planned direction, + = too deep), *lateral*
(perpendicular to the planned direction) and the angle between the needle axis and the
planned trajectory.

Examples
--------
>>> import numpy as np
>>> from ctbot.imaging.simulate import simulate_slice
>>> ct, truth = simulate_slice(seed=1, shape=(256, 256), needle={"tip": [10, 20, 0.2], "entry": [-30, -40, 0.0]})
>>> obs = detect_needle([ct], entry_patient=[-30, -40, 0], target_patient=[10, 20, 0])
>>> obs.kind, bool(np.linalg.norm(obs.tip_patient[:2] - [10, 20]) < 0.5)
('line', True)
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from ctbot.transforms import check_point
from ctbot.errors import InputError
from ctbot.imaging.slice import CTSlice

__all__ = ["SliceNeedle", "NeedleObservation", "ControlReport", "find_needle_in_slice", "detect_needle",
           "control_report"]

log = logging.getLogger(__name__)


class NeedleNotFound(InputError):
    """No needle was found near the planned trajectory in the control scan."""


@dataclass
class SliceNeedle:
    """The needle as seen in one slice.

    Attributes
    ----------
    kind : "line" or "spot"
        An in-plane needle, or its cross-section.
    index : int
        Position of the slice in the list given.
    centroid_patient : ndarray (3,)
        Weighted centroid of the needle's pixels, mm, patient.
    points_patient : ndarray (K, 3)
        Pixel centres, mm, patient.
    weights : ndarray (K,)
        Their weights (intensity above the threshold, + 1).
    excess : float
        Integrated intensity above the threshold (HU·mm²).
    length_mm, width_mm : float
        Principal extents (4σ) of the component.
    distance_to_plan_mm : float
        Distance of the centroid to the planned line.
    rc_img : ndarray (K, 2)
        The pixels, (row, col), px.

    Examples
    --------
    A needle drawn along column 100 of a 0.5 mm slice, rows 20 to 100:

    >>> from ctbot.imaging.slice import CTSlice
    >>> px = np.full((200, 200), -1000.0, np.float32); px[20:101, 99:102] = 3000.0
    >>> ct = CTSlice(px, pixel_spacing=(0.5, 0.5), slice_thickness=1.0)
    >>> sn = find_needle_in_slice(ct, [50, 10, 0], [50, 60, 0])
    >>> sn.kind, sn.centroid_patient.tolist(), sn.distance_to_plan_mm, len(sn.rc_img)
    ('line', [50.0, 30.0, 0.0], 0.0, 243)
    """

    kind: str
    index: int
    centroid_patient: np.ndarray
    points_patient: np.ndarray
    weights: np.ndarray
    excess: float
    length_mm: float
    width_mm: float
    distance_to_plan_mm: float
    rc_img: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))


@dataclass
class NeedleObservation:
    """The needle found in a control scan.

    Attributes
    ----------
    kind : "line", "series" or "spot"
        How it was seen: an in-plane line, spots (and lines) over a series, one spot.
    tip_patient : ndarray (3,) or None
        Estimated tip, mm, patient (None for a single spot).
    axis_patient : ndarray (3,) or None
        Unit axis pointing towards the tip.
    crossing_patient : ndarray (3,) or None
        For a single spot: where the needle crosses the slice.
    tip_cov_patient : ndarray (3, 3)
        Predicted covariance of the tip estimate, mm² (the measurement's own uncertainty).
    slices : list of SliceNeedle
        What each slice showed.

    Examples
    --------
    >>> from ctbot.imaging.slice import CTSlice
    >>> px = np.full((200, 200), -1000.0, np.float32); px[20:101, 99:102] = 3000.0
    >>> obs = detect_needle(CTSlice(px, pixel_spacing=(0.5, 0.5), slice_thickness=1.0), [50, 10, 0], [50, 60, 0])
    >>> d = obs.to_dict()
    >>> d["kind"], d["tip_patient"], d["axis_patient"], len(d["slices"])
    ('line', [50.0, 50.25, 0.0], [0.0, 1.0, 0.0], 1)
    """

    kind: str
    tip_patient: np.ndarray | None
    axis_patient: np.ndarray | None
    crossing_patient: np.ndarray | None
    tip_cov_patient: np.ndarray
    slices: list = field(default_factory=list)

    def to_dict(self) -> dict:
        v = lambda a: None if a is None else [round(float(x), 4) for x in a]  # noqa: E731
        return {"kind": self.kind, "tip_patient": v(self.tip_patient), "axis_patient": v(self.axis_patient),
                "crossing_patient": v(self.crossing_patient),
                "tip_sigma_mm": round(math.sqrt(float(np.trace(self.tip_cov_patient))), 4),
                "slices": [{"index": s.index, "kind": s.kind, "centroid_patient": v(s.centroid_patient),
                            "length_mm": round(s.length_mm, 3), "distance_to_plan_mm": round(s.distance_to_plan_mm, 3)}
                           for s in self.slices]}


def _line(entry, target):
    E = check_point(entry, "`entry_patient`", unit="mm, patient")
    X = check_point(target, "`target_patient`", unit="mm, patient")
    L = np.linalg.norm(X - E)
    if L < 1.0:
        raise InputError(f"entry and target must be at least 1 mm apart, got {L:.3f} mm")
    return E, (X - E) / L


def _dist_to_line(p, E, d):
    v = np.asarray(p, float) - E
    return np.linalg.norm(v - np.outer(v @ d, d) if v.ndim == 2 else v - (v @ d) * d, axis=-1)


def find_needle_in_slice(ct: CTSlice, entry_patient, target_patient, *, index: int = 0, roi_mm: float = 10.0,
                         threshold_hu: float = 1500.0, min_line_mm: float = 5.0) -> SliceNeedle | None:
    """The needle component nearest the planned line in one slice, or None.

    Parameters
    ----------
    ct : CTSlice
        A CT slice in HU.
    entry_patient, target_patient : array_like, shape (3,)
        The planned trajectory, mm, patient; the search stays within ``roi_mm`` of its line.
    index : int
        The slice's position in its series (copied into the result).
    roi_mm : float
        How far from the planned line a component may lie, mm.
    threshold_hu : float
        Metal threshold, HU.
    min_line_mm : float
        Shortest component called a line, mm.

    Returns
    -------
    SliceNeedle or None
        Lines first, then the spot nearest the plan; None when nothing is above the threshold.

    Raises
    ------
    InputError
        Not a CTSlice, or a CT slice not in HU.

    Examples
    --------
    >>> from ctbot.imaging.slice import CTSlice
    >>> px = np.full((200, 200), -1000.0, np.float32)
    >>> ct = CTSlice(px, pixel_spacing=(0.5, 0.5))
    >>> find_needle_in_slice(ct, [50, 10, 0], [50, 60, 0]) is None
    True
    >>> px[60:63, 99:102] = 3000.0   # a needle across the slice: a spot at (50, 30.5)
    >>> sn = find_needle_in_slice(CTSlice(px, pixel_spacing=(0.5, 0.5)), [50, 10, 0], [50, 60, 0])
    >>> sn.kind, sn.centroid_patient.tolist()
    ('spot', [50.0, 30.5, 0.0])
    """
    if not isinstance(ct, CTSlice):
        raise InputError(f"expected a CTSlice, got {type(ct).__name__}")
    if ct.modality == "CT" and not ct.is_hu:
        raise InputError("control-scan needle detection needs a CT slice in HU")
    E, d = _line(entry_patient, target_patient)
    px = ct.pixels
    mask = px > threshold_hu
    if not mask.any():
        return None
    lab, n = ndimage.label(mask, structure=np.ones((3, 3)))
    rr, cc = np.nonzero(mask)
    ll = lab[rr, cc]
    pts = ct.rc_to_patient(np.column_stack([rr, cc]).astype(float))
    near = _dist_to_line(pts, E, d) <= roi_mm
    cand = np.unique(ll[near])
    best = None
    for k in cand:
        sel = ll == k
        P = pts[sel]
        w = (px[rr[sel], cc[sel]] - threshold_hu).astype(float) + 1.0
        c = (w[:, None] * P).sum(0) / w.sum()
        Q = P - c
        cov = (w[:, None, None] * Q[:, :, None] * Q[:, None, :]).sum(0) / w.sum()
        ev = np.sqrt(np.maximum(np.linalg.eigvalsh(cov), 0))
        pixel_mm = math.sqrt(ct.pixel_spacing[0] * ct.pixel_spacing[1])
        length = 4 * ev[-1] + pixel_mm
        width = 4 * ev[-2] + pixel_mm
        kind = "line" if (length >= min_line_mm and length >= 3 * width) else "spot"
        dist = float(_dist_to_line(c, E, d))
        area = ct.pixel_spacing[0] * ct.pixel_spacing[1]
        sn = SliceNeedle(kind, index, c, P, w, float((w - 1.0).sum() * area), float(length), float(width), dist,
                         np.column_stack([rr[sel], cc[sel]]).astype(float))
        # prefer lines, then the nearest to the plan
        key = (0 if kind == "line" else 1, dist if kind == "spot" else -length)
        if best is None or key < best[0]:
            best = (key, sn)
    return None if best is None else best[1]


def _principal_axis(P, w, d_ref):
    c = (w[:, None] * P).sum(0) / w.sum()
    Q = P - c
    cov = (w[:, None, None] * Q[:, :, None] * Q[:, None, :]).sum(0) / w.sum()
    a = np.linalg.eigh(cov)[1][:, -1]
    return c, (a if a @ d_ref >= 0 else -a)


def _edge_tip(ct: CTSlice, sn: SliceNeedle, axis_p, threshold_hu) -> np.ndarray:
    """50 % edge of the intensity profile along the axis beyond the far end of a line."""
    T = ct.patient_T_slice
    # axis in the slice plane (x, y) and the far end of the component
    a2 = np.array([axis_p @ T[:3, 0], axis_p @ T[:3, 1]])
    a2 /= np.linalg.norm(a2)
    xy = ct.rc_to_slice(sn.rc_img)
    cxy = (sn.weights[:, None] * xy).sum(0) / sn.weights.sum()
    s_end = float(((xy - cxy) @ a2).max())
    step = 0.05
    s = np.arange(s_end - 8.0, s_end + 4.0, step)
    pts = cxy + s[:, None] * a2
    rc = ct.slice_to_rc(pts).T
    prof = ndimage.map_coordinates(ct.pixels.astype(float), rc, order=1, mode="nearest")
    plateau = float(np.median(prof[(s > s_end - 6.0) & (s < s_end - 2.0)]))
    bg = float(np.median(prof[(s > s_end + 2.0)]))
    level = (plateau + bg) / 2
    idx = np.flatnonzero((prof[:-1] >= level) & (prof[1:] < level))
    if not len(idx):
        tip_s = s_end
    else:
        i = idx[-1]
        f = (prof[i] - level) / (prof[i] - prof[i + 1])
        tip_s = s[i] + f * step
    tip_xy = cxy + tip_s * a2
    return tip_xy[0] * T[:3, 0] + tip_xy[1] * T[:3, 1] + T[:3, 3]


def detect_needle(slices, entry_patient, target_patient, *, roi_mm: float = 10.0,
                  threshold_hu: float = 1500.0, min_line_mm: float = 5.0) -> NeedleObservation:
    """Find the needle in a control scan (one slice or a series) near the planned trajectory.

    Parameters
    ----------
    slices : CTSlice or list of CTSlice
        The control scan, in any order (a series is sorted along the slice normal).
    entry_patient, target_patient : array_like, shape (3,)
        The planned trajectory, mm, patient.
    roi_mm : float
        How far from the planned line the needle may lie, mm.
    threshold_hu : float
        Metal threshold, HU.
    min_line_mm : float
        Shortest component called a line, mm.

    Returns
    -------
    NeedleObservation

    Raises
    ------
    NeedleNotFound
        Nothing bright enough near the planned line.

    Examples
    --------
    An in-plane needle whose last pixel (row 100, 0.5 mm) is centred at y = 50 mm: the tip
    is read at its edge, half a pixel beyond.

    >>> from ctbot.imaging.slice import CTSlice
    >>> px = np.full((200, 200), -1000.0, np.float32); px[20:101, 99:102] = 3000.0
    >>> obs = detect_needle(CTSlice(px, pixel_spacing=(0.5, 0.5), slice_thickness=1.0), [50, 10, 0], [50, 60, 0])
    >>> obs.kind, obs.tip_patient.tolist()
    ('line', [50.0, 50.25, 0.0])
    >>> detect_needle(CTSlice(np.zeros((50, 50)), pixel_spacing=(0.5, 0.5)), [50, 10, 0], [50, 60, 0])
    Traceback (most recent call last):
    ...
    ctbot.planning.needle.NeedleNotFound: no metal above 1500 HU within 10.0 mm of the planned trajectory in the 1 control slice(s)
    """
    if isinstance(slices, CTSlice):
        slices = [slices]
    slices = list(slices)
    if not slices:
        raise InputError("`slices` must hold at least one CTSlice")
    E, d = _line(entry_patient, target_patient)
    found = [find_needle_in_slice(ct, entry_patient, target_patient, index=i, roi_mm=roi_mm,
                                  threshold_hu=threshold_hu, min_line_mm=min_line_mm) for i, ct in enumerate(slices)]
    seen = [f for f in found if f is not None]
    if not seen:
        raise NeedleNotFound(f"no metal above {threshold_hu:.0f} HU within {roi_mm:.1f} mm of the planned trajectory "
                             f"in the {len(slices)} control slice(s)")
    thickness = [s.slice_thickness if math.isfinite(s.slice_thickness) else 1.0 for s in slices]
    lines = [f for f in seen if f.kind == "line"]
    if len(seen) == 1 and not lines:
        sn = seen[0]
        ct = slices[sn.index]
        return NeedleObservation("spot", None, None, sn.centroid_patient, np.full((3, 3), np.nan), seen)
    # axis: from lines' pixels and spot centroids (each slice weighs the same)
    P, W = [], []
    for f in seen:
        if f.kind == "line":
            P.append(f.points_patient)
            W.append(f.weights / f.weights.sum())
        else:
            P.append(f.centroid_patient[None])
            W.append(np.ones(1))
    P, W = np.vstack(P), np.concatenate(W)
    c, axis = _principal_axis(P, W, d)
    spots = [f for f in seen if f.kind == "spot"]
    keep = _consensus(spots, d) if len(spots) >= 2 else []
    if lines and (len(lines) == len(seen) or len(seen) == 1 or len(keep) < 2):
        # in-plane needle: the line that reaches farthest along the axis holds the tip
        far = max(lines, key=lambda f: float(((f.points_patient - c) @ axis).max()))
        ct = slices[far.index]
        if len(lines) == 1:
            _, axis = _principal_axis(far.points_patient, far.weights, d)
        tip = _edge_tip(ct, far, axis, threshold_hu)
        n = ct.patient_T_slice[:3, 2]
        # along the axis: the clipped 50 % edge reads ~0.3 mm deep (docs/planning.md)
        cov = (thickness[far.index] ** 2 / 12) * np.outer(n, n) + 0.35**2 * np.outer(axis, axis) + 0.05**2 * np.eye(3)
        return NeedleObservation("line", tip, axis, None, cov, seen)
    # spots over a series: centroids on one common line (consensus), then refined
    if len(keep) < 2:
        sn = min(spots, key=lambda f: f.distance_to_plan_mm)
        return NeedleObservation("spot", None, None, sn.centroid_patient, np.full((3, 3), np.nan), [sn])
    P = np.array([f.centroid_patient for f in keep])
    c, axis = _principal_axis(P, np.ones(len(P)), d)
    # then re-measure every slice within a small radius of the fitted line (rods and
    # clutter that touch the needle's spot are cut away), keep the run of consecutive
    # slices from the entry side, refit
    obs = []
    for _ in range(3):
        obs = []
        for i, ct in enumerate(slices):
            m = _spot_near_line(ct, c, axis, threshold_hu, radius_mm=1.6)
            if m is not None:
                obs.append((i,) + m)
        if len(obs) < 2:
            break
        order = np.argsort([(o[1] - c) @ axis for o in obs])
        obs = [obs[k] for k in order]
        run = [obs[0]]
        for o in obs[1:]:
            if _adjacent(slices, run[-1][0], o[0], axis):
                run.append(o)
            else:
                break
        obs = run
        if len(obs) < 2:
            break
        P = np.array([o[1] for o in obs])
        c, axis = _principal_axis(P, np.ones(len(P)), d)
    if len(obs) < 2:
        sn = min(spots, key=lambda f: f.distance_to_plan_mm)
        return NeedleObservation("spot", None, None, sn.centroid_patient, np.full((3, 3), np.nan), [sn])
    last_i, last_c, last_excess = obs[-1]
    ct = slices[last_i]
    n = ct.patient_T_slice[:3, 2]
    cosphi = max(abs(float(axis @ n)), 0.2)
    h = thickness[last_i] / (2 * cosphi)
    full = [o[2] for o in obs[:-1]]
    rho = float(np.clip(last_excess / np.median(full), 0.0, 1.0)) if full else 1.0
    o_ = ct.patient_T_slice[:3, 3]
    lam = ((o_ - c) @ n) / (axis @ n)
    cross = c + lam * axis
    tip = cross + h * (2 * rho - 1) * axis
    cov = ((2 * h) ** 2 / 12) * np.outer(axis, axis) + 0.15**2 * (np.eye(3) - np.outer(axis, axis))
    used = {o[0] for o in obs}
    return NeedleObservation("series", tip, axis, None, cov, [f for f in seen if f.index in used])


def _consensus(spots, d, *, tol_mm: float = 1.0, max_angle_deg: float = 25.0, prior_mm: float = 2.0):
    """Spot centroids on one common line (RANSAC over all pairs, inliers weighed by the plan prior).

    Lines turning more than ``max_angle_deg`` from the planned direction are not the needle
    (a fiducial rod crossing the same slices, say).
    """
    P = np.array([f.centroid_patient for f in spots])
    best, best_key = [], None
    cos_max = math.cos(math.radians(max_angle_deg))
    for i in range(len(P)):
        for j in range(i + 1, len(P)):
            a = P[j] - P[i]
            L = np.linalg.norm(a)
            if L < 1e-6 or abs(a @ d) / L < cos_max:
                continue
            inl = np.flatnonzero(_dist_to_line(P, P[i], a / L) <= tol_mm)
            # inliers weighed by their distance to the plan (the prior): a rod a few mm off the
            # path that happens to cross as many slices loses to the needle on the path
            key = sum(math.exp(-0.5 * (spots[k].distance_to_plan_mm / prior_mm) ** 2) for k in inl)
            if best_key is None or key > best_key:
                best, best_key = inl, key
    return [spots[k] for k in best]


def _adjacent(slices, i, j, axis) -> bool:
    """Two slices are neighbours along the needle: their planes are at most 1.5 spacings apart."""
    a, b = slices[i].patient_T_slice, slices[j].patient_T_slice
    n = a[:3, 2]
    gap = abs(float((b[:3, 3] - a[:3, 3]) @ n))
    T = slices[i].slice_thickness if math.isfinite(slices[i].slice_thickness) else 1.0
    return gap <= 1.5 * max(T, 1e-3) + 1e-6 or gap <= 1.5 * _min_spacing(slices) + 1e-6


def _min_spacing(slices) -> float:
    if len(slices) < 2:
        return 1.0
    n = slices[0].patient_T_slice[:3, 2]
    z = np.sort([float(s.patient_T_slice[:3, 3] @ n) for s in slices])
    dz = np.diff(z)
    dz = dz[dz > 1e-6]
    return float(dz.min()) if len(dz) else 1.0


def _spot_near_line(ct: CTSlice, c, axis, threshold_hu, radius_mm):
    """Weighted centroid and excess of metal pixels within ``radius_mm`` of the line's crossing."""
    T = ct.patient_T_slice
    n = T[:3, 2]
    den = float(axis @ n)
    if abs(den) < 1e-6:
        return None
    lam = ((T[:3, 3] - c) @ n) / den
    q = ct.patient_to_slice((c + lam * axis)[None])[0, :2]
    rc0 = ct.slice_to_rc(q[None])[0]
    hr = int(math.ceil(radius_mm / ct.pixel_spacing[0])) + 1
    hc = int(math.ceil(radius_mm / ct.pixel_spacing[1])) + 1
    r0, c0 = int(round(rc0[0])), int(round(rc0[1]))
    rows, cols = ct.shape
    if not (0 <= r0 < rows and 0 <= c0 < cols):
        return None
    rr, cc = np.mgrid[max(0, r0 - hr):min(rows, r0 + hr + 1), max(0, c0 - hc):min(cols, c0 + hc + 1)]
    rr, cc = rr.ravel(), cc.ravel()
    xy = ct.rc_to_slice(np.column_stack([rr, cc]).astype(float))
    v = ct.pixels[rr, cc].astype(float)
    sel = (np.linalg.norm(xy - q, axis=1) <= radius_mm) & (v > threshold_hu)
    if sel.sum() < 2:
        return None
    w = v[sel] - threshold_hu + 1.0
    cxy = (w[:, None] * xy[sel]).sum(0) / w.sum()
    p = cxy[0] * T[:3, 0] + cxy[1] * T[:3, 1] + T[:3, 3]
    return p, float((w - 1.0).sum() * ct.pixel_spacing[0] * ct.pixel_spacing[1])


@dataclass
class ControlReport:
    """Error of the inserted needle against the plan (mm, degrees; patient frame).

    ``depth_mm`` is signed along the planned direction (+: beyond the target);
    ``lateral_mm`` perpendicular to it. For a single spot only ``lateral_mm`` (offset of
    the crossing from the planned line, in the slice) is known; the others are None.

    Attributes
    ----------
    observation : NeedleObservation
        What the control scan showed.
    error_patient : ndarray (3,) or None
        Tip minus target, mm, patient.
    total_mm, lateral_mm, depth_mm : float or None
        ``|error|``, its part perpendicular to the plan, its signed part along it, mm.
    angle_deg : float or None
        Angle between the needle's axis and the planned direction.
    note : str or None
        Why figures are missing (a single spot).

    Examples
    --------
    >>> from ctbot.imaging.slice import CTSlice
    >>> px = np.full((200, 200), -1000.0, np.float32); px[20:101, 99:102] = 3000.0
    >>> obs = detect_needle(CTSlice(px, pixel_spacing=(0.5, 0.5), slice_thickness=1.0), [50, 10, 0], [50, 60, 0])
    >>> r = control_report(obs, [50, 10, 0], [50, 60, 0]).to_dict()
    >>> r["status"], r["total_mm"], r["depth_mm"], r["lateral_mm"], r["angle_deg"]
    ('ok', 9.75, -9.75, 0.0, 0.0)
    """

    observation: NeedleObservation
    error_patient: np.ndarray | None
    total_mm: float | None
    lateral_mm: float | None
    depth_mm: float | None
    angle_deg: float | None
    note: str | None = None

    def to_dict(self) -> dict:
        r = lambda x: None if x is None else round(float(x), 4)  # noqa: E731
        return {"status": "ok", "kind": self.observation.kind,
                "error_patient_mm": None if self.error_patient is None else [round(float(x), 4) for x in self.error_patient],
                "total_mm": r(self.total_mm), "lateral_mm": r(self.lateral_mm), "depth_mm": r(self.depth_mm),
                "angle_deg": r(self.angle_deg), "note": self.note, "needle": self.observation.to_dict()}


def control_report(observation: NeedleObservation, entry_patient, target_patient) -> ControlReport:
    """Compare a needle observation with the planned trajectory.

    Parameters
    ----------
    observation : NeedleObservation
        From :func:`detect_needle`.
    entry_patient, target_patient : array_like, shape (3,)
        The planned trajectory, mm, patient.

    Returns
    -------
    ControlReport

    Examples
    --------
    A needle 9.75 mm short of its target, on the planned line:

    >>> from ctbot.imaging.slice import CTSlice
    >>> px = np.full((200, 200), -1000.0, np.float32); px[20:101, 99:102] = 3000.0
    >>> obs = detect_needle(CTSlice(px, pixel_spacing=(0.5, 0.5), slice_thickness=1.0), [50, 10, 0], [50, 60, 0])
    >>> rep = control_report(obs, [50, 10, 0], [50, 60, 0])
    >>> rep.error_patient.tolist(), rep.depth_mm, rep.lateral_mm
    ([0.0, -9.75, 0.0], -9.75, 0.0)
    """
    E, d = _line(entry_patient, target_patient)
    X = np.asarray(target_patient, float)
    if observation.tip_patient is None:
        p = observation.crossing_patient
        v = p - E
        lat = float(np.linalg.norm(v - (v @ d) * d))
        return ControlReport(observation, None, None, lat, None, None,
                             "one slice across the needle: the tip is not in it; only the offset of the needle "
                             "from the planned line at this slice is known (scan a series over the tip)")
    e = observation.tip_patient - X
    depth = float(e @ d)
    lat = float(np.linalg.norm(e - depth * d))
    ang = math.degrees(math.acos(min(1.0, abs(float(observation.axis_patient @ d)))))
    return ControlReport(observation, e, float(np.linalg.norm(e)), lat, depth, ang)
