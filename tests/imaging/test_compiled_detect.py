"""Each spot's texture sigma, compiled (ctbot/_compiled.py), against the numpy code it stands
in for: the same sigmas, the same spots left unmeasured (NaN), on slices the detector really
sees (the fast renderer's clutter and streaks, 0.5-0.8 mm pixels, four designs, spots at the
image border)."""

import numpy as np
import pytest

from ctbot import _compiled
from ctbot.fiducial import builtin_design
from ctbot.imaging import detect
from ctbot.imaging.simulate import simulate_slice


@pytest.fixture
def calls(monkeypatch):
    """The detector's own calls of _texture_sigma on simulated slices (arguments recorded)."""
    seen = []
    orig = detect._texture_sigma

    def spy(pix, rc, half, thr, params):
        seen.append((pix.copy(), rc.copy(), np.array(half).copy(), thr, params))
        return orig(pix, rc, half, thr, params)

    monkeypatch.setattr(detect, "_texture_sigma", spy)
    for seed in range(24):
        design = builtin_design(("ctbot-facecube", "ctbot-cube", "zframe", "ctbot-facecube")[seed % 4])
        sp = (0.5, 0.65, 0.8)[seed % 3]
        ct, _ = simulate_slice(design, seed=seed, pixel_spacing=(sp, sp))
        detect.detect_spots(ct, design)
    monkeypatch.setattr(detect, "_texture_sigma", orig)
    # and spots at and beyond the image border, where windows are cut (clipped indices)
    pix, rc, half, thr, params = seen[0]
    H, W = pix.shape
    edge = np.array([[0.4, 3.0], [2.0, W - 1.2], [H - 3.0, 5.0], [H / 2, W - 0.6], [1.0, 1.0]])
    seen.append((pix, np.vstack([rc, edge]), np.r_[half, np.full(len(edge), half[0])], thr, params))
    return seen


def test_the_compiled_texture_sigma_is_the_numpy_one(calls):
    prev = _compiled.use_compiled(None)
    try:
        out = {}
        for flag in (False, True):
            _compiled.use_compiled(flag)
            out[flag] = [detect._texture_sigma(*c) for c in calls]
    finally:
        _compiled.use_compiled(prev)
    assert _compiled.active()
    n_spots, n_nan, worst = 0, 0, 0.0
    for a, b in zip(out[False], out[True]):
        assert a.shape == b.shape and np.array_equal(np.isnan(a), np.isnan(b)), (a, b)
        ok = np.isfinite(a)
        n_spots += len(a)
        n_nan += int((~ok).sum())
        if ok.any():
            worst = max(worst, float(np.max(np.abs(a[ok] - b[ok]) / np.maximum(a[ok], 1e-6))))  # px
    assert n_spots > 130 and n_nan >= 3 and worst < 1e-12, (n_spots, n_nan, worst)
