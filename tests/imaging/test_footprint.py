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
    assert np.linalg.norm(with_face.rc[0] - true[0]) < 0.01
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


def test_footprint_sigma_follows_the_scatter_of_the_centre_over_noise():
    # one vertical 1 mm rod, 1 mm slab, 40 HU white noise: the claimed sigma against the
    # centre's spread over 40 noise draws
    shape = (120, 120)
    true = np.array([[60.3, 59.8]])
    clean = -20.0 + 2500.0 * render_footprint(shape, SP, true, UP, np.array([1.0]), 1.0, 0.4)
    rng = np.random.default_rng(5)
    centres, sigmas = [], []
    for _ in range(40):
        img = clean + rng.normal(0.0, 40.0, shape)
        fit = fit_footprints(img, SP, true + rng.normal(0, 0.1, (1, 2)), UP, np.array([1.0]), 1.0, threshold=1500.0)
        assert fit.ok[0]
        centres.append(fit.rc[0])
        sigmas.append(fit.sigma_px[0])
    spread = np.std(np.asarray(centres), axis=0)[::-1]  # [col, row]
    claimed = np.median(np.asarray(sigmas), axis=0)
    assert np.all(np.isfinite(claimed))
    assert np.all(claimed > 0.6 * spread) and np.all(claimed < 1.8 * spread), (claimed, spread)
    assert np.linalg.norm(np.mean(centres, axis=0) - true[0]) < 0.01  # no bias


def test_registration_centres_on_the_fast_chain_beat_the_detector_against_truth():
    # the block, the body and the streaks of ctbot's own renderer, 0.8 mm pixels (where the
    # detector's centroid was least precise): the re-estimated centres against the truth
    d = load_design("ctbot-cube")
    from ctbot.imaging.simulate import random_pose, slice_geometry

    errs = {"old": [], "new": []}
    rng = np.random.default_rng(11)
    for seed in range(6):
        P = slice_geometry((200, 200), (0.8, 0.8))
        T = random_pose(d, rng, patient_T_slice=P, shape=(200, 200), pixel_spacing=(0.8, 0.8), slice_thickness=2.0)
        ct, truth = simulate_slice(d, T, seed=seed, shape=(200, 200), pixel_spacing=(0.8, 0.8), slice_thickness=2.0,
                                   patient_T_slice=P)
        tr = {t["rod"]: (t["row"], t["col"]) for t in truth.spots if not t.get("partial")}
        for name, kw in (("old", {"respot": None}), ("new", {})):
            r = register(ct, d, **kw)
            errs[name] += [np.hypot(m["row"] - tr[m["rod"]][0], m["col"] - tr[m["rod"]][1])
                           for m in r.matches if m["rod"] in tr]
    old, new = (np.sqrt(np.mean(np.square(errs[k]))) for k in ("old", "new"))
    assert len(errs["new"]) >= 24
    assert new < 0.75 * old, (new, old)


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
