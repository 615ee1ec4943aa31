"""Thick slabs (issue 11): tilted 1 mm rods through a 5 mm slab, rendered into a real 512²
head CT (pydicom-data's 693_UNCR), are found with the design-derived threshold where the
fixed +2000 HU loses them; bright rods are not made to look too wide by it."""

from dataclasses import replace

import numpy as np
import pytest

from ctbot.fiducial import builtin_design
from ctbot.imaging.detect import design_threshold, detect_spots, rod_peak_fraction
from ctbot.imaging.simulate import HU_MAX, HU_MIN, random_pose, simulate_slice


def _head():
    from pydicom.data import get_testdata_file

    from ctbot.imaging.dicom import read_slice

    path = get_testdata_file("693_UNCR.dcm")
    if path is None:
        pytest.skip("pydicom-data is not installed")
    return read_slice(path)


def _with_rods(bg, d, seed, slab):
    T = random_pose(d, np.random.default_rng(seed), patient_T_slice=bg.patient_T_slice, shape=bg.pixels.shape,
                    pixel_spacing=bg.pixel_spacing, slice_thickness=slab, tilt_deg_max=20.0)  # the threshold assumes <= 20 deg
    rods, truth = simulate_slice(d, T, seed=seed, shape=bg.pixels.shape, pixel_spacing=bg.pixel_spacing,
                                 slice_thickness=slab, patient_T_slice=bg.patient_T_slice, noise_hu=0.0, body=False,
                                 fiducial_body=False, streaks=False, quantize=False)
    px = np.round(np.clip(bg.pixels + (rods.pixels + 1000.0), HU_MIN, HU_MAX)).astype(np.float32)
    return replace(bg, pixels=px, slice_thickness=slab), truth


def _found(ct, truth, d, threshold=None):
    sp = detect_spots(ct, d, threshold=threshold)
    trc = truth.spots_rc
    if not len(sp):
        return 0
    return int((np.linalg.norm(trc[:, None] - sp.rc_img[None], axis=2).min(axis=1) < 1.0).sum())


def test_peak_fraction_follows_the_slab():
    assert rod_peak_fraction(1.0, 5.0, 45.0, 0.5) < 0.5 * rod_peak_fraction(1.0, 1.0, 45.0, 0.5)
    assert rod_peak_fraction(1.0, 1.0, 0.0, 0.5) == pytest.approx(rod_peak_fraction(1.0, 5.0, 0.0, 0.5), abs=1e-6)


def test_tilted_rods_in_a_5mm_slab_of_a_real_head_ct():
    bg = _head()
    d = builtin_design()
    fixed = derived = total = 0
    for seed in range(6):
        ct, truth = _with_rods(bg, d, 900 + seed, 5.0)
        thr, _ = design_threshold(ct, d)
        assert thr < 2000.0  # a 5 mm slab dilutes the design's tilted rods
        total += len(truth.spots)
        fixed += _found(ct, truth, d, threshold=2000.0)
        derived += _found(ct, truth, d)
    # rods that land on the skull merge with the bone at either threshold (not a clinical
    # placement, but a real background): 28 of 36 found here, against 21 at +2000 HU
    assert derived >= 0.75 * total, (derived, total)
    assert derived >= fixed + 4, (derived, fixed)  # the fixed +2000 HU loses the diluted ones


def test_thin_slab_keeps_the_usual_threshold():
    bg = _head()
    d = builtin_design()
    ct, truth = _with_rods(bg, d, 950, 1.0)
    assert design_threshold(ct, d)[0] == 2000.0
    assert _found(ct, truth, d) == len(truth.spots)
