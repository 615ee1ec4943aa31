"""Control scan: find the needle in a slice and measure the error to the planned target.

Two views of a needle in one slice:

- **in plane** (the slice contains the needle axis, the usual control scan): the needle
  is a long bright streak. Its axis is the principal axis of the thresholded streak; its
  tip is where the intensity profile along the axis falls to half way between the
  needle's plateau and the background (for a blurred step, the half-maximum point is the
  true end; when the needle saturates the scanner's range, the clipped profile's half
  maximum lies beyond the end — by ~0.4 mm (0.8 px) in ctbot's simulated scans — and the
  result says so in ``tip_method``). Reported: the tip (patient mm), the 3-D tip-to-target error, its lateral
  and depth components along the needle, and the angle to the planned direction.
- **across** (the slice cuts the needle): only the needle's cross-section is seen; the
  lateral offset from the planned line where it crosses the slice is reported, the tip
  is not.

The needle is told from the fiducial's rods by its length in the slice (rods cut a
slice over a few mm; an in-plane needle over tens of mm) and, when across, by being the
bright spot nearest the planned line.

Examples
--------
>>> import numpy as np
>>> from ctbot.imaging.slice import CTSlice
>>> img = np.zeros((100, 100), np.float32); img[50, 20:71] = 3000.0     # a needle along a row
>>> s = CTSlice(img, (1.0, 1.0), 1.0, np.eye(4), "CT", True)
>>> m = measure_needle(s, entry_patient=[10.0, 50.0, 0.0], target_patient=[70.0, 50.0, 0.0])
>>> m["status"], m["view"], [round(x, 1) for x in m["tip_patient"]], round(m["tip_error_mm"], 1)
('ok', 'in_plane', [70.5, 50.0, 0.0], 0.5)
"""

from __future__ import annotations

import logging
import math

import numpy as np

from ctbot.errors import InputError

__all__ = ["measure_needle", "measure_control"]

log = logging.getLogger(__name__)


def _point(v, name: str) -> np.ndarray:
    a = np.asarray(v, float).reshape(-1)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise InputError(f"`{name}` must be 3 finite numbers (mm, patient), got {v!r}")
    return a


def measure_needle(slc, *, entry_patient, target_patient, threshold: float | None = None,
                   min_length_mm: float = 10.0) -> dict:
    """Find the needle in ``slc`` and measure it against the planned entry → target line.

    Parameters
    ----------
    slc : CTSlice
    entry_patient, target_patient : array_like, shape (3,)
        The plan, mm, patient frame.
    threshold : float, optional
        Needle threshold (HU for CT). Default: 1500 HU on HU images, else the 99.9th
        percentile of the slice.
    min_length_mm : float
        A streak at least this long in the slice is an in-plane needle.

    Returns
    -------
    dict
        ``status`` ("ok" | "failed"), ``reason``, ``view`` ("in_plane" | "across"),
        ``tip_patient`` (mm), ``tip_rc`` (px), ``axis_patient`` (unit), ``tip_error_mm``,
        ``lateral_error_mm``, ``depth_error_mm`` (+ = beyond the target), ``angle_deg``,
        ``target_off_slice_mm`` (distance of the target from the slice plane).
    """
    from scipy import ndimage

    E = _point(entry_patient, "entry_patient")
    X = _point(target_patient, "target_patient")
    L = float(np.linalg.norm(X - E))
    if L < 1.0:
        raise InputError(f"entry and target must be at least 1 mm apart, got {L:.3f} mm")
    d_plan = (X - E) / L
    img = np.asarray(slc.pixels, float)
    if threshold is None:
        threshold = 1500.0 if slc.is_hu else float(np.percentile(img, 99.9))
    mask = img >= threshold
    lab, n = ndimage.label(mask, structure=np.ones((3, 3)))
    if n == 0:
        return {"status": "failed", "reason": f"no pixel above {threshold:g} in the control scan: no needle seen"}
    sp = np.asarray(slc.pixel_spacing, float)  # (row mm, col mm)
    idx = ndimage.find_objects(lab)
    best, best_len = None, -1.0
    for k, sl in enumerate(idx, start=1):
        rr, cc = np.nonzero(lab[sl] == k)
        rr = rr + sl[0].start
        cc = cc + sl[1].start
        pts = np.stack([rr * sp[0], cc * sp[1]], 1)
        if len(pts) < 2:
            length = 0.0
        else:
            c = pts - pts.mean(0)
            w, v = np.linalg.eigh(c.T @ c)
            proj = c @ v[:, -1]
            length = float(proj.max() - proj.min())
        if length > best_len:
            best, best_len = (rr, cc), length
    P = slc.patient_T_slice
    n_plane = P[:3, 2]
    off = float(abs(np.dot(X - P[:3, 3], n_plane)))
    out: dict = {"threshold": float(threshold), "target_off_slice_mm": round(off, 3)}
    if best_len >= min_length_mm:
        rr, cc = best
        w = img[rr, cc]
        rc = np.stack([rr, cc], 1).astype(float)
        centre = (rc * w[:, None]).sum(0) / w.sum()
        cov = ((rc - centre) * sp).T @ (((rc - centre) * sp) * w[:, None])
        evals, evecs = np.linalg.eigh(cov)
        ax_mm = evecs[:, -1]  # (row mm, col mm)
        ax_rc = ax_mm / sp
        ax_rc /= np.linalg.norm(ax_rc)
        # tip side: the end farther along the planned direction
        p_c = slc.rc_to_patient(centre[None])[0]
        p_a = slc.rc_to_patient((centre + ax_rc)[None])[0]
        if np.dot(p_a - p_c, d_plan) < 0:
            ax_rc = -ax_rc
        # intensity profile along the axis through the weighted centre, 0.1 px steps
        half_len = np.hypot(*img.shape)
        t = np.arange(-half_len, half_len, 0.1)
        pts = centre[None] + t[:, None] * ax_rc[None]
        inside = (pts[:, 0] >= 0) & (pts[:, 0] <= img.shape[0] - 1) & (pts[:, 1] >= 0) & (pts[:, 1] <= img.shape[1] - 1)
        t, pts = t[inside], pts[inside]
        prof = ndimage.map_coordinates(img, pts.T, order=1)
        proj = (rc - centre) @ ax_rc
        on = (t >= proj.min()) & (t <= proj.max())
        plateau = float(np.median(prof[on])) if np.any(on) else float(w.max())
        bg = float(np.median(img))
        half = bg + 0.5 * (plateau - bg)
        beyond = np.nonzero((t > 0) & (prof < half))[0]
        if len(beyond) == 0:
            return {**out, "status": "failed", "reason": "the needle runs off the image: its tip is not in the slice"}
        j = beyond[0]
        if j > 0:  # linear interpolation of the half-maximum crossing
            f = (prof[j - 1] - half) / max(prof[j - 1] - prof[j], 1e-9)
            t_tip = t[j - 1] + f * (t[j] - t[j - 1])
        else:
            t_tip = t[j]
        tip_method = "half-maximum"
        hi = float(img.max())
        saturated = bool(np.count_nonzero(img[rr, cc] >= hi - 0.5) >= 3 and plateau >= hi - 0.5)
        if saturated:
            # values clipped at the scanner's range: the half-maximum of the clipped profile lies
            # beyond the true end (by ~0.8 px in ctbot's simulations: see docs/server.md)
            tip_method = "half-maximum of a saturated profile (tip biased outwards by up to ~1 px)"
        tip_rc = centre + t_tip * ax_rc
        tip = slc.rc_to_patient(tip_rc[None])[0]
        axis = slc.rc_to_patient((tip_rc + ax_rc)[None])[0] - tip
        axis /= np.linalg.norm(axis)
        err = tip - X
        depth = float(np.dot(err, axis))
        lateral = float(np.linalg.norm(err - depth * axis))
        ang = float(np.degrees(np.arccos(np.clip(np.dot(axis, d_plan), -1, 1))))
        out.update(status="ok", reason=None, view="in_plane", tip_method=tip_method, tip_rc=[float(tip_rc[0]), float(tip_rc[1])],
                   tip_patient=[float(x) for x in tip], axis_patient=[float(x) for x in axis],
                   tip_error_mm=float(np.linalg.norm(err)), lateral_error_mm=lateral, depth_error_mm=depth,
                   angle_deg=ang, needle_length_in_slice_mm=best_len)
        thick = slc.slice_thickness if math.isfinite(slc.slice_thickness) else 1.0
        if off > max(thick, 1.0):
            out["reason"] = (f"the target lies {off:.1f} mm from the control slice: the error is measured "
                             f"to a target outside the slice")
        return out
    # across: the needle cross-section nearest the planned line's crossing of the slice
    denom = float(np.dot(d_plan, n_plane))
    if abs(denom) < 1e-6:
        return {**out, "status": "failed", "reason": "the needle is not in the slice plane and the plan is parallel to it"}
    s = float(np.dot(P[:3, 3] - E, n_plane)) / denom
    cross = E + s * d_plan
    coms = np.array(ndimage.center_of_mass(img * mask, lab, range(1, n + 1)), float).reshape(-1, 2)
    pts = slc.rc_to_patient(coms)
    dist = np.linalg.norm(pts - cross, axis=1)
    k = int(np.argmin(dist))
    if dist[k] > 20.0:
        return {**out, "status": "failed", "reason": f"no bright spot within 20 mm of the planned line (nearest {dist[k]:.1f} mm)"}
    out.update(status="ok", reason="the slice cuts the needle: the tip is not visible, only the lateral offset",
               view="across", needle_rc=[float(x) for x in coms[k]], needle_patient=[float(x) for x in pts[k]],
               lateral_error_mm=float(dist[k]), planned_crossing_patient=[float(x) for x in cross],
               depth_along_plan_mm=s)
    return out


def measure_control(path, case: dict, *, design=None) -> dict:
    """:func:`measure_needle` on a stored control scan against the case's confirmed plan."""
    from ctbot.imaging.dicom import read_slices

    plan = (case.get("data") or {}).get("plan")
    if not plan:
        return {"status": "failed", "reason": "the case has no plan to compare the needle with"}
    slices = read_slices(path)
    best = None
    for i, s in enumerate(slices):
        m = measure_needle(s, entry_patient=plan["entry_patient"], target_patient=plan["target_patient"])
        m["frame"] = i
        if m["status"] == "ok" and (best is None or best["status"] != "ok"
                                    or (m.get("view") == "in_plane" and best.get("view") != "in_plane")):
            best = m
        elif best is None:
            best = m
    for k, v in list(best.items()):
        if isinstance(v, float) and math.isfinite(v):
            best[k] = round(v, 4)
    return best
