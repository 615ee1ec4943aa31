import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ctbot.errors import InputError
from ctbot.fiducial import builtin_design
from ctbot.transforms import invert
from ctbot.registration.match import _cover, design_tables, match_spots, segment_distance_bounds


def _truth_assign(lab, m):
    t = np.full(m, -1)
    for s, l in enumerate(lab):
        if l >= 0:
            t[l] = s
    return t


def test_segment_distance_bounds_against_sampling():
    rng = np.random.default_rng(0)
    for _ in range(30):
        a0, a1, b0, b1 = rng.normal(0, 10, (4, 3))
        lo, hi = segment_distance_bounds(a0, a1, b0, b1)
        s = np.linspace(0, 1, 201)
        A = a0 + s[:, None] * (a1 - a0)
        B = b0 + s[:, None] * (b1 - b0)
        D = np.linalg.norm(A[:, None] - B[None], axis=2)
        assert lo <= D.min() + 1e-9 and D.min() - lo < 0.1
        assert hi == pytest.approx(D.max())
    # parallel segments
    assert segment_distance_bounds([0, 0, 0], [0, 0, 10], [3, 0, 5], [3, 0, 20])[0] == pytest.approx(3.0)


def test_cover_property():
    d = builtin_design()
    tab = design_tables(d)
    import itertools

    for k in range(4, 7):
        cov = _cover(tab, 6, k)
        for sub in itertools.combinations(range(6), k):
            assert any(set(q) <= set(sub) for q in cov)
    assert len(_cover(tab, 6, 6)) == 1


@pytest.mark.parametrize("n_out, missing", [(0, ()), (2, ()), (8, ()), (5, ("c",)), (12, ("a", "e"))])
def test_finds_true_assignment(synth, n_out, missing):
    d = builtin_design()
    rng = np.random.default_rng(10 + n_out)
    for _ in range(15):
        T = synth.random_fid_T_slice(d, rng)
        pts, lab = synth.make_spots(d, T, rng, sigma_mm=0.02, n_out=n_out, missing=missing, spread_mm=50)
        if np.sum(lab >= 0) < 4:
            continue
        m = match_spots(d, pts, np.full((len(pts), 2), 0.02))
        assert m.best is not None
        truth = _truth_assign(lab, 6)
        if np.sum(truth >= 0) < 5:
            # 4 rods leave 2 redundant equations: among 12 outliers another 4 (or 5) spots
            # often fit as well; that is why the API's gate needs 5 rods
            assert m.best.n_rods >= np.sum(truth >= 0)
            continue
        if m.best.n_rods > np.sum(truth >= 0):
            # with 2 rods missing and 12 outliers, 5 of the 16 spots may fit some pose by
            # chance: by its contract the matcher prefers it; the API refuses such a pose, whose
            # two missing rods cross the slice where no spot is (test_api.py)
            continue
        assert np.array_equal(m.best.assign, truth)
        S = invert(T)
        c = np.append(d.centre(), 1)
        from ctbot.registration.refine import predicted_tre

        if m.best.n_rods < 5:
            continue  # 4 rods: the pose problem has several branches; the gate needs 5 rods anyway
        err = np.linalg.norm(m.best.slice_T_fid @ c - S @ c)
        assert err < 5 * predicted_tre(m.best.refinement.cov, S, [d.centre()])[0] + 1e-6


def test_rodlike_decoy_next_to_rod_loses_on_residual(synth):
    # an outlier 3 sigma-gates away from a true spot: the refined residual picks the true spot
    d = builtin_design()
    rng = np.random.default_rng(5)
    T = synth.random_fid_T_slice(d, rng)
    xy, inside, _ = d.intersect_plane(T)
    sig = 0.02
    pts = xy + rng.normal(0, sig, xy.shape)
    decoy = xy[2] + [0.09, 0.0]  # ~0.09 mm away: within the coarse tolerance, worse fit
    allp = np.vstack([decoy, pts])
    m = match_spots(d, allp, np.full((7, 2), sig))
    assert m.best.assign[2] == 3  # the true spot (index 2 shifted by the decoy in front)


def test_zframe_parallel_rods_and_half_turn_ambiguity():
    d = builtin_design("zframe")
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", [6, -4, 20], degrees=True).as_matrix()
    T[:3, 3] = [-100.0, -100.0, 3.0]
    xy, inside, _ = d.intersect_plane(T)
    assert inside.all()
    rng = np.random.default_rng(0)
    pts = xy + rng.normal(0, 0.03, xy.shape)
    m = match_spots(d, pts, np.full((7, 2), 0.03))
    assert len(m.hypotheses) >= 2
    a, b = m.hypotheses[:2]
    assert a.n_rods == b.n_rods == 7
    assert abs(a.chi2 - b.chi2) < 1e-6  # mirror poses: exactly equally good
    # the half-turn about y: the two poses' z axes point opposite ways
    assert a.slice_T_fid[:3, 2] @ b.slice_T_fid[:3, 2] < 0
    # a prior on the z axis picks one, the true one
    S = invert(T)
    m2 = match_spots(d, pts, np.full((7, 2), 0.03), prior=lambda X: X[2, 2] > 0)
    assert np.abs(m2.best.slice_T_fid - S).max() < 0.05
    assert all(h.slice_T_fid[2, 2] > 0 for h in m2.hypotheses)


@pytest.mark.parametrize("seed", range(3, 13))
def test_no_match_in_pure_clutter(seed):
    """30 random spots: no assignment of 5 or more rods fits, and the registration fails.

    A 4-rod assignment can fit random points (4 spots determine a pose exactly: no
    redundancy, no evidence), which is why the quality gate asks for 5 of the 6 rods;
    seeds 4 and 5 give such a 4-rod fit here. The gate is what must refuse it.
    """
    from ctbot.registration.api import register_spots

    d = builtin_design()
    rng = np.random.default_rng(seed)
    pts = rng.uniform(0, 250, (30, 2))
    m = match_spots(d, pts, np.full((30, 2), 0.02))
    assert m.best is None or m.best.n_rods == 4  # never 5 or 6 rods in clutter
    res = register_spots(pts, (1.0, 1.0), d, sigma_px=0.02)
    assert res.status == "failed" and res.patient_T_fid is None, res.reason


def test_validation():
    d = builtin_design()
    with pytest.raises(InputError, match=r"`xy_slice` must have shape \(N, 2\)"):
        match_spots(d, np.zeros((5, 3)), np.ones(5))
    with pytest.raises(InputError, match="`sigma_xy` must be positive"):
        match_spots(d, np.zeros((5, 2)), -np.ones(5))
    with pytest.raises(InputError, match="`min_rods` must be at least 4"):
        match_spots(d, np.zeros((5, 2)), np.ones(5), min_rods=3)


def test_tuple_budget_makes_search_incomplete_not_a_guess(synth):
    from ctbot.registration.api import register_spots

    d = builtin_design()
    rng = np.random.default_rng(8)
    T = synth.random_fid_T_slice(d, rng)
    pts, lab = synth.make_spots(d, T, rng, sigma_mm=0.01, n_out=20, spread_mm=40)
    m = match_spots(d, pts, np.full((len(pts), 2), 0.01), max_tuples=50)
    assert m.incomplete and m.n_tuples <= 50
    res = register_spots(pts[:, ::-1] / 0.5, (0.5, 0.5), d, sigma_px=0.02)
    assert res.status == "ok"  # the default budget is ample here
    import ctbot.registration.match as M

    old = M.DEFAULT_MAX_TUPLES
    try:
        M.DEFAULT_MAX_TUPLES = 50
        res = register_spots(pts[:, ::-1] / 0.5, (0.5, 0.5), d, sigma_px=0.02)
    finally:
        M.DEFAULT_MAX_TUPLES = old
    assert res.status == "failed" and "Too many bright spots" in res.reason and res.patient_T_fid is None
