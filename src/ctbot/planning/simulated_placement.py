"""End-to-end simulated placements with ground truth: register → plan → move → control scan → report.

One case (:func:`run_case`, seeded):

1. A patient-mounted robot: base z into the patient along patient +y (anterior →
   posterior), tilted up to 10°, the fiducial beside the needle path above the skin
   (the built-in design's ``base_T_fid``: its rods cross axial slices).
2. A registration slice (512², 0.5 mm, 1 mm thick) is simulated and registered with the
   real pipeline (:func:`ctbot.registration.api.register_slice`).
3. A target 60-100 mm deep and a skin entry are drawn around a reachable guide pose;
   :func:`~ctbot.planning.trajectory.plan_trajectory` plans it with the *estimated* registration.
4. The robot moves — the kinematic model (FK of the planned joints) plus a drawn robot
   error with the :class:`~ctbot.planning.uncertainty.RobotAccuracy` statistics — and the
   needle is rendered where it truly is, in the *true* frame.
5. A control series (256², 0.5 mm, around the target) is simulated and the needle
   detected (:func:`~ctbot.planning.needle.detect_needle`); the report's error is compared
   with the prediction (plan error + the control measurement's own uncertainty).
"""

from __future__ import annotations

import math

import numpy as np

from ctbot.fiducial import load_design
from ctbot.transforms import invert
from ctbot.planning.needle import NeedleNotFound, control_report, detect_needle
from ctbot.planning.trajectory import plan_trajectory
from ctbot.planning.uncertainty import RobotAccuracy, radial_quantile

__all__ = ["run_case"]


def _rot(axis, angle):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def run_case(seed: int, *, mode: str = "series", accuracy: RobotAccuracy | None = None, prob: float = 0.95) -> dict:
    """One seeded end-to-end case; returns the figures (mm, deg) and pass/fail against the bound.

    Simulated registration slice, plan, robot move with its error, control scan, needle
    detection and report, all in one seeded run.

    Parameters
    ----------
    seed : int
        Seeds ``numpy.random.default_rng``: the same seed gives the same case.
    mode : {"series", "axial"}
        Control scan: a 17-slice series over the tip, or one slice holding the needle.
    accuracy : RobotAccuracy, optional
        The robot's error terms (used for the simulated error and the prediction).
    prob : float
        Probability of the predicted bound.

    Returns
    -------
    dict
        ``seed``, ``mode``, ``registered``, ``planned``, ``found`` and, when all are True,
        the predicted and true errors (``predicted_bound_mm``, ``true_error_mm``,
        ``reported_total_mm``, ...) and ``true_within_bound``; else ``reason``.

    Examples
    --------
    >>> r = run_case(1, mode="axial")
    >>> r["registered"], r["planned"], r["found"], r == run_case(1, mode="axial")
    (True, True, True, True)
    >>> bool(r["true_error_mm"] <= r["bound_with_measurement_mm"]) == r["true_within_bound"]
    True
    """
    from ctbot.imaging.simulate import simulate_series, simulate_slice, slice_geometry
    from ctbot.registration.api import register_slice
    from ctbot.robot import builtin_geometry, fk

    rng = np.random.default_rng(seed)
    acc = RobotAccuracy() if accuracy is None else accuracy
    geom = builtin_geometry()
    design = load_design(None)
    # 1. robot on the patient
    R = np.column_stack([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])
    R = _rot(rng.normal(size=3), math.radians(rng.uniform(0, 10))) @ R
    P_B = np.eye(4)
    P_B[:3, :3] = R
    P_B[:3, 3] = [rng.uniform(-20, 20), -60.0 + rng.uniform(-5, 5), rng.uniform(-5, 5)]
    P_F = P_B @ design.base_T_fid
    fid_mid = (P_F @ np.r_[15.0, 15.0, 20.0, 1])[:3]
    # 2. registration slice through the fiducial
    ct, _ = simulate_slice(design, P_F, seed=rng, slice_z=float(fid_mid[2] + rng.uniform(-8, 8)))
    reg = register_slice(ct, design)
    out = {"seed": seed, "mode": mode, "registered": bool(reg.ok)}
    if not reg.ok:
        out["reason"] = reg.reason
        return out
    # 3. a reachable line in the true base frame
    if mode == "series":
        tilt, az = math.radians(rng.uniform(20, 30)), rng.choice([math.pi / 2, -math.pi / 2]) + rng.uniform(-0.4, 0.4)
    else:  # in the axial plane: no component along base y (patient z) before the mount tilt
        tilt, az = math.radians(rng.uniform(0, 20)), rng.choice([0.0, math.pi])
    d_b = np.array([math.sin(tilt) * math.cos(az), math.sin(tilt) * math.sin(az), math.cos(tilt)])
    exit_b = np.r_[rng.uniform(-8, 8, 2), geom.guide_exit_z]
    X_b = exit_b + rng.uniform(65, 105) * d_b
    E_b = exit_b + (0.0 - exit_b[2]) / d_b[2] * d_b
    to_p = lambda p: (P_B[:3, :3] @ p + P_B[:3, 3])  # noqa: E731
    E, X = to_p(E_b), to_p(X_b)
    plan = plan_trajectory(E, X, reg.patient_T_fid, reg.pose_cov_patient, base_T_fid=design.base_T_fid,
                           geometry=geom, accuracy=acc, prob=prob)
    out["planned"] = bool(plan)
    if not plan:
        out["reason"] = plan.reason
        return out
    # 4. the robot moves (kinematic model + robot error), the needle lands in the true frame
    ex, dd = fk(geom, plan.joints)
    ex = ex + rng.normal(scale=acc.position_sigma_mm, size=3)
    perp = np.cross(dd, rng.normal(size=3))
    dd = _rot(perp, abs(rng.normal(scale=math.radians(acc.angle_sigma_deg) * math.sqrt(2)))) @ dd if np.linalg.norm(perp) > 0 else dd
    depth = plan.depth_mm + rng.normal(scale=acc.depth_sigma_mm)
    to_true = P_F @ invert(design.base_T_fid)
    tip = (to_true @ np.r_[ex + depth * dd, 1])[:3]
    guide = (to_true @ np.r_[ex, 1])[:3]
    needle = {"tip": tip, "entry": guide, "diameter_mm": 1.2, "shaft_mm": 20.0}
    # 5. control scan around the planned target
    if mode == "series":
        P0 = slice_geometry((192, 192), (0.5, 0.5), slice_z=float(X[2] - 3.0), centre_patient=(X[0], X[1]))
        vol = simulate_series(design, P_F, n_slices=17, spacing_mm=1.0, seed=rng, patient_T_slice=P0,
                              needle=needle, shape=(192, 192))
        slices = [c for c, _ in vol]
    else:
        P0 = slice_geometry((192, 192), (0.5, 0.5), slice_z=float(X[2]), centre_patient=(X[0], X[1]))
        slices = [simulate_slice(design, P_F, seed=rng, patient_T_slice=P0, needle=needle, shape=(192, 192))[0]]
    try:
        obs = detect_needle(slices, E, X)
    except NeedleNotFound as e:  # the slice missed the needle (it left the plane): rescan in a real procedure
        out.update(found=False, reason=str(e))
        return out
    out["found"] = True
    rep = control_report(obs, E, X)
    true_err = tip - X
    # baseline: the naive reading, the metal pixel farthest along the needle
    allp = np.vstack([f.points_patient for f in obs.slices]) if obs.slices else np.zeros((0, 3))
    ax = obs.axis_patient if obs.axis_patient is not None else plan.direction_patient
    base_tip = allp[np.argmax(allp @ ax)] if len(allp) else None
    meas_cov = obs.tip_cov_patient if np.all(np.isfinite(obs.tip_cov_patient)) else np.zeros((3, 3))
    bound_total = radial_quantile(plan.error.cov_patient + meas_cov, prob)
    out.update(kind=obs.kind, predicted_rms_mm=plan.error.rms_mm, predicted_bound_mm=plan.error.bound_mm,
               bound_with_measurement_mm=bound_total, true_error_mm=float(np.linalg.norm(true_err)),
               reported_total_mm=rep.total_mm, reported_lateral_mm=rep.lateral_mm, reported_depth_mm=rep.depth_mm,
               reported_angle_deg=rep.angle_deg,
               tip_detection_error_mm=None if obs.tip_patient is None else float(np.linalg.norm(obs.tip_patient - tip)),
               baseline_tip_error_mm=None if base_tip is None else float(np.linalg.norm(base_tip - tip)),
               true_within_bound=bool(np.linalg.norm(true_err) <= plan.error.bound_mm),
               reported_within_bound=None if rep.total_mm is None else bool(rep.total_mm <= bound_total))
    return out
