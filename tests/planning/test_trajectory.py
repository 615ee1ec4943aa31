"""Trajectory planning: geometry, refusal + alternative, error prediction against Monte Carlo."""

import math

import numpy as np
import pytest

from ctbot.errors import InputError, UnreachableError
from ctbot.transforms import invert
from ctbot.planning.trajectory import plan_trajectory
from ctbot.planning.uncertainty import RobotAccuracy, radial_quantile, registration_point_cov
from ctbot.registration.refine import se3_exp_update
from ctbot.robot import builtin_geometry, fk, reachable

G = builtin_geometry()
COV = np.diag([2e-6, 2e-6, 2e-6, 0.01, 0.01, 0.01])  # ~0.08 deg, 0.1 mm


def _to_patient(P_F, B_F, p_base):
    P_B = P_F @ invert(B_F)
    return P_B[:3, :3] @ np.asarray(p_base, float) + P_B[:3, 3]


@pytest.mark.parametrize("seed", range(5))
def test_plan_geometry_consistent_in_every_frame(seed, rigid):
    rng = np.random.default_rng(seed)
    P_F, B_F = rigid(rng), rigid(rng, 30.0)
    exit_b = np.r_[rng.uniform(-10, 10, 2), G.guide_exit_z]  # inside the stages' reach
    tilt = np.radians(rng.uniform(0, 25))
    az = rng.uniform(0, 2 * np.pi)
    d_b = np.array([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), np.cos(tilt)])
    target_b = exit_b + rng.uniform(40, 120) * d_b
    entry_b = target_b - (target_b[2] / d_b[2]) * d_b  # on the skin plane z = 0
    E, X = _to_patient(P_F, B_F, entry_b), _to_patient(P_F, B_F, target_b)
    plan = plan_trajectory(E, X, P_F, COV, base_T_fid=B_F, geometry=G)
    assert plan, plan.reason
    np.testing.assert_allclose(plan.entry_base, entry_b, atol=1e-9)
    np.testing.assert_allclose(plan.direction_base, d_b, atol=1e-12)
    assert plan.exit_base[2] == pytest.approx(G.guide_exit_z)
    # the robot's FK of the planned joints reproduces the guide line
    exit_fk, d_fk = fk(G, plan.joints)
    np.testing.assert_allclose(exit_fk, plan.exit_base, atol=1e-6)
    np.testing.assert_allclose(d_fk, d_b, atol=1e-9)
    # patient_T_guide: the tip at the insertion depth is the target, z along the needle
    tip = plan.patient_T_guide @ np.r_[0, 0, plan.depth_mm, 1]
    np.testing.assert_allclose(tip[:3], X, atol=1e-6)
    np.testing.assert_allclose(plan.patient_T_guide[:3, 2], (X - E) / np.linalg.norm(X - E), atol=1e-9)
    np.testing.assert_allclose(plan.exit_base, exit_b, atol=1e-9)
    assert plan.depth_mm == pytest.approx(np.linalg.norm(target_b - exit_b))
    d = plan.to_dict()
    assert d["status"] == "ok" and d["joints"]["extension_mm"] == pytest.approx(plan.joints[4], abs=1e-4)


def test_unreachable_tilt_is_refused_with_nearest_alternative():
    target_b = np.array([0.0, 0.0, 80.0])
    d_b = np.array([np.sin(np.radians(55)), 0, np.cos(np.radians(55))])
    entry_b = target_b - 80 / d_b[2] * d_b
    plan = plan_trajectory(entry_b, target_b, np.eye(4), COV, base_T_fid=np.eye(4), geometry=G)
    assert not plan
    assert "tilted" in plan.reason or "limit" in plan.reason or "reach" in plan.reason
    with pytest.raises(UnreachableError, match="nearest reachable direction"):
        plan.require()
    alt = plan.alternative
    assert alt is not None and alt
    np.testing.assert_allclose(alt.target_patient, target_b)
    # the exit point 85 mm above the target must stay within the stages' reach (~40 mm
    # off-centre): the direction comes back to a tilt of ~25 deg, a turn of ~30 deg
    assert 20.0 < plan.alternative_angle_deg < 35.0
    ang = math.degrees(math.acos(np.clip(alt.direction_base @ d_b, -1, 1)))
    assert ang == pytest.approx(plan.alternative_angle_deg, abs=1e-6)
    assert reachable(G, alt.exit_base, alt.direction_base)
    # one degree less along the same great circle is not reachable (it is the nearest)
    axis = np.cross(d_b, alt.direction_base)
    axis /= np.linalg.norm(axis)
    th = np.radians(plan.alternative_angle_deg - 1.0)
    closer = d_b * np.cos(th) + np.cross(axis, d_b) * np.sin(th)
    ex = target_b + (G.guide_exit_z - target_b[2]) / closer[2] * closer
    assert not reachable(G, ex, closer)
    assert plan.to_dict()["alternative"]["status"] == "ok"


def test_direction_away_from_patient_and_entry_above_guide_are_refused():
    plan = plan_trajectory([0, 0, 80], [0, 0, 10], np.eye(4), COV, base_T_fid=np.eye(4), geometry=G,
                           search_alternative=False)
    assert not plan and "away from the patient" in plan.reason
    plan = plan_trajectory([0, 0, -20], [0, 0, 60], np.eye(4), COV, base_T_fid=np.eye(4), geometry=G,
                           search_alternative=False)
    assert not plan and "above the guide exit plane" in plan.reason


def test_depth_beyond_needle_driver_is_refused():
    plan = plan_trajectory([0, 0, 0], [0, 0, 200], np.eye(4), COV, base_T_fid=np.eye(4), geometry=G,
                           search_alternative=False)
    assert not plan and "needle driver" in plan.reason


def test_predicted_registration_error_matches_monte_carlo(rigid):
    """Plan with a perturbed registration, execute the joints, land in the truth: the scatter
    of the tip is the predicted registration covariance (signs, frames, lever arm)."""
    rng = np.random.default_rng(7)
    P_true, B_F = rigid(rng), np.eye(4)
    C = np.diag([4e-5, 1e-5, 2e-5, 0.04, 0.01, 0.02])
    target_b, entry_b = np.array([5.0, -3.0, 90.0]), np.array([0.0, 0.0, 0.0])
    X, E = _to_patient(P_true, B_F, target_b), _to_patient(P_true, B_F, entry_b)
    L = np.linalg.cholesky(C)
    errs = []
    for _ in range(1500):
        P_est = se3_exp_update(P_true, L @ rng.normal(size=6))
        plan = plan_trajectory(E, X, P_est, C, base_T_fid=B_F, geometry=G, search_alternative=False)
        assert plan, plan.reason
        exit_b, d_b = fk(G, plan.joints)
        tip_b = exit_b + plan.depth_mm * d_b
        tip_true = P_true @ invert(B_F) @ np.r_[tip_b, 1]
        errs.append(tip_true[:3] - X)
    errs = np.array(errs)
    emp = np.cov(errs.T)
    pred = registration_point_cov(C, X)
    assert np.abs(errs.mean(axis=0)).max() < 0.05
    np.testing.assert_allclose(np.sqrt(np.diag(emp)), np.sqrt(np.diag(pred)), rtol=0.1)
    # the point covariance must depend on the lever arm (rotation error matters)
    assert np.trace(pred) > np.trace(C[3:, 3:]) * 1.5


def test_robot_term_adds_and_bound_is_the_95_percent_radius():
    acc = RobotAccuracy(position_sigma_mm=0.5, angle_sigma_deg=0.3, depth_sigma_mm=0.4)
    p0 = plan_trajectory([0, 0, 0], [0, 0, 90], np.eye(4), COV, base_T_fid=np.eye(4), geometry=G,
                         accuracy=RobotAccuracy(0, 0, 0, 0))
    p1 = plan_trajectory([0, 0, 0], [0, 0, 90], np.eye(4), COV, base_T_fid=np.eye(4), geometry=G, accuracy=acc)
    lever = np.radians(0.3) * p1.depth_mm
    assert p1.error.depth_sigma_mm**2 == pytest.approx(p0.error.depth_sigma_mm**2 + 0.5**2 + 0.4**2, rel=1e-9)
    assert p1.error.lateral_rms_mm**2 == pytest.approx(p0.error.lateral_rms_mm**2 + 2 * (0.5**2 + lever**2), rel=1e-9)
    rng = np.random.default_rng(3)
    e = rng.multivariate_normal(np.zeros(3), p1.error.cov_patient, size=40000)
    assert np.mean(np.linalg.norm(e, axis=1) <= p1.error.bound_mm) == pytest.approx(0.95, abs=0.005)


@pytest.mark.parametrize("cov", [np.eye(3), np.diag([9.0, 1.0, 0.01]), np.diag([1.0, 1.0])])
def test_radial_quantile_against_sampling(cov):
    rng = np.random.default_rng(11)
    e = rng.multivariate_normal(np.zeros(len(cov)), cov, size=200000)
    for p in (0.5, 0.95):
        assert radial_quantile(cov, p) == pytest.approx(np.quantile(np.linalg.norm(e, axis=1), p), rel=0.01)


def test_inputs_are_validated():
    with pytest.raises(InputError, match=r"`entry_patient` must be 3 finite numbers"):
        plan_trajectory([0, 0], [0, 0, 50], np.eye(4), COV, base_T_fid=np.eye(4))
    with pytest.raises(InputError, match=r"at least 1 mm apart"):
        plan_trajectory([0, 0, 0], [0, 0, 0.5], np.eye(4), COV, base_T_fid=np.eye(4))
    with pytest.raises(InputError, match=r"`patient_T_fid` must be a rigid transform"):
        plan_trajectory([0, 0, 0], [0, 0, 50], 2 * np.eye(4), COV, base_T_fid=np.eye(4))
    with pytest.raises(InputError, match=r"`pose_cov` must have shape \(6, 6\)"):
        plan_trajectory([0, 0, 0], [0, 0, 50], np.eye(4), np.eye(3), base_T_fid=np.eye(4))
    with pytest.raises(InputError, match=r"positive semi-definite"):
        plan_trajectory([0, 0, 0], [0, 0, 50], np.eye(4), -np.eye(6), base_T_fid=np.eye(4))
    with pytest.raises(InputError, match=r"RobotAccuracy.angle_sigma_deg must be a finite number >= 0"):
        RobotAccuracy(angle_sigma_deg=-1)
    with pytest.raises(InputError, match=r"unknown keys \['foo'\]"):
        RobotAccuracy.from_dict({"foo": 1})


@pytest.mark.parametrize("depth, ok", [(1.5, True), (149.9, True), (150.1, False), (400.0, False)])
def test_planner_and_robot_apply_the_same_limits(depth, ok):
    """One rule (robot.workspace.insertion_depth_ok, from the geometry file) for the planner and the robot."""
    from ctbot.errors import UnreachableError
    from ctbot.net.robot_sim import SimulatedRobot
    from ctbot.robot import builtin_geometry

    g = builtin_geometry()
    assert g.needle.depth_range.tolist() == [0.0, 150.0]
    exit_ = np.r_[g.home_entry[:2], g.guide_exit_z]
    target = exit_ + [0.0, 0.0, depth]
    entry = exit_ + [0.0, 0.0, 0.4]
    plan = plan_trajectory(entry, target, np.eye(4), np.eye(6) * 1e-8, base_T_fid=np.eye(4), geometry=g,
                           search_alternative=False)
    robot = SimulatedRobot(g)
    robot.patient_T_base = np.eye(4)
    T = np.eye(4)
    T[:3, 3] = target
    try:
        robot.plan_target(T)
        robot_ok, why = True, None
    except UnreachableError as e:
        robot_ok, why = False, str(e)
    assert bool(plan) == robot_ok == ok, (plan.reason, why)
    if not ok:
        assert plan.reason == why  # the same sentence, from the same function
