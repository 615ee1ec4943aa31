"""N-wire and every planar-family fiducial (issue 12): solver, matcher, ratio method, CLI.

The fCal 2.0 phantom (PLUS toolkit) has nine wires all perpendicular to its z axis: the
9-unknown linear system of the cube designs loses rank there, which is what made ctbot
fail on it before ("no 4 of its 9 rods fit").
"""

import itertools
import json
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from ctbot.errors import DegenerateError, InputError
from ctbot.fiducial import builtin_design
from ctbot.fiducial.analysis import natural_normal
from ctbot.registration import register_spots
from ctbot.registration import match as match_mod
from ctbot.registration.api import load_spots_json
from ctbot.registration.design_check import check_design, tilted_plane
from ctbot.registration.linear import family_normal, family_rank, solve_linear, solve_planar_batch
from ctbot.registration.match import match_spots
from ctbot.registration.nwire import cross_check, middle_points, n_patterns, solve_nwire
from ctbot.transforms import invert

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "benchmarks"))
sys.path.insert(0, str(ROOT / "benchmarks" / "peers"))

import bench_nwire  # noqa: E402
import plus_nwire  # noqa: E402

FCAL = builtin_design("fcal-2.0")
DIAGONALS = {FCAL.ids.index(i) for i in ("8:L1_h1", "5:H3_l3", "2:L5_i5")}


def _plane(rng):
    return tilted_plane([45.0, rng.uniform(8, 32), 10.0], rng.uniform(0, 20), rng.uniform(0, 360), normal=[0, 1, 0])


def test_the_family_is_found_from_the_design():
    assert family_rank(FCAL.directions) == 2
    assert np.allclose(family_normal(FCAL.directions), [0, 0, 1])
    assert natural_normal(FCAL).tolist() == [0.0, 1.0, 0.0]  # the wires run along y: slices cut across them
    for name in ("ctbot-facecube", "ctbot-cube", "zframe"):
        d = builtin_design(name)
        assert family_normal(d.directions) is None and natural_normal(d).tolist() == [0.0, 0.0, 1.0]


def test_planar_solver_recovers_the_pose_from_any_determined_four_wires():
    """Every 4-set with a diagonal and two layers fixes the pose (a seen diagonal among
    parallel wires included, which no linear solve does); sets of parallel wires only do
    not, and say so."""
    rng = np.random.default_rng(0)
    subs = [list(q) for q in itertools.combinations(range(9), 4)]
    solved = missed = 0
    for _ in range(15):
        T = _plane(rng)
        xy, inside, _ = FCAL.intersect_plane(T)
        assert inside.all()
        Ts, ok = solve_planar_batch(xy[subs], FCAL.starts[subs], FCAL.directions[subs], family_normal(FCAL.directions))
        Ts, ok = Ts.reshape(len(subs), 4, 4, 4), ok.reshape(len(subs), 4)
        for k, q in enumerate(subs):
            if not set(q) & DIAGONALS:  # translation along the wires unobservable
                assert not ok[k].any()
                continue
            if not ok[k].any():
                continue
            solved += 1
            missed += min(np.abs(Ts[k, j] - T).max() for j in range(4) if ok[k, j]) > 1e-5
    assert solved > 15 * 80 and missed <= 2  # a near-double root may lose a digit, not the solution
    one_diag = [q for q in subs if len(set(q) & DIAGONALS) == 1]
    T = _plane(rng)
    xy, _, _ = FCAL.intersect_plane(T)
    Ts, ok = solve_planar_batch(xy[one_diag], FCAL.starts[one_diag], FCAL.directions[one_diag], [0, 0, 1])
    assert ok.reshape(-1, 4).any(axis=1).mean() > 0.5


def test_linear_solver_takes_the_one_parameter_family_of_five_wires():
    rng = np.random.default_rng(1)
    T = _plane(rng)
    xy, _, _ = FCAL.intersect_plane(T)
    idx = [0, 1, 3, 4, 6]  # two diagonals, parallel wires from three layers: rank 8 of 9
    assert np.allclose(solve_linear(xy[idx], FCAL.starts[idx], FCAL.directions[idx]), T, atol=1e-8)
    with pytest.raises(DegenerateError):  # one diagonal: two free parameters, the linear method cannot
        solve_linear(xy[[0, 1, 2, 3, 5, 6]], FCAL.starts[[0, 1, 2, 3, 5, 6]], FCAL.directions[[0, 1, 2, 3, 5, 6]])


def test_n_patterns_and_the_ratio_method_against_plus():
    pats = [tuple(FCAL.ids[i] for i in p) for p in n_patterns(FCAL)]
    assert pats == [("7:G1_g1", "8:L1_h1", "9:M1_m1"), ("4:G3_g3", "5:H3_l3", "6:M3_m3"),
                    ("1:H5_h5", "2:L5_i5", "3:M5_m5")]
    assert n_patterns(builtin_design("ctbot-facecube")) == []
    rng = np.random.default_rng(2)
    geom = plus_nwire.geometry_from_design(FCAL, pats)
    for _ in range(10):
        T = _plane(rng)
        xy, _, _ = FCAL.intersect_plane(T)
        assert np.allclose(solve_nwire(FCAL, xy, np.arange(9)), T, atol=1e-9)
        index = {r: i for i, r in enumerate(FCAL.ids)}
        for noise, tol in ((0.0, 1e-9), (0.07, 0.02)):
            noisy = xy + rng.normal(0, noise, xy.shape)
            spots = np.array([[noisy[index[r]] for r in trio] for trio in pats])
            # PLUS's middle points and its rigid fit of them: the same on exact data; with noise
            # ctbot projects the middle spot on the outer spots' line (PLUS takes the distance
            # ratio, which perpendicular noise biases): within 0.02 mm
            assert np.allclose(middle_points(FCAL, n_patterns(FCAL), noisy), plus_nwire.middle_points(spots, geom),
                               atol=tol)
            ours = solve_nwire(FCAL, noisy, np.arange(9))
            assert np.allclose(ours, plus_nwire.nwire_pose(spots, geom, method="rigid"), atol=20 * tol)
    with pytest.raises(DegenerateError, match="needs 3"):
        solve_nwire(FCAL, xy, np.array([0, 1, 2, 3, 4, 5, -1, -1, -1]))
    with pytest.raises(InputError, match="one entry per rod"):
        solve_nwire(FCAL, xy, np.arange(8))
    cc = cross_check(FCAL, xy, np.arange(9), invert(T))
    assert cc["patterns"] == 3 and cc["difference_mm"] < 1e-6


@pytest.fixture(scope="module")
def frames():
    return bench_nwire.make_frames(FCAL, 150, seed=7)


def test_simulated_ultrasound_frames_are_labelled_right_and_calibrated(frames):
    """The issue's must-show, on 150 frames (the benchmark runs 2000): 0.05-0.1 mm noise,
    0-2 missing and 0-3 extra spots, shuffled, 0.074 x 0.080 mm pixels."""
    s = bench_nwire.summarise(bench_nwire.evaluate(FCAL, frames))
    assert s["labels_right_any"] >= 0.98 * len(frames)
    assert s["wrong"] == 0  # never an ok pose on a wrong label
    assert s["ok"] >= 0.6 * len(frames)
    assert 0.75 <= s["rms_over_predicted"] <= 1.3
    assert 0.88 <= s["coverage95"] <= 0.995


def test_a_labelling_with_two_optima_is_flagged_not_guessed(frames, monkeypatch):
    """Near symmetric heights one labelling has two local optima, equally good. ctbot keeps
    every distinct optimum of a labelling (starts far apart are refined separately; the
    linear solution of all spots and the ratio method give more starts) and reports a tie
    as ambiguous. Without that (monkeypatched away) the same frames come out ``ok``: a
    guess between two poses the data cannot tell apart."""
    amb = []
    for i, f in enumerate(frames):
        r = register_spots(f["rc"], bench_nwire.SPACING, FCAL, sigma_px=f["sigma_px"], gate=bench_nwire.US_GATE,
                           check_unseen=False)
        if r.status == "ambiguous":
            amb.append(i)
            t_true = f["fid_T_slice"][:3, 3]  # slice frame = patient frame here
            assert min(np.abs(invert(C)[:3, 3] - t_true).max() for C in r.candidates) < 5.0
    assert amb
    monkeypatch.setattr(match_mod, "_other_optima", lambda *a, **k: [])
    monkeypatch.setattr(match_mod, "_MAX_POSES_PER_ASSIGNMENT", 1)
    guessed = sum(register_spots(frames[i]["rc"], bench_nwire.SPACING, FCAL, sigma_px=frames[i]["sigma_px"],
                                 gate=bench_nwire.US_GATE, check_unseen=False).status == "ok" for i in amb)
    assert guessed >= len(amb) // 2


def test_design_check_slices_across_the_wires_by_default_and_warns_nothing():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        rep = check_design(FCAL, n_heights=5, tilts_deg=(0, 20))
    assert rep.normal == [0.0, 1.0, 0.0] and rep.seed_size == 4
    assert all(r["rods_cut"] == 9 for r in rep.rows)
    # what the check finds: slices through the wires' middle (y = 20 mm, where two diagonals
    # cross at the same x) have a rival pose within a few centroid sigmas, and the bound is
    # worst there; elsewhere the design is sound
    assert not rep.passed and len(rep.reasons) == 1 and rep.reasons[0].startswith("ambiguous")
    assert rep.margin_where["height_mm"] == pytest.approx(20.0)
    assert max(rep.rows, key=lambda r: r["crb_tre_mm"])["height_mm"] == pytest.approx(20.0)
    assert sum(r["crb_tre_mm"] < 1.5 for r in rep.rows) >= len(rep.rows) - 2
    along_z = check_design(FCAL, n_heights=3, tilts_deg=(0,), normal=[0, 0, 1])
    assert not along_z.passed and "slicing normal" in along_z.reasons[-1]
    with pytest.raises(InputError, match="slicing normal"):
        check_design(FCAL, normal=[0, 0, 0])


def test_design_check_cli_normal(tmp_path):
    run = subprocess.run([sys.executable, "-W", "error::RuntimeWarning", "-m", "ctbot", "design", "check", "fcal-2.0",
                          "--heights", "3", "--tilts", "0", "20"], capture_output=True, text=True)
    assert run.returncode == 1, run.stderr  # ambiguous at mid-height (see the test above)
    assert "slicing normal: (0, 1, 0)" in run.stdout and "minimal set: 4 rods" in run.stdout
    assert "Warning" not in run.stderr
    z = subprocess.run([sys.executable, "-m", "ctbot", "design", "check", "fcal-2.0", "--normal", "0", "0", "1",
                        "--heights", "3", "--tilts", "0", "--json"], capture_output=True, text=True)
    assert z.returncode == 1 and json.loads(z.stdout)["slicing_normal"] == [0.0, 0.0, 1.0]


def _spots_file(tmp_path, f, name="s.json", sigma=True, drop_sigma=()):
    spots = []
    for k, (r, c) in enumerate(f["rc"]):
        s = {"col": float(c), "row": float(r)}
        if sigma and k not in drop_sigma:
            s["sigma_px"] = [float(f["sigma_px"][k, 0]), float(f["sigma_px"][k, 1])]
        spots.append(s)
    p = tmp_path / name
    p.write_text(json.dumps({"pixel_spacing": list(bench_nwire.SPACING), "spots": spots}))
    return p


def test_cli_registers_an_ultrasound_frame_with_per_spot_sigma(tmp_path):
    full = next(f for f in bench_nwire.make_frames(FCAL, 40, seed=3)
                if (f["labels"] >= 0).all() and len(f["labels"]) == 9)
    p = _spots_file(tmp_path, full)
    args = ["register", "--spots", str(p), "--fiducial", "fcal-2.0", "--json", "--max-rms-px", "1000",
            "--max-tre-mm", "5", "--max-tre99-mm", "10"]
    run = subprocess.run([sys.executable, "-m", "ctbot", *args], capture_output=True, text=True)
    out = json.loads(run.stdout)
    assert out["status"] == "ok", out["reason"]
    assert len(out["matches"]) == 9 and out["cross_check"]["method"] == "n-wire ratio"
    assert {m["rod"] for m in out["matches"]} == set(FCAL.ids)
    # a frame with a wire missing: refused by default (a rod where no spot is), with the way out
    miss = next(f for f in bench_nwire.make_frames(FCAL, 40, seed=4)
                if (f["labels"] >= 0).sum() == 8 and (f["labels"] < 0).sum() == 0)
    q = _spots_file(tmp_path, miss, "m.json")
    run = subprocess.run([sys.executable, "-m", "ctbot", *args[:2], str(q), *args[3:]], capture_output=True, text=True)
    out = json.loads(run.stdout)
    if out["status"] == "failed" and "no spot was found" in (out["reason"] or ""):
        assert "--missing-ok" in out["reason"]
    run = subprocess.run([sys.executable, "-m", "ctbot", *args[:2], str(q), *args[3:], "--missing-ok",
                          "--max-tre99-mm", "20"], capture_output=True, text=True)
    assert json.loads(run.stdout)["status"] in ("ok", "ambiguous")


def test_spots_json_sigma_per_spot(tmp_path):
    f = bench_nwire.make_frames(FCAL, 1, seed=5)[0]
    p = _spots_file(tmp_path, f, drop_sigma=(0,))
    s = load_spots_json(p)
    assert s["sigma_px"].shape == (len(f["rc"]), 2) and np.isnan(s["sigma_px"][0]).all()
    assert np.allclose(s["sigma_px"][1:], f["sigma_px"][1:])
    data = json.loads(p.read_text())
    data["spots"][1]["sigma_px"] = 0.5  # one number: both axes
    p.write_text(json.dumps(data))
    assert load_spots_json(p)["sigma_px"][1].tolist() == [0.5, 0.5]
    for bad in (-1, 0, [1, 2, 3], "x", True, [1, float("nan")]):
        data["spots"][1]["sigma_px"] = bad
        p.write_text(json.dumps(data))
        with pytest.raises(InputError, match=r"spots\[1\]\.sigma_px: must be a positive number of pixels or \[col, row\]"):
            load_spots_json(p)
    with pytest.raises(InputError, match=r"\(3, 2\) \[col, row\]"):
        register_spots(np.zeros((3, 2)), (0.1, 0.1), FCAL, sigma_px=np.ones((3, 3)))


@pytest.mark.parametrize("pixel_mm", [0.05, 1.0])
def test_pixels_from_0_05_to_1_mm(pixel_mm):
    """The same physical spots at 0.05 mm (ultrasound) and 1 mm (coarse CT) pixels."""
    rng = np.random.default_rng(8)
    for name, noise in (("fcal-2.0", 0.03), ("ctbot-facecube", 0.03)):
        d = builtin_design(name)
        if name == "fcal-2.0":
            T = _plane(rng)
        else:
            T = tilted_plane([15.0, 15.0, 20.0], 5.0, 30.0)
        T[:3, 3] -= 40 * (T[:3, 0] + T[:3, 1])
        xy, inside, _ = d.intersect_plane(T)
        xy = xy[inside] + rng.normal(0, noise, (inside.sum(), 2))
        rc = xy[:, ::-1] / pixel_mm
        r = register_spots(rc, (pixel_mm, pixel_mm), d, sigma_px=noise / pixel_mm, check_unseen=False,
                           gate=bench_nwire.US_GATE)
        assert r.status == "ok", (name, pixel_mm, r.reason)
        assert r.n_rods == inside.sum()


def test_matching_the_fcal_frame_is_fast_enough_to_be_per_frame(frames):
    """Not a timing assertion (benchmarks print those): the search stays small, measured in
    hypotheses, where it used to run 560 ms and fail."""
    sp = np.array([bench_nwire.SPACING[1], bench_nwire.SPACING[0]])
    for f in frames[:30]:
        m = match_spots(FCAL, f["rc"][:, ::-1] * sp, f["sigma_px"] * sp)
        assert m.best is not None and m.n_hypotheses < 20_000 and not m.incomplete


def _search_inputs(f):
    """The matcher's inputs for a benchmark frame: spots (mm), per-spot tolerances, pair tables."""
    sp = np.array([bench_nwire.SPACING[1], bench_nwire.SPACING[0]])
    xy, sig = f["rc"][:, ::-1] * sp, f["sigma_px"] * sp
    tab = match_mod.design_tables(FCAL)
    s_spot = np.sqrt(sig**2 + 0.03**2).max(axis=1)
    D = np.linalg.norm(xy[:, None] - xy[None], axis=2)
    np.fill_diagonal(D, np.nan)
    tau = 4 * np.sqrt(s_spot[:, None] ** 2 + s_spot[None, :] ** 2)
    with np.errstate(invalid="ignore"):
        comp = (D >= tab.dmin[:, :, None, None] - tau) & (D <= tab.dmax[:, :, None, None] + tau)
    return xy, s_spot, tab, comp


def test_the_layer_test_keeps_every_true_wire_and_the_batched_enumeration_is_the_same(frames):
    """The extension bound's five-spot layer test is a necessary condition: for every 4-subset
    of a frame's true wires, every other visible wire keeps its own spot as a candidate. And
    the rod 4-sets enumerated together give the tuples, in the same order, and the bounds that
    one 4-set at a time gives."""
    fd = match_mod.design_tables(FCAL).fast
    pruned = 0
    for f in frames[:60]:
        xy, s_spot, tab, comp = _search_inputs(f)
        lab = f["labels"]
        spot_of = {int(r): k for k, r in enumerate(lab) if r >= 0}
        for q in itertools.combinations(sorted(spot_of), 4):
            t = np.array([[spot_of[r] for r in q]])
            others = [r for r in range(9) if r not in q]
            ok = match_mod._layer_candidates(fd.heights[list(q)][None], fd.heights[others][None], t, xy,
                                             s_spot)[0]
            for i, r in enumerate(others):
                if r in spot_of:
                    assert ok[i, spot_of[r]], (q, r)
        quads = match_mod._cover(tab, 9, 7)
        together = match_mod._enumerate_planar(fd, comp, quads, xy, s_spot, 9)
        for q in quads:
            raw = match_mod._quads_for(comp, q)
            t = match_mod._layer_consistent(fd, q, raw, xy, s_spot)
            ext_alone = match_mod._extension_count(comp, q, t, 9, (fd, xy, s_spot))
            ext_pairwise = match_mod._extension_count(comp, q, t, 9)
            assert together[q][0] == len(raw)
            assert np.array_equal(together[q][1], t) and np.array_equal(together[q][2], ext_alone)
            assert (ext_alone <= ext_pairwise).all()
            pruned += int((ext_alone < ext_pairwise).sum())
    assert pruned > 0  # and it is stronger than the pairwise distance bounds


def test_the_refinement_reaches_the_optimum_along_the_flat_direction(frames):
    """An N-wire pose has one nearly flat direction (rotation about the wires against translation
    along them). Gauss-Newton crawls along it (linearly) and its convergence test can stop it
    millimetres short, which made one optimum look like two. With Newton's Hessian near the
    optimum, starts 3 sigma out along that direction, either side, end at the same pose."""
    from ctbot.registration.refine import refine_pose, se3_exp_update

    fd = match_mod.design_tables(FCAL).fast
    sp = np.array([bench_nwire.SPACING[1], bench_nwire.SPACING[0]])
    worst, n = 0.0, 0
    for f in frames[:40]:
        lab = f["labels"]
        keep = lab >= 0
        xy, sig = (f["rc"][:, ::-1] * sp)[keep], (f["sigma_px"] * sp)[keep]
        rods = lab[keep]
        opt = refine_pose(fd, xy, sig, rods, invert(f["fid_T_slice"]))
        w, V = np.linalg.eigh(opt.cov)
        for sign in (1.0, -1.0):
            start = se3_exp_update(opt.slice_T_fid, sign * 3 * np.sqrt(w[-1]) * V[:, -1])
            r = refine_pose(fd, xy, sig, rods, start)
            assert r.converged
            worst = max(worst, match_mod._pose_distance_mm(fd, r.slice_T_fid, opt.slice_T_fid))
            n += 1
    assert worst < 0.05, worst


def test_the_mirror_tie_is_searched_for_not_left_to_chance(frames, monkeypatch):
    """Reflecting a pose across a plane perpendicular to the parallel wires (the slice turned
    over) leaves their six crossings where they were; only the three diagonals tell the two
    apart, sometimes within the ambiguity margin. _other_optima starts from each optimum's
    mirror image, so that tie is found whether or not a chance spot tuple happened to start
    there. Without those starts a frame of this set comes out ``ok`` on the wrong one of the
    two poses: off by more than its own 99 % bound."""
    def run(idx):
        return {i: register_spots(frames[i]["rc"], bench_nwire.SPACING, FCAL, sigma_px=frames[i]["sigma_px"],
                                  gate=bench_nwire.US_GATE, check_unseen=False) for i in idx}

    fd = match_mod.design_tables(FCAL).fast
    T = invert(frames[0]["fid_T_slice"])
    xy = match_mod.predict_spots(fd, T)[0]
    for F in match_mod._mirror_starts(fd, T, xy):
        moved = np.abs(match_mod.predict_spots(fd, invert(F))[0] - xy).max(axis=1)
        par = np.abs(fd.directions[:, 1]) == 1.0
        assert moved[par].max() < 1e-9 and moved[~par].min() > 0.01  # the parallel wires' crossings stay
    with_mirror = run(range(len(frames)))
    monkeypatch.setattr(match_mod, "_mirror_starts", lambda *a, **k: [])
    without = run(range(len(frames)))
    changed = [i for i in with_mirror if with_mirror[i].status != without[i].status]
    assert changed
    pts = bench_nwire._targets(FCAL)
    ph = np.column_stack([pts, np.ones(len(pts))])
    for i in changed:
        assert with_mirror[i].status == "ambiguous" and without[i].status == "ok"
        err = np.linalg.norm((invert(without[i].fid_T_slice) @ ph.T - invert(frames[i]["fid_T_slice"]) @ ph.T)[:3],
                             axis=0).max()
        assert err > without[i].predicted_tre99_mm  # the guess was the wrong pose


def test_a_tuple_solved_at_a_higher_stage_is_hypothesised_again_at_the_stage_it_fits(frames):
    """A spot tuple is solved once, at the highest stage its extension bound admits. A pose of
    it that verifies too few rods for that stage (k - 1) but enough for a lower one must still
    be refined there, as a tuple solved first at that stage would be: 7 wires seen, the true
    tuple solved at stage 9 (it needs 8) is kept for stage 8 and refined there."""
    fd = match_mod.design_tables(FCAL).fast
    sp = np.array([bench_nwire.SPACING[1], bench_nwire.SPACING[0]])
    f = next(f for f in frames if (f["labels"] >= 0).sum() == 7)
    xy, sig = f["rc"][:, ::-1] * sp, f["sigma_px"] * sp
    spot_of = {int(r): k for k, r in enumerate(f["labels"]) if r >= 0}
    sig_gate = np.sqrt(sig**2 + 0.03**2)
    tol = np.maximum(10 * sig_gate.max(axis=1), float(np.min(fd.diameters)) / 2)
    margin = float(np.max(fd.diameters)) / 2

    def stage(k, q, t, only, deferred):
        hyps, out = {}, match_mod.MatchOutcome([])
        match_mod._stage(fd, xy, sig, sig_gate, t, np.array([q]), tol, 4.0, margin, k, hyps, None, out,
                         np.zeros(1, int), only, deferred, 4)
        return hyps

    for _, q in match_mod.design_tables(FCAL).quads:  # a true tuple whose minimal pose verifies all 7
        if all(r in spot_of for r in q):
            t = np.array([[spot_of[r] for r in q]])
            deferred = {}
            assert stage(9, q, t, np.ones((1, 4), bool), deferred) == {}  # at most 7 rods verified, 8 asked
            if 8 in deferred:
                break
    assert list(deferred) == [8]
    (bt, bq, mask), = deferred[8]
    assert np.array_equal(bt, t) and np.array_equal(bq, [q]) and mask.sum() >= 1
    hyps = stage(8, q, bt, mask, {})
    truth = tuple(spot_of.get(r, -1) for r in range(9))
    assert truth in hyps and hyps[truth][0].n_rods == 7


