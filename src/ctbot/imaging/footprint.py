"""Re-estimate rod spots once the pose is known: what surrounds each rod, modelled and removed.

The detector's centroid (:mod:`ctbot.imaging.detect`, the centroid of max(I − t, 0) at a
local clip level t) knows nothing of the fiducial. It is exact for a point-symmetric spot
on a flat background, whatever the spot's shape — how metal blooms, clips at 12 bits and
streaks in a real reconstruction included — and biased by what is *not* symmetric about
the rod: a bone edge or the block's face under the spot (a gradient, a step), another
rod's spot merged with it (the Z-frame's corners), the image's edge or the
reconstruction circle cutting it.

Once a pose is fitted, most of that is predictable. Each rod's footprint is known up to
its position (the cylinder of diameter *d* along the rod's direction **u**, averaged over
the slab's thickness *T*, integrated over each pixel, blurred by a Gaussian PSF), and so
are the block's cut and where every other rod is. This module fits, over a window holding
the spot,

    I(p) = b0 + bx·x + by·y + a_B·B(p) + Σ_j A_j · F_j(p − c_j; σ)

(B the block's cut at the pose, F_j the footprints of this rod and of any other reaching
the window, σ = 0.4 mm; censoring the pixels at the 12-bit ceiling; Huber-reweighted; linear
in everything with this rod's footprint at its current centre) — and then takes **the
detector's clip-level centroid of the window with the fitted surround removed**
(everything but this rod's own footprint), moving the footprint there and repeating at most
twice.
The footprint model only has to be right where it is subtracted; the centre itself keeps
the detector's robustness to the rod's own appearance. Where another rod's footprint
overlaps this one's (merged spots), no centroid can separate them: there Gauss–Newton fits
the centres and σ of the model, and the model's own centre is taken (the footprints split
them). (Taking the model's own centre
instead was tried: better on ctbot's renderer, 1.4× worse on the independent physics
chain, whose blooming and streaks no uniform-cylinder footprint reproduces. So was a
one-sided dark band towards each other rod, the beam-hardening band: it mended the
Z-frame on ctbot's renderer, whose bands are drawn that way, and hurt on the physics
chain; it is not modelled.)

The re-estimated centre uses the same estimator as the detector's, on a window whose
modelled surround (plane, block face, other rods) is gone. Pixels at the scanner's ceiling
(a thick rod's clipped core) keep their flat plateau: the fitted plane's slope is not taken
off them, since what lies under a clipped pixel does not show in it (taking it off pulled a
6 mm rod's centroid down a bone edge's gradient, 0.2 px at 80 HU/mm; rods in real CT slices,
Z-frame: the re-measured centres' RMS error went 0.063 -> 0.037 px, the cubes' unchanged).
Its sigma (:func:`centre_sigma`)
is the detector's measured part (the image's background, and its base floor) times
``CENTRE_SIGMA_SCALE`` (0.6), its sampling and clipping floors whole, and the fit's
*misfit*, in quadrature: what the fit leaves around the spot that is not point-symmetric
about it (an edge the plane cannot follow), which a centroid cannot ignore
(:attr:`FootprintFit.misfit_sigma_px`); for a large spot the larger of the misfit and the
detector's large-spot floor (both stand for what is asymmetric under it; with the floor
added in quadrature as well the Z-frame's bound was 2-7x its error on ctbot's renderer,
without the floor it was too small on a smooth real background at 0.86 mm pixels: 62 % in
the 95 % bound). Both are calibrations on the three image chains of
``benchmarks/bench_coverage.py`` (ctbot's fast renderer, the physics chain, rods in real CT
slices; ``--centre-sigma-scale`` re-runs it with another factor). With the detector's sigma
as it was, the 95 % bound of the error 80 mm away held in 99.8 / 99.2 / 98.0 % of the
accepted slices, the fits' reduced chi² at a median of 0.1-0.6 (too conservative), while the
real slices' worst cases were centroids 1-3 px off on a skin or bone edge that their sigma
put at 0.1 px. At 0.7 without the misfit: 97.4 / 96.2 / 95.5 %, those cases still ``ok`` and
wrong. At 0.6 with it and the floors whole: the figures in the README, the cases refused.

A spot whose footprint leaves the image or the reconstructed field is *truncated*: its
centre is not measurable and :func:`fit_footprints` says so (the registration leaves it
out).

Examples
--------
A vertical 1 mm rod in a 1 mm slab on a background ramp (a bone edge's gradient),
0.5 mm pixels; the detector's centroid is pulled up the ramp, the re-estimate is not:

>>> import numpy as np
>>> from ctbot.imaging.footprint import fit_footprints, render_footprint
>>> yy, xx = np.mgrid[0:40, 0:40].astype(float)
>>> rod = render_footprint((40, 40), (0.5, 0.5), np.array([[20.3, 19.6]]), np.array([[0.0, 0.0, 1.0]]),
...                        np.array([1.0]), 1.0, psf_mm=0.35)
>>> img = -20.0 + 20.0 * xx + 4000.0 * rod      # 40 HU/mm ramp along the columns
>>> from ctbot.imaging.detect import detect_spots
>>> from ctbot.imaging.slice import CTSlice
>>> det = detect_spots(CTSlice(img.astype(np.float32), pixel_spacing=(0.5, 0.5)), threshold=1500.0)
>>> fit = fit_footprints(img, (0.5, 0.5), det.rc_img, np.array([[0.0, 0.0, 1.0]]), np.array([1.0]), 1.0)
>>> err = lambda rc: round(float(np.hypot(*(rc - [20.3, 19.6]))), 3)
>>> err(det.rc_img[0]), err(fit.rc[0]) < 0.015, bool(fit.ok[0])
(0.034, True, True)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from ctbot.imaging.detect import DetectionParams

__all__ = ["FootprintFit", "fit_footprints", "render_footprint", "footprint_extent_mm"]

CEILING = 3071.0  # a 12-bit scanner's highest stored value: pixels at it are censored
OUTSIDE_FOV = -1500.0  # below any tissue or air: outside the reconstruction circle (padding)
PSF0_MM = 0.4  # the blur (Gaussian sigma, mm) held in a window, and merged spots' start
PSF_MAX_MM = 1.0  # the widest blur fitted (Gaussian sigma, mm)
PSF_MIN_PX = 0.2  # the fitted blur is kept above this (px): the pixel's own integration is modelled apart
SUPPORT = 0.01  # a rod's footprint reaches where its template exceeds this share of its peak
MERGED = 0.25  # two footprints whose parts above this share of their peaks overlap: merged spots
STEP_TOL_PX = 0.005  # the model's centres converged (the centre given is the centroid after removal)
_CLIP = DetectionParams()  # the detector's clip level: t = max(k noise, f peak)
CENTRE_SIGMA_SCALE = 0.6  # a re-estimated centre's sigma: this times the detector's, + misfit (calibrated, see above)
HUBER_K = 2.0  # robust weights: residuals beyond K robust sigmas are down-weighted


@dataclass
class FootprintFit:
    """Result of :func:`fit_footprints` for K spots.

    Attributes
    ----------
    rc : ndarray (K, 2)
        Re-estimated centres (row, col), px; the input centre where ``ok`` is False.
    model_rc : ndarray (K, 2)
        The footprint model's own centres (NaN where not ``ok``): for comparison; the
        centres given in ``rc`` are the clip-level centroids with the modelled surround
        removed.
    ok : ndarray of bool (K,)
        The fit converged inside the window.
    truncated : ndarray of bool (K,)
        The footprint leaves the image or the reconstructed field: not measurable.
    psf_mm : ndarray (K,)
        The fitted blur (Gaussian sigma, mm) of each window.
    misfit_sigma_px : ndarray (K, 2) or None
        What the fit leaves unexplained around each spot that can move its centroid (row,
        col; px): the residual of the window outside the rod's footprint that is not
        point-symmetric about the centre (each pixel against its reflection), beyond what
        white noise gives (the sigma of neighbouring pixels' differences), taken as
        extending under the spot the way an edge through it does (the centroid then moves
        by the first moment of the spot's pixels below the ceiling: a clipped pixel does not
        change with what lies under it). Near 0 where the surround is modelled, and
        for what is symmetric about the rod (its blooming, streaks radiating from it); large
        on a skin or bone edge the plane cannot follow. NaN where not measured (merged
        spots, no fit).

    Examples
    --------
    >>> u = np.array([[0.0, 0.0, 1.0]])
    >>> img = 3000.0 * render_footprint((30, 30), (0.5, 0.5), np.array([[15.2, 14.7]]), u, np.array([1.0]), 1.0)
    >>> f = fit_footprints(img, (0.5, 0.5), np.array([[15.0, 15.0]]), u, np.array([1.0]), 1.0)
    >>> bool(f.ok[0]), bool(f.truncated[0]), bool(np.abs(f.rc[0] - [15.2, 14.7]).max() < 0.02)
    (True, False, True)
    """

    rc: np.ndarray
    model_rc: np.ndarray
    ok: np.ndarray
    truncated: np.ndarray
    psf_mm: np.ndarray
    misfit_sigma_px: np.ndarray | None = None


def centre_sigma(detector_sigma, misfit_sigma, floor=None, large=None):
    """The standard deviation of a re-estimated centre (any unit, per axis): the detector's
    measured part times ``CENTRE_SIGMA_SCALE``, its sampling and clipping floor (no
    re-measurement changes those; :func:`ctbot.imaging.detect.sigma_floor_px` with
    ``base=False``) whole, and the fit's misfit (:attr:`FootprintFit.misfit_sigma_px`), in
    quadrature. Without ``floor`` the whole of the detector's sigma is scaled. NaN misfits
    count as 0.

    Parameters
    ----------
    detector_sigma, misfit_sigma : array_like, broadcastable
    floor : array_like, optional
        The part of ``detector_sigma`` that is its floor, same unit.
    large : array_like, optional
        The part of ``detector_sigma`` that is its large-spot floor (whatever is asymmetric
        under a large spot, :func:`ctbot.imaging.detect.sigma_floor_px`): the misfit measures
        the same thing, so the larger of the two counts.

    Returns
    -------
    ndarray

    Examples
    --------
    >>> s = centre_sigma([0.1, 0.1], [0.0, 0.2])
    >>> bool(np.isclose(s[0], CENTRE_SIGMA_SCALE * 0.1)), bool(np.isclose(s[1], np.hypot(CENTRE_SIGMA_SCALE * 0.1, 0.2)))
    (True, True)
    >>> f = centre_sigma([0.05], [0.0], floor=[0.05])    # all of it the floor: kept whole
    >>> bool(np.isclose(f[0], 0.05))
    True
    >>> g = centre_sigma([0.05, 0.05], [0.02, 0.08], floor=[0.0, 0.0], large=[0.05, 0.05])   # a large spot's floor
    >>> g.round(3).tolist()                                       # under its misfit: the larger counts
    [0.05, 0.08]
    """
    d = np.asarray(detector_sigma, float)
    m = np.nan_to_num(np.asarray(misfit_sigma, float), nan=0.0)
    if floor is None:
        return np.hypot(CENTRE_SIGMA_SCALE * d, m)
    f = np.asarray(floor, float)
    g = np.zeros_like(f) if large is None else np.asarray(large, float)
    measured = np.sqrt(np.maximum(d * d - f * f - g * g, 0.0))
    return np.sqrt((CENTRE_SIGMA_SCALE * measured) ** 2 + f * f + np.maximum(m, g) ** 2)


def footprint_extent_mm(direction, diameter_mm: float, slab_mm: float) -> tuple[float, float]:
    """Half-length (along the rod's in-plane direction) and half-width of a rod's cut, mm,
    before blur: the ellipse of axes d and d/cos θ smeared by T tan θ.

    Parameters
    ----------
    direction : (3,) unit vector of the rod in the slice frame (z: the slice normal)
    diameter_mm, slab_mm : float

    Returns
    -------
    (half_length, half_width) : float, float

    Examples
    --------
    >>> footprint_extent_mm([0.0, 0.0, 1.0], 1.0, 2.0)
    (0.5, 0.5)
    >>> [round(v, 3) for v in footprint_extent_mm([0.0, np.sin(np.pi / 4), np.cos(np.pi / 4)], 1.0, 2.0)]
    [1.707, 0.5]
    """
    u = np.asarray(direction, float)
    cz = max(abs(float(u[2])), 1e-3)
    tan = math.sqrt(max(1.0 - cz * cz, 0.0)) / cz
    return 0.5 * diameter_mm / cz + 0.5 * slab_mm * tan, 0.5 * diameter_mm


def _fraction(x, y, u, radius: float, slab: float) -> np.ndarray:
    """Share of the slab's thickness over which in-plane point (x, y) (mm, relative to the
    rod's crossing of the slab's middle plane) lies inside the rod's cylinder."""
    ux, uy, uz = u
    s = x * ux + y * uy
    a = 1.0 - uz * uz
    c = x * x + y * y - s * s - radius * radius
    h = 0.5 * slab
    if a < 1e-9:  # the rod along the normal: inside over the whole slab or not at all
        return (c <= 0).astype(float)
    b = -2.0 * uz * s
    disc = b * b - 4.0 * a * c
    root = np.sqrt(np.clip(disc, 0.0, None))
    z1 = (-b - root) / (2.0 * a)
    z2 = (-b + root) / (2.0 * a)
    lo = np.maximum(z1, -h)
    hi = np.minimum(z2, h)
    return np.where(disc > 0, np.clip(hi - lo, 0.0, None), 0.0) / slab


FINE = 4  # template cells per pixel and axis


try:
    from scipy.ndimage._filters import _gaussian_kernel1d  # the weights gaussian_filter uses
except ImportError:  # another SciPy: gaussian_filter itself (the same values, a little slower)
    _gaussian_kernel1d = None
_WEIGHTS: dict = {}


def _gauss_weights(sigma: float, radius: int) -> np.ndarray:
    """The weights ``gaussian_filter1d(..., sigma, truncate=3.5)`` correlates with (cached)."""
    key = (float(sigma), int(radius))
    w = _WEIGHTS.get(key)
    if w is None:
        if len(_WEIGHTS) > 256:
            _WEIGHTS.clear()
        w = _WEIGHTS[key] = np.ascontiguousarray(_gaussian_kernel1d(float(sigma), 0, int(radius))[::-1])
    return w


def _zero_pad(a: np.ndarray, by) -> np.ndarray:
    """``np.pad(a, [(by[0],) * 2, (by[1],) * 2])`` (zeros), without np.pad's overhead."""
    out = np.zeros((a.shape[0] + 2 * by[0], a.shape[1] + 2 * by[1]), a.dtype)
    out[by[0]:by[0] + a.shape[0], by[1]:by[1] + a.shape[1]] = a
    return out


class _Template:
    """One rod's footprint on a fine grid anchored at its crossing (so its shape does not
    depend on where the crossing falls between pixels), blurred by the pixel's box and the
    PSF, and sampled at pixel centres by interpolation on that grid: continuous in the
    centre, which the Gauss–Newton steps need."""

    def __init__(self, u, diameter: float, slab: float, sp, half_rc_px):
        self.sp = np.asarray(sp, float)
        pad = int(math.ceil(3.5 * PSF_MAX_MM / self.sp.min())) + 1  # room for the widest blur fitted
        self.n = (np.ceil(np.asarray(half_rc_px, float)).astype(int) + pad) * FINE
        g = self.sp / FINE
        sub = np.array([-0.25, 0.25])  # 2 x 2 points per cell
        inner = (np.ceil(np.asarray(half_rc_px, float)).astype(int) + 1) * FINE  # the footprint: zero beyond
        ry = ((np.arange(-inner[0], inner[0] + 1)[:, None] + sub) * g[0]).reshape(-1)
        cx = ((np.arange(-inner[1], inner[1] + 1)[:, None] + sub) * g[1]).reshape(-1)
        f = _fraction(cx[None, :], ry[:, None], u, 0.5 * diameter, slab)
        # the mean of each cell's 2 x 2 points, summed in the order numpy's mean over (1, 3) does
        f = ((f[0::2, 0::2] + f[0::2, 1::2]) + (f[1::2, 0::2] + f[1::2, 1::2])) / 4
        # The grid is n cells either side of the crossing (room for the widest blur), but the
        # footprint is zero beyond `inner` and the pixel's box spreads it by FINE / 2 cells: it
        # is convolved, and later blurred, on the part that can be non-zero only (the values
        # there are the same, the rest is zeros). `m` cells either side: an exact 0 border.
        self.m = np.minimum(inner + FINE, self.n)
        f = _zero_pad(f, self.m - inner)
        box = np.r_[0.5, np.ones(FINE - 1), 0.5] / FINE  # the pixel's own area: a centred 1-px box
        self.raw = ndimage.convolve1d(ndimage.convolve1d(f, box, axis=0, mode="constant"), box, axis=1,
                                      mode="constant")
        self._psf = None

    def _blurred(self, psf_mm: float):
        """The footprint blurred by the PSF on the part of the grid it reaches (truncated at
        3.5 sigma, as gaussian_filter does), and that part's offset in the grid's index."""
        if self._psf != psf_mm:
            sig = psf_mm / (self.sp / FINE)
            lw = (3.5 * sig + 0.5).astype(int)  # gaussian_filter's radius at truncate=3.5
            reach = np.minimum(self.m + lw + FINE, self.n)
            pad = reach - self.m
            if _gaussian_kernel1d is None:
                self._b = ndimage.gaussian_filter(_zero_pad(self.raw, pad), sig, mode="constant", truncate=3.5)
            else:  # gaussian_filter's two passes, the first on the columns the footprint fills only
                a = ndimage.correlate1d(_zero_pad(self.raw, (pad[0], 0)), _gauss_weights(sig[0], lw[0]), axis=0,
                                        mode="constant")
                self._b = ndimage.correlate1d(_zero_pad(a, (0, pad[1])), _gauss_weights(sig[1], lw[1]), axis=1,
                                              mode="constant")
            self._off = (self.n - reach).astype(float)
            self._psf = psf_mm
        return self._b, self._off

    def sample(self, rr, cc, centre_rc, psf_mm: float) -> np.ndarray:
        """Values at pixel centres (rr, cc) (arrays, px) of the footprint crossing at centre_rc
        (bilinear on the fine grid, a quarter pixel: the blurred footprint is smooth at that
        scale, and the steps' finite differences stay exact within a cell)."""
        b, off = self._blurred(psf_mm)
        q = np.stack([(rr - centre_rc[0]) * FINE + self.n[0], (cc - centre_rc[1]) * FINE + self.n[1]])
        q = q.reshape(2, -1) - off[:, None]  # grid index to the blurred part's: exact (integers)
        return ndimage.map_coordinates(b, q, order=1, mode="constant", prefilter=False).reshape(np.shape(rr))


def render_footprint(shape, pixel_spacing, rc, directions, diameters, slab_mm: float, psf_mm: float = PSF0_MM):
    """The footprints of rods crossing the slab's middle plane at ``rc`` (row, col px), on
    a whole image of ``shape`` (1 where a pixel is filled by rod over the whole slab).

    Parameters
    ----------
    shape : (rows, cols)
    pixel_spacing : (row mm, col mm)
    rc : (J, 2) crossings, px
    directions : (J, 3) unit rod directions in the slice frame (x along cols, y along rows,
        z the normal)
    diameters : (J,) mm
    slab_mm : float
    psf_mm : float
        Gaussian blur sigma, mm.

    Returns
    -------
    ndarray (rows, cols)

    Examples
    --------
    >>> f = render_footprint((21, 21), (0.5, 0.5), np.array([[10.0, 10.0]]), np.array([[0.0, 0.0, 1.0]]),
    ...                      np.array([2.0]), 1.0, psf_mm=0.0)
    >>> abs(float(f.sum() * 0.25) - np.pi) < 0.05         # the area of a 2 mm disc, mm^2
    True
    """
    sp = np.asarray(pixel_spacing, float)
    rr, cc = np.mgrid[0:shape[0], 0:shape[1]].astype(float)
    out = np.zeros(tuple(shape))
    for c, u, d in zip(np.asarray(rc, float).reshape(-1, 2), np.asarray(directions, float).reshape(-1, 3),
                       np.asarray(diameters, float).reshape(-1)):
        hl, hw = footprint_extent_mm(u, d, slab_mm)
        t = _Template(u, d, slab_mm, sp, (hl / sp.min() + 2, hl / sp.min() + 2))
        out += t.sample(rr, cc, c, max(float(psf_mm), PSF_MIN_PX * sp.min()))
    return out


def _median(a) -> float:
    """``np.median(a)`` (the same value, NaN included) without its general machinery, which
    cost more than the partition itself on a window's few hundred pixels."""
    a = np.ravel(a)
    n = a.size
    if n == 0:
        return np.median(a)
    h = n // 2
    part = np.partition(a, sorted({h - 1, h, n - 1}) if n % 2 == 0 else sorted({h, n - 1}))
    if np.isnan(part[-1]):
        return np.median(a)
    return part[h] if n % 2 else (part[h - 1] + part[h]) / 2.0


def _huber(r: np.ndarray) -> np.ndarray:
    s = 1.4826 * _median(np.abs(r - _median(r)))
    s = max(s, 1e-6)
    a = np.abs(r) / (HUBER_K * s)
    return np.where(a <= 1, 1.0, 1.0 / np.maximum(a, 1e-12))


def _solve(J: np.ndarray, z: np.ndarray, wts: np.ndarray):
    """Weighted least squares on the column-scaled normal equations: the coefficients, or
    None if they are singular or nearly so."""
    scale = np.sqrt(np.einsum("ij,ij->j", J, J))
    if not np.all(scale > 0):
        return None
    Js = J / scale
    Jw = Js * wts[:, None]
    N = Js.T @ Jw
    if not np.all(np.isfinite(N)):
        return None
    try:
        L = np.linalg.cholesky(N)
        d = np.diag(L)
        if not d.min() >= 1e-7 * d.max():  # nearly singular: two shapes alike
            return None
        return np.linalg.solve(N, Jw.T @ z) / scale
    except np.linalg.LinAlgError:
        return None


def fit_footprints(pix, pixel_spacing, rc, directions, diameters, slab_mm: float, *,
                   others_rc=None, others_dir=None, others_diam=None, threshold: float | None = None,
                   ceiling: float = CEILING, outside: float = OUTSIDE_FOV, nuisance=None,
                   psf_mm: float | None = None, max_iter: int = 12) -> FootprintFit:
    """Fit each spot's predicted footprint to the image (see the module's description).

    Parameters
    ----------
    pix : ndarray (rows, cols)
        The slice, HU for CT (any linear intensity; ``ceiling`` and ``threshold`` in its unit).
    pixel_spacing : (row mm, col mm)
    rc : (K, 2)
        Starting centres (row, col) px: the detector's centroids.
    directions : (K, 3)
        Each spot's rod direction in the slice frame (x along columns, y along rows, z the
        slice normal), from the fitted pose.
    diameters : (K,)
        Rod diameters, mm.
    slab_mm : float
        Slice thickness, mm.
    others_rc, others_dir, others_diam : optional (J, 2), (J, 3), (J,)
        The other rods the pose puts across the slab (predicted crossings): modelled where
        their footprints reach a window.
    threshold : float, optional
        Above it a pixel is bright (a background window holding one is not used for sigma);
        default: half-way from the image's median to the ceiling.
    ceiling : float
        The scanner's highest value; pixels at it are left out of the fit (``inf`` for
        images that are not CT in HU).
    outside : float
        Pixels below it are outside the reconstructed field (``-inf`` when not CT in HU).
    nuisance : callable, optional
        ``nuisance(k, r0, c0, h, w) -> list of (h, w) arrays``: more background shapes for
        spot k's window of rows r0..r0+h-1, cols c0..c0+w-1, each fitted with its own amplitude
        (the registration gives the plastic block's cut at the pose: its face's step).
    psf_mm : float, optional
        The scanner's blur (Gaussian sigma, mm) held in the windows of spots that are not
        merged (default ``PSF0_MM``); merged spots' windows fit their own.
    max_iter : int

    Returns
    -------
    FootprintFit

    Raises
    ------
    ValueError
        Shapes that do not agree.

    Examples
    --------
    Two 6 mm rods 4.5 mm apart, their spots merged into one blob (0.8 mm pixels, 2 mm
    slab, one of them at 45°): each centre comes back.

    >>> import numpy as np
    >>> u = np.array([[0.0, 0.0, 1.0], [0.0, np.sin(np.pi / 4), np.cos(np.pi / 4)]])
    >>> true = np.array([[30.0, 30.0], [35.6, 30.2]])
    >>> img = 40.0 + 3000.0 * render_footprint((64, 64), (0.8, 0.8), true, u, np.array([6.0, 6.0]), 2.0, 0.5)
    >>> fit = fit_footprints(img, (0.8, 0.8), np.array([[31.5, 30.0], [34.0, 30.0]]), u, np.array([6.0, 6.0]), 2.0,
    ...                      others_rc=np.zeros((0, 2)))
    >>> np.round(fit.rc, 2).tolist()
    [[30.0, 30.0], [35.6, 30.2]]
    """
    pix = np.asarray(pix)
    H, W = pix.shape
    if not (np.isfinite(slab_mm) and slab_mm > 0):
        raise ValueError(f"slab_mm must be a positive number, got {slab_mm!r}")
    sp = np.asarray(pixel_spacing, float)
    rc = np.asarray(rc, float).reshape(-1, 2)
    K = len(rc)
    dirs = np.asarray(directions, float).reshape(K, 3)
    diams = np.asarray(diameters, float).reshape(K)
    orc = np.zeros((0, 2)) if others_rc is None else np.asarray(others_rc, float).reshape(-1, 2)
    odir = np.zeros((0, 3)) if others_dir is None else np.asarray(others_dir, float).reshape(-1, 3)
    odiam = np.zeros(0) if others_diam is None else np.asarray(others_diam, float).reshape(-1)
    if not (len(orc) == len(odir) == len(odiam)):
        raise ValueError("others_rc, others_dir and others_diam must have the same length")
    if threshold is None:
        threshold = 0.5 * (float(np.median(pix)) + ceiling)
    out = FootprintFit(rc.copy(), np.full((K, 2), np.nan), np.zeros(K, bool), np.zeros(K, bool),
                       np.full(K, np.nan), np.full((K, 2), np.nan))
    all_rc = np.vstack([rc, orc])
    all_dir = np.vstack([dirs, odir])
    all_diam = np.concatenate([diams, odiam])
    ext = np.array([footprint_extent_mm(u, d, slab_mm) for u, d in zip(all_dir, all_diam)])  # (half L, half W)
    uxy = all_dir[:, :2] / np.maximum(np.linalg.norm(all_dir[:, :2], axis=1, keepdims=True), 1e-12)
    # a footprint's half-extent along rows and columns (mm): the rotated rectangle's box
    half_y = np.abs(uxy[:, 1]) * ext[:, 0] + np.abs(uxy[:, 0]) * ext[:, 1]
    half_x = np.abs(uxy[:, 0]) * ext[:, 0] + np.abs(uxy[:, 1]) * ext[:, 1]
    half_y = np.where(np.linalg.norm(all_dir[:, :2], axis=1) < 1e-9, ext[:, 1], half_y)
    half_x = np.where(np.linalg.norm(all_dir[:, :2], axis=1) < 1e-9, ext[:, 1], half_x)
    margin = 3.0 * PSF0_MM + 2.0 * sp.max()
    # the blur: a merged window fits its own (its model's centre is the answer there); every
    # other window holds PSF0_MM (its answer is a centroid after the surround's removal, which
    # the blur barely changes). Fitting one blur for the image on the most isolated spots first
    # cost 40 % of the time and changed no centre by more than 0.01 px.
    fixed_psf = PSF0_MM if psf_mm is None else float(psf_mm)
    cache: dict[int, _Template] = {}
    psf_image = None
    for k in range(K):
        hr = int(math.ceil((half_y[k] + margin) / sp[0]))
        hc = int(math.ceil((half_x[k] + margin) / sp[1]))
        r0, c0 = int(round(rc[k, 0])) - hr, int(round(rc[k, 1])) - hc
        r1, c1 = r0 + 2 * hr + 1, c0 + 2 * hc + 1
        # the footprint itself (blur included) must lie inside the image and the field
        fr = (half_y[k] + 2 * PSF0_MM) / sp[0]
        fc = (half_x[k] + 2 * PSF0_MM) / sp[1]
        if rc[k, 0] - fr < 0 or rc[k, 0] + fr > H - 1 or rc[k, 1] - fc < 0 or rc[k, 1] + fc > W - 1:
            out.truncated[k] = True
            continue
        r0c, c0c, r1c, c1c = max(r0, 0), max(c0, 0), min(r1, H), min(c1, W)
        z = pix[r0c:r1c, c0c:c1c].astype(np.float64)
        core = np.zeros_like(z, bool)  # pixels within the footprint: must all be in the field
        cr = slice(max(int(rc[k, 0] - fr) - r0c, 0), int(rc[k, 0] + fr) - r0c + 1)
        cc = slice(max(int(rc[k, 1] - fc) - c0c, 0), int(rc[k, 1] + fc) - c0c + 1)
        core[cr, cc] = True
        if (z[core] < outside).any():
            out.truncated[k] = True
            continue
        hh, ww = z.shape
        # the rods modelled in this window: this one, and any other reaching it
        lo_y, hi_y = (r0c - all_rc[:, 0]) * sp[0], (r1c - 1 - all_rc[:, 0]) * sp[0]
        lo_x, hi_x = (c0c - all_rc[:, 1]) * sp[1], (c1c - 1 - all_rc[:, 1]) * sp[1]
        reach = 3.0 * PSF0_MM
        near = (lo_y <= half_y + reach) & (hi_y >= -half_y - reach) & (lo_x <= half_x + reach) & (hi_x >= -half_x - reach)
        near[k] = True
        idx = np.concatenate([[k], np.flatnonzero(near & (np.arange(len(all_rc)) != k))])
        cen = all_rc[idx].copy()
        cens = z >= ceiling - 0.5
        use = ~cens & (z > outside)
        iy, ix = np.indices((hh, ww))  # (np.mgrid's values, without its overhead)
        yy = (iy - hh / 2) / max(hh, 1)
        xx = (ix - ww / 2) / max(ww, 1)
        zu = z[use]
        wts = np.ones(zu.size)
        amp = np.full(len(idx), max(float(z.max() - _median(z)), 1.0))
        # the background: a plane (a quadratic surface was tried for curved bone edges: over a
        # window this small it trades with the spot's own footprint, and its removal then
        # moved good centres by up to 0.9 px)
        full = [np.ones((hh, ww)), yy, xx]
        if nuisance is not None:
            for extra in nuisance(k, r0c, c0c, hh, ww):
                e = np.asarray(extra, float)
                if np.ptp(e[use]) > 1e-3:  # a shape that varies over the window (a constant is the offset)
                    full.append(e)
        for i in idx:
            if i not in cache:
                cache[i] = _Template(all_dir[i], all_diam[i], slab_mm, sp, (half_y[i] / sp[0] + 2, half_x[i] / sp[1] + 2))
        tpl = [cache[i] for i in idx]
        rr, cc = iy + r0c, ix + c0c  # the window's pixel indices
        pr, pc = rr.astype(float), cc.astype(float)

        def render(c, s_):
            return np.stack([t.sample(pr, pc, cj, s_) for t, cj in zip(tpl, c)])

        def jacobian(base_, cen_, psf_, amp_, with_psf):
            F0_ = render(cen_, psf_)
            Fr_, Fc_ = render(cen_ + [h, 0.0], psf_), render(cen_ + [0.0, h], psf_)
            cols_ = list(base_)
            for j in range(len(idx)):
                cols_ += [F0_[j][use], ((Fr_[j] - F0_[j]) / h)[use], ((Fc_[j] - F0_[j]) / h)[use]]
            if with_psf:  # the blur is fitted per window (held at one value per image, centres came out worse)
                dpsf = 0.05 * psf_
                Fs_ = render(cen_, psf_ + dpsf)
                cols_.append((((Fs_ - F0_) / dpsf) * amp_[:, None, None]).sum(axis=0)[use])
            return np.column_stack(cols_)

        def gauss_newton(base_, cen_, psf_, amp_, wts_):
            """Centres and blur by Gauss-Newton (halving steps that raise the cost), amplitudes
            and background linear; returns (converged, centres, psf, amplitudes, weights,
            Jacobian at the solution, its coefficients)."""
            nb_ = len(base_)
            prev_cost, prev = np.inf, None
            step, dps = np.zeros_like(cen_), 0.0
            for it in range(max_iter):
                A0 = np.column_stack(list(base_) + [f[use] for f in render(cen_, psf_)])
                co0 = _solve(A0, zu, wts_)
                cost = np.inf if co0 is None else float((wts_ * (zu - A0 @ co0) ** 2).sum())
                if cost > prev_cost * (1 + 1e-9) and prev is not None:  # the step overshot: halve it
                    step, dps = 0.5 * step, 0.5 * dps
                    cen_, psf_ = prev[0] + step, max(prev[1] + dps, PSF_MIN_PX * sp.min())
                    if np.abs(step).max() < STEP_TOL_PX / 2:
                        cen_, psf_ = prev
                        J_ = jacobian(base_, cen_, psf_, amp_, False)
                        coef_ = _solve(J_, zu, wts_)
                        return coef_ is not None, cen_, psf_, amp_, wts_, J_, coef_
                    continue
                prev_cost, prev = cost, (cen_.copy(), psf_)
                J_ = jacobian(base_, cen_, psf_, amp_, psf_mm is None)
                coef_ = _solve(J_, zu, wts_)
                if coef_ is None:
                    break
                a = coef_[nb_:nb_ + 3 * len(idx):3]
                if a[0] <= 0:
                    break
                amp_ = np.where(a > 0, a, amp_)
                step = np.column_stack([coef_[nb_ + 1:nb_ + 3 * len(idx):3],
                                        coef_[nb_ + 2:nb_ + 3 * len(idx):3]]) / amp_[:, None]
                step = np.clip(step, -0.5, 0.5)
                dps = float(np.clip(coef_[-1], -0.5 * psf_, psf_)) if psf_mm is None else 0.0
                if np.abs(step).max() < STEP_TOL_PX and it >= 1:
                    return True, cen_, psf_, amp_, wts_, J_, coef_
                wts_ = _huber(zu - J_ @ coef_)
                prev_cost = float((wts_ * (zu - A0 @ co0) ** 2).sum())  # here, under the new weights
                cen_ = cen_ + step
                psf_ = float(np.clip(psf_ + dps, PSF_MIN_PX * sp.min(), PSF_MAX_MM))
            return False, cen_, psf_, amp_, None, None, None

        h = 0.05  # px: finite-difference step of the centres
        base = [f[use] for f in full]
        nb = len(base)
        F = render(cen, fixed_psf)
        if not _merged(F):
            # the surround (plane, block, other rods at the pose's places) fitted linearly with
            # this rod's footprint at its current centre, removed, and the centroid taken again;
            # twice more with the footprint moved there
            centre = None
            for _ in range(3):
                A = np.column_stack(base + [f[use] for f in F])
                coef = _solve(A, zu, wts)
                if coef is None or coef[nb] <= 0:
                    centre = None
                    break
                wts = _huber(zu - A @ coef)
                coef = _solve(A, zu, wts)
                if coef is None:
                    centre = None
                    break
                bg = sum(c * f for c, f in zip(coef[:nb], full)) + sum(coef[nb + j] * F[j] for j in range(1, len(idx)))
                spot = z - bg
                if cens.any():  # a plateau at the ceiling: the plane's slope is not taken off it
                    tilt = coef[1] * yy + coef[2] * xx
                    spot[cens] += tilt[cens] - float(tilt[cens].mean())
                last = (spot, zu - A @ coef, F[0])
                centre = _clip_centroid(*last, rr, cc)
                if centre is None:
                    break
                moved = float(np.abs(centre - cen[0]).max())
                cen[0] = centre
                if moved < STEP_TOL_PX:
                    break
                F = render(cen, fixed_psf)
            if centre is None or np.linalg.norm(centre - rc[k]) > max(2.0, ext[k, 1] / sp.min() + 1.0):
                continue  # no fit, or wandered off: not this spot
            out.rc[k] = centre
            out.misfit_sigma_px[k] = _misfit_sigma(*last, rr, cc, use, centre)  # of the pass that gave it
            out.ok[k] = True
            out.psf_mm[k] = fixed_psf
            continue
        psf0 = psf_mm if psf_mm is not None else (PSF0_MM if psf_image is None else psf_image)
        converged, cen, psf, amp, wts, J, coef = gauss_newton(base, cen, psf0, amp, wts)
        if not converged:
            continue
        # merged spots: another rod's footprint overlaps this one's, so no centroid can
        # separate them (and where they clip at the ceiling nothing can be subtracted): the
        # footprint model's centre splits them
        centre = cen[0]
        if np.linalg.norm(centre - rc[k]) > max(2.0, ext[k, 1] / sp.min() + 1.0):  # beyond the rod's radius + 1 px
            continue  # wandered off: not this spot
        out.rc[k] = centre
        out.model_rc[k] = cen[0]
        out.ok[k] = True
        out.psf_mm[k] = psf
        psf_image = psf
    return out


def _merged(F: np.ndarray) -> bool:
    """Another rod's footprint overlaps this one's (F[0]) where both exceed MERGED of their peaks."""
    if len(F) < 2:
        return False
    return bool((F[1:].max(axis=0) > MERGED * F[1:].max())[F[0] > MERGED * F[0].max()].any())


def _clip_weights(spot: np.ndarray, resid: np.ndarray, own: np.ndarray):
    """The detector's clip-level weights max(spot - t, 0) of ``spot`` (the window with the
    fitted surround removed), over the rod's own footprint ``own`` only (symmetric about its
    centre, so no bias; what is left of a neighbour's or of a blob beyond it does not
    count); t from the fit's residuals ``resid``. Returns (weights, support, noise)."""
    noise = 1.4826 * float(_median(np.abs(resid - _median(resid))))
    t = max(_CLIP.clip_sigma * noise, _CLIP.clip_frac * float(spot.max()))
    support = own > SUPPORT * own.max()
    return np.clip(spot - t, 0.0, None) * support, support, noise


def _clip_centroid(spot: np.ndarray, resid: np.ndarray, own: np.ndarray, rr, cc):
    """The detector's centroid of ``spot`` with :func:`_clip_weights` (row, col px), None if empty."""
    w, _, _ = _clip_weights(spot, resid, own)
    tot = float(w.sum())
    if tot <= 0:
        return None
    return np.array([(w * rr).sum() / tot, (w * cc).sum() / tot])


def _misfit_sigma(spot: np.ndarray, resid: np.ndarray, own: np.ndarray, rr, cc, use: np.ndarray, c) -> np.ndarray:
    """:attr:`FootprintFit.misfit_sigma_px` (row, col px) of the centroid ``c`` that
    :func:`_clip_centroid` gave for these arguments; ``resid``: the fit's residuals at the
    ``use`` pixels."""
    w, support, noise = _clip_weights(spot, resid, own)
    tot = float(w.sum())
    r2 = np.zeros(spot.shape)
    r2[use] = resid
    ring = use & ~support
    # what a centroid cannot ignore is what is not point-symmetric about it (a skin or bone
    # edge, a gradient's step): the residual's antisymmetric part, pixel against its
    # reflection through the centre, beyond what white noise gives it (its sigma from
    # neighbouring pixels' differences), taken as extending under the spot (an edge through
    # it: the centroid moves by the first moment of its pixels below the ceiling, which are
    # the only ones an edge under the spot changes; counting the clipped core too made a
    # Z-frame's 6 mm rods' misfit 3x their error on ctbot's renderer)
    pair = ring[:, 1:] & ring[:, :-1]
    white = (1.4826 * float(_median(np.abs(np.diff(r2, axis=1)[pair]))) / math.sqrt(2.0)) if pair.sum() >= 8 else noise
    i0, j0 = rr[0, 0], cc[0, 0]
    qi = np.rint(2 * c[0] - rr).astype(int) - i0
    qj = np.rint(2 * c[1] - cc).astype(int) - j0
    inside = (qi >= 0) & (qi < spot.shape[0]) & (qj >= 0) & (qj < spot.shape[1])
    both = ring & inside
    both[both] = ring[qi[both], qj[both]]
    if both.sum() >= 8:
        a = 0.5 * (r2[both] - r2[qi[both], qj[both]])
        structure = math.sqrt(max(float(np.mean(a * a)) - 0.5 * white * white, 0.0))
    else:
        structure = 0.0
    on = (w > 0) & use
    return structure * np.array([np.abs(rr[on] - c[0]).sum(), np.abs(cc[on] - c[1]).sum()]) / tot
