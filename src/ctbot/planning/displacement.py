"""Point-and-click relative displacement (CT-Bot paper §4.3).

The radiologist clicks the needle tip's current pixel and the target pixel, in the same
slice or in two slices of a series. The clicks map to patient points through each
slice's geometry (``CTSlice.rc_to_patient``), their difference to the base frame through
the registration's *rotation* only::

    Δ_base = base_R_fid · fid_R_patient · (p_target - p_tip)

so the registration's translation error and the robot's constant calibration error
cancel (paper §5). The predicted uncertainty of ``Δ_base`` (3x3, mm², base frame) has
three parts: the registration rotation ``[Δ]× C_ωω [Δ]×ᵀ`` (rotated to base), the two
clicks (``click_sigma_px`` per pixel axis, through each slice's pixel spacing and
orientation) and the robot's relative repeatability (``RobotAccuracy.relative_sigma_mm``).

Examples
--------
>>> import numpy as np
>>> from ctbot.imaging.slice import CTSlice
>>> s = CTSlice(np.zeros((512, 512), np.float32), pixel_spacing=(0.5, 0.5))
>>> cov = np.diag([1e-6] * 3 + [0.01] * 3)
>>> m = point_and_click(s, [200.0, 100.0], s, [206.0, 150.0], np.eye(4), cov, base_T_fid=np.eye(4))
>>> m.delta_base.round(3).tolist()
[25.0, 3.0, 0.0]
>>> round(m.bound_mm, 2) < 1.0
True
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from ctbot.transforms import as_rigid, check_point, invert
from ctbot.errors import InputError
from ctbot.planning.uncertainty import RobotAccuracy, check_pose_cov, radial_quantile, registration_displacement_cov

__all__ = ["Displacement", "point_and_click", "relative_displacement", "plan_displacement", "MAX_SKIN_SHIFT_MM"]

#: How far a displacement may move the needle's crossing of the skin plane (base z = 0): a
#: needle in the patient cannot be dragged sideways through the skin; beyond this, retract
#: it and plan a new trajectory.
MAX_SKIN_SHIFT_MM = 30.0

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Displacement:
    """A relative Cartesian move for the robot, with its predicted uncertainty.

    Attributes
    ----------
    tip_patient, target_patient : ndarray (3,)
        The clicked points, mm, patient (LPS).
    delta_patient, delta_base : ndarray (3,)
        Target minus tip, mm, in patient and in base.
    cov_base : ndarray (3, 3)
        Covariance of ``delta_base``, mm² (registration + clicks + robot).
    sigma_base_mm : ndarray (3,)
        Per-axis 1σ, mm, base frame.
    rms_mm, bound_mm : float
        RMS error and the radius containing it with probability ``prob``.
    prob : float
        The probability of ``bound_mm``.

    Examples
    --------
    >>> cov = np.diag([1e-6] * 3 + [0.01] * 3)
    >>> m = relative_displacement([0, 0, 50.0], [3.0, 4.0, 50.0], np.eye(4), cov, base_T_fid=np.eye(4))
    >>> d = m.to_dict()
    >>> d["delta_base_mm"], d["distance_mm"], d["bound_probability"]
    ([3.0, 4.0, 0.0], 5.0, 0.95)
    """

    tip_patient: np.ndarray
    target_patient: np.ndarray
    delta_patient: np.ndarray
    delta_base: np.ndarray
    cov_base: np.ndarray
    sigma_base_mm: np.ndarray
    rms_mm: float
    bound_mm: float
    prob: float

    def to_dict(self) -> dict:
        v = lambda a: [round(float(x), 4) for x in a]  # noqa: E731
        return {"tip_patient": v(self.tip_patient), "target_patient": v(self.target_patient),
                "delta_patient_mm": v(self.delta_patient), "delta_base_mm": v(self.delta_base),
                "distance_mm": round(float(np.linalg.norm(self.delta_base)), 4),
                "sigma_base_mm": v(self.sigma_base_mm), "rms_mm": round(self.rms_mm, 4),
                "bound_mm": round(self.bound_mm, 4), "bound_probability": self.prob,
                "cov_base_mm2": [[round(float(x), 6) for x in row] for row in self.cov_base]}


def relative_displacement(tip_patient, target_patient, patient_T_fid, pose_cov, *, base_T_fid,
                          cov_tip_patient=None, cov_target_patient=None, accuracy: RobotAccuracy | None = None,
                          prob: float = 0.95) -> Displacement:
    """Displacement (base frame) taking a point at ``tip_patient`` to ``target_patient``.

    Parameters
    ----------
    tip_patient, target_patient : array_like, shape (3,)
        mm, patient frame.
    patient_T_fid : array_like, shape (4, 4)
        The registration (mm).
    pose_cov : array_like, shape (6, 6)
        Left perturbation (ω rad, v mm) of ``patient_T_fid``, patient frame.
    base_T_fid : array_like, shape (4, 4)
        Where the fiducial sits on the robot base (mm).
    cov_tip_patient, cov_target_patient : array_like, shape (3, 3), optional
        Uncertainty of each picked point (mm², patient); default 0.
    accuracy : RobotAccuracy, optional
        The robot's error terms (its ``relative_sigma_mm`` enters); default :class:`RobotAccuracy`.
    prob : float
        Probability of the reported radius ``bound_mm``.

    Returns
    -------
    Displacement

    Raises
    ------
    InputError
        A point, transform or covariance of the wrong shape or not finite.

    Examples
    --------
    Only the rotation reaches the move: a registration rotated 90° about z turns a
    patient x move into a base y move, and its translation does not matter.

    >>> patient_T_fid = np.array([[0.0, -1, 0, 40], [1, 0, 0, -7], [0, 0, 1, 3], [0, 0, 0, 1]])
    >>> cov = np.diag([1e-6] * 3 + [0.01] * 3)
    >>> m = relative_displacement([1, 2, 3], [11, 2, 3], patient_T_fid, cov, base_T_fid=np.eye(4))
    >>> m.delta_base.round(9).tolist()
    [0.0, -10.0, 0.0]
    """
    a = _p3(tip_patient, "tip_patient")
    b = _p3(target_patient, "target_patient")
    P_F = as_rigid(patient_T_fid, "patient_T_fid")
    B_F = as_rigid(base_T_fid, "base_T_fid")
    C = check_pose_cov(pose_cov)
    acc = RobotAccuracy() if accuracy is None else accuracy
    R_bp = (B_F @ invert(P_F))[:3, :3]
    d_p = b - a
    d_b = R_bp @ d_p
    cov_p = registration_displacement_cov(C, d_p)
    for name, M in (("cov_tip_patient", cov_tip_patient), ("cov_target_patient", cov_target_patient)):
        if M is not None:
            M = np.asarray(M, float)
            if M.shape != (3, 3) or not np.all(np.isfinite(M)):
                raise InputError(f"`{name}` must be a finite (3, 3) matrix, got shape {M.shape}")
            cov_p = cov_p + M
    cov_b = R_bp @ cov_p @ R_bp.T + acc.relative_sigma_mm**2 * np.eye(3)
    return Displacement(a, b, d_p, d_b, cov_b, np.sqrt(np.diag(cov_b)), math.sqrt(float(np.trace(cov_b))),
                        radial_quantile(cov_b, prob), prob)


def point_and_click(tip_slice, tip_rc, target_slice, target_rc, patient_T_fid, pose_cov, *, base_T_fid,
                    click_sigma_px: float = 0.5, accuracy: RobotAccuracy | None = None,
                    prob: float = 0.95) -> Displacement:
    """The paper's point-and-click move: tip pixel and target pixel → base displacement.

    Parameters
    ----------
    tip_slice, target_slice : CTSlice
        The slices clicked on (the same object, or two slices of a series).
    tip_rc, target_rc : array_like, shape (2,)
        Clicked pixels, (row, col), ``img`` frame, px.
    patient_T_fid, pose_cov, base_T_fid : array_like
        As in :func:`relative_displacement`.
    click_sigma_px : float
        1σ of a click per pixel axis (the operator's share, paper §5).
    accuracy : RobotAccuracy, optional
        The robot's error terms.
    prob : float
        Probability of the reported radius ``bound_mm``.

    Returns
    -------
    Displacement

    Raises
    ------
    InputError
        A click outside the image or not two finite numbers, or a bad ``click_sigma_px``.

    Examples
    --------
    >>> from ctbot.imaging.slice import CTSlice
    >>> s = CTSlice(np.zeros((512, 512), np.float32), pixel_spacing=(0.5, 0.5))
    >>> cov = np.diag([1e-6] * 3 + [0.01] * 3)
    >>> m = point_and_click(s, [200.0, 100.0], s, [206.0, 150.0], np.eye(4), cov, base_T_fid=np.eye(4))
    >>> m.delta_base.round(3).tolist()     # 50 columns and 6 rows of 0.5 mm
    [25.0, 3.0, 0.0]
    >>> point_and_click(s, [600.0, 100.0], s, [206.0, 150.0], np.eye(4), cov, base_T_fid=np.eye(4))
    Traceback (most recent call last):
    ...
    ctbot.errors.InputError: `tip_rc` [600.0, 100.0] lies outside the 512x512 image
    """
    if not (isinstance(click_sigma_px, (int, float)) and math.isfinite(click_sigma_px) and click_sigma_px >= 0):
        raise InputError(f"`click_sigma_px` must be a finite number >= 0, got {click_sigma_px!r}")
    covs, pts = [], []
    for name, slc, rc in (("tip_rc", tip_slice, tip_rc), ("target_rc", target_slice, target_rc)):
        r = np.asarray(rc, float)
        if r.shape != (2,) or not np.all(np.isfinite(r)):
            raise InputError(f"`{name}` must be 2 finite numbers (row, col), got {np.asarray(rc).tolist()!r}")
        rows, cols = slc.shape
        if not (-0.5 <= r[0] <= rows - 0.5 and -0.5 <= r[1] <= cols - 0.5):
            raise InputError(f"`{name}` {r.tolist()} lies outside the {rows}x{cols} image")
        pts.append(slc.rc_to_patient(r[None])[0])
        T = slc.patient_T_slice
        J = np.column_stack([T[:3, 1] * slc.pixel_spacing[0], T[:3, 0] * slc.pixel_spacing[1]])  # d p / d (r, c)
        covs.append(click_sigma_px**2 * J @ J.T)
    return relative_displacement(pts[0], pts[1], patient_T_fid, pose_cov, base_T_fid=base_T_fid,
                                 cov_tip_patient=covs[0], cov_target_patient=covs[1], accuracy=accuracy, prob=prob)


def plan_displacement(tip_patient, target_patient, patient_T_fid, pose_cov, *, base_T_fid, patient_T_guide_now,
                      depth_now_mm: float, geometry=None, joints_now=None, cov_tip_patient=None,
                      cov_target_patient=None, accuracy: RobotAccuracy | None = None, prob: float = 0.95,
                      max_skin_shift_mm: float = MAX_SKIN_SHIFT_MM) -> dict:
    """The point-and-click move as a plan the robot can execute: translate the needle by the clicks.

    The needle held by the robot (its guide pose as the robot reports it,
    ``patient_T_guide_now``: origin at the guide exit, z along the needle; inserted
    ``depth_now_mm``) is translated, direction unchanged, by ``Δ = target − tip`` (the
    clicks, patient frame). Through the robot's own calibration this is the base-frame
    move ``Δ_base = base_R_patient Δ`` (:func:`relative_displacement`): the robot's goal
    becomes its current tip goal plus ``Δ``, i.e. a new TGT_ whose origin is the current
    one moved by ``Δ`` — the registration's translation and the robot's constant
    calibration error cancel (paper §5). The new line is planned like any trajectory
    (:func:`ctbot.planning.trajectory.plan_trajectory`: reach, joints, insertion depth),
    its skin crossing (base z = 0) must stay within ``max_skin_shift_mm`` of the current
    one, and the predicted error is the *relative* one (rotation of the registration,
    the clicks, the robot's repeatability).

    Parameters
    ----------
    tip_patient, target_patient : array_like, shape (3,)
        The clicked needle tip and target, mm, patient (LPS).
    patient_T_fid, pose_cov, base_T_fid : array_like
        Registration (4, 4), its covariance (6, 6; ω rad, v mm, patient frame) and the
        fiducial's mounting (4, 4), as in :func:`relative_displacement`.
    patient_T_guide_now : array_like, shape (4, 4)
        The guide pose now, as the robot reports it, mm.
    depth_now_mm : float
        The current insertion depth, mm, >= 0.
    geometry : RobotGeometry, optional
        Default: the built-in positioner.
    joints_now : array_like, shape (5,), optional
        The current joints (rad x4, mm), for the joint changes.
    cov_tip_patient, cov_target_patient : array_like, shape (3, 3), optional
        Uncertainty of each click, mm², patient.
    accuracy : RobotAccuracy, optional
        The robot's error terms.
    prob : float
        Probability of the reported radius ``bound_mm``.
    max_skin_shift_mm : float
        How far the needle's skin crossing may move, mm.

    Returns
    -------
    dict
        A plan (the keys of ``Plan.to_dict``: ``status``, ``reason``, ``entry_patient``,
        ``target_patient``, ``patient_T_guide``, ``base_T_guide``, ``insertion_depth_mm``,
        ``joints``, ...) with ``kind: "displacement"``, ``predicted_error`` the relative
        error (``rms_mm``, ``bound_mm``, ``sigma_base_mm``) and ``displacement``: the
        clicks, ``delta_patient_mm``, ``delta_base_mm``, ``distance_mm``, the pose it
        starts from (``from_patient_T_guide``, ``from_depth_mm``), the skin shift and the
        joint changes.

    Raises
    ------
    InputError
        A bad depth, pose, point or covariance.

    Examples
    --------
    The robot's goal moves by the clicked displacement, the direction unchanged:

    >>> from ctbot.planning.trajectory import plan_trajectory
    >>> cov = np.diag([1e-6] * 3 + [0.01] * 3)
    >>> p = plan_trajectory([0, 0, 0], [5, 3, 70], np.eye(4), cov, base_T_fid=np.eye(4))
    >>> tip = p.target_patient
    >>> d = plan_displacement(tip, tip + [8.0, 3.0, -4.0], np.eye(4), cov, base_T_fid=np.eye(4),
    ...                       patient_T_guide_now=p.patient_T_guide, depth_now_mm=p.depth_mm)
    >>> d["status"], d["kind"], np.round(np.subtract(d["target_patient"], tip), 3).tolist()
    ('ok', 'displacement', [8.0, 3.0, -4.0])
    >>> bool(np.allclose(d["direction_patient"], p.direction_patient))
    True
    """
    from ctbot.planning.trajectory import plan_trajectory
    from ctbot.robot import builtin_geometry

    geometry = builtin_geometry() if geometry is None else geometry
    if not (isinstance(depth_now_mm, (int, float)) and math.isfinite(depth_now_mm) and depth_now_mm >= 0):
        raise InputError(f"`depth_now_mm` must be a finite number >= 0, got {depth_now_mm!r}")
    G = as_rigid(patient_T_guide_now, "patient_T_guide_now")
    disp = relative_displacement(tip_patient, target_patient, patient_T_fid, pose_cov, base_T_fid=base_T_fid,
                                 cov_tip_patient=cov_tip_patient, cov_target_patient=cov_target_patient,
                                 accuracy=accuracy, prob=prob)
    P_F = as_rigid(patient_T_fid, "patient_T_fid")
    B_P = as_rigid(base_T_fid, "base_T_fid") @ invert(P_F)
    P_B = invert(B_P)
    exit_p, d_p = G[:3, 3], G[:3, 2] / np.linalg.norm(G[:3, 2])
    goal_now = exit_p + float(depth_now_mm) * d_p  # where the robot puts the tip now
    goal_new = goal_now + disp.delta_patient
    d_b = B_P[:3, :3] @ d_p

    def skin_crossing(point_p):  # the line through point_p along d, at base z = 0 (the skin plane)
        pb = B_P[:3, :3] @ point_p + B_P[:3, 3]
        if d_b[2] <= 1e-6:
            return None
        return pb - (pb[2] / d_b[2]) * d_b

    s0, s1 = skin_crossing(goal_now), skin_crossing(goal_new)
    skin_shift = float("nan") if s0 is None else float(np.linalg.norm(s1 - s0))
    entry_new = P_B[:3, :3] @ s1 + P_B[:3, 3] if s1 is not None else exit_p + disp.delta_patient
    if np.linalg.norm(goal_new - entry_new) < 1.0:  # the new goal on the skin: plan from above it
        entry_new = goal_new - 5.0 * d_p
    plan = plan_trajectory(entry_new, goal_new, P_F, pose_cov, base_T_fid=base_T_fid, geometry=geometry,
                           accuracy=accuracy, prob=prob, search_alternative=False)
    out = plan.to_dict()
    out["kind"] = "displacement"
    reason = out["reason"]
    if reason is None and np.isfinite(skin_shift) and skin_shift > max_skin_shift_mm:
        reason = (f"the move shifts the needle's crossing of the skin by {skin_shift:.1f} mm (limit "
                  f"{max_skin_shift_mm:g} mm): a needle in the patient cannot be dragged sideways; retract it and "
                  f"plan a new trajectory")
    elif reason is not None:
        reason = f"the displaced needle cannot be placed: {reason}"
    out["status"] = "ok" if reason is None else "unreachable"
    out["reason"] = reason
    out["predicted_error"] = {"kind": "relative", "rms_mm": round(disp.rms_mm, 4), "bound_mm": round(disp.bound_mm, 4),
                              "bound_probability": prob,
                              "sigma_base_mm": [round(float(x), 4) for x in disp.sigma_base_mm]}
    joint_change = None
    if plan.joints is not None and joints_now is not None:
        q0 = np.asarray(joints_now, float).reshape(-1)[:5]
        dq = np.asarray(plan.joints, float) - q0
        joint_change = {"theta_deg": [round(math.degrees(float(x)), 3) for x in dq[:4]],
                        "extension_mm": round(float(dq[4]), 3)}
    out["displacement"] = {**disp.to_dict(), "from_patient_T_guide": [[round(float(x), 6) for x in r] for r in G],
                           "from_depth_mm": round(float(depth_now_mm), 4),
                           "from_goal_patient": [round(float(x), 4) for x in goal_now],
                           "skin_shift_mm": None if not np.isfinite(skin_shift) else round(skin_shift, 3),
                           "max_skin_shift_mm": max_skin_shift_mm, "joint_change": joint_change}
    return out


def _p3(v, name):
    return check_point(v, f"`{name}`", unit="mm, patient")
