"""The control scan as the server and the GUI show it.

The needle is found and measured by one mechanism, :mod:`ctbot.planning.needle`
(:func:`~ctbot.planning.needle.detect_needle` and
:func:`~ctbot.planning.needle.control_report`, also behind ``ctbot control`` and the
planning benchmark): the search stays within 10 mm of the planned trajectory, which keeps
the fiducial's rods and other metal out; an in-plane needle gives its tip and axis, a
series of slices across it gives its tip from the last slab that shows it, and one slice
across it only the lateral offset from the planned line. This module only flattens that
result into the fields the case record, the event log and the GUI use:

``status`` ("ok" | "failed"), ``reason``, ``view`` ("in_plane" | "series" | "across"),
``frame`` (the frame holding the tip, or the crossing), ``tip_patient`` (mm), ``tip_rc``
(px, in that frame), ``axis_patient`` (unit), ``tip_error_mm``, ``lateral_error_mm``,
``depth_error_mm`` (+ = beyond the target, along the plan), ``angle_deg``,
``tip_sigma_mm`` (the measurement's own RMS uncertainty), ``target_off_slice_mm``; for
``across``: ``needle_patient``, ``needle_rc``, ``lateral_error_mm`` only.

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

from ctbot.errors import CtbotError
from ctbot.imaging.slice import CTSlice
from ctbot.planning.needle import NeedleNotFound, control_report, detect_needle

__all__ = ["measure_needle", "measure_control"]

log = logging.getLogger(__name__)

_VIEW = {"line": "in_plane", "series": "series", "spot": "across"}


def _vec(a) -> list[float]:
    return [float(x) for x in a]


def measure_needle(slices, *, entry_patient, target_patient, threshold: float = 1500.0,
                   roi_mm: float = 10.0) -> dict:
    """Find the needle in a control scan and measure it against the plan, as a flat dict.

    Parameters
    ----------
    slices : CTSlice or list of CTSlice
        The control scan (CT in HU): one slice, or the frames / slices of a series.
    entry_patient, target_patient : array_like, shape (3,)
        The plan, mm, patient frame.
    threshold : float
        Metal threshold, HU.
    roi_mm : float
        Search radius around the planned line, mm.

    Returns
    -------
    dict
        The fields listed in the module docstring. ``status`` is "failed" (with a
        ``reason``) when no needle is found near the plan.

    Raises
    ------
    InputError
        A malformed plan (not 3-vectors, entry and target closer than 1 mm) or a CT
        slice not in HU.
    """
    slices = [slices] if isinstance(slices, CTSlice) else list(slices)
    try:
        obs = detect_needle(slices, entry_patient, target_patient, roi_mm=roi_mm, threshold_hu=threshold)
    except NeedleNotFound as e:
        return {"status": "failed", "reason": f"no needle seen: {e}", "threshold": float(threshold)}
    rep = control_report(obs, entry_patient, target_patient)
    X = np.asarray(target_patient, float)
    out: dict = {"status": "ok", "reason": rep.note, "view": _VIEW[obs.kind], "threshold": float(threshold)}
    if obs.tip_patient is None:  # one slice across the needle
        sn = obs.slices[0]
        ct = slices[sn.index]
        out.update(frame=sn.index, needle_patient=_vec(sn.centroid_patient),
                   needle_rc=_vec(ct.slice_to_rc(ct.patient_to_slice(sn.centroid_patient[None])[:, :2])[0]),
                   lateral_error_mm=rep.lateral_mm)
        return out
    # the frame that holds the tip: the one nearest to it
    dist = [abs(float((obs.tip_patient - s.patient_T_slice[:3, 3]) @ s.patient_T_slice[:3, 2])) for s in slices]
    k = int(np.argmin(dist))
    ct = slices[k]
    off = abs(float((X - ct.patient_T_slice[:3, 3]) @ ct.patient_T_slice[:3, 2]))
    out.update(frame=k, tip_patient=_vec(obs.tip_patient),
               tip_rc=_vec(ct.slice_to_rc(ct.patient_to_slice(obs.tip_patient[None])[:, :2])[0]),
               axis_patient=_vec(obs.axis_patient), tip_error_mm=rep.total_mm, lateral_error_mm=rep.lateral_mm,
               depth_error_mm=rep.depth_mm, angle_deg=rep.angle_deg,
               tip_sigma_mm=math.sqrt(float(np.trace(obs.tip_cov_patient))), target_off_slice_mm=off)
    thick = ct.slice_thickness if math.isfinite(ct.slice_thickness) else 1.0
    if obs.kind == "line" and off > max(thick, 1.0):
        out["reason"] = (f"the target lies {off:.1f} mm from the control slice: the error is measured "
                         f"to a target outside the slice")
    return out


def measure_control(path, case: dict, *, design=None) -> dict:
    """:func:`measure_needle` on a stored control scan (all its frames) against the case's confirmed plan."""
    from ctbot.imaging.dicom import read_slices

    plan = (case.get("data") or {}).get("plan")
    if not plan:
        return {"status": "failed", "reason": "the case has no plan to compare the needle with"}
    # a point-and-click displacement is judged against the target the operator clicked, on
    # the new line (its plan's own target is the robot's goal in the robot's frame)
    entry = plan.get("control_entry_patient") or plan["entry_patient"]
    target = plan.get("control_target_patient") or plan["target_patient"]
    try:
        m = measure_needle(read_slices(path, require_hu=True), entry_patient=entry, target_patient=target)
    except CtbotError as e:
        return {"status": "failed", "reason": str(e)}
    for k, v in list(m.items()):
        if isinstance(v, float) and math.isfinite(v):
            m[k] = round(v, 4)
        elif isinstance(v, list):
            m[k] = [round(x, 4) if isinstance(x, float) else x for x in v]
    return m
