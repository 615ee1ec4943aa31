import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ctbot.errors import InputError
from ctbot.fiducial import builtin_design
from ctbot.transforms import invert
from ctbot.imaging.slice import patient_T_slice_from_dicom
from ctbot.registration import QualityGate, load_spots_json, make_prior, register, register_spots

CONTRACT_KEYS = ["input", "status", "reason", "patient_T_fid", "rms_residual_mm", "rms_residual_px",
                 "matches", "unmatched_spots", "timing_ms"]


def _rc(design, fid_T_slice, spacing, rng, sigma_px=0.05, extra=()):
    xy, inside, _ = design.intersect_plane(fid_T_slice)
    xy = xy[inside]
    xy = np.vstack([xy, np.reshape(extra, (-1, 2))]) if len(extra) else xy
    rc = xy[:, ::-1] / np.asarray(spacing)
    return rc + rng.normal(0, sigma_px, rc.shape)


def test_oblique_anisotropic_geometry_to_patient(synth):
    d = builtin_design()
    rng = np.random.default_rng(0)
    iop = np.concatenate([Rotation.from_euler("xyz", [20, 0, 10], degrees=True).as_matrix()[:, 0],
                          Rotation.from_euler("xyz", [20, 0, 10], degrees=True).as_matrix()[:, 1]])
    P = patient_T_slice_from_dicom([-120.0, -80.0, 35.0], iop)
    fid_T_slice = synth.random_fid_T_slice(d, rng, max_tilt_deg=25, height_frac=(0.4, 0.6))
    assert d.intersect_plane(fid_T_slice)[1].all()
    spacing = (0.4, 0.7)  # rows 0.4 mm apart, columns 0.7 mm
    rc = _rc(d, fid_T_slice, spacing, rng, sigma_px=0.02, extra=[[10.0, 12.0]])
    res = register_spots(rc, spacing, d, patient_T_slice=P, sigma_px=0.02)
    assert res.status == "ok", res.reason
    truth = P @ invert(fid_T_slice)
    c = np.append(d.centre(), 1)
    assert np.linalg.norm((res.patient_T_fid - truth) @ c) < 0.1
    assert res.n_rods == 6 and len(res.unmatched_rc) == 1
    # pixels taken as isotropic would not register
    bad = register_spots(rc, (0.5, 0.5), d, patient_T_slice=P, sigma_px=0.02)
    assert not bad


def test_result_json_contract():
    d = builtin_design()
    rng = np.random.default_rng(1)
    T = np.eye(4)
    T[:3, 3] = [-90.0, -80.0, 20.0]
    rc = _rc(d, T, (0.5, 0.5), rng, extra=[[30.0, 40.0]])
    res = register_spots(rc, (0.5, 0.5), d, sigma_px=0.05, input_name="x.json")
    out = res.to_dict()
    assert list(out)[: len(CONTRACT_KEYS)] == CONTRACT_KEYS
    assert out["status"] == "ok" and out["reason"] is None
    assert np.asarray(out["patient_T_fid"]).shape == (4, 4) and out["patient_T_fid"][3] == [0, 0, 0, 1]
    assert set(out["timing_ms"]) == {"read", "detect", "match", "refine", "total"}
    assert sorted(m["rod"] for m in out["matches"]) == list("abcdef")
    # the contract's keys, and (added, as CONVENTIONS allows) the sigma the centre was fitted with
    assert set(out["matches"][0]) == {"rod", "col", "row", "residual_mm", "sigma_px"}
    assert all(m["sigma_px"] == [0.05, 0.05] for m in out["matches"])
    assert out["unmatched_spots"] == [{"col": pytest.approx(rc[-1, 1], abs=1e-3), "row": pytest.approx(rc[-1, 0], abs=1e-3)}]
    assert out["rms_residual_px"] == pytest.approx(out["rms_residual_mm"] / 0.5, rel=1e-2)
    json.dumps(out)  # serialisable
    assert "candidates" not in out


def test_zframe_ambiguous_without_prior_ok_with_prior():
    d = builtin_design("zframe")
    rng = np.random.default_rng(2)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", [5, -3, 15], degrees=True).as_matrix()
    T[:3, 3] = [-90.0, -90.0, 4.0]
    rc = _rc(d, T, (0.7, 0.7), rng, sigma_px=0.05)
    res = register_spots(rc, (0.7, 0.7), d, sigma_px=0.05)
    assert res.status == "ambiguous"
    assert "prior" in res.reason
    out = res.to_dict()
    assert out["patient_T_fid"] is None and len(out["candidates"]) == 2
    ok = register_spots(rc, (0.7, 0.7), d, sigma_px=0.05, prior_z="normal", prior_z_angle_deg=90)
    assert ok.status == "ok", ok.reason
    assert np.linalg.norm((ok.patient_T_fid - invert(T))[:3, 3]) < 0.5
    # an approximate pose works as prior too
    approx = invert(T).copy()
    approx[:3, 3] += [5.0, -5.0, 3.0]
    ok2 = register_spots(rc, (0.7, 0.7), d, sigma_px=0.05, approx_patient_T_fid=approx, prior_tol_mm=15, prior_tol_deg=15)
    assert ok2.status == "ok" and np.allclose(ok2.patient_T_fid, ok.patient_T_fid, atol=1e-6)
    # a prior nothing satisfies
    wrong = register_spots(rc, (0.7, 0.7), d, sigma_px=0.05, prior_z=[1.0, 0, 0], prior_z_angle_deg=10)
    assert wrong.status == "failed" and "prior" in wrong.reason


def test_gate_min_rods_and_reasons():
    d = builtin_design()
    rng = np.random.default_rng(3)
    T = np.eye(4)
    T[:3, 3] = [-90.0, -80.0, 20.0]
    xy, inside, _ = d.intersect_plane(T)
    rc = xy[:4, ::-1] / 0.5 + rng.normal(0, 0.05, (4, 2))
    res = register_spots(rc, (0.5, 0.5), d, sigma_px=0.05)
    assert res.status == "failed" and "Only 4 of the fiducial's 6 rods" in res.reason
    assert res.to_dict()["patient_T_fid"] is None
    rc5 = xy[:5, ::-1] / 0.5 + rng.normal(0, 0.02, (5, 2))
    # five spots: the pose puts the sixth rod across the slice where no spot was given
    res5 = register_spots(rc5, (0.5, 0.5), d, sigma_px=0.02)
    assert res5.status == "failed" and "where no spot was found" in res5.reason
    # ... unless the caller says a missing rod is expected (spots from elsewhere, a broken rod)
    res5 = register_spots(rc5, (0.5, 0.5), d, sigma_px=0.02, check_unseen=False)
    assert res5.status == "ok" and res5.n_rods == 5
    # the same spots with a noisier detector: the predicted error at 80 mm exceeds the gate
    loose = register_spots(rc5, (0.5, 0.5), d, sigma_px=0.1, check_unseen=False)
    assert loose.status == "failed" and "too uncertain" in loose.reason
    tight = register_spots(rc5, (0.5, 0.5), d, sigma_px=0.02, gate=QualityGate(max_tre_mm=1e-3), check_unseen=False)
    assert tight.status == "failed" and "too uncertain" in tight.reason
    none = register_spots(rc[:2], (0.5, 0.5), d)
    assert none.status == "failed" and "Only 2 bright spot" in none.reason
    junk = register_spots(np.random.default_rng(0).uniform(0, 500, (12, 2)), (0.5, 0.5), d)
    assert junk.status == "failed" and junk.reason


def test_rms_gate_fires_on_misfit():
    d = builtin_design()
    rng = np.random.default_rng(4)
    T = np.eye(4)
    T[:3, 3] = [-90.0, -80.0, 20.0]
    rc = _rc(d, T, (0.5, 0.5), rng, sigma_px=0.3)  # noisy: 0.15 mm per axis
    res = register_spots(rc, (0.5, 0.5), d, sigma_px=0.3, max_sigma_px=1.0, gate=QualityGate(max_rms_mm=0.05, max_tre_mm=100))
    assert res.status == "failed" and "RMS misfit" in res.reason


def test_spots_json_roundtrip_and_register(tmp_path):
    d = builtin_design()
    rng = np.random.default_rng(5)
    T = np.eye(4)
    T[:3, 3] = [-90.0, -80.0, 20.0]
    rc = _rc(d, T, (0.5, 0.5), rng)
    p = tmp_path / "s.json"
    p.write_text(json.dumps({"pixel_spacing": [0.5, 0.5], "image_position": [10, 20, 30],
                             "spots": [{"col": c, "row": r} for r, c in rc]}))
    args = load_spots_json(p)
    assert args["rc_img"].shape == (6, 2) and args["sigma_px"] is None
    assert args["patient_T_slice"][:3, 3].tolist() == [10, 20, 30]
    res = register(p, d, sigma_px=0.05)
    assert res.status == "ok" and res.input == str(p)
    # 0.05 px of noise on 0.5 mm pixels: the block's centre comes out ~0.05 mm off here; 5x that is allowed
    c = np.append(d.centre(), 1.0)
    assert np.allclose(res.patient_T_fid @ c, args["patient_T_slice"] @ invert(T) @ c, atol=0.25)


@pytest.mark.parametrize(
    "content, message",
    [
        ("not json", "not valid JSON"),
        ("[]", "must be a JSON object"),
        ('{"spots": []}', "missing key 'pixel_spacing'"),
        ('{"pixel_spacing": [0.5], "spots": []}', r"s.json: pixel_spacing: must be 2 positive numbers \[row mm, col mm\], got \[0.5\]"),
        ('{"pixel_spacing": [0.5, 0.5], "spots": {}}', "s.json: spots: must be a list, got an object"),
        ('{"pixel_spacing": [0.5, 0.5], "spots": [{"col": 1}]}', r"s.json: spots\[0\]: missing key 'row'"),
        ('{"pixel_spacing": [0.5, 0.5], "spots": [{"col": "a", "row": 2}]}', r"s.json: spots\[0\]\.col: must be a number, got 'a'"),
        ('{"pixel_spacing": [0.5, 0.5], "image_orientation": [1, 0, 0, 1, 0, 0], "spots": []}', "s.json: image_orientation: .*not two orthogonal"),
    ],
)
def test_spots_json_validation(tmp_path, content, message):
    p = tmp_path / "s.json"
    p.write_text(content)
    with pytest.raises(InputError, match=message):
        load_spots_json(p)


def test_spots_json_missing_file(tmp_path):
    with pytest.raises(InputError, match="spots file not found"):
        load_spots_json(tmp_path / "nope.json")


def test_argument_validation():
    d = builtin_design()
    with pytest.raises(InputError, match=r"`rc_img` must have shape \(N, 2\)"):
        register_spots(np.zeros((3, 3)), (0.5, 0.5), d)
    with pytest.raises(InputError, match="`pixel_spacing` must be 2 positive"):
        register_spots(np.zeros((3, 2)), (0.5, -1), d)
    with pytest.raises(InputError, match="`min_rods` must be an integer >= 4"):
        QualityGate(min_rods=3)
    with pytest.raises(InputError, match="`max_tre_mm` must be a positive"):
        QualityGate(max_tre_mm=0)
    with pytest.raises(InputError, match="'normal'"):
        make_prior(np.eye(4), z_axis_patient="up")
    with pytest.raises(InputError, match="non-zero 3-vector"):
        make_prior(np.eye(4), z_axis_patient=[0, 0, 0])
    assert make_prior(np.eye(4)) is None


def test_register_simulated_slice_end_to_end():
    from ctbot.imaging.simulate import simulate_slice

    d = builtin_design()
    ct, truth = simulate_slice(d, seed=7, n_blobs=4)
    res = register(ct, d)
    assert res.status == "ok", res.reason
    c = np.append(d.centre() + [0, 0, 80.0], 1)
    assert np.linalg.norm((res.patient_T_fid - truth.patient_T_fid) @ c) < 1.0
    assert res.timing_ms["detect"] > 0 and res.timing_ms["total"] >= res.timing_ms["match"]


def test_a_chance_fit_of_clutter_with_rods_unseen_is_refused(synth):
    """4 true rods and 12 rod-like outliers: 5 spots can fit some pose by chance, which the
    matcher prefers by its contract (more rods). Such a pose puts the remaining rods across
    the slice where no spot is, and is refused; no `ok` result comes out of these slices."""
    from ctbot.registration.match import match_spots

    d = builtin_design()
    rng = np.random.default_rng(1)
    chance = 0
    for _ in range(60):
        T = synth.random_fid_T_slice(d, rng)
        pts, lab = synth.make_spots(d, T, rng, sigma_mm=0.02, n_out=12, missing=("a", "e"), spread_mm=50)
        if np.sum(lab >= 0) < 4:
            continue
        best = match_spots(d, pts, np.full((len(pts), 2), 0.02)).best
        res = register_spots(pts[:, ::-1] / 0.5, (0.5, 0.5), d, sigma_px=0.04)
        assert res.status != "ok", res.matches
        if best is not None and best.n_rods > np.sum(lab >= 0):
            chance += 1
            # without the check, such a chance fit would pass the other gates
            bare = register_spots(pts[:, ::-1] / 0.5, (0.5, 0.5), d, sigma_px=0.04, check_unseen=False)
            if bare.ok:
                assert "across the slice where no spot was found" in res.reason
    assert chance >= 3  # the case occurred (about 1 in 6 here)
