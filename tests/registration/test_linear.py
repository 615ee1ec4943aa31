import numpy as np
import pytest

from ctbot.errors import DegenerateError, InputError
from ctbot.fiducial import builtin_design, design_from_dict
from ctbot.registration.linear import nearest_rotation, solve_linear, solve_minimal, solve_minimal_batch


def _cube():
    return builtin_design("ctbot-cube")


def test_minimal_and_linear_exact_on_random_poses(synth):
    d = _cube()
    rng = np.random.default_rng(1)
    n = 0
    for _ in range(100):
        T = synth.random_fid_T_slice(d, rng, max_tilt_deg=40)
        xy, inside, _ = d.intersect_plane(T)
        idx = np.flatnonzero(inside)
        if len(idx) < 5:
            continue
        n += 1
        sub = rng.choice(idx, 4, replace=False)
        T4 = solve_minimal(xy[sub], d.starts[sub], d.directions[sub])
        assert np.abs(T4 - T).max() < 1e-9
        # rod points anywhere on the line give the same answer
        shift = d.starts[sub] + rng.uniform(-50, 50, (4, 1)) * d.directions[sub]
        assert np.abs(solve_minimal(xy[sub], shift, d.directions[sub]) - T).max() < 1e-9
        TN = solve_linear(xy[idx], d.starts[idx], d.directions[idx])
        assert np.abs(TN - T).max() < 1e-9
        Tb, ok = solve_minimal_batch(xy[sub][None], d.starts[sub][None], d.directions[sub][None])
        assert Tb.shape == (2, 4, 4)
        assert ok[0] and np.abs(Tb[0] - T).max() < 1e-3
    assert n > 80


def test_anisotropic_pixels_in_mm():
    # spots given in px with anisotropic spacing must be scaled before solving: the solver works in mm
    d = _cube()
    T = np.eye(4)
    T[:3, 3] = [-40.0, -25.0, 12.0]
    xy, inside, _ = d.intersect_plane(T)
    spacing_xy = np.array([0.3, 0.7])
    rc = (xy / spacing_xy)[:, ::-1]
    xy_back = rc[:, ::-1] * spacing_xy
    assert np.abs(solve_linear(xy_back, d.starts, d.directions) - T).max() < 1e-9
    # using px as if mm gives a wrong (non-rigid) answer, not the truth
    wrong = solve_linear(rc[:, ::-1], d.starts, d.directions)
    assert np.abs(wrong - T).max() > 1.0


def test_noise_degrades_gracefully(synth):
    d = _cube()
    rng = np.random.default_rng(2)
    T = synth.random_fid_T_slice(d, rng)
    xy, inside, _ = d.intersect_plane(T)
    idx = np.flatnonzero(inside)
    noisy = xy[idx] + rng.normal(0, 0.05, (len(idx), 2))
    TN = solve_linear(noisy, d.starts[idx], d.directions[idx])
    from ctbot.transforms import invert

    c = np.append(d.centre(), 1.0)
    # where the fiducial's centre lands in the slice: within a fraction of a mm
    assert np.linalg.norm(invert(TN) @ c - invert(T) @ c) < 0.5
    assert np.allclose(TN[:3, :3].T @ TN[:3, :3], np.eye(3), atol=1e-12)
    assert np.linalg.det(TN[:3, :3]) == pytest.approx(1.0)


def test_parallel_rods_degenerate():
    rods = [{"id": str(i), "start": [10.0 * i, 5.0 * (i % 2), 0], "end": [10.0 * i, 5.0 * (i % 2), 40]} for i in range(4)]
    d = design_from_dict({"name": "par", "rods": rods})
    T = np.eye(4)
    T[:3, 3] = [-10.0, -10.0, 20.0]
    xy, inside, _ = d.intersect_plane(T)
    with pytest.raises(DegenerateError, match="degenerate"):
        solve_minimal(xy, d.starts, d.directions)
    _, ok = solve_minimal_batch(xy[None], d.starts[None], d.directions[None])
    assert not ok[0]


def test_coplanar_rods_collinear_spots_degenerate():
    # four rods in the plane y = 0: their spots are collinear in any slice
    rods = [
        {"id": "a", "start": [0, 0, 0], "end": [5, 0, 40]},
        {"id": "b", "start": [10, 0, 0], "end": [20, 0, 40]},
        {"id": "c", "start": [20, 0, 0], "end": [15, 0, 40]},
        {"id": "d", "start": [30, 0, 0], "end": [40, 0, 40]},
    ]
    d = design_from_dict({"name": "flat", "rods": rods})
    T = np.eye(4)
    T[:3, 3] = [-30.0, -30.0, 20.0]
    xy, inside, _ = d.intersect_plane(T)
    assert inside.all()
    with pytest.raises(DegenerateError, match="do not fix a pose"):
        solve_minimal(xy, d.starts, d.directions)
    with pytest.raises(DegenerateError):
        solve_linear(np.vstack([xy, xy[:1] + 1e-9]), np.vstack([d.starts, d.starts[:1]]), np.vstack([d.directions, d.directions[:1]]))
    _, ok = solve_minimal_batch(xy[None], d.starts[None], d.directions[None])
    assert not ok[0]


def test_zframe_subsets_some_degenerate_some_not():
    from scipy.spatial.transform import Rotation

    d = builtin_design("zframe")
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", [8, -5, 30], degrees=True).as_matrix()
    T[:3, 3] = [-100.0, -100.0, 5.0]
    xy, inside, _ = d.intersect_plane(T)
    assert inside.all()
    import itertools

    good = bad = 0
    for sub in itertools.combinations(range(7), 4):
        sub = list(sub)
        try:
            sols = solve_minimal(xy[sub], d.starts[sub], d.directions[sub], all_solutions=True)
        except DegenerateError:
            bad += 1
            continue
        good += 1
        # two parallel rods in the sample: mirror-tilt twin solutions; the truth is one of them
        assert min(np.abs(S - T).max() for S in sols) < 1e-9
        Tb, ok = solve_minimal_batch(xy[sub][None], d.starts[sub][None], d.directions[sub][None])
        assert min(np.abs(Tb[k] - T).max() for k in range(2) if ok[k]) < 1e-2  # hypotheses only: refined later
    assert good > 0 and bad > 0


@pytest.mark.parametrize(
    "args, message",
    [
        ((np.zeros((4, 3)), np.zeros((4, 3)), np.ones((4, 3))), r"`xy_slice` must have shape \(N, 2\)"),
        ((np.zeros((4, 2)), np.zeros((3, 3)), np.ones((4, 3))), r"`rod_points` must have shape \(4, 3\)"),
        ((np.zeros((3, 2)), np.zeros((3, 3)), np.ones((3, 3))), "at least 4 correspondences"),
        ((np.full((4, 2), np.nan), np.zeros((4, 3)), np.ones((4, 3))), "NaN"),
        ((np.zeros((4, 2)), np.zeros((4, 3)), np.zeros((4, 3))), "zero vector"),
    ],
)
def test_validation(args, message):
    with pytest.raises(InputError, match=message):
        solve_linear(*args)


def test_minimal_rejects_five():
    with pytest.raises(InputError, match="exactly 4"):
        solve_minimal(np.zeros((5, 2)), np.zeros((5, 3)), np.ones((5, 3)))


def test_nearest_rotation_proper():
    rng = np.random.default_rng(3)
    M = rng.normal(size=(20, 3, 3))
    R = nearest_rotation(M)
    assert np.allclose(R @ R.transpose(0, 2, 1), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(R), 1.0)


from hypothesis import given, settings
from hypothesis import strategies as st


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), m=st.integers(4, 10))
def test_property_random_designs_and_poses_exact(seed, m):
    """Any non-degenerate design, any pose cutting >= 4 rods: the linear solvers are exact."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    a = rng.uniform(0, 2 * np.pi, m)
    tw = rng.uniform(np.radians(60), np.radians(140), m)
    r = rng.uniform(6, 14, m)
    rods = [{"id": str(i), "start": [r[i] * np.cos(a[i]), r[i] * np.sin(a[i]), 0.0],
             "end": [r[i] * np.cos(a[i] + tw[i]), r[i] * np.sin(a[i] + tw[i]), 40.0]} for i in range(m)]
    d = design_from_dict({"name": "rand", "rods": rods})
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rng.normal(0, 0.3, 3)).as_matrix()
    T[:3, 3] = [0, 0, rng.uniform(8, 32)] - rng.uniform(50, 200, 2) @ T[:3, :3][:, :2].T
    xy, inside, _ = d.intersect_plane(T)
    idx = np.flatnonzero(inside)
    if len(idx) < 4:
        return
    try:
        TN = solve_linear(xy[idx], d.starts[idx], d.directions[idx])
    except DegenerateError:
        return  # e.g. three spots nearly collinear by chance: refused, not solved into garbage
    assert np.abs(TN - T).max() < 1e-7
    sub = idx[:4]
    try:
        sols = solve_minimal(xy[sub], d.starts[sub], d.directions[sub], all_solutions=True)
    except DegenerateError:
        return
    assert min(np.abs(S - T).max() for S in sols) < 1e-6


def test_closed_form_cubic_roots_match_numpy_roots():
    from ctbot.registration.linear import _monic_cubic_roots

    rng = np.random.default_rng(5)
    a = rng.normal(size=(300, 3)) * rng.choice([0.01, 1.0, 100.0], size=(300, 1))
    got = _monic_cubic_roots(a)
    for k in range(len(a)):
        ref = np.roots(np.r_[1.0, a[k]])
        real = np.sort(ref[np.abs(ref.imag) < 1e-9 * (1 + np.abs(ref))].real)
        if len(real) == 3:  # three real roots: all of them
            np.testing.assert_allclose(np.sort(got[k]), real, rtol=1e-6, atol=1e-6)
        else:  # one real root, and the complex pair's real part (twice)
            np.testing.assert_allclose(np.sort(got[k]), np.sort(np.r_[real, ref[np.abs(ref.imag) > 0].real]),
                                       rtol=1e-6, atol=1e-6)


def test_batch_solver_agrees_for_few_and_many_hypotheses():
    """The same 4-point problems solved in one big batch and in small ones give the same poses."""
    d = builtin_design()
    rng = np.random.default_rng(8)
    xs, Ps, Ys = [], [], []
    for _ in range(150):
        T = np.eye(4)
        T[:3, 3] = [-30 + rng.normal(), -10 + rng.normal(), 20 + 3 * rng.normal()]
        xy, inside, _ = d.intersect_plane(T)
        q = rng.permutation(np.flatnonzero(inside))[:4]
        xs.append(xy[q] + rng.normal(0, 0.01, (4, 2)))
        Ps.append(d.starts[q])
        Ys.append(d.directions[q])
    xs, Ps, Ys = np.array(xs), np.array(Ps), np.array(Ys)
    T_big, ok_big = solve_minimal_batch(xs, Ps, Ys)
    parts = [solve_minimal_batch(xs[i:i + 10], Ps[i:i + 10], Ys[i:i + 10]) for i in range(0, len(xs), 10)]
    T_small, ok_small = np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])
    np.testing.assert_array_equal(ok_big, ok_small)
    assert ok_big[::2].all()
    np.testing.assert_allclose(T_big[ok_big], T_small[ok_small], atol=1e-7)
