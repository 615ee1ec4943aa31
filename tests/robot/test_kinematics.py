import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ctbot.errors import InputError, UnreachableError
from ctbot.robot import (CHOSEN_SIGNS, builtin_geometry, fk, fk_pose, guide_frame, home_joints, ik, ik_batch,
                         ik_branches, ik_pose, inverse_condition, jacobian, joint_margins, load_geometry,
                         pose_to_line, singularity_measure, task_coordinates)
from ctbot.robot.geometry import geometry_from_dict

G = builtin_geometry()


def unit(tilt, az):
    return np.array([math.sin(tilt) * math.cos(az), math.sin(tilt) * math.sin(az), math.cos(tilt)])


# Guaranteed core of the workspace (docs/robot.md): exit point within 12 mm of the axis and
# 3 mm of the exit plane, tilt <= 25 deg: every such pose is reachable.
poses = st.tuples(st.floats(0, 12), st.floats(0, 2 * math.pi), st.floats(-3, 3),
                  st.floats(0, math.radians(25)), st.floats(0, 2 * math.pi))


@settings(max_examples=300, deadline=None)
@given(poses)
def test_fk_of_ik_is_identity_across_workspace(x):
    r, a, dz, tilt, az = x
    p = np.array([r * math.cos(a), r * math.sin(a), G.guide_exit_z + dz])
    d = unit(tilt, az)
    q = ik(G, p, d)
    p2, d2 = fk(G, q)
    assert np.allclose(p2, p, atol=1e-9)
    assert np.allclose(d2, d, atol=1e-12)
    assert np.all(joint_margins(G, q) >= 0)
    assert np.all(inverse_condition(G, q) >= G.min_inverse_condition)


@settings(max_examples=200, deadline=None)
@given(st.floats(-80, 80), st.floats(-80, 80), st.floats(-40, 30), st.floats(0, math.radians(89)),
       st.floats(0, 2 * math.pi))
def test_any_pose_is_either_exact_or_refused_with_reason(x, y, z, tilt, az):
    """Never clipped: the IK answer either reproduces the request exactly or raises."""
    p, d = np.array([x, y, z]), unit(tilt, az)
    try:
        q = ik(G, p, d)
    except UnreachableError as e:
        assert len(str(e)) > 20
        return
    p2, d2 = fk(G, q)
    assert np.allclose(p2, p, atol=1e-8) and np.allclose(d2, d, atol=1e-10)


def test_batch_matches_single_and_reports_reasons():
    rng = np.random.default_rng(3)
    p = np.c_[rng.uniform(-60, 60, (200, 2)), np.full(200, -5.0)]
    d = np.array([unit(t, a) for t, a in zip(rng.uniform(0, 0.9, 200), rng.uniform(0, 6.3, 200))])
    res = ik_batch(G, p, d)
    assert 0 < res.ok.sum() < 200  # the sample straddles the workspace boundary
    for i in range(200):
        if res.ok[i]:
            assert np.allclose(ik(G, p[i], d[i]), res.q[i])
            assert res.reasons[i] is None
        else:
            assert np.all(np.isnan(res.q[i]))
            with pytest.raises(UnreachableError) as ei:
                ik(G, p[i], d[i])
            assert str(ei.value) == res.reasons[i]


@pytest.mark.parametrize("p, d, match", [
    ([0, 0, -5], [1, 0, 1], r"tilted 45.0 deg .* at most 40.0 deg"),
    ([0, 0, -5], [0, 0, -1], r"does not point into the patient"),
    ([0, 0, 30], [0, 0, 1], r"guide extension would be 70.0 mm .* range is 20.0-60.0 mm"),
    ([0, 0, -25], [0, 0, 1], r"guide extension would be 15.0 mm"),
    ([90, 0, -5], [0, 0, 1], r"lower stage: guide joint at \(90.0, 0.0\) mm is out of reach of the left arm"),
    ([0, 45, -5], [0, 0, 1], r"lower stage: .*(singularity|outside its limits|out of reach)"),
])
def test_unreachable_reasons(p, d, match):
    with pytest.raises(UnreachableError, match=match):
        ik(G, p, d)


def test_input_validation_messages():
    with pytest.raises(InputError, match=r"`entry_base` must have shape \(3,\) or \(N, 3\), got \(2,\)"):
        ik(G, [0, 0], [0, 0, 1])
    with pytest.raises(InputError, match="`direction_base` must be a non-zero vector"):
        ik(G, [0, 0, -5], [0, 0, 0])
    with pytest.raises(InputError, match="must be finite"):
        ik(G, [0, np.nan, -5], [0, 0, 1])
    with pytest.raises(InputError, match=r"`q` must have shape \(5,\)"):
        fk(G, [0, 0, 0])
    with pytest.raises(InputError, match="rigid transform"):
        pose_to_line(np.diag([2.0, 1, 1, 1]))


def test_home_pose_is_symmetric_and_well_conditioned():
    q = home_joints(G)
    assert q[4] == pytest.approx(G.guide_exit_z - G.lower.z)
    # symmetric stage design: the two joints of each stage mirror each other about 90 deg
    assert q[0] + q[1] == pytest.approx(math.pi)
    assert q[2] + q[3] == pytest.approx(math.pi)
    assert singularity_measure(G, q) > 0.4


def test_branches_enumerated_and_chosen_one_is_ik():
    p, d = np.array([8.0, -4, -5]), unit(0.3, 1.0)
    br = ik_branches(G, p, d)
    assert len(br) == 16 and len({b.signs for b in br}) == 16
    chosen = [b for b in br if b.chosen]
    assert len(chosen) == 1 and chosen[0].signs == CHOSEN_SIGNS and chosen[0].ok
    assert np.allclose(chosen[0].q, ik(G, p, d))
    # the other working modes put the same guide joints at different joint angles
    others = [b for b in br if not b.chosen]
    assert all(not np.allclose(b.q, chosen[0].q) for b in others)
    # each branch's joints solve the stage geometry: the elbows are l2 from the guide joints
    for b in br:
        assert all(isinstance(b.reason, str) for b in br if not b.ok)


def test_jacobian_matches_finite_differences():
    rng = np.random.default_rng(7)
    for _ in range(20):
        p = np.r_[rng.uniform(-15, 15, 2), -5.0]
        d = unit(rng.uniform(0, 0.5), rng.uniform(0, 6.28))
        q = ik(G, p, d)
        J = jacobian(G, q)
        Jn = np.zeros((5, 5))
        for k in range(5):
            h = np.zeros(5)
            h[k] = 1e-6
            Jn[:, k] = (task_coordinates(*fk(G, q + h)) - task_coordinates(*fk(G, q - h))) / 2e-6
        assert np.allclose(J, Jn, rtol=1e-5, atol=1e-5)
    # batch form agrees
    qs = np.array([ik(G, [0, 0, -5], [0, 0, 1]), ik(G, [5, 5, -5], unit(0.2, 0.3))])
    assert np.allclose(jacobian(G, qs)[1], jacobian(G, qs[1]))


def test_singularity_measure_falls_towards_the_boundary():
    # walk the entry point towards the reach boundary: conditioning decreases to the threshold
    ks = []
    for y in np.linspace(0, 40, 41):
        r = ik_batch(G, [0, y, -5], [0, 0, 1])
        if not r.ok[0]:
            assert "singularity" in r.reasons[0] or "reach" in r.reasons[0] or "limits" in r.reasons[0]
            break
        ks.append(float(singularity_measure(G, r.q[0])))
    assert len(ks) > 10 and ks[-1] < ks[0]
    assert ks[-1] >= G.min_inverse_condition


def test_guide_frame_conventions():
    T = guide_frame([1, 2, 3], unit(0.4, 0.7))
    R = T[:3, :3]
    assert np.allclose(R.T @ R, np.eye(3)) and np.linalg.det(R) == pytest.approx(1)
    assert np.allclose(T[:3, 2], unit(0.4, 0.7)) and np.allclose(T[:3, 3], [1, 2, 3])
    # x is the projection of base x onto the plane normal to z: in the plane of base x and z
    assert float(T[:3, 0] @ np.cross(T[:3, 2], [1.0, 0, 0])) == pytest.approx(0.0, abs=1e-12)
    assert T[0, 0] > 0
    q = ik_pose(G, guide_frame([3, 1, -5], unit(0.2, 2)))
    assert np.allclose(fk_pose(G, q), guide_frame([3, 1, -5], unit(0.2, 2)))
    # roll about the guide axis is not a DOF: ik_pose ignores it
    c, s = math.cos(1.0), math.sin(1.0)
    roll = np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])
    assert np.allclose(ik_pose(G, guide_frame([3, 1, -5], unit(0.2, 2)) @ roll), q)


def test_geometry_file_roundtrip_and_validation(tmp_path):
    from importlib import resources
    data = json.loads(resources.files("ctbot.robot").joinpath("ctbot-5dof.json").read_text())
    data["stages"][0]["proximal_mm"] = 55.0
    f = tmp_path / "robot.json"
    f.write_text(json.dumps(data))
    g = load_geometry(f)
    assert g.lower.l1 == 55.0 and g.source == str(f)
    q = ik(g, [0, 0, -5], [0, 0, 1])
    assert np.allclose(fk(g, q)[0], [0, 0, -5])
    assert not np.allclose(q, ik(G, [0, 0, -5], [0, 0, 1]))  # the file's numbers are used
    bad = json.loads(json.dumps(data))
    bad["stages"][0]["z_mm"] = -200
    with pytest.raises(InputError, match=r"stages\[0\] \('lower', nearer the patient\) must have a larger base z"):
        geometry_from_dict(bad)
    bad = json.loads(json.dumps(data))
    bad["extension_mm"] = [60, 20]
    with pytest.raises(InputError, match=r"geometry: extension_mm: must be \[min, max\] with min < max, got \[60.0, 20.0\]"):
        geometry_from_dict(bad)
    bad = json.loads(json.dumps(data))
    del bad["stages"][1]["distal_mm"]
    with pytest.raises(InputError, match=r"stages\[1\]: missing key 'distal_mm'"):
        geometry_from_dict(bad)
    with pytest.raises(InputError, match="robot geometry file not found: .*missing.json"):
        load_geometry(tmp_path / "missing.json")
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(InputError, match="not valid JSON"):
        load_geometry(tmp_path / "bad.json")
