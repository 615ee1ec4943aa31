"""The footprint fit (ctbot.imaging.footprint) and its use by the registration: each
matched spot re-estimated with its rod's predicted footprint once the pose is known."""

from __future__ import annotations

import numpy as np
import pytest

from ctbot.fiducial import builtin_design, load_design
from ctbot.imaging.detect import detect_spots
from ctbot.imaging.footprint import fit_footprints, footprint_extent_mm, render_footprint
from ctbot.imaging.simulate import simulate_slice
from ctbot.imaging.slice import CTSlice
from ctbot.registration import register

SP = (0.5, 0.5)
UP = np.array([[0.0, 0.0, 1.0]])


def _tilted(deg: float, az: float = 0.0) -> np.ndarray:
    t, a = np.radians(deg), np.radians(az)
    return np.array([[np.sin(t) * np.cos(a), np.sin(t) * np.sin(a), np.cos(t)]])


def test_a_background_ramp_biases_the_centroid_not_the_footprint_fit():
    # a 1 mm rod, 20 deg from the normal, 2 mm slab, on a bone edge's gradient (40 HU/mm)
    shape = (48, 48)
    true = np.array([[24.31, 23.62]])
    u = _tilted(20.0, 30.0)
    xx = np.mgrid[0:48, 0:48][1].astype(float)
    img = 40.0 + 20.0 * xx + 3500.0 * render_footprint(shape, SP, true, u, np.array([1.0]), 2.0, psf_mm=0.4)
    rng = np.random.default_rng(0)
    img = img + rng.normal(0.0, 5.0, shape)
    det = detect_spots(CTSlice(img.astype(np.float32), pixel_spacing=SP, slice_thickness=2.0), threshold=1500.0)
    assert len(det) == 1
    fit = fit_footprints(img, SP, det.rc_img, u, np.array([1.0]), 2.0, threshold=1500.0)
    assert fit.ok[0] and not fit.truncated[0]
    e_fit = np.linalg.norm(fit.rc[0] - true[0])
    e_det = np.linalg.norm(det.rc_img[0] - true[0])
    assert e_fit < 0.02, (e_fit, e_det)
    assert e_det > 3 * e_fit  # the detector's centroid is pulled up the ramp


def test_a_spot_merged_with_another_rods_is_split_by_their_footprints():
    # the Z-frame's corner: 6 mm rods 4.5 mm apart, one at 45 deg, 0.8 mm pixels, 2 mm slab;
    # the detector sees one blob (matched to rod A), the pose predicts rod B 0.3 px off
    u = np.array([[0.0, 0.0, 1.0], [0.0, np.sin(np.pi / 4), np.cos(np.pi / 4)]])
    true = np.array([[30.0, 30.4], [35.6, 30.2]])
    img = 40.0 + 3000.0 * render_footprint((64, 64), (0.8, 0.8), true, u, np.array([6.0, 6.0]), 2.0, 0.5)
    img = np.minimum(img, 3071.0)  # the 12-bit ceiling: censored in the fit
    blob = np.argwhere(img > 1500.0)  # one blob: its centroid is the detector's spot
    rc = blob.mean(axis=0, keepdims=True)
    alone = fit_footprints(img, (0.8, 0.8), rc, u[:1], np.array([6.0]), 2.0)
    split = fit_footprints(img, (0.8, 0.8), rc, u[:1], np.array([6.0]), 2.0,
                           others_rc=true[1:] + [0.3, -0.2], others_dir=u[1:], others_diam=np.array([6.0]))
    assert split.ok[0]
    assert np.linalg.norm(split.rc[0] - true[0]) < 0.02
    assert np.linalg.norm(rc[0] - true[0]) > 1.0  # the blob's centroid is between the two
    assert not alone.ok[0] or np.linalg.norm(alone.rc[0] - true[0]) > 0.1  # unmodelled, the neighbour pulls


def test_the_block_face_under_a_spot_is_modelled():
    # a 1 mm rod 0.8 mm from the block's face: +100 HU plastic on one side, water on the other
    shape = (40, 40)
    true = np.array([[20.2, 19.7]])
    cols = np.mgrid[0:40, 0:40][1].astype(float)
    face = ((cols - 21.8) * 0.5 > 0).astype(float)  # the block, x > 0.8 mm from the rod's centre
    img = 0.0 + 900.0 * face + 5000.0 * render_footprint(shape, SP, true, UP, np.array([1.0]), 1.0, 0.4)
    start = true + [[0.3, -0.4]]
    without = fit_footprints(img, SP, start, UP, np.array([1.0]), 1.0, threshold=1500.0)
    with_face = fit_footprints(img, SP, start, UP, np.array([1.0]), 1.0, threshold=1500.0,
                               nuisance=lambda k, r0, c0, h, w: [face[r0:r0 + h, c0:c0 + w]])
    assert with_face.ok[0]
    assert np.linalg.norm(with_face.rc[0] - true[0]) < 0.02
    assert np.linalg.norm(without.rc[0] - true[0]) > 2 * np.linalg.norm(with_face.rc[0] - true[0])


def test_a_spot_cut_by_the_image_edge_is_truncated_and_left_out_of_the_registration():
    d = builtin_design()
    ct, truth = simulate_slice(d, np.eye(4), seed=2, slice_z=20.0)
    # crop the image through the first rod's spot
    k = int(np.argmin(truth.spots_rc[:, 1]))
    c = int(round(truth.spots_rc[k, 1]))
    from dataclasses import replace

    P = ct.patient_T_slice.copy()
    P[:3, 3] = P[:3, 3] + P[:3, 1] * 0.0 + P[:3, 0] * c * ct.pixel_spacing[1]
    cut = replace(ct, pixels=np.ascontiguousarray(ct.pixels[:, c:]), patient_T_slice=P)
    u = np.array([[0.0, 0.0, 1.0]])
    fit = fit_footprints(cut.pixels, cut.pixel_spacing, [[truth.spots_rc[k, 0], 0.3]], u, np.array([1.0]), 1.0)
    assert fit.truncated[0]
    r = register(cut, d)
    dropped = (r.stats or {}).get("dropped_spots", [])
    assert any("image's edge" in x["why"] for x in dropped) or r.n_rods <= 5


def test_on_noise_the_re_estimate_is_as_precise_as_the_detector():
    # one vertical 1 mm rod, 1 mm slab, 40 HU white noise, 40 draws: the same estimator as
    # the detector's, so the detector's sigma stays the spot's sigma
    shape = (120, 120)
    true = np.array([[60.3, 59.8]])
    clean = -20.0 + 5000.0 * render_footprint(shape, SP, true, UP, np.array([1.0]), 1.0, 0.4)
    thr = 0.5 * float(clean.max())
    rng = np.random.default_rng(5)
    fit_c, det_c = [], []
    for _ in range(40):
        img = clean + rng.normal(0.0, 40.0, shape)
        det = detect_spots(CTSlice(img.astype(np.float32), pixel_spacing=SP, slice_thickness=1.0), threshold=thr)
        assert len(det) == 1
        fit = fit_footprints(img, SP, det.rc_img, UP, np.array([1.0]), 1.0, threshold=thr)
        assert fit.ok[0]
        fit_c.append(fit.rc[0])
        det_c.append(det.rc_img[0])
    fit_c, det_c = np.asarray(fit_c), np.asarray(det_c)
    # a flat background: nothing to remove, the re-estimate is the detector's estimator, as good
    assert np.linalg.norm(fit_c.mean(axis=0) - true[0]) < np.linalg.norm(det_c.mean(axis=0) - true[0]) + 0.005
    assert np.all(fit_c.std(axis=0) < 1.15 * det_c.std(axis=0)), (fit_c.std(axis=0), det_c.std(axis=0))


# rods in real CT slices whose detector centroids were worst in the coverage benchmark's
# sample (benchmarks/bench_coverage.py, real chain, ctbot-facecube): (seed, background, slab)
WORST_REAL = [(320037, "ct-128-0.66mm", 5.0), (320005, "ct-128-0.66mm", 3.0), (320009, "ct-128-0.66mm", 5.0),
              (320041, "ct-128-0.66mm", 1.0), (320049, "ct-128-0.66mm", 1.0), (320026, "ct-512-0.86mm", 5.0),
              (320034, "ct-512-0.86mm", 3.0), (320010, "ct-512-0.86mm", 2.0)]


def test_rods_in_real_ct_slices_come_out_nearer_their_true_crossings():
    # real anatomy and the small field of view's edge under the spots: each detected spot of a
    # true crossing measured again at the true pose (the re-measurement itself, whatever the
    # gate later says), against the truth; truncated spots are left out, as the registration does
    from ctbot.registration.api import footprint_respot
    from ctbot.study.cases import Setting, available_backgrounds, render

    if not {bg for _, bg, _ in WORST_REAL} <= set(available_backgrounds()):
        pytest.skip("pydicom-data's CT slices are not installed")
    d = load_design("ctbot-facecube")
    worst = {"old": 0.0, "new": 0.0}
    n_new = 0
    for seed, bg, slab in WORST_REAL:
        ct, truth = render(Setting("real", "ctbot-facecube", 0.0, slab, 0.0, seed, background=bg))
        sp = detect_spots(ct, d)
        S = np.linalg.inv(truth.patient_T_slice) @ truth.patient_T_fid
        ids = [r.id for r in d.rods]
        rods, spots, true_rc = [], [], []
        for t, trc in zip(truth.spots, truth.spots_rc):
            dist = np.linalg.norm(sp.rc_img - trc, axis=1) if len(sp) else np.array([np.inf])
            if t.get("partial") or dist.min() > 1.5:
                continue
            rods.append(ids.index(t["rod"]))
            spots.append(int(np.argmin(dist)))
            true_rc.append(trc)
        fit = footprint_respot(ct, d, sp.rc_img, sp.threshold)(S, np.array(rods), np.array(spots))
        true_rc = np.array(true_rc)
        used = fit.ok & ~fit.truncated
        n_new += int(used.sum())
        worst["old"] = max(worst["old"], float(np.max(np.linalg.norm(sp.rc_img[spots] - true_rc, axis=1))))
        if used.any():
            worst["new"] = max(worst["new"], float(np.max(np.linalg.norm(fit.rc[used] - true_rc[used], axis=1))))
    assert n_new >= 30
    assert worst["old"] > 1.0  # the cases are hard for the detector ...
    assert worst["new"] < 0.4 * worst["old"], worst  # ... and much less so once the surround is known


@pytest.mark.parametrize("deg", [0.0, 30.0])
def test_extent_matches_the_rendered_footprint(deg):
    u = _tilted(deg)[0]
    hl, hw = footprint_extent_mm(u, 1.0, 2.0)
    f = render_footprint((80, 80), (0.25, 0.25), np.array([[40.0, 40.0]]), u[None], np.array([1.0]), 2.0, 0.05)
    rows = np.flatnonzero(f.max(axis=1) > 0.05)
    cols = np.flatnonzero(f.max(axis=0) > 0.05)
    # u tilts along x (columns): the long extent is along the columns
    assert abs((cols.max() - cols.min()) * 0.25 / 2 - hl) < 0.3
    assert abs((rows.max() - rows.min()) * 0.25 / 2 - hw) < 0.3


def test_slices_whose_windows_made_the_fit_singular_register_without_an_exception():
    # found by the coverage benchmark: the Cholesky of a normal matrix with NaNs did not raise,
    # the solve after it did (LinAlgError out of register())
    from ctbot.study.cases import Setting, render

    for s in (Setting("fast", "ctbot-cube", 0.8, 1.0, 24.0, 401259),
              Setting("fast", "zframe", 0.8, 5.0, 22.5, 110593)):
        ct, _ = render(s)
        r = register(ct, load_design(s.design), **({"prior_z": [0.0, 0.0, 1.0]} if s.design == "zframe" else {}))
        assert r.status in ("ok", "failed", "ambiguous")


def test_a_spot_on_an_edge_the_fit_cannot_model_says_so_in_its_sigma():
    # a vertical 1 mm rod on a skin edge (a 1000 HU step through the spot, which a plane
    # cannot fit) and the same rod on flat noise: the misfit sigma tells them apart
    shape = (80, 80)
    true = np.array([[40.3, 39.8]])
    rod = 4000.0 * render_footprint(shape, SP, true, UP, np.array([1.0]), 1.0, 0.4)
    rng = np.random.default_rng(3)
    noise = rng.normal(0.0, 15.0, shape)
    cols = np.arange(shape[1])[None, :]
    edge = np.where(cols + 0.4 * np.arange(shape[0])[:, None] < 59.0, 0.0, -1000.0)  # 3 px beside the spot
    out = {}
    for name, bg in (("flat", np.zeros(shape)), ("edge", edge)):
        img = bg + rod + noise
        det = detect_spots(CTSlice(img.astype(np.float32), pixel_spacing=SP, slice_thickness=1.0), threshold=1000.0)
        assert len(det) == 1
        fit = fit_footprints(img, SP, det.rc_img, UP, np.array([1.0]), 1.0, threshold=1000.0)
        assert fit.ok[0]
        out[name] = (float(np.max(fit.misfit_sigma_px[0])), float(np.linalg.norm(fit.rc[0] - true[0])))
    assert out["flat"][0] < 0.02, out
    assert out["edge"][0] > 5 * out["flat"][0] and out["edge"][0] > 0.05, out


@pytest.mark.parametrize("slope_hu_per_mm", [20.0, 40.0, 80.0])
def test_a_saturated_spot_on_a_sloped_background_is_not_pulled_down_the_slope(slope_hu_per_mm):
    """A 6 mm rod whose core is clipped at the 12-bit ceiling, on a background ramp (a bone or
    skin edge's gradient): the plateau is flat in the image whatever the background under it,
    so the fitted plane's slope must not be taken off it (that made the centroid run down the
    slope: 0.07 px at 40 HU/mm, 0.21 px at 80 HU/mm before)."""
    true = np.array([[32.3, 31.6]])
    xx = np.mgrid[0:64, 0:64][1].astype(float)
    rod = render_footprint((64, 64), SP, true, UP, np.array([6.0]), 1.0, psf_mm=0.4)
    img = np.minimum(40.0 + slope_hu_per_mm * SP[1] * xx + 4000.0 * rod, 3071.0)
    assert (img >= 3071.0).sum() > 50  # a plateau at the ceiling
    fit = fit_footprints(img, SP, true + 0.3, UP, np.array([6.0]), 1.0)
    assert fit.ok[0]
    assert np.abs(fit.rc[0] - true[0]).max() < 0.02
