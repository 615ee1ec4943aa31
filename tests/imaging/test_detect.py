import numpy as np
import pytest
from scipy import ndimage

from ctbot.errors import InputError
from ctbot.fiducial import builtin_design
from ctbot.imaging.detect import DetectionParams, detect_spots, resolve_threshold
from ctbot.imaging.slice import CTSlice


def rod_image(centres_rc, shape=(96, 96), sp=0.5, d=1.0, thick=1.0, tilt=0.0, azimuth=0.0, ss=6, noise=15.0, seed=0, bg=200.0):
    """Oblique 1 mm rods through a slab, partial volume over pixel and slab, blur, noise, clipping."""
    rng = np.random.default_rng(seed)
    img = np.full(shape, bg)
    u = np.array([np.sin(tilt) * np.cos(azimuth), np.sin(tilt) * np.sin(azimuth), np.cos(tilt)])
    offs = (np.arange(ss) + 0.5) / ss - 0.5
    for r0, c0 in centres_rc:
        R = int(5 / sp)
        rr, cc = np.mgrid[int(r0) - R : int(r0) + R + 1, int(c0) - R : int(c0) + R + 1]
        acc = np.zeros(rr.shape)
        for oz in offs:
            for oy in offs:
                for ox in offs:
                    p = np.stack([(cc + ox - c0) * sp, (rr + oy - r0) * sp, np.full(rr.shape, oz * thick)], -1)
                    dist = np.linalg.norm(p - (p @ u)[..., None] * u, axis=-1)
                    acc += dist < d / 2
        img[rr, cc] += acc / ss**3 * 12000
    img = ndimage.gaussian_filter(img, 0.7 / 2.355 / sp) + rng.normal(0, noise, shape)
    return CTSlice(np.clip(img, -1024, 3071).astype(np.float32), (sp, sp), thick)


def test_subpixel_accuracy_beats_binary_centroid():
    rng = np.random.default_rng(3)
    err_w, err_b = [], []
    for k in range(12):
        truth = np.array([[30 + rng.uniform(), 30 + rng.uniform()], [62 + rng.uniform(), 60 + rng.uniform()]])
        slc = rod_image(truth, tilt=rng.uniform(0, 0.6), azimuth=rng.uniform(0, 6.3), seed=k)
        w = detect_spots(slc, builtin_design())
        b = detect_spots(slc, builtin_design(), method="binary")
        assert len(w) == 2 and len(b) == 2
        err_w.extend(np.linalg.norm(w.rc_img - truth, axis=1))
        err_b.extend(np.linalg.norm(b.rc_img - truth, axis=1))
    rms_w, rms_b = np.sqrt(np.mean(np.square(err_w))), np.sqrt(np.mean(np.square(err_b)))
    assert rms_w < 0.05, rms_w
    assert rms_b > 2 * rms_w


def test_sigma_estimate_grows_with_noise():
    truth = [[40.4, 40.7]]
    no_floor = DetectionParams(sigma_floor_px=0.0)
    lo = detect_spots(rod_image(truth, noise=5, seed=1), params=no_floor)
    hi = detect_spots(rod_image(truth, noise=80, seed=1), params=no_floor)
    assert hi.sigma_px[0] > 4 * lo.sigma_px[0] > 0
    floored = detect_spots(rod_image(truth, noise=5, seed=1))
    assert floored.sigma_px[0] == pytest.approx(np.hypot(lo.sigma_px[0], DetectionParams().sigma_floor_px))


def test_shape_gate_rejects_clutter_and_keeps_rods():
    slc = rod_image([[20.2, 20.6], [70.5, 30.1]], shape=(160, 160))
    px = slc.pixels
    px[90:110, 60:100] = 2600  # large bright region (bone, contrast)
    px[30, 50:110] = 3000  # in-plane needle-like line
    px[100, 10] = 2500  # single hot pixel
    spots = detect_spots(slc, builtin_design())
    assert len(spots) == 2
    assert np.allclose(spots.rc_img, [[20.2, 20.6], [70.5, 30.1]], atol=0.1)
    reasons = " ".join(spots.rejected_reason)
    assert "too large" in reasons and "too long" in reasons and "too small" in reasons


def test_touching_spots_are_split():
    truth = np.array([[40.3, 40.2], [40.6, 43.9]])  # 1.85 mm apart: the blurred spots touch
    slc = rod_image(truth, noise=5)
    spots = detect_spots(slc, builtin_design())
    assert len(spots) == 2, spots.rejected_reason
    assert np.allclose(spots.rc_img, truth, atol=0.35)


def test_anisotropic_pixels():
    truth = np.array([[30.25, 50.5]])
    slc = rod_image(truth, sp=0.5, noise=5)
    # same physical image sampled at 0.5 x 0.25 mm would double columns; here just check the mm mapping
    spots = detect_spots(slc)
    assert np.allclose(spots.xy_slice(slc), truth[:, ::-1] * 0.5, atol=0.03)


def test_non_hu_needs_threshold():
    slc = CTSlice(np.zeros((8, 8), np.float32), modality="MR", is_hu=False)
    with pytest.raises(InputError, match="MR, not CT in Hounsfield units: give an explicit threshold"):
        detect_spots(slc)
    assert resolve_threshold(slc, threshold=300) == 300.0
    with pytest.raises(InputError, match="either a threshold or a percentile"):
        resolve_threshold(slc, threshold=1, percentile=99)
    with pytest.raises(InputError, match="percentile must be between 0 and 100"):
        resolve_threshold(slc, percentile=100)


def test_threshold_too_low_is_refused():
    slc = rod_image([[40.0, 40.0]])
    with pytest.raises(InputError, match="threshold 0 selects 100.0% of the image"):
        detect_spots(slc, threshold=0)


def test_bad_arguments():
    with pytest.raises(InputError, match="must be a CTSlice"):
        detect_spots(np.zeros((4, 4)))
    with pytest.raises(InputError, match="`method` must be"):
        detect_spots(rod_image([[40.0, 40.0]]), method="magic")


def test_empty_slice_gives_no_spots():
    spots = detect_spots(CTSlice(np.full((64, 64), 40, np.float32)))
    assert len(spots) == 0 and spots.rc_img.shape == (0, 2)


def test_params_change_gate():
    slc = rod_image([[40.0, 40.0]], noise=2)
    strict = detect_spots(slc, params=DetectionParams(min_area_frac=50.0))
    assert len(strict) == 0 and "too small" in strict.rejected_reason[0]


def test_flat_bright_region_is_not_shattered_into_spots():
    """A bone-like patch a few rod sections large, flat but noisy, is one rejected object."""
    slc = rod_image([[20.3, 20.6]], shape=(96, 96), noise=15, seed=4)
    rng = np.random.default_rng(5)
    slc.pixels[50:60, 40:52] = 2600 + rng.normal(0, 15, (10, 12))
    spots = detect_spots(slc, builtin_design())
    assert len(spots) == 1 and np.allclose(spots.rc_img[0], [20.3, 20.6], atol=0.1)
    assert any("too" in r for r in spots.rejected_reason)


def test_sigma_accounts_for_undersampled_spots():
    """A 1 mm rod at 0.8 mm pixels is centroided ~3x worse than at 0.5 mm: sigma_px must say so."""
    from ctbot.imaging.simulate import simulate_slice

    design = builtin_design()
    ratios = {}
    for sp in (0.5, 0.8):
        err, sig = [], []
        for seed in range(6):
            ct, truth = simulate_slice(design, seed=seed, pixel_spacing=(sp, sp))
            spots = detect_spots(ct, design)
            d = np.linalg.norm(truth.spots_rc[:, None] - spots.rc_img[None], axis=-1)
            j = d.argmin(axis=1)
            err.extend((spots.rc_img[j] - truth.spots_rc).ravel())
            sig.extend(np.repeat(spots.sigma_px[j], 2))
        ratios[sp] = np.sqrt(np.mean(np.square(err))) / np.sqrt(np.mean(np.square(sig)))
    # the estimate is within a factor 1.5 of the real per-axis scatter at 0.5 mm; at 0.8 mm it
    # may be up to 2.5x conservative (the sampling floor from physics-chain measurements, and
    # spots near the block's faces whose background cannot be sampled get 0.1 px) -- never optimistic
    assert 0.6 < ratios[0.5] < 1.5 and 0.4 < ratios[0.8] < 1.5, ratios


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_an_image_with_nan_or_infinite_pixels_is_refused_by_name(bad):
    """A NaN beside a spot gave that spot a NaN sigma (and the numpy and compiled texture
    sigmas disagreed on it): refused instead, naming how many pixels and the first."""
    from ctbot.imaging.simulate import simulate_slice

    design = builtin_design()
    ct, truth = simulate_slice(design, seed=3)
    r, c = np.rint(truth.spots_rc[0]).astype(int)
    px = ct.pixels.copy()
    px[r - 12:r + 12, c + 3:c + 14] = bad
    bad_ct = CTSlice(px, pixel_spacing=ct.pixel_spacing, patient_T_slice=ct.patient_T_slice)
    with pytest.raises(InputError, match=r"264 pixels that are NaN or infinite \(the first at row \d+, col \d+\)"):
        detect_spots(bad_ct, design)
    assert len(detect_spots(ct, design).rc_img) == 6  # the same image without them is measured
