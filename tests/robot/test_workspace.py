import math

import numpy as np
import pytest

from ctbot.errors import InputError
from ctbot.robot import (builtin_geometry, check_path, direction_cone, fk, ik, ik_batch, nearest_reachable,
                         plan_trapezoid, reachable)

G = builtin_geometry()


def unit(tilt, az):
    return np.array([math.sin(tilt) * math.cos(az), math.sin(tilt) * math.sin(az), math.cos(tilt)])


def test_reachable_is_falsy_with_reason():
    r = reachable(G, [0, 0, -5], [0, 0, 1])
    assert r and r.reason is None and r.q.shape == (5,)
    r = reachable(G, [0, 0, -5], unit(math.radians(60), 0))
    assert not r and "tilted 60.0 deg" in r.reason and r.q is None


def test_direction_cone_agrees_with_ik():
    cone = direction_cone(G, [5, -5, -5], n_azimuth=24, resolution_deg=0.5)
    assert cone and 0 < cone.half_angle <= G.max_tilt
    rng = np.random.default_rng(1)
    inside = outside = 0
    for _ in range(300):
        t, a = rng.uniform(0, G.max_tilt + 0.1), rng.uniform(0, 2 * math.pi)
        d = unit(t, a)
        if cone.contains(d):
            inside += 1
            assert reachable(G, [5, -5, -5], d), (t, a)
    assert inside > 50
    # on each sampled azimuth, just beyond the boundary is unreachable (unless it is the joint limit)
    for a, tmax in zip(cone.azimuth, cone.max_tilt):
        beyond = tmax + cone.resolution
        if beyond <= G.max_tilt:
            assert not reachable(G, [5, -5, -5], unit(beyond, a))
            outside += 1


def test_direction_cone_empty_with_reason_off_workspace():
    cone = direction_cone(G, [90, 0, -5])
    assert not cone and "out of reach" in cone.reason and math.isnan(cone.half_angle)
    assert not cone.contains([0, 0, 1])


@pytest.mark.parametrize("p, d", [([10, 0, -5], unit(math.radians(60), 0)), ([80, 0, -5], [0, 0, 1.0]),
                                  ([0, 0, 40], [0, 0, 1.0])])
def test_nearest_reachable_is_reachable_and_close(p, d):
    assert not reachable(G, p, d)
    n = nearest_reachable(G, p, d)
    assert n.requested_reason and reachable(G, n.entry, n.direction)
    assert np.allclose(fk(G, n.q)[0], n.entry)
    cost = n.distance_mm**2 + n.angle_deg**2
    # no random reachable pose nearby is closer than the answer (allow a small optimiser slack)
    rng = np.random.default_rng(0)
    p0, d0 = np.asarray(p, float), np.asarray(d, float) / np.linalg.norm(d)
    P = n.entry + rng.normal(0, 3, (2000, 3))
    D = n.direction + rng.normal(0, 0.05, (2000, 3))
    D /= np.linalg.norm(D, axis=1, keepdims=True)
    ok = ik_batch(G, P, D).ok
    costs = np.sum((P - p0) ** 2, 1) + np.degrees(np.arccos(np.clip(D @ d0, -1, 1))) ** 2
    assert np.all(costs[ok] >= cost * 0.98 - 0.5)


def test_nearest_reachable_of_reachable_is_itself():
    n = nearest_reachable(G, [3, 2, -5], unit(0.2, 1))
    assert n.distance_mm == 0 and n.angle_deg == 0 and n.requested_reason is None


def test_trapezoid_respects_limits_and_arrives():
    q0 = ik(G, [0, 0, -5], [0, 0, 1])
    q1 = ik(G, [10, -8, -5], unit(0.4, 2.0))
    prof = plan_trapezoid(q0, q1, G.velocity_limits, G.acceleration_limits)
    t = np.linspace(0, prof.duration, 2001)
    Q = np.array([prof.sample(x)[0] for x in t])
    V = np.array([prof.sample(x)[1] for x in t])
    assert np.allclose(Q[0], q0) and np.allclose(Q[-1], q1)
    assert np.all(np.abs(V) <= G.velocity_limits * (1 + 1e-9))
    A = np.diff(V, axis=0) / np.diff(t)[:, None]
    assert np.all(np.abs(A) <= G.acceleration_limits * 1.001 + 1e-6)
    # at least one joint saturates velocity or acceleration (the profile is the fastest)
    assert np.any(np.isclose(np.abs(V).max(0), G.velocity_limits, rtol=1e-3)) or \
        np.any(np.isclose(np.abs(A).max(0), G.acceleration_limits, rtol=1e-2))
    assert check_path(G, q0, q1) is None


def test_trapezoid_validation():
    with pytest.raises(InputError, match="must all have shape"):
        plan_trapezoid([0, 0], [1], [1, 1], [1, 1])
    with pytest.raises(InputError, match="must be > 0"):
        plan_trapezoid([0], [1], [0], [1])
    z = plan_trapezoid([1.0], [1.0], [1], [1])
    assert z.duration == 0 and z.sample(0.5)[0].tolist() == [1.0]


def test_check_path_flags_a_path_through_the_joint_limits():
    q0 = ik(G, [0, 0, -5], [0, 0, 1])
    q1 = q0.copy()
    q1[0] = G.joint_max[0] + 0.3
    assert "joint limit" in check_path(G, q0, q1) or "singularity" in check_path(G, q0, q1) \
        or "assembled" in check_path(G, q0, q1)
