"""Trajectory planning: entry and target in patient coordinates → guide pose, depth, joints.

Frames (``shared/CONVENTIONS.md``): points picked on slices are in ``patient`` (LPS, mm).
The registration gives ``patient_T_fid``; the design gives ``base_T_fid`` (how the
fiducial sits on the robot base), so ``base_T_patient = base_T_fid @ fid_T_patient`` and
``patient_T_guide = patient_T_fid @ fid_T_base @ base_T_guide``.

How the guide is placed. The needle line runs from the skin entry point ``E`` to the
target ``X``; ``d = (X - E)/|X - E|`` must point into the patient (base +z). The guide's
exit point is put where that line crosses the plane ``z = guide_exit_z`` of the base
(the robot geometry's choice, a few mm above the skin) and must lie *before* the entry
point along ``d``. The needle is then inserted by ``depth = |X - exit|`` (needle driver:
depth 0 = tip at the guide exit). The joints come from the robot's inverse kinematics
(:func:`ctbot.robot.kinematics.ik_batch`); nothing is clipped.

Refusal. A plan that the robot cannot execute (direction outside the joints' cone, exit
point out of the stages' reach, depth beyond the driver's stroke, near a singularity) is
returned falsy with the reason, plus the *nearest reachable alternative with the same
target*: the reachable direction through the target that turns least from the planned
one (a vectorised search over a cone of directions, then bisection on the boundary).
Its entry point is given on the new line at the original skin-to-target distance; the
radiologist must check it on the images (ctbot does not segment the skin).

Predicted error at the target (patient frame): the registration term
``J C Jᵀ`` at the target (:mod:`ctbot.planning.uncertainty`) plus the robot term
(:class:`~ctbot.planning.uncertainty.RobotAccuracy`), summarised as RMS, lateral,
depth and a 95 % radius.

Examples
--------
>>> import numpy as np
>>> from ctbot.robot import builtin_geometry
>>> cov = np.diag([1e-6] * 3 + [0.01] * 3)
>>> plan = plan_trajectory([0, 0, 0], [5, 3, 80], np.eye(4), cov, base_T_fid=np.eye(4),
...                        geometry=builtin_geometry())
>>> bool(plan), round(plan.depth_mm, 2), plan.exit_base.round(3).tolist()
(True, 85.23, [-0.312, -0.188, -5.0])
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np

from ctbot.errors import InputError, UnreachableError
from ctbot.transforms import as_rigid, check_point, invert, skew
from ctbot.planning.uncertainty import (ErrorPrediction, RobotAccuracy, check_pose_cov, predict_error,
                                        registration_point_cov, robot_cov)

__all__ = ["Plan", "plan_trajectory", "line_to_guide"]

log = logging.getLogger(__name__)


def _point(v, name: str) -> np.ndarray:
    return check_point(v, f"`{name}`")


@dataclass
class Plan:
    """A planned needle trajectory. Truthy only when the robot can execute it.

    Attributes
    ----------
    entry_patient, target_patient : ndarray (3,)
        Skin entry point and target, mm, patient (LPS).
    direction_patient : ndarray (3,)
        Unit needle direction, entry → target, patient.
    entry_base, target_base, direction_base : ndarray (3,)
        The same in ``base``.
    exit_base : ndarray (3,)
        Where the guide's exit point is placed, base, mm.
    base_T_guide, patient_T_guide : ndarray (4, 4)
        The guide pose (origin at the exit point, z along the needle), mm.
    depth_mm : float
        Insertion depth from the guide exit to the target.
    skin_depth_mm : float
        Entry → target distance.
    joints : ndarray (5,) or None
        Positioner joints (rad x4, mm) when reachable.
    ok : bool
        The robot can execute the plan.
    reason : str or None
        Why the robot cannot execute the plan.
    alternative : Plan or None
        Nearest reachable plan with the same target (when not ok and one exists).
    alternative_angle_deg : float
        How far the alternative's direction turns from this plan's.
    error : ErrorPrediction or None
        Predicted error at the target.

    Examples
    --------
    >>> import numpy as np
    >>> cov = np.diag([1e-6] * 3 + [0.01] * 3)
    >>> plan = plan_trajectory([0, 0, 0], [5, 3, 80], np.eye(4), cov, base_T_fid=np.eye(4))
    >>> exit_ = plan.patient_T_guide[:3, 3]   # the target lies depth_mm along the guide's z
    >>> bool(np.allclose(exit_ + plan.depth_mm * plan.patient_T_guide[:3, 2], plan.target_patient))
    True
    >>> plan.require() is plan
    True
    """

    entry_patient: np.ndarray
    target_patient: np.ndarray
    direction_patient: np.ndarray
    entry_base: np.ndarray
    target_base: np.ndarray
    direction_base: np.ndarray
    exit_base: np.ndarray
    base_T_guide: np.ndarray
    patient_T_guide: np.ndarray
    depth_mm: float
    skin_depth_mm: float
    joints: np.ndarray | None
    ok: bool
    reason: str | None = None
    alternative: "Plan | None" = None
    alternative_angle_deg: float = float("nan")
    error: ErrorPrediction | None = None
    patient_T_fid: np.ndarray = field(default_factory=lambda: np.eye(4))
    base_T_fid: np.ndarray = field(default_factory=lambda: np.eye(4))

    def __bool__(self) -> bool:
        return self.ok

    def require(self) -> "Plan":
        """Return self when executable, else raise :class:`~ctbot.errors.UnreachableError`."""
        if not self.ok:
            alt = ""
            if self.alternative is not None:
                alt = f"; nearest reachable direction to the same target turns {self.alternative_angle_deg:.1f} deg"
            raise UnreachableError(f"{self.reason}{alt}")
        return self

    def to_dict(self) -> dict:
        """JSON-ready dict (row-major matrices, mm, joints in degrees and mm)."""
        v = lambda a: [round(float(x), 4) for x in np.asarray(a).reshape(-1)]  # noqa: E731
        m = lambda T: [[round(float(x), 6) for x in row] for row in np.asarray(T)]  # noqa: E731
        out = {
            "status": "ok" if self.ok else "unreachable",
            "reason": self.reason,
            "entry_patient": v(self.entry_patient),
            "target_patient": v(self.target_patient),
            "direction_patient": [round(float(x), 6) for x in self.direction_patient],
            "entry_base": v(self.entry_base),
            "target_base": v(self.target_base),
            "direction_base": [round(float(x), 6) for x in self.direction_base],
            "guide_exit_base": v(self.exit_base),
            "base_T_guide": m(self.base_T_guide),
            "patient_T_guide": m(self.patient_T_guide),
            "insertion_depth_mm": round(self.depth_mm, 3),
            "skin_to_target_mm": round(self.skin_depth_mm, 3),
            "joints": None if self.joints is None else {
                "theta_deg": [round(math.degrees(float(x)), 4) for x in self.joints[:4]],
                "extension_mm": round(float(self.joints[4]), 4)},
            "predicted_error": None if self.error is None else self.error.to_dict(),
            "alternative": None,
        }
        if self.alternative is not None:
            alt = self.alternative.to_dict()
            alt.pop("alternative", None)
            alt["angle_from_requested_deg"] = round(self.alternative_angle_deg, 3)
            out["alternative"] = alt
        return out


def line_to_guide(geometry, entry_base, direction_base) -> tuple[np.ndarray, float, str | None]:
    """Guide exit point on a needle line (base frame) and why it cannot be used, if so.

    Parameters
    ----------
    geometry : RobotGeometry
        The robot's geometry (its ``guide_exit_z``).
    entry_base : array_like, shape (3,)
        Skin entry point, base, mm.
    direction_base : array_like, shape (3,)
        Needle direction, base (normalised here; must have base z > 0).

    Returns
    -------
    exit_base : ndarray, shape (3,)
        ``exit = entry + t d`` on the plane ``z = geometry.guide_exit_z``, mm (NaN when the
        direction does not point into the patient).
    t : float
        Signed distance along ``d`` from the entry to the exit, mm (negative when usable).
    reason : str or None
        None when the exit lies before the entry.

    Examples
    --------
    >>> from ctbot.robot import builtin_geometry
    >>> g = builtin_geometry()
    >>> exit_, t, reason = line_to_guide(g, [0, 0, 0], [0, 0, 1.0])
    >>> exit_.tolist() == [0, 0, g.guide_exit_z], bool(t == g.guide_exit_z), reason
    (True, True, None)
    >>> line_to_guide(g, [0, 0, 0], [0, 0, -1.0])[2]
    'the needle direction points away from the patient in the robot base frame (base z component -1.000); the robot inserts along +z'
    """
    p = _point(entry_base, "entry_base")
    d = _point(direction_base, "direction_base")
    d = d / np.linalg.norm(d)
    if d[2] <= 1e-6:
        return np.full(3, np.nan), float("nan"), (
            f"the needle direction points {'along' if abs(d[2]) <= 1e-6 else 'away from'} the patient in the robot "
            f"base frame (base z component {d[2]:.3f}); the robot inserts along +z")
    t = (geometry.guide_exit_z - p[2]) / d[2]
    exit_ = p + t * d
    if t > 1e-9:
        return exit_, t, (f"the entry point lies {t:.1f} mm above the guide exit plane (base z = "
                          f"{geometry.guide_exit_z:.1f} mm): it is not on the patient's side of the robot")
    return exit_, t, None


def _evaluate_lines(geometry, target_base, dirs) -> tuple[np.ndarray, np.ndarray, np.ndarray, list]:
    """For directions (K, 3) through a target: exit points, depth, ok mask, joints, reasons."""
    from ctbot.robot.kinematics import ik_batch
    from ctbot.robot.workspace import insertion_depth_ok, insertion_depth_problem

    dirs = np.atleast_2d(dirs)
    dz = dirs[:, 2]
    good_dir = dz > 1e-6
    t = np.where(good_dir, (geometry.guide_exit_z - target_base[2]) / np.where(good_dir, dz, 1.0), np.nan)
    exits = target_base + t[:, None] * dirs
    depth = -t
    depth_ok = good_dir & insertion_depth_ok(geometry, depth)
    q = np.full((len(dirs), 5), np.nan)
    ok = np.zeros(len(dirs), bool)
    reasons: list = [None] * len(dirs)
    idx = np.flatnonzero(good_dir)
    if len(idx):
        res = ik_batch(geometry, exits[idx], dirs[idx])
        q[idx] = res.q
        ok[idx] = res.ok & depth_ok[idx]
        for k, i in enumerate(idx):
            if not res.ok[k]:
                reasons[i] = res.reasons[k]
            elif not depth_ok[i]:
                reasons[i] = insertion_depth_problem(geometry, float(depth[i]))
    for i in np.flatnonzero(~good_dir):
        reasons[i] = "direction does not point into the patient"
    return exits, depth, ok, q, reasons


def _nearest_direction(geometry, target_base, d0, *, max_turn_deg: float = 60.0, step_deg: float = 1.0,
                       n_azimuth: int = 72) -> tuple[np.ndarray, float] | None:
    """Reachable direction through the target that turns least from ``d0`` (or None)."""
    # orthonormal frame around d0
    a = np.array([1.0, 0, 0]) if abs(d0[0]) < 0.9 else np.array([0, 1.0, 0])
    u = np.cross(d0, a)
    u /= np.linalg.norm(u)
    w = np.cross(d0, u)
    turns = np.radians(np.arange(step_deg, max_turn_deg + 1e-9, step_deg))
    az = np.arange(n_azimuth) * (2 * math.pi / n_azimuth)
    T, A = np.meshgrid(turns, az, indexing="ij")
    dirs = (np.cos(T)[..., None] * d0 + np.sin(T)[..., None] * (np.cos(A)[..., None] * u + np.sin(A)[..., None] * w))
    _, _, ok, _, _ = _evaluate_lines(geometry, target_base, dirs.reshape(-1, 3))
    ok = ok.reshape(T.shape)
    rows = np.flatnonzero(ok.any(axis=1))
    if not len(rows):
        return None
    i = rows[0]
    # among the reachable azimuths at the first reachable turn, refine each by bisection on the turn angle
    best = None
    for j in np.flatnonzero(ok[i]):
        lo_t, hi_t = (turns[i - 1] if i > 0 else 0.0), turns[i]
        dir_of = lambda t: math.cos(t) * d0 + math.sin(t) * (math.cos(az[j]) * u + math.sin(az[j]) * w)  # noqa: E731
        for _ in range(20):
            mid = (lo_t + hi_t) / 2
            if _evaluate_lines(geometry, target_base, dir_of(mid))[2][0]:
                hi_t = mid
            else:
                lo_t = mid
        if best is None or hi_t < best[1]:
            best = (dir_of(hi_t), hi_t)
    return best[0] / np.linalg.norm(best[0]), math.degrees(best[1])


def plan_trajectory(entry_patient, target_patient, patient_T_fid, pose_cov, *, base_T_fid, geometry=None,
                    accuracy: RobotAccuracy | None = None, prob: float = 0.95,
                    search_alternative: bool = True) -> Plan:
    """Plan a needle trajectory from a skin entry point to a target.

    Parameters
    ----------
    entry_patient, target_patient : array_like, shape (3,)
        Picked points, mm, patient frame (LPS).
    patient_T_fid : array_like, shape (4, 4)
        Registration.
    pose_cov : array_like, shape (6, 6)
        Covariance of the registration: left perturbation ξ = (ω rad, v mm) of
        ``patient_T_fid`` in the patient frame (``RegistrationResult.pose_cov_patient``).
    base_T_fid : array_like, shape (4, 4)
        Where the fiducial sits on the robot base (``Design.base_T_fid``).
    geometry : RobotGeometry, optional
        Default: the built-in positioner.
    accuracy : RobotAccuracy, optional
        Robot error terms for the prediction (default :class:`RobotAccuracy`).
    prob : float
        Probability of the reported error radius ``error.bound_mm``.
    search_alternative : bool
        Look for the nearest reachable direction when the plan is not reachable.

    Returns
    -------
    Plan
        Falsy with ``reason`` (and ``alternative``) when the robot cannot execute it.

    Raises
    ------
    InputError
        Bad shapes, non-rigid transforms, entry and target closer than 1 mm.

    Examples
    --------
    A needle tilted 45° is beyond the guide joints' cone: the plan is refused, with the
    nearest reachable direction through the same target as an alternative.

    >>> cov = np.diag([1e-6] * 3 + [0.01] * 3)
    >>> plan = plan_trajectory([0, 0, 0], [60, 0, 60], np.eye(4), cov, base_T_fid=np.eye(4))
    >>> bool(plan), plan.reason.startswith("direction is tilted 45.0 deg")
    (False, True)
    >>> alt = plan.alternative
    >>> bool(alt), bool(np.allclose(alt.target_patient, [60, 0, 60])), round(plan.alternative_angle_deg, 3)
    (True, True, 5.0)
    >>> plan.require()  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    ctbot.errors.UnreachableError: direction is tilted 45.0 deg...
    """
    from ctbot.robot import builtin_geometry

    geometry = builtin_geometry() if geometry is None else geometry
    accuracy = RobotAccuracy() if accuracy is None else accuracy
    E = _point(entry_patient, "entry_patient")
    X = _point(target_patient, "target_patient")
    if np.linalg.norm(X - E) < 1.0:
        raise InputError(f"entry and target must be at least 1 mm apart, got {np.linalg.norm(X - E):.3f} mm")
    patient_T_fid = as_rigid(patient_T_fid, "patient_T_fid")
    base_T_fid = as_rigid(base_T_fid, "base_T_fid")
    C = check_pose_cov(pose_cov)
    base_T_patient = base_T_fid @ invert(patient_T_fid)
    patient_T_base = invert(base_T_patient)
    Eb = base_T_patient[:3, :3] @ E + base_T_patient[:3, 3]
    Xb = base_T_patient[:3, :3] @ X + base_T_patient[:3, 3]
    d_b = (Xb - Eb) / np.linalg.norm(Xb - Eb)
    d_p = (X - E) / np.linalg.norm(X - E)
    plan = _make_plan(geometry, E, X, d_p, Eb, Xb, d_b, patient_T_fid, base_T_fid, patient_T_base, C, accuracy, prob)
    if not plan.ok and search_alternative:
        found = _nearest_direction(geometry, Xb, d_b) if d_b[2] > -1 else None
        if found is not None:
            d_alt_b, ang = found
            d_alt_p = patient_T_base[:3, :3] @ d_alt_b
            L = float(np.linalg.norm(X - E))
            E_alt = X - L * d_alt_p
            E_alt_b = Xb - L * d_alt_b
            alt = _make_plan(geometry, E_alt, X, d_alt_p, E_alt_b, Xb, d_alt_b, patient_T_fid, base_T_fid,
                             patient_T_base, C, accuracy, prob, entry_check=False)
            if alt.ok:
                plan.alternative = alt
                plan.alternative_angle_deg = ang
        log.info("plan refused: %s; alternative %s", plan.reason,
                 "none" if plan.alternative is None else f"turns {plan.alternative_angle_deg:.1f} deg")
    return plan


def _make_plan(geometry, E, X, d_p, Eb, Xb, d_b, patient_T_fid, base_T_fid, patient_T_base, C, accuracy, prob,
               entry_check=True) -> Plan:
    from ctbot.robot.kinematics import guide_frame

    exit_b, t, reason = line_to_guide(geometry, Eb, d_b)
    if not entry_check and reason is not None and d_b[2] > 1e-6:
        reason = None  # alternative: the entry is re-derived, only the exit plane matters
        t = (geometry.guide_exit_z - Xb[2]) / d_b[2]
        exit_b = Xb + t * d_b
    q = None
    depth = float(np.linalg.norm(Xb - exit_b)) if np.all(np.isfinite(exit_b)) else float("nan")
    if reason is None:
        exits, depths, ok, qs, reasons = _evaluate_lines(geometry, Xb, d_b)
        if ok[0]:
            q = qs[0]
        else:
            reason = reasons[0]
    if np.all(np.isfinite(exit_b)):
        base_T_guide = guide_frame(exit_b, d_b)
    else:
        base_T_guide = np.full((4, 4), np.nan)
    patient_T_guide = patient_T_fid @ invert(base_T_fid) @ base_T_guide
    # predicted error at the target
    Creg = registration_point_cov(C, X)
    Crob = robot_cov(accuracy, d_p, depth if math.isfinite(depth) else 0.0)
    S = skew(d_p)
    ang_var = float(np.trace(S @ C[:3, :3] @ S.T)) + 2 * math.radians(accuracy.angle_sigma_deg) ** 2
    err = predict_error(Creg, Crob, d_p, prob=prob, angle_var_rad2=ang_var)
    return Plan(E, X, d_p, Eb, Xb, d_b, exit_b, base_T_guide, patient_T_guide, depth, float(np.linalg.norm(X - E)), q,
                reason is None, reason, None, float("nan"), err, patient_T_fid, base_T_fid)
