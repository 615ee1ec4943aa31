"""The CT simulator and the DICOM writer: ground truth, physics, geometry, files, CLI.

Tolerances (stated once, used below):

- Truth spot vs intensity centroid of the rendered spot, noiseless, unclipped
  (rod at +2000 HU true): max 0.02 px, RMS 0.006 px. With the default +8000 HU rods
  clipped at 3071 HU: RMS 0.02 px (clipping after sampling is not band-limited; this
  residual is physical, a real scanner has it too).
- Spot integral vs the rod's cross-section area / cos(tilt): 1 %.
- Principal axis of an oblique spot vs the rod's projected direction: 4 degrees; its second
  moments vs those of an oblique cylinder cut by the slab, blurred: 5 %.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import shutil
import subprocess

import numpy as np
import pydicom
import pytest

from ctbot.cli import main as cli_main
from ctbot.errors import InputError
from ctbot.fiducial import builtin_design
from ctbot.transforms import invert
from ctbot.imaging.dicom_write import read_sidecar, sidecar_path, write_dicom, write_series
from ctbot.imaging.simulate import (
    HU_MAX,
    HU_MIN,
    Needle,
    SliceParams,
    SliceTruth,
    random_pose,
    simulate_series,
    simulate_slice,
    slice_geometry,
)
from ctbot.imaging.slice import CTSlice

DESIGN = builtin_design("ctbot-cube")  # the golden digests and pinned figures below were recorded with it
CLEAN = dict(noise_hu=0.0, body=False, fiducial_body=False, streaks=False, quantize=False)


def _spot_moments(ct: CTSlice, truth: SliceTruth, bg: float, w: int = 8):
    """Per truth spot: (centroid error (2,) px, covariance (2, 2) px², integral HU·px).

    Pixels nearer another truth spot than this one are left out (spots are >= 9 px apart).
    """
    rc = truth.spots_rc
    out = []
    for i, s in enumerate(truth.spots):
        r, c = int(round(s["row"])), int(round(s["col"]))
        rr, cc = np.mgrid[r - w:r + w + 1, c - w:c + w + 1]
        win = ct.pixels[r - w:r + w + 1, c - w:c + w + 1].astype(float) - bg
        d = np.hypot(rr[..., None] - rc[:, 0], cc[..., None] - rc[:, 1])
        win = win * (d.argmin(-1) == i)
        m = win.sum()
        mr, mc = (win * rr).sum() / m, (win * cc).sum() / m
        cov = np.array([[(win * (rr - mr) ** 2).sum(), (win * (rr - mr) * (cc - mc)).sum()],
                        [(win * (rr - mr) * (cc - mc)).sum(), (win * (cc - mc) ** 2).sum()]]) / m
        out.append((np.array([mr - s["row"], mc - s["col"]]), cov, m))
    return out


# --------------------------------------------------------------------------- truth vs image


@pytest.mark.parametrize("spacing, thickness, tilt", [((0.5, 0.5), 1.0, 0.0), ((0.6, 0.4), 2.0, 15.0),
                                                      ((0.5, 0.5), 3.0, 0.0)])
def test_truth_spots_are_the_centroids_of_noiseless_spots(spacing, thickness, tilt):
    errs = []
    for seed in range(6):
        ct, truth = simulate_slice(DESIGN, seed=seed, pixel_spacing=spacing, slice_thickness=thickness,
                                   gantry_tilt_deg=tilt, shape=(400, 400), rod_hu=2000.0, **CLEAN)
        assert len(truth.spots) == 6 and not any(s["partial"] for s in truth.spots)
        errs += [e for e, _, _ in _spot_moments(ct, truth, bg=-1000.0)]
    errs = np.array(errs)
    assert np.abs(errs).max() < 0.02, np.abs(errs).max()
    assert np.sqrt((errs ** 2).mean()) < 0.006


def test_clipped_spots_still_centre_on_truth():
    errs = []
    for seed in range(6):
        ct, truth = simulate_slice(DESIGN, seed=seed, shape=(400, 400), **CLEAN)
        assert ct.pixels.max() == HU_MAX  # the default +8000 HU rods saturate
        errs += [e for e, _, _ in _spot_moments(ct, truth, bg=-1000.0)]
    assert np.sqrt((np.array(errs) ** 2).mean()) < 0.02


def test_partial_volume_integral_is_the_rods_cross_section():
    """Sum of (HU - background) over a spot = (rod HU - bg) * pi r^2 / cos(tilt), in px."""
    ct, truth = simulate_slice(DESIGN, seed=3, shape=(400, 400), rod_hu=2000.0, slice_thickness=2.0,
                               pose_kwargs=dict(tilt_deg_max=35.0), **CLEAN)
    fid_T_slice = invert(truth.patient_T_fid) @ truth.patient_T_slice
    d_slice = DESIGN.directions @ fid_T_slice[:3, :3]  # rows: rod directions in the slice frame
    area_px = ct.pixel_spacing[0] * ct.pixel_spacing[1]
    tilts = []
    for s, (_, _, integral) in zip(truth.spots, _spot_moments(ct, truth, bg=-1000.0)):
        i = DESIGN.ids.index(s["rod"])
        cos_t = abs(d_slice[i, 2])
        tilts.append(math.degrees(math.acos(cos_t)))
        expected = 3000.0 * math.pi * 0.5**2 / cos_t / area_px
        assert integral == pytest.approx(expected, rel=0.01)
    assert max(tilts) > 15  # the check covered oblique cuts


def test_oblique_rods_make_elongated_spots_along_the_rod():
    ct, truth = simulate_slice(DESIGN, seed=7, slice_thickness=3.0, shape=(400, 400),
                               pose_kwargs=dict(tilt_deg_max=40.0), rod_hu=2000.0, **CLEAN)
    fid_T_slice = invert(truth.patient_T_fid) @ truth.patient_T_slice
    d_slice = DESIGN.directions @ fid_T_slice[:3, :3]
    checked = 0
    for s, (_, cov, _) in zip(truth.spots, _spot_moments(ct, truth, bg=-1000.0)):
        d = d_slice[DESIGN.ids.index(s["rod"])]
        tilt = math.degrees(math.acos(abs(d[2])))
        evals, evecs = np.linalg.eigh(cov)
        if tilt < 20:
            continue
        major = evecs[:, 1]  # (row, col) direction
        proj = np.array([d[1] / ct.pixel_spacing[0], d[0] / ct.pixel_spacing[1]])
        proj /= np.linalg.norm(proj)
        angle = math.degrees(math.acos(min(1.0, abs(float(major @ proj)))))
        assert angle < 4.0, (s["rod"], tilt, angle)
        # second moments, mm²: the cut ellipse (semi-axes r, r/cos t) swept by T tan t over
        # the slab, plus the PSF (FWHM 0.7 mm) and the pixel aperture (0.5 mm box)
        th = math.radians(tilt)
        extra = (0.7 / 2.3548) ** 2 + 0.5**2 / 12
        major_mm2 = (0.5 / math.cos(th)) ** 2 / 4 + (3.0 * math.tan(th)) ** 2 / 12 + extra
        minor_mm2 = 0.5**2 / 4 + extra
        assert evals[1] * 0.25 == pytest.approx(major_mm2, rel=0.05)
        assert evals[0] * 0.25 == pytest.approx(minor_mm2, rel=0.05)
        checked += 1
    assert checked >= 2


def test_anisotropic_pixels_scale_the_spot():
    """The same rod in 0.5 x 0.25 mm pixels spans twice as many columns as rows."""
    T = np.eye(4)
    T[:3, 3] = [-15.0, -15.0, -20.0]  # upright, centred in the image, cut at z = 20 mm of the rods
    ct, truth = simulate_slice(DESIGN, T, seed=0, pixel_spacing=(0.5, 0.25), shape=(128, 256), rod_hu=2000.0,
                               **CLEAN)
    spots = _spot_moments(ct, truth, bg=-1000.0, w=6)
    ratio = np.mean([cov[1, 1] / cov[0, 0] for _, cov, _ in spots])
    assert 2.5 < ratio < 4.5  # (0.5/0.25)^2 = 4 for the rod's own extent, less with the isotropic PSF


def test_clipping_quantisation_and_range():
    ct, truth = simulate_slice(DESIGN, seed=1, n_regions=2, noise_hu=30.0)
    px = ct.pixels
    assert px.dtype == np.float32
    assert px.max() == HU_MAX and px.min() == HU_MIN
    assert np.array_equal(px, np.rint(px))
    assert len(truth.outliers) == 2


def test_noise_level_and_correlation():
    kw = dict(seed=5, shape=(256, 256), streaks=False)
    ref, _ = simulate_slice(DESIGN, noise_hu=0.0, quantize=False, **kw)
    noisy, _ = simulate_slice(DESIGN, noise_hu=15.0, quantize=False, **kw)
    corr, _ = simulate_slice(DESIGN, noise_hu=15.0, noise_corr_mm=1.5, quantize=False, **kw)
    flat = (ref.pixels > -200) & (ref.pixels < 500)  # body and block, away from clipping
    for img in (noisy, corr):
        n = (img.pixels - ref.pixels)[flat]
        assert n.std() == pytest.approx(15.0, rel=0.05)
    d_white = noisy.pixels - ref.pixels
    d_corr = corr.pixels - ref.pixels
    lag1 = lambda d: np.corrcoef(d[100:200, 100:199].ravel(), d[100:200, 101:200].ravel())[0, 1]  # noqa: E731
    assert abs(lag1(d_white)) < 0.05 and lag1(d_corr) > 0.5


# --------------------------------------------------------------------------- clutter and needles


def test_outliers_are_where_truth_says():
    ct, truth = simulate_slice(DESIGN, seed=21, n_blobs=8, n_needles=6, n_regions=3, noise_hu=0.0, streaks=False)
    kinds = [o["kind"] for o in truth.outliers]
    assert kinds.count("blob") == 8 and kinds.count("needle") == 6 and kinds.count("region") == 3
    rc_rods = truth.spots_rc
    px = ct.pixels
    for o in truth.outliers:
        r, c = int(round(o["row"])), int(round(o["col"]))
        assert np.min(np.hypot(*(rc_rods - [o["row"], o["col"]]).T)) > 4.0  # kept apart from the rods
        local = px[max(r - 2, 0):r + 3, max(c - 2, 0):c + 3]
        if o["kind"] == "region":
            if o["shape"] == "solid":
                assert px[r, c] > 2000
            else:  # bone: cortical shell above 2000 HU, cancellous inside
                assert px[r, c] < 1000
        elif o.get("shape") == "line":
            (r0, c0), (r1, c1) = o["rc_ends"]
            t = np.linspace(0.1, 0.9, 20)
            vals = px[np.rint(r0 + t * (r1 - r0)).astype(int), np.rint(c0 + t * (c1 - c0)).astype(int)]
            assert np.median(vals) > 1000
        elif o.get("shape") == "rod-like":
            assert local.max() >= 3000  # looks like a rod: saturated
        elif o.get("shape") == "spot":  # a needle across the slab, 0.5-1.5 mm
            assert local.max() > 1500
        else:  # sphere
            assert local.max() > 500


def test_rodlike_blobs_centre_on_their_truth():
    ct, truth = simulate_slice(DESIGN, seed=4, n_blobs=10, n_needles=4, rod_hu=2000.0, **CLEAN)
    for shape, n_min, tol in (("rod-like", 4, 0.02), ("spot", 2, 0.06)):  # needles are steel: clipped
        fake = SliceTruth(truth.design_name, truth.patient_T_fid, truth.patient_T_slice, truth.pixel_spacing,
                          truth.slice_thickness,
                          spots=[dict(o, rod=str(i)) for i, o in enumerate(truth.outliers) if o.get("shape") == shape])
        errs = [e for e, _, _ in _spot_moments(ct, fake, bg=-1000.0, w=6)]
        assert len(errs) >= n_min
        assert np.abs(errs).max() < tol, shape


def test_clutter_radius_puts_clutter_near_the_fiducial():
    ct, truth = simulate_slice(DESIGN, seed=2, n_blobs=6, clutter_radius_mm=30.0)
    centre = truth.spots_rc.mean(axis=0)
    d_mm = [np.hypot((o["row"] - centre[0]) * 0.5, (o["col"] - centre[1]) * 0.5) for o in truth.outliers]
    assert len(d_mm) == 6 and max(d_mm) < 30.0 + 15.0


def test_missing_rods_are_not_rendered():
    T = random_pose(DESIGN, 8)
    full, t_full = simulate_slice(DESIGN, T, seed=8, **CLEAN)
    miss, t_miss = simulate_slice(DESIGN, T, seed=8, missing_rods=["b", "e"], **CLEAN)
    assert t_miss.spot_rods == ["a", "c", "d", "f"] and t_miss.missing_rods == ["b", "e"]
    for s in t_full.spots:
        r, c = int(round(s["row"])), int(round(s["col"]))
        assert full.pixels[r, c] > 2000
        assert (miss.pixels[r, c] > 2000) == (s["rod"] not in ("b", "e"))


def test_needle_across_and_in_plane():
    ct0, truth0 = simulate_slice(DESIGN, seed=9)
    P = truth0.patient_T_slice
    centre = P[:3, :3] @ np.array([60.0, 200.0, 0.0]) + P[:3, 3]  # a point on the plane, inside the body
    # across: a needle 30 degrees off the slice normal, tip 10 mm beyond the plane
    axis = P[:3, :3] @ np.array([math.sin(math.radians(30)), 0.0, math.cos(math.radians(30))])
    nd = Needle(tip_patient=centre + 10 * axis, entry_patient=centre - 50 * axis)
    ct, truth = simulate_slice(DESIGN, truth0.patient_T_fid, seed=9, needle=nd)
    n = truth.needle
    assert n["seen"] == "across" and not n["tip_in_slab"]
    assert n["rc"] == pytest.approx([200.0 / 0.5, 60.0 / 0.5])
    assert ct.pixels[400, 120] == HU_MAX and ct0.pixels[400, 120] < 500
    # in plane: tip inside the slab
    axis = P[:3, :3] @ np.array([0.0, -1.0, 0.0])
    ct, truth = simulate_slice(DESIGN, truth0.patient_T_fid, seed=9,
                               needle={"tip": centre, "entry": centre - 40 * axis, "diameter_mm": 1.2})
    n = truth.needle
    assert n["seen"] == "in_plane" and n["tip_in_slab"]
    assert n["tip_rc"] == pytest.approx([400.0, 120.0])
    assert np.median(ct.pixels[402:470, 120]) > 2000 and ct.pixels[390, 120] < 1000  # shaft behind the tip only


# --------------------------------------------------------------------------- poses and series


def test_random_pose_is_plausible_and_cuts_every_rod():
    for seed in range(20):
        T = random_pose(DESIGN, seed, tilt_deg_max=30.0)
        assert np.allclose(T[:3, :3].T @ T[:3, :3], np.eye(3)) and np.linalg.det(T[:3, :3]) > 0
        assert T[2, 2] >= math.cos(math.radians(30.0)) - 1e-12
        _, truth = simulate_slice(DESIGN, T, seed=seed, shape=(512, 512), **CLEAN)
        assert truth.spot_rods == DESIGN.ids and not any(s["partial"] for s in truth.spots)
        assert np.all((truth.spots_rc > 4) & (truth.spots_rc < 507))


def test_random_pose_min_rods_allows_partial_cuts():
    counts = []
    for seed in range(30):
        T = random_pose(DESIGN, seed, min_rods=3)
        _, truth = simulate_slice(DESIGN, T, seed=seed, **CLEAN, shape=(512, 512))
        full = [s for s in truth.spots if not s["partial"]]
        assert len(full) >= 3
        counts.append(len(full))
    assert min(counts) < 6  # some of them are partial cuts


def test_truth_spots_lie_on_the_rods_and_in_the_plane():
    """Independent of Design.intersect_plane: back to patient coordinates, onto the rod lines."""
    ct, truth = simulate_slice(DESIGN, seed=12, gantry_tilt_deg=-18.0, pixel_spacing=(0.7, 0.45), **CLEAN)
    p = ct.rc_to_patient(truth.spots_rc)
    assert np.allclose(ct.patient_to_slice(p)[:, 2], 0.0, atol=1e-9)
    for s, q in zip(truth.spots, p):
        rod = DESIGN.rods[DESIGN.ids.index(s["rod"])]
        a = truth.patient_T_fid[:3, :3] @ rod.start + truth.patient_T_fid[:3, 3]
        u = truth.patient_T_fid[:3, :3] @ rod.direction
        off = (q - a) - ((q - a) @ u) * u
        assert np.linalg.norm(off) < 1e-9
        assert s["lambda_mm"] == pytest.approx((q - a) @ u)


def test_series_geometry_uids_and_consistent_clutter():
    vol = simulate_series(DESIGN, n_slices=5, spacing_mm=2.0, seed=3, gantry_tilt_deg=15.0, shape=(256, 256),
                          n_blobs=10)
    assert len(vol) == 5
    P = [ct.patient_T_slice for ct, _ in vol]
    for k in range(4):
        assert np.allclose(P[k + 1][:3, 3] - P[k][:3, 3], [0.0, 0.0, 2.0])  # the table moves along z
        assert np.allclose(P[k + 1][:3, :3], P[0][:3, :3])
        assert (P[k + 1][:3, 3] - P[k][:3, 3]) @ P[0][:3, 2] == pytest.approx(2.0 * math.cos(math.radians(15)))
    centre = vol[2][0].rc_to_patient([[127.5, 127.5]])[0]
    assert np.allclose(centre, [0.0, 0.0, 0.0])  # the central slice is the given plane
    assert len({ct.series_uid for ct, _ in vol}) == 1 and len({ct.study_uid for ct, _ in vol}) == 1
    assert len({ct.instance_uid for ct, _ in vol}) == 5
    assert len({ct.pixels.tobytes() for ct, _ in vol}) == 5
    assert all(np.allclose(t.patient_T_fid, vol[0][1].patient_T_fid) for _, t in vol)
    # the same 3-D blobs: a blob is seen in a slice iff its centre is within its radius of the slab
    seen = [{tuple(o["centre_patient"]) for o in t.outliers} for _, t in vol]
    assert any(len(s) > 0 for s in seen) and len(set().union(*seen)) <= 10
    for (ct, t), s in zip(vol, seen):
        for o in t.outliers:
            z = ct.patient_to_slice([o["centre_patient"]])[0, 2]
            assert abs(z) <= ct.slice_thickness / 2 + o["diameter_mm"] / 2 + 8.0  # rod-like ones are long


def test_same_seed_same_slice_other_seed_other_slice():
    a = simulate_slice(DESIGN, seed=17, n_blobs=3, n_needles=2, n_regions=1)
    b = simulate_slice(DESIGN, seed=17, n_blobs=3, n_needles=2, n_regions=1)
    c = simulate_slice(DESIGN, seed=18, n_blobs=3, n_needles=2, n_regions=1)
    assert np.array_equal(a[0].pixels, b[0].pixels)
    assert json.dumps(a[1].to_dict()) == json.dumps(b[1].to_dict())
    assert a[0].instance_uid == b[0].instance_uid and a[0].instance_uid != c[0].instance_uid
    assert not np.allclose(a[1].patient_T_fid, c[1].patient_T_fid)
    g = np.random.default_rng(17)
    d = simulate_slice(DESIGN, seed=g, n_blobs=3)
    assert d[1].params["seed"] is None  # a Generator: no integer seed to record


def test_slice_geometry_tilt_convention():
    T = slice_geometry((512, 512), (0.5, 0.5), slice_z=30.0, gantry_tilt_deg=20.0)
    t = math.radians(20.0)
    assert np.allclose(T[:3, 0], [1, 0, 0]) and np.allclose(T[:3, 1], [0, math.cos(t), math.sin(t)])
    ct = CTSlice(np.zeros((512, 512), np.float32), (0.5, 0.5), patient_T_slice=T)
    assert np.allclose(ct.rc_to_patient([[255.5, 255.5]]), [[0.0, 0.0, 30.0]])


# --------------------------------------------------------------------------- bad input


@pytest.mark.parametrize("kwargs, match", [
    (dict(shape=(4, 512)), r"`shape` must be 2 integers"),
    (dict(shape=(512.5, 512)), r"`shape` must be 2 integers"),
    (dict(pixel_spacing=(0.5, -1)), r"`pixel_spacing` must be 2 positive numbers"),
    (dict(pixel_spacing=(0.5,)), r"`pixel_spacing` must be 2 positive numbers"),
    (dict(slice_thickness=0.0), r"`slice_thickness` must be > 0"),
    (dict(slice_thickness=float("nan")), r"`slice_thickness` must be finite"),
    (dict(gantry_tilt_deg=60.0), r"`gantry_tilt_deg` must be within \[-45, 45\]"),
    (dict(noise_hu=-1.0), r"`noise_hu` must be >= 0"),
    (dict(blur_mm="wide"), r"`blur_mm` must be a number"),
    (dict(n_blobs=-1), r"`n_blobs` must be between 0 and 1000"),
    (dict(n_needles=2.5), r"`n_needles` must be an integer"),
    (dict(missing_rods=["z"]), r"`missing_rods` \['z'\] are not rods of design 'ctbot-cube'"),
    (dict(seed=-3), r"`seed` must be >= 0"),
    (dict(seed="x"), r"`seed` must be an int or a numpy.random.Generator"),
    (dict(patient_T_slice=np.eye(4), slice_z=3.0), r"either `patient_T_slice` or `slice_z`"),
    (dict(patient_T_slice=np.eye(3)), r"`patient_T_slice` must have shape \(4, 4\)"),
    (dict(needle={"tip": [0, 0, 0]}), r"needle needs 'tip' and 'entry'"),
    (dict(needle={"tip": [0, 0, 0], "entry": [0, 0, 0.5]}), r"at least 1 mm apart"),
    (dict(needle={"tip": [0, 0, 0], "entry": [0, 0, 9], "gauge": 18}), r"unknown keys \['gauge'\]"),
])
def test_bad_parameters_are_refused_clearly(kwargs, match):
    with pytest.raises(InputError, match=match):
        simulate_slice(DESIGN, **kwargs)


def test_bad_pose_and_impossible_requests():
    bad = np.eye(4)
    bad[0, 0] = 2.0
    with pytest.raises(InputError, match=r"`patient_T_fid` must be a rigid transform: the rotation part is not orthonormal"):
        simulate_slice(DESIGN, bad)
    with pytest.raises(InputError, match=r"`min_rods` must be between 1 and 6"):
        random_pose(DESIGN, 0, min_rods=7)
    with pytest.raises(InputError, match=r"no pose found in 50 tries"):
        random_pose(DESIGN, 0, shape=(16, 16), max_tries=50)
    with pytest.raises(InputError, match=r"`pose_kwargs` only applies"):
        simulate_slice(DESIGN, np.eye(4), pose_kwargs=dict(min_rods=3))
    with pytest.raises(InputError, match=r"`n_slices` must be between 1"):
        simulate_series(DESIGN, n_slices=0, spacing_mm=1.0)


# --------------------------------------------------------------------------- parameters


def test_params_object_and_keyword_overrides_render_the_same():
    kw = dict(seed=3, shape=(128, 128))
    by_kw = simulate_slice(DESIGN, **kw, noise_hu=5.0, n_blobs=3, streaks=False)
    by_params = simulate_slice(DESIGN, **kw, params=SliceParams(noise_hu=5.0, n_blobs=3, streaks=False))
    mixed = simulate_slice(DESIGN, **kw, params=SliceParams(noise_hu=5.0, n_blobs=1, streaks=False), n_blobs=3)
    for ct, truth in (by_params, mixed):
        assert np.array_equal(ct.pixels, by_kw[0].pixels)
        assert json.dumps(truth.to_dict()) == json.dumps(by_kw[1].to_dict())
    vol_kw = simulate_series(DESIGN, n_slices=2, spacing_mm=1.0, seed=4, shape=(96, 96), n_regions=1)
    vol_p = simulate_series(DESIGN, n_slices=2, spacing_mm=1.0, seed=4, shape=(96, 96), params=SliceParams(n_regions=1))
    assert all(np.array_equal(a.pixels, b.pixels) for (a, _), (b, _) in zip(vol_kw, vol_p))
    p = SliceParams(n_blobs=3, missing_rods=["b"], supersample=4)
    assert {k: by_kw[1].params[k] for k in p.names()} == SliceParams(noise_hu=5, n_blobs=3, streaks=False).to_dict()
    assert p.missing_rods == ("b",) and p.supersample == 5 and p.to_dict()["missing_rods"] == ["b"]
    assert dataclasses.replace(p, n_blobs=1) == p.replace(n_blobs=1) and p.replace(n_blobs=1).n_blobs == 1
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.n_blobs = 4  # type: ignore[misc]


@pytest.mark.parametrize("call, match", [
    (lambda: simulate_slice(DESIGN, n_blob=2),
     r"unknown simulator parameter\(s\) \['n_blob'\]; SliceParams fields: noise_hu, .*, n_blobs, "),
    (lambda: simulate_slice(DESIGN, n_slices=3), r"unknown simulator parameter\(s\) \['n_slices'\]"),
    (lambda: simulate_series(DESIGN, n_slices=2, spacing_mm=1.0, nois_hu=1.0), r"\['nois_hu'\]"),
    (lambda: simulate_slice(DESIGN, params={"noise_hu": 0.0}), r"`params` must be a SliceParams, got dict"),
    (lambda: SliceParams(supersample=0), r"`supersample` must be between 1 and 31, got 0"),
    (lambda: SliceParams(clutter_radius_mm=0), r"`clutter_radius_mm` must be > 0, got 0"),
    (lambda: SliceParams(rod_hu=float("inf")), r"`rod_hu` must be finite"),
    (lambda: SliceParams(missing_rods=5), r"`missing_rods` must be rod ids"),
    (lambda: SliceParams().replace(streak_hu=-2), r"`streak_hu` must be >= 0, got -2"),
])
def test_bad_params_and_unknown_keywords_are_refused_by_name(call, match):
    with pytest.raises(InputError, match=match):
        call()


# Digests of pixels + truth of small renders, recorded with the single-module simulator
# before it became a package (identical after). They pin the fast renderer bit for bit:
# a change here means the output changed; if on purpose, record the new digests.
GOLDEN = {
    "clutter": ("slice", dict(seed=11, shape=(160, 160), n_blobs=3, n_needles=2, n_regions=1), "c7a0b00dff8fe473"),
    "tilt-aniso": ("slice", dict(seed=12, shape=(96, 128), gantry_tilt_deg=-18.0, pixel_spacing=(0.7, 0.45),
                                 slice_thickness=2.0, noise_corr_mm=1.0, supersample=4), "223ea9605af9d9b9"),
    "needle": ("slice", dict(seed=9, shape=(128, 128), needle={"tip": [5.0, 10.0, 0.3], "entry": [-25.0, -30.0, 8.0]}),
               "17f3064230629367"),
    "series": ("series", dict(seed=4, shape=(96, 96), n_slices=3, spacing_mm=1.5, gantry_tilt_deg=10.0, n_blobs=4,
                              missing_rods=["c"]), "202050cf0c5565da"),
}


@pytest.mark.parametrize("name", sorted(GOLDEN))
def test_renders_are_bit_identical_to_the_recorded_ones(name):
    kind, kw, expected = GOLDEN[name]
    res = [simulate_slice(DESIGN, **kw)] if kind == "slice" else simulate_series(DESIGN, **kw)
    h = hashlib.sha256()
    for ct, truth in res:
        h.update(ct.pixels.tobytes())
        h.update(json.dumps(truth.to_dict(), sort_keys=True).encode())
    assert h.hexdigest()[:16] == expected


# --------------------------------------------------------------------------- DICOM


def _ds_geometry(ds):
    ipp = np.array(ds.ImagePositionPatient, float)
    iop = np.array(ds.ImageOrientationPatient, float)
    ps = np.array(ds.PixelSpacing, float)
    return ipp, iop, ps


def test_dicom_round_trip_pixels_and_oblique_anisotropic_geometry(tmp_path):
    ct, truth = simulate_slice(DESIGN, seed=6, gantry_tilt_deg=17.0, pixel_spacing=(0.7, 0.45), shape=(300, 420),
                               n_blobs=2)
    path = write_dicom(ct, tmp_path / "s.dcm", truth=truth, instance_number=7)
    ds = pydicom.dcmread(path)
    assert ds.file_meta.TransferSyntaxUID == pydicom.uid.ExplicitVRLittleEndian
    assert ds.SOPClassUID == "1.2.840.10008.5.1.4.1.1.2" and ds.file_meta.MediaStorageSOPClassUID == ds.SOPClassUID
    assert (ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation) == (16, 12, 11, 0)
    assert (ds.Rows, ds.Columns, int(ds.InstanceNumber)) == (300, 420, 7)
    hu = ds.pixel_array.astype(float) * float(ds.RescaleSlope) + float(ds.RescaleIntercept)
    assert np.array_equal(hu, ct.pixels)
    assert float(ds.SliceThickness) == 1.0 and float(ds.GantryDetectorTilt) == pytest.approx(17.0)
    assert (ds.StudyInstanceUID, ds.SeriesInstanceUID, ds.SOPInstanceUID) == (ct.study_uid, ct.series_uid,
                                                                             ct.instance_uid)
    ipp, iop, ps = _ds_geometry(ds)
    assert ps.tolist() == [0.7, 0.45]
    rc = np.array([[0.0, 0.0], [299.0, 0.0], [0.0, 419.0], [123.4, 321.9]])
    p = ipp + rc[:, 1:2] * ps[1] * iop[:3] + rc[:, 0:1] * ps[0] * iop[3:6]
    assert np.allclose(p, ct.rc_to_patient(rc), atol=1e-9)
    # the truth spots, via the file's own geometry, lie on the rods of the sidecar's pose
    side = read_sidecar(path)
    T = np.array(side["patient_T_fid"])
    for s in side["spots"]:
        q = ipp + s["col"] * ps[1] * iop[:3] + s["row"] * ps[0] * iop[3:6]
        rod = DESIGN.rods[DESIGN.ids.index(s["rod"])]
        a, u = T[:3, :3] @ rod.start + T[:3, 3], T[:3, :3] @ rod.direction
        assert np.linalg.norm((q - a) - ((q - a) @ u) * u) < 1e-6


def test_sidecar_holds_the_truth(tmp_path):
    ct, truth = simulate_slice(DESIGN, seed=2, shape=(128, 128), n_needles=1)
    path = write_dicom(ct, tmp_path / "slice.dcm", truth=truth)
    assert sidecar_path(path).name == "slice.dcm.json"
    side = read_sidecar(path)
    assert side["design"] == "ctbot-cube"
    assert np.allclose(side["patient_T_fid"], truth.patient_T_fid)
    assert np.allclose(side["patient_T_slice"], ct.patient_T_slice)
    assert [(s["rod"], s["row"], s["col"]) for s in side["spots"]] == [(s["rod"], s["row"], s["col"]) for s in truth.spots]
    assert side["outliers"] == truth.outliers and side["params"]["seed"] == 2 and side["params"]["noise_hu"] == 15.0
    assert side["dicom"]["sop_instance_uid"] == ct.instance_uid
    back = SliceTruth.from_dict(side)
    assert np.array_equal(back.spots_rc, truth.spots_rc)
    # no truth, no sidecar; sidecar=False, no sidecar
    write_dicom(ct, tmp_path / "b.dcm")
    write_dicom(ct, tmp_path / "c.dcm", truth=truth, sidecar=False)
    assert not sidecar_path(tmp_path / "b.dcm").exists() and not sidecar_path(tmp_path / "c.dcm").exists()


@pytest.mark.skipif(shutil.which("dcmdump") is None, reason="dcmtk's dcmdump is not installed")
def test_dcmdump_reads_the_files_without_warnings(tmp_path):
    ct, truth = simulate_slice(DESIGN, seed=1, gantry_tilt_deg=10.0, pixel_spacing=(0.6, 0.5), shape=(200, 240))
    path = write_dicom(ct, tmp_path / "s.dcm", truth=truth)
    out = subprocess.run(["dcmdump", str(path)], capture_output=True, text=True)
    lines = (out.stdout + out.stderr).splitlines()
    assert out.returncode == 0
    assert not [ln for ln in lines if ln.startswith(("W:", "E:"))], lines
    assert any("CTImageStorage" in ln for ln in lines) and any("ImagePositionPatient" in ln for ln in lines)


@pytest.mark.skipif(shutil.which("dciodvfy") is None, reason="dicom3tools' dciodvfy is not installed")
def test_dciodvfy_finds_no_errors_or_warnings(tmp_path):
    ct, truth = simulate_slice(DESIGN, seed=1, gantry_tilt_deg=-12.0, shape=(128, 128))
    path = write_dicom(ct, tmp_path / "s.dcm", truth=truth)
    out = subprocess.run(["dciodvfy", str(path)], capture_output=True, text=True)
    lines = (out.stdout + out.stderr).splitlines()
    assert "CTImage" in lines[0]
    assert not [ln for ln in lines if ln.startswith(("Error", "Warning"))], lines


def test_write_series_numbers_files_and_shares_uids(tmp_path):
    vol = simulate_series(DESIGN, n_slices=3, spacing_mm=1.5, seed=4, shape=(96, 96))
    paths = write_series(vol, tmp_path / "vol")
    assert [p.name for p in paths] == ["IM0001.dcm", "IM0002.dcm", "IM0003.dcm"]
    dss = [pydicom.dcmread(p) for p in paths]
    assert [int(d.InstanceNumber) for d in dss] == [1, 2, 3]
    assert len({d.SeriesInstanceUID for d in dss}) == 1 and len({d.FrameOfReferenceUID for d in dss}) == 1
    assert len({d.SOPInstanceUID for d in dss}) == 3
    z = [float(d.ImagePositionPatient[2]) for d in dss]
    assert np.allclose(np.diff(z), 1.5)
    assert all(sidecar_path(p).exists() for p in paths)


def test_writer_refuses_what_it_cannot_store(tmp_path):
    ct = CTSlice(np.full((16, 16), 5000.0, np.float32), (0.5, 0.5), 1.0)
    with pytest.raises(InputError, match=r"outside the 12-bit range \[-1024, 3071\] HU; pass clip=True"):
        write_dicom(ct, tmp_path / "a.dcm")
    p = write_dicom(ct, tmp_path / "a.dcm", clip=True)
    assert int(pydicom.dcmread(p).pixel_array.max()) == 4095
    mr = CTSlice(np.zeros((16, 16), np.float32), (0.5, 0.5), modality="MR", is_hu=False)
    with pytest.raises(InputError, match=r"writes CT slices in HU, got modality 'MR'"):
        write_dicom(mr, tmp_path / "b.dcm")
    nan = CTSlice(np.full((16, 16), np.nan, np.float32), (0.5, 0.5))
    with pytest.raises(InputError, match=r"NaN or infinite"):
        write_dicom(nan, tmp_path / "c.dcm")
    with pytest.raises(InputError, match=r"cannot write DICOM file"):
        write_dicom(CTSlice(np.zeros((16, 16), np.float32)), tmp_path / "no" / "such" / "d.dcm")


# --------------------------------------------------------------------------- CLI


def test_cli_writes_slice_and_sidecar(tmp_path, capsys):
    out = tmp_path / "a.dcm"
    rc = cli_main(["simulate", str(out), "--seed", "5", "--blobs", "3", "--needles", "2", "--size", "200", "256",
                   "--spacing", "0.6", "0.5", "--tilt", "8"])
    cap = capsys.readouterr()
    assert rc == 0 and cap.out.strip() == str(out)
    assert "wrote 1 slice(s) of ctbot-facecube" in cap.err and "outliers 5" in cap.err  # the default design
    ds = pydicom.dcmread(out)
    assert (ds.Rows, ds.Columns) == (200, 256) and [float(v) for v in ds.PixelSpacing] == [0.6, 0.5]
    side = read_sidecar(out)
    assert len(side["outliers"]) == 5 and side["params"]["seed"] == 5
    # a given pose is used as given
    pose = np.array(side["patient_T_fid"])
    (tmp_path / "pose.json").write_text(json.dumps({"patient_T_fid": pose.tolist()}))
    rc = cli_main(["simulate", str(tmp_path / "b.dcm"), "--pose", str(tmp_path / "pose.json"), "--seed", "9"])
    assert rc == 0 and np.allclose(read_sidecar(tmp_path / "b.dcm")["patient_T_fid"], pose)


def test_cli_series_writes_a_directory(tmp_path, capsys):
    out = tmp_path / "vol"
    rc = cli_main(["simulate", str(out), "--series", "4", "--slice-spacing", "2", "--size", "128", "128"])
    cap = capsys.readouterr()
    assert rc == 0 and len(cap.out.split()) == 4
    assert sorted(p.name for p in out.iterdir() if p.suffix == ".dcm") == [f"IM000{k}.dcm" for k in range(1, 5)]


@pytest.mark.parametrize("argv, match", [
    (["--spacing", "0", "1"], r"`pixel_spacing` must be 2 positive numbers"),
    (["--fiducial", "/no/such/design.json"], r"design file not found"),
    (["--pose", "/no/such/pose.json"], r"pose file not found"),
    (["--missing", "q"], r"`missing_rods` \['q'\] are not rods"),
    (["--slice-spacing", "2"], r"--slice-spacing needs --series N"),
    (["--series", "0"], r"--series must be >= 1"),
    (["--seed", "-1"], r"--seed must be >= 0"),
])
def test_cli_bad_arguments_exit_2_with_a_message(tmp_path, capsys, argv, match):
    rc = cli_main(["simulate", str(tmp_path / "x.dcm"), *argv])
    err = capsys.readouterr().err
    assert rc == 2
    assert __import__("re").search(match, err), err


def test_cli_bad_pose_file(tmp_path, capsys):
    (tmp_path / "pose.json").write_text('{"patient_T_fid": [[1, 0], [0, 1]]}')
    rc = cli_main(["simulate", str(tmp_path / "x.dcm"), "--pose", str(tmp_path / "pose.json")])
    assert rc == 2 and "`patient_T_fid` must have shape (4, 4)" in capsys.readouterr().err
    (tmp_path / "pose.json").write_text("{not json")
    rc = cli_main(["simulate", str(tmp_path / "x.dcm"), "--pose", str(tmp_path / "pose.json")])
    assert rc == 2 and "not valid JSON" in capsys.readouterr().err
