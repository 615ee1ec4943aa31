"""Joint registration over slices and fiducials (ctbot.registration.joint, ``ctbot register --joint``).

Every test renders real CT slices with the fast chain and checks against the truth the
renderer used: the joint pose must beat the slices registered alone, a slice of another
pose (patient motion) must be found and left out, and alike fiducials must be told apart
or reported ambiguous.
"""

import json
import subprocess
import sys

import numpy as np
import pytest

from ctbot.errors import DesignError, InputError
from ctbot.fiducial import builtin_design
from ctbot.fiducial.fiducial_set import as_fiducial_set, fiducial_set_from_dict, load_fiducial
from ctbot.imaging.simulate import simulate_series, simulate_slice
from ctbot.registration.api import register_slice, register_spots
from ctbot.registration.joint import View, register_joint, view_from_slice


def _T(x, y, z, rz_deg=0.0):
    M = np.eye(4)
    c, s = np.cos(np.radians(rz_deg)), np.sin(np.radians(rz_deg))
    M[:2, :2] = [[c, -s], [s, c]]
    M[:3, 3] = [x, y, z]
    return M


def _tre80(U, A, B):
    pts = U.centre() + 80 * np.vstack([np.eye(3), -np.eye(3)])
    return float(np.max(np.linalg.norm((pts @ A[:3, :3].T + A[:3, 3]) - (pts @ B[:3, :3].T + B[:3, 3]), axis=1)))


THREE = {"name": "three", "fiducials": [
    {"design": "ctbot-facecube", "base_T_fid": _T(0, 0, 0).tolist()},
    {"design": "ctbot-facecube", "base_T_fid": _T(70, 0, 0, 90).tolist()},
    {"design": "ctbot-cube", "base_T_fid": _T(0, 70, 0, 45).tolist()}]}


def test_joint_over_slices_beats_each_slice_and_its_bound_holds():
    d = builtin_design()
    errs_single, errs_joint, ratios = [], [], []
    for seed in range(6):
        vol = simulate_series(d, n_slices=5, spacing_mm=3.0, seed=seed, shape=(256, 256))
        truth = vol[0][1].patient_T_fid
        singles = [register_slice(ct, d) for ct, _ in vol]
        errs_single += [_tre80(d, s.patient_T_fid, truth) for s in singles if s.ok]
        j = register_joint([view_from_slice(ct, d, name=f"s{k}")[0] for k, (ct, _) in enumerate(vol)], d)
        assert j.status == "ok", j.reason
        assert j.slices_rejected == [] and len(j.slices_used) == 5
        e = _tre80(d, j.patient_T_fid, truth)
        errs_joint.append(e)
        ratios.append(e / j.predicted_tre_mm)
        # the joint covariance is the information of all spots: tighter than any one slice's
        assert j.predicted_tre_mm < min(s.predicted_tre_mm for s in singles if s.ok)
    assert np.median(errs_joint) < 0.6 * np.median(errs_single)
    assert max(ratios) < 3.0  # the worst of 6 within 3x its RMS prediction (30 spots each)


@pytest.mark.parametrize("shift_mm", [0.15, 0.6])
def test_a_moved_slice_is_found_and_left_out(shift_mm):
    d = builtin_design()
    vol = simulate_series(d, n_slices=4, spacing_mm=3.0, seed=11, shape=(256, 256))
    truth = vol[0][1].patient_T_fid
    moved = truth.copy()
    moved[:3, 3] += [0.0, shift_mm, 0.0]  # the patient moved between slices 3 and 4
    ct4, _ = simulate_slice(d, moved, seed=12, shape=(256, 256), patient_T_slice=vol[3][0].patient_T_slice)
    views = [view_from_slice(ct, d, name=f"s{k}")[0] for k, (ct, _) in enumerate(vol[:3])]
    views.append(view_from_slice(ct4, d, name="moved")[0])
    j = register_joint(views, d)
    assert j.status == "ok", j.reason
    assert [x["input"] for x in j.slices_rejected] == ["moved"]
    assert "motion" in j.slices_rejected[0]["reason"]
    # slice s1 has one spot off (its rod d near a rod end): that spot is left out, not the slice
    assert [x["input"] for x in j.stats["dropped_spots"]] == ["s1"]
    assert _tre80(d, j.patient_T_fid, truth) < 0.1
    if shift_mm < 0.3:  # within the association gate: the slice test is what keeps it out
        assert "chi2" in j.slices_rejected[0]["reason"]
        from ctbot.registration import joint as jm

        alpha = jm.SLICE_ALPHA
        try:
            jm.SLICE_ALPHA = 0.0
            biased = register_joint(views, d)
        finally:
            jm.SLICE_ALPHA = alpha
        # without it the moved slice's spots are only left out one by one, as single bad spots
        assert sum(x["input"] == "moved" for x in biased.stats["dropped_spots"]) >= 2


def test_a_set_of_three_fiducials_gives_patient_T_base():
    fs = fiducial_set_from_dict(THREE)
    U = fs.union
    truth = _T(-40, -40, -20, rz_deg=20)
    vol = simulate_series(U, truth, n_slices=2, spacing_mm=3.0, seed=3, shape=(400, 400))
    views = [view_from_slice(ct, fs, name=f"s{k}")[0] for k, (ct, _) in enumerate(vol)]
    j = register_joint(views, fs)
    assert j.status == "ok", j.reason
    assert {m["fiducial"] for m in j.matches} == {1, 2, 3}
    assert _tre80(U, j.patient_T_fid, truth) < 0.2
    d = j.to_dict()
    assert "patient_T_base" in d and "patient_T_fid" not in d
    assert d["input"] == ["s0", "s1"] and d["slices_used"] == ["s0", "s1"]
    assert np.allclose(d["patient_T_base"], truth, atol=0.05)
    # every member's own rods, by id, with the slice they were seen in
    m = {(x["fiducial"], x["rod"], x["input"]) for x in d["matches"]}
    assert {(f, r) for f, r, i in m if i == "s1"} >= {(3, rod) for rod in "abcdef"}


def test_alike_fiducials_one_seen_is_ambiguous_unless_the_image_refutes_the_other():
    two = fiducial_set_from_dict({"name": "twins", "fiducials": [
        {"design": "ctbot-facecube", "base_T_fid": _T(0, 0, 0).tolist()},
        {"design": "ctbot-facecube", "base_T_fid": _T(0, 0, 300).tolist()}]})  # the twin far out of any slice
    d = builtin_design()
    truth_fid = _T(-15, -15, -20, 30)
    ct, _ = simulate_slice(d, truth_fid, seed=5, shape=(256, 256))
    v = view_from_slice(ct, two, name="s0")[0]
    j = register_joint([v], two)
    # the spots are either twin's: two base poses 300 mm apart explain them equally
    assert j.status == "ambiguous", j.reason
    assert "alike fiducials" in j.reason and len(j.candidates) == 2
    near = fiducial_set_from_dict({"name": "neighbours", "fiducials": [
        {"design": "ctbot-facecube", "base_T_fid": _T(0, 0, 0).tolist()},
        {"design": "ctbot-facecube", "base_T_fid": _T(45, 0, 0).tolist()}]})
    B = _T(25, -15, -20)  # the second cube is beyond the image's right edge
    ct2, t2 = simulate_slice(near.union, B, seed=5, shape=(256, 256))
    assert {s["rod"][0] for s in t2.spots} == {"1"}
    j2 = register_joint([view_from_slice(ct2, near, name="s0")[0]], near)
    # were the spots the second cube's, the first would be 45 mm to their left, inside this
    # image, where it shows nothing: that reading is refuted, the result is not ambiguous
    assert j2.status == "ok", j2.reason
    assert _tre80(near.union, j2.patient_T_fid, B) < 0.5


def test_one_cube_with_its_twins_in_view_is_ambiguous_not_a_guess():
    """A design registered alone in an image that holds three identical cubes: any of them fits."""
    fs3 = fiducial_set_from_dict({"name": "three", "fiducials": [
        {"design": "ctbot-facecube", "base_T_fid": _T(0, 0, 0).tolist()},
        {"design": "ctbot-facecube", "base_T_fid": _T(55, 0, 0).tolist()},
        {"design": "ctbot-facecube", "base_T_fid": _T(0, 55, 0).tolist()}]})
    B = _T(-40, -40, -20, 15)
    ct, t = simulate_slice(fs3.union, B, seed=8, shape=(400, 400))
    assert len(t.spots) == 18
    d = builtin_design()
    j = register_joint([view_from_slice(ct, d, name="s0")[0]], d)
    assert j.status == "ambiguous", (j.status, j.reason)
    assert len(j.candidates) == 3
    # the set itself is not: its three cubes fix the pose together
    j3 = register_joint([view_from_slice(ct, fs3, name="s0")[0]], fs3)
    assert j3.status == "ok" and j3.n_rods == 18 and _tre80(fs3.union, j3.patient_T_fid, B) < 0.1


def test_joint_bad_input_is_named():
    d = builtin_design()
    with pytest.raises(InputError, match="at least one slice"):
        register_joint([], d)
    with pytest.raises(InputError, match="View objects"):
        register_joint([np.zeros((4, 2))], d)
    with pytest.raises(InputError, match="pixel_spacing"):
        register_joint([View("x", np.zeros((4, 2)), (0.5, -1), np.eye(4))], d)
    with pytest.raises(InputError, match=r"view 'w': `spot_width_mm` must have one width per spot \(4\), got shape \(3,\)"):
        register_joint([View("w", np.zeros((4, 2)), (0.5, 0.5), np.eye(4), spot_width_mm=[1.0, 1.0, 1.0])], d)
    with pytest.raises(DesignError, match=r"fiducial set: fiducials\[1\]\.design: 'nope' is neither a file"):
        fiducial_set_from_dict({"fiducials": [{"design": "ctbot-cube"}, {"design": "nope"}]})
    with pytest.raises(DesignError, match=r"fiducial set: fiducials: must be a non-empty list"):
        fiducial_set_from_dict({"fiducials": []})
    with pytest.raises(DesignError, match=r"fiducials\[0\]\.base_T_fid: must be a rigid transform"):
        fiducial_set_from_dict({"fiducials": [{"design": "ctbot-cube", "base_T_fid": [[2, 0, 0, 0]] * 4}]})
    with pytest.raises(DesignError, match="same design at the same place"):
        fiducial_set_from_dict({"fiducials": [{"design": "ctbot-cube"}, {"design": "ctbot-cube"}]})
    assert as_fiducial_set(d).is_set is False
    failed = register_joint([View("empty", np.zeros((0, 2)), (0.5, 0.5), np.eye(4))], d)
    assert failed.status == "failed" and "No slice has 4 spots" in failed.reason


def test_set_file_paths_are_relative_to_the_set_file(tmp_path):
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "mine.json").write_text(json.dumps(builtin_design("ctbot-cube").to_dict()))
    (tmp_path / "set.json").write_text(json.dumps({"name": "s", "fiducials": [
        {"design": "sub/mine.json"}, {"design": "ctbot-facecube", "base_T_fid": _T(60, 0, 0).tolist()},
        {"design": builtin_design("zframe").to_dict(), "base_T_fid": _T(0, 80, 0).tolist()}]}))
    fs = load_fiducial(tmp_path / "set.json")
    assert [d.name for d in fs.designs] == ["ctbot-cube", "ctbot-facecube", "zframe"]
    assert load_fiducial("ctbot-cube").name == "ctbot-cube"


@pytest.mark.slow
def test_cli_joint_one_line_for_the_series_and_set_per_input(tmp_path):
    from ctbot.imaging.dicom_write import write_dicom

    fs_path = tmp_path / "three.json"
    fs_path.write_text(json.dumps(THREE))
    U = fiducial_set_from_dict(THREE).union
    truth = _T(-40, -40, -20, rz_deg=20)
    files = []
    for k, (ct, _) in enumerate(simulate_series(U, truth, n_slices=3, spacing_mm=3.0, seed=3, shape=(400, 400))):
        f = tmp_path / f"s{k}.dcm"
        write_dicom(ct, f)
        files.append(str(f))
    bad = tmp_path / "bad.dcm"
    bad.write_bytes(b"not dicom")
    cmd = [sys.executable, "-m", "ctbot", "register", "--joint", *files, str(bad), "--fiducial", str(fs_path), "--json"]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    lines = out.stdout.strip().splitlines()
    assert len(lines) == 1, out.stderr
    r = json.loads(lines[0])
    assert out.returncode == 0, r["reason"]
    assert r["status"] == "ok" and r["input"] == files + [str(bad)]
    assert r["slices_used"] == files
    assert [x["input"] for x in r["slices_rejected"]] == [str(bad)]
    assert "cannot read" in r["slices_rejected"][0]["reason"]
    assert np.allclose(r["patient_T_base"], truth, atol=0.05)
    for key in ("predicted_tre_mm", "pose_covariance", "timing_ms", "matches", "unmatched_spots", "rms_residual_mm"):
        assert key in r
    assert np.asarray(r["pose_covariance"]).shape == (6, 6)
    # without --joint, each input against the set: one line each, patient_T_base each
    out = subprocess.run([sys.executable, "-m", "ctbot", "register", *files[:2], "--fiducial", str(fs_path), "--json"],
                         capture_output=True, text=True, timeout=300)
    rows = [json.loads(x) for x in out.stdout.strip().splitlines()]
    assert [x["input"] for x in rows] == files[:2] and out.returncode == 0, out.stderr
    assert all(np.allclose(x["patient_T_base"], truth, atol=0.3) for x in rows)
    # a bad set file is a usage error, exit 2, named
    (tmp_path / "bad_set.json").write_text(json.dumps({"fiducials": [{"design": "nope"}]}))
    out = subprocess.run([sys.executable, "-m", "ctbot", "register", "--joint", files[0], "--fiducial",
                          str(tmp_path / "bad_set.json")], capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and "fiducials[0].design: 'nope' is neither a file" in out.stderr and out.stderr.count("\n") == 1


def test_register_gives_one_result_per_scan_a_multiframe_one_jointly(tmp_path):
    """`ctbot.register` has one return type: a multi-frame image is one scan, registered over its
    frames; `register_frames` gives one result per frame."""
    from ctbot.registration import register, register_frames
    from ctbot.registration.joint import JointResult

    from ..web.test_gui_multiframe import enhanced_ct

    d = builtin_design()
    vol = simulate_series(d, n_slices=3, spacing_mm=3.0, seed=21, shape=(256, 256))
    path = enhanced_ct([ct for ct, _ in vol], tmp_path / "mf.dcm")
    truth = vol[0][1].patient_T_fid
    r = register(path, d)
    assert isinstance(r, JointResult) and r.status == "ok", r.reason
    assert r.inputs == [f"{path}#{k}" for k in range(3)] and r.to_dict()["input"] == r.inputs
    frames = register_frames(path, d)
    assert len(frames) == 3 and all(not isinstance(f, JointResult) for f in frames)
    # better than a typical frame alone (the median of the three; one noise draw may favour one frame)
    assert _tre80(d, r.patient_T_fid, truth) < np.median([_tre80(d, f.patient_T_fid, truth) for f in frames if f.ok])
    with pytest.raises(InputError, match="spot_extent_mm: not an option of the joint registration"):
        register(path, d, spot_extent_mm=np.zeros((6, 2)))  # named, not silently dropped
    assert register(path, d, sigma_px=0.05).sigma_px == 0.05  # an explicit sigma reaches every frame
    one = register(vol[1][0], d)  # a CTSlice: one result, not a list
    assert one.status == "ok" and not isinstance(one, list)


# Six spots of `ctbot-cube` in one axial slice (0.5 mm pixels, 0.05 px noise), the spot of
# rod b moved 1 px (a blob touching it): found by a search over random poses, the one case in
# 400 where leaving out b's spot or a's fits the other five as well, the fiducial > 1 mm apart.
WHICH_SPOT_RC = [[184.63, 189.311], [188.605, 173.539], [171.9, 164.276], [163.371, 168.807],
                 [160.121, 179.868], [172.468, 189.585]]


def test_joint_one_spot_off_but_which_cannot_be_told_is_ambiguous_as_for_one_slice():
    """The joint registration's spot test is the one-slice one: of the failing spots the one
    whose leaving out fits best goes, and when another's leaving out fits as well at a pose
    more than 1 mm away, the result is ambiguous and names both (before: the largest deleted
    residual went, unchallenged)."""
    d = load_fiducial("ctbot-cube")
    P = np.eye(4)
    P[:2, 3] = -100.0
    rc = np.array(WHICH_SPOT_RC)
    one = register_spots(rc, (0.5, 0.5), d, patient_T_slice=P, sigma_px=0.05)
    res = register_joint([View("s0", rc, (0.5, 0.5), P, sigma_px=0.05)], d)
    for r in (one, res):
        assert r.status == "ambiguous", (r.status, r.reason)
        assert "which cannot be told" in r.reason and "rod b" in r.reason.replace(" or b", " or rod b"), r.reason
        assert r.patient_T_fid is None and len(r.candidates) >= 2
    assert "rod b in s0" in res.reason and "rod a in s0" in res.reason, res.reason
    # the same alternatives, one slice or joint
    for A in one.candidates[:2]:
        assert min(_tre80(d, A, B) for B in res.candidates) < 0.05


def test_one_ct_slice_jointly_reports_the_centres_and_sigmas_it_alone_reports():
    """A joint registration of one CT slice re-measures its spots by the one-slice rule: the
    matches give the re-measured centres (not the detector's) and the same sigma
    (the sampling floor of each spot's measured width kept whole)."""
    d = builtin_design()
    for seed in (3, 4):
        ct, _ = simulate_slice(d, seed=seed, pixel_spacing=(0.8, 0.8))
        one = register_slice(ct, d)
        view, _ = view_from_slice(ct, d)
        res = register_joint([view], d)
        assert one.status == res.status == "ok", (one.reason, res.reason)
        a = {m["rod"]: m for m in one.to_dict()["matches"]}
        b = {m["rod"]: m for m in res.to_dict()["matches"]}
        assert a.keys() == b.keys()
        det = {tuple(np.round(rc, 3)) for rc in view.rc_img}
        for rod in a:
            assert (a[rod]["row"], a[rod]["col"]) == pytest.approx((b[rod]["row"], b[rod]["col"]), abs=2e-3), rod
            assert (b[rod]["row"], b[rod]["col"]) not in det  # re-measured, not the detector's
            assert a[rod]["sigma_px"] == pytest.approx(b[rod]["sigma_px"], rel=1e-3), rod
