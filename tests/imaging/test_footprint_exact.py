"""The re-measurement's cheaper arithmetic gives bitwise the values of the straightforward one
(issue 14: the edge made faster without changing a single registration)."""

import math

import numpy as np
import pytest
from scipy import ndimage

from ctbot.imaging import footprint as fp


def _reference_template(u, diameter, slab, sp, half, psf_mm):
    """The template as first written: the whole padded grid, np.pad, mean over the 2 x 2
    sub-samples, gaussian_filter over everything."""
    sp = np.asarray(sp, float)
    pad = int(math.ceil(3.5 * fp.PSF_MAX_MM / sp.min())) + 1
    n = (np.ceil(np.asarray(half, float)).astype(int) + pad) * fp.FINE
    g = sp / fp.FINE
    sub = np.array([-0.25, 0.25])
    inner = (np.ceil(np.asarray(half, float)).astype(int) + 1) * fp.FINE
    ry = ((np.arange(-inner[0], inner[0] + 1)[:, None] + sub) * g[0]).reshape(-1)
    cx = ((np.arange(-inner[1], inner[1] + 1)[:, None] + sub) * g[1]).reshape(-1)
    f = fp._fraction(cx[None, :], ry[:, None], u, 0.5 * diameter, slab)
    f = f.reshape(2 * inner[0] + 1, 2, 2 * inner[1] + 1, 2).mean(axis=(1, 3))
    f = np.pad(f, [(n[0] - inner[0],) * 2, (n[1] - inner[1],) * 2])
    box = np.r_[0.5, np.ones(fp.FINE - 1), 0.5] / fp.FINE
    raw = ndimage.convolve1d(ndimage.convolve1d(f, box, axis=0, mode="constant"), box, axis=1, mode="constant")
    blurred = ndimage.gaussian_filter(raw, psf_mm / g, mode="constant", truncate=3.5)

    def sample(rr, cc, c):
        q = np.stack([(rr - c[0]) * fp.FINE + n[0], (cc - c[1]) * fp.FINE + n[1]])
        return ndimage.map_coordinates(blurred, q.reshape(2, -1), order=1, mode="constant",
                                       prefilter=False).reshape(np.shape(rr))
    return sample


@pytest.mark.parametrize("helper", [True, False], ids=["cached weights", "gaussian_filter"])
def test_template_samples_bitwise_as_the_reference(monkeypatch, helper):
    if not helper:
        monkeypatch.setattr(fp, "_gaussian_kernel1d", None)
    rng = np.random.default_rng(14)
    rr, cc = np.mgrid[0:44, 0:44].astype(float)
    for k in range(60):
        u = rng.normal(size=3)
        u[2] = abs(u[2]) + rng.uniform(0.0, 2.0)
        u = np.array([0.0, 0.0, 1.0]) if k % 10 == 0 else u / np.linalg.norm(u)
        sp = np.array([0.5, 0.5]) if k % 2 else rng.uniform(0.3, 1.0, 2)  # anisotropic too
        d, slab = rng.choice([1.0, 1.5, 3.0, 6.0]), rng.choice([0.5, 1.0, 2.0, 5.0])
        hl, _ = fp.footprint_extent_mm(u, d, slab)
        half = (hl / sp.min() + 2, hl / sp.min() + 2)
        t = fp._Template(u, d, slab, sp, half)
        for psf in (fp.PSF0_MM, fp.PSF_MAX_MM, float(rng.uniform(0.1, 1.0))):
            c = 22.0 + rng.uniform(-3.0, 3.0, 2)
            got, want = t.sample(rr, cc, c, psf), _reference_template(u, d, slab, sp, half, psf)(rr, cc, c)
            assert want.max() > 0.01  # the footprint is in the sampled grid
            assert np.array_equal(got, want), (k, psf)


def test_median_is_numpys_bitwise():
    rng = np.random.default_rng(3)
    for n in list(range(1, 30)) + [168, 169]:
        for trial in range(20):
            a = rng.normal(size=n) * rng.uniform(0.1, 1e4)
            if trial % 4 == 0 and n > 3:
                a[: n // 3] = a[0]  # ties
            want = np.median(a)
            got = fp._median(a)
            assert np.array_equal(got, want) and type(got) is type(want), (n, trial)
    a = np.array([1.0, np.nan, 3.0, 2.0])
    with np.errstate(invalid="ignore"):
        assert np.isnan(fp._median(a)) and np.isnan(np.median(a))
    assert np.array_equal(fp._median(np.arange(12.0).reshape(3, 4)), np.median(np.arange(12.0).reshape(3, 4)))


def test_zero_pad_is_np_pad():
    a = np.arange(12.0).reshape(3, 4)
    assert np.array_equal(fp._zero_pad(a, (2, 1)), np.pad(a, [(2, 2), (1, 1)]))
    assert np.array_equal(fp._zero_pad(a, (0, 3)), np.pad(a, [(0, 0), (3, 3)]))
