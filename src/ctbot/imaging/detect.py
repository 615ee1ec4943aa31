"""Sub-pixel detection of the rods' cross-sections ("spots") in one slice.

Pipeline (paper §3.1, made sub-pixel and robust):

1. **Threshold**: for CT, +2000 HU or, where the slab is thick enough to dilute a tilted
   rod, half the partial-volume peak the design's faintest rod should produce
   (:func:`rod_peak_fraction`, :func:`design_threshold`), never below a noise-aware
   floor; for images that are not in HU an explicit value or a percentile is required.
2. **Connected components** (8-connected) of the pixels above threshold, labelled on a
   compact grid of only the rows and columns the bright pixels use (a 512 × 512 slice
   has a few hundred), several times faster than labelling the whole image.
3. **Shape gate** from the design and the slice: a rod of diameter *d* cut by a slab
   of thickness *T* at up to ``max_tilt_deg`` from the slice normal makes an
   elliptical spot no wider than *d* and no longer than ``d/cos θ + T tan θ``, both
   plus the scanner blur. Components that are too large, too long or too fat are not
   rod cuts; too small ones (a pixel or two of noise or a partial cut of a different
   object) neither. A component too large for one spot is first tried as two or more
   touching spots by raising the threshold until it splits.
4. **Sub-pixel centre**: the centroid of the intensity above a *local clip level*
   ``t = background + max(k·noise, f·(peak − background))`` in a window centred on the
   spot, iterated once so the window is centred. Clipping the weights at a level
   (rather than subtracting the background) removes the noise floor that biases plain
   background-subtracted centroids towards the window centre, and for a spot that is
   point-symmetric about its centre — any cut of a straight cylinder, even after 12-bit
   clipping of its top — the centroid of ``max(I − t, 0)`` is the centre for any t.
   ``method="binary"`` (centroid of the thresholded pixels, the paper's) and
   ``method="fit"`` (an elliptical Gaussian fit ignoring clipped pixels) are kept for
   comparison; ``benchmarks/bench_detect.py`` measures all three.

Each spot carries an estimate of its centroid's standard deviation (``sigma_px``),
propagated from the local noise through the centroid formula; registration uses it
to weigh residuals and set tolerances.

Examples
--------
>>> import numpy as np
>>> from ctbot.imaging.slice import CTSlice
>>> yy, xx = np.mgrid[0:64, 0:64]
>>> img = 40 + 3000 * np.exp(-((yy - 20.3) ** 2 + (xx - 40.6) ** 2) / (2 * 1.2 ** 2))
>>> spots = detect_spots(CTSlice(img.astype(np.float32), pixel_spacing=(0.5, 0.5)))
>>> len(spots), np.round(spots.rc_img[0], 2).tolist()
(1, [20.3, 40.6])
"""

from __future__ import annotations

import functools
import logging
import math
import warnings
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from ctbot import _compiled
from ctbot.errors import InputError
from ctbot.imaging.slice import CTSlice

__all__ = ["Spots", "DetectionParams", "detect_spots", "resolve_threshold", "design_threshold",
           "rod_peak_fraction", "DEFAULT_HU_THRESHOLD"]

log = logging.getLogger(__name__)

DEFAULT_HU_THRESHOLD = 2000.0
UNMEASURED_SIGMA_PX = 0.1  # centroid sigma of a spot whose background cannot be sampled
_EIGHT = np.ones((3, 3), bool)  # 8-connectivity


@dataclass(frozen=True)
class DetectionParams:
    """Tunable parameters of :func:`detect_spots` (defaults documented in the README).

    Attributes
    ----------
    max_tilt_deg : float
        Largest angle between a rod and the slice normal that the shape gate accepts.
    blur_mm : float
        Allowance for the scanner's point-spread function on each side of a spot.
    min_area_frac : float
        Smallest component kept, as a fraction of the rod's cross-section area.
    clip_sigma : float
        k: the weight clip level is at least k noise standard deviations above background.
    clip_frac : float
        f: ... and at least this fraction of the way from background to peak.
    max_bright_frac : float
        Refuse a threshold that selects more than this fraction of the image.
    margin_px : int
        Extra pixels around a spot in its centroid window.
    max_split_spots : int
        A component is tried as touching spots only if it could hold at most this many.
    rod_contrast_hu : float
        The least attenuation (HU above tissue) a rod's material is assumed to have, for the
        thick-slab threshold: steel and tungsten exceed it at every CT energy; rods of
        aluminium or titanium need an explicit threshold.
    fiducial_tilt_deg : float
        How far the fiducial's z axis may be from the slice normal when the threshold is
        derived: the design's most oblique rod plus this is the tilt the faintest rod has.
    min_threshold_hu : float
        The derived threshold never goes below this (cortical bone reaches +1500 HU) ...
    min_threshold_sigma : float
        ... nor below this many noise standard deviations above the image's soft tissue.
    sigma_floor_px : float
        Added in quadrature to each spot's noise-propagated ``sigma_px``: the error floor
        of a centroid from pixel sampling and 12-bit saturation of the spot's top, measured
        on simulated rods (~0.01 px RMS per axis for spots >= 2.5 px wide).
    undersampled_floor_px : float
        Extra floor for spots the pixels undersample: it ramps from 0 for spots 2.5 px
        wide to this value at 1.25 px and below, the width taken as at most the rod's
        diameter in pixels plus one (a bloomed spot's measured width hides undersampling).
        Measured: a 1 mm rod at 0.8 mm pixels is centroided to 0.03-0.05 px on the fast
        simulator and 0.03-0.11 px on the physics chain, against 0.012 px at 0.5 mm.
    large_spot_floor_px : float
        Extra floor per pixel of a spot's width beyond 3 px (the width taken as for
        ``undersampled_floor_px``). Measured on the Z-frame's 6 mm rods (8-13 px wide): their
        centroids are 0.07-0.13 px RMS from the truth on the fast simulator and 0.25-0.4 px
        on the physics chain, while the background windows give them 0.01-0.02 px; rods of
        1-2 mm (at most 3 px) are unaffected. CT in HU only.

    Examples
    --------
    A 12-pixel spot (a 1 mm rod at 0.5 mm pixels) is a rod cut by default, and too small
    when the least area is set to 10 rod cross-sections:

    >>> from ctbot.imaging.slice import CTSlice
    >>> px = np.full((64, 64), 40.0, np.float32)
    >>> yy, xx = np.mgrid[:64, :64]
    >>> px[(yy - 20.5) ** 2 + (xx - 30.5) ** 2 <= 4.0] = 3000.0
    >>> ct = CTSlice(px, pixel_spacing=(0.5, 0.5), slice_thickness=1.0)
    >>> len(detect_spots(ct, params=DetectionParams()))
    1
    >>> detect_spots(ct, params=DetectionParams(min_area_frac=10.0)).rejected_reason
    ['too small (12 px) for a rod cut']
    """

    max_tilt_deg: float = 60.0
    blur_mm: float = 0.75
    min_area_frac: float = 0.15
    clip_sigma: float = 4.0
    clip_frac: float = 0.10
    max_bright_frac: float = 0.10
    margin_px: int = 2
    sigma_floor_px: float = 0.01
    undersampled_floor_px: float = 0.06
    large_spot_floor_px: float = 0.01
    max_split_spots: int = 3
    rod_contrast_hu: float = 8000.0
    fiducial_tilt_deg: float = 20.0
    min_threshold_hu: float = 900.0
    min_threshold_sigma: float = 12.0


_DEFAULT_PARAMS = DetectionParams()


@dataclass(frozen=True)
class Spots:
    """Detected spots of one slice.

    Attributes
    ----------
    rc_img : ndarray, shape (N, 2)
        Sub-pixel centres (row, col), ``img`` frame.
    sigma_px : ndarray, shape (N,)
        Estimated standard deviation of each centre, px (the larger of row and col).
    area_px : ndarray, shape (N,)
        Number of pixels above threshold.
    peak : ndarray, shape (N,)
        Highest pixel value.
    length_mm, width_mm : ndarray, shape (N,)
        Extent of the spot along its major and minor axes, mm.
    threshold : float
        The threshold used.
    rejected_rc : ndarray, shape (K, 2)
        Centres of components rejected by the shape gate.
    rejected_reason : list of str, length K
    note : str or None
        Why some rods may have been missed (a thick slab diluting tilted rods), if so.

    Examples
    --------
    >>> from ctbot.imaging.slice import CTSlice
    >>> px = np.full((64, 64), 40.0, np.float32)
    >>> yy, xx = np.mgrid[:64, :64]
    >>> px[(yy - 20.5) ** 2 + (xx - 30.5) ** 2 <= 4.0] = 3000.0
    >>> ct = CTSlice(px, pixel_spacing=(0.5, 0.5), slice_thickness=1.0)
    >>> s = detect_spots(ct)
    >>> len(s), s.rc_img.tolist(), s.xy_slice(ct).tolist()     # (row, col) px -> (x, y) mm
    (1, [[20.5, 30.5]], [[15.25, 10.25]])
    """

    rc_img: np.ndarray
    sigma_px: np.ndarray
    area_px: np.ndarray
    peak: np.ndarray
    length_mm: np.ndarray
    width_mm: np.ndarray
    threshold: float
    rejected_rc: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    rejected_reason: list[str] = field(default_factory=list)
    note: str | None = None

    def __len__(self) -> int:
        return len(self.rc_img)

    def xy_slice(self, slc: CTSlice) -> np.ndarray:
        """Centres in slice coordinates (x, y), mm. Shape (N, 2)."""
        return slc.rc_to_slice(self.rc_img)

    def sigma_mm(self, slc: CTSlice) -> np.ndarray:
        """Centroid standard deviation in mm (using the larger pixel spacing). Shape (N,)."""
        return self.sigma_px * max(slc.pixel_spacing)


def resolve_threshold(slc: CTSlice, threshold: float | None = None, percentile: float | None = None) -> float:
    """The spot threshold for a slice: explicit value, percentile, or +2000 HU for CT.

    Parameters
    ----------
    slc : CTSlice
        The slice.
    threshold : float, optional
        An explicit threshold, in the image's units.
    percentile : float, optional
        Or the image's percentile in (0, 100) to use.

    Returns
    -------
    float
        The threshold, in the image's units.

    Raises
    ------
    InputError
        Both given, a bad value, or an image not in HU (MR, ...) with neither
        ``threshold`` nor ``percentile``.

    Examples
    --------
    >>> from ctbot.imaging.slice import CTSlice
    >>> ct = CTSlice(np.arange(100.0).reshape(10, 10))
    >>> resolve_threshold(ct), resolve_threshold(ct, 900.0), resolve_threshold(ct, percentile=50)
    (2000.0, 900.0, 49.5)
    >>> resolve_threshold(ct, 900.0, 50)
    Traceback (most recent call last):
    ...
    ctbot.errors.InputError: give either a threshold or a percentile, not both
    """
    if threshold is not None and percentile is not None:
        raise InputError("give either a threshold or a percentile, not both")
    if threshold is not None:
        t = float(threshold)
        if not math.isfinite(t):
            raise InputError(f"threshold must be a finite number, got {threshold!r}")
        return t
    if percentile is not None:
        p = float(percentile)
        if not 0 < p < 100:
            raise InputError(f"percentile must be between 0 and 100 (exclusive), got {percentile!r}")
        return float(np.percentile(slc.pixels, p))
    if not slc.is_hu:
        raise InputError(
            f"this image is {slc.modality or 'not CT'}, not CT in Hounsfield units: "
            "give an explicit threshold (a pixel value) or a percentile for the rod spots"
        )
    return DEFAULT_HU_THRESHOLD


@functools.lru_cache(maxsize=256)
def rod_peak_fraction(diameter_mm: float, slab_mm: float, tilt_deg: float, pixel_mm: float,
                      blur_mm: float = 0.75) -> float:
    """Peak of a rod's spot as a fraction of its material's contrast (partial volume).

    A rod of diameter *d* at *θ* from the slice normal, cut by a slab of thickness *T*
    (rectangular profile), seen through pixels of size *p* and a Gaussian PSF of FWHM
    *b*: its cross-section (an ellipse of axes *d* and *d/cos θ*) slides by *T tan θ*
    across the slab, the image averages it over the slab, the pixel and the PSF. The
    fraction is the maximum of that average (1 for a thick upright rod, about
    ``d / (T tan θ)`` once the slide exceeds the rod), computed on a 0.05 mm grid.

    Parameters
    ----------
    diameter_mm : float
        Rod diameter, mm.
    slab_mm : float
        Slice thickness, mm.
    tilt_deg : float
        Angle between the rod and the slice normal, degrees.
    pixel_mm : float
        Pixel size, mm.
    blur_mm : float
        FWHM of the scanner's point-spread function, mm.

    Returns
    -------
    float
        In (0, 1].

    Examples
    --------
    >>> round(rod_peak_fraction(1.0, 1.0, 0.0, 0.5), 2)
    0.64
    >>> bool(rod_peak_fraction(1.0, 5.0, 40.0, 0.5) < 0.35)
    True
    """
    h = 0.05
    th = math.radians(min(abs(tilt_deg), 85.0))
    a, slide = diameter_mm / math.cos(th), slab_mm * math.tan(th)
    sg = blur_mm / 2.3548
    ext_x = a / 2 + slide / 2 + pixel_mm / 2 + 3 * sg + h
    ext_y = diameter_mm / 2 + pixel_mm / 2 + 3 * sg + h
    x = np.arange(-ext_x, ext_x + h / 2, h)
    y = np.arange(-ext_y, ext_y + h / 2, h)
    X, Y = np.meshgrid(x, y)
    inside = ((X / (a / 2)) ** 2 + (Y / (diameter_mm / 2)) ** 2 <= 1).astype(float)
    n_slide = max(1, int(round(slide / h)))
    prof = ndimage.uniform_filter1d(inside, n_slide, axis=1, mode="constant") if n_slide > 1 else inside
    n_pix = max(1, int(round(pixel_mm / h)))
    prof = ndimage.uniform_filter(prof, n_pix, mode="constant")
    if sg > 0:
        prof = ndimage.gaussian_filter(prof, sg / h, mode="constant")
    return float(min(1.0, prof.max()))


def design_threshold(slc: CTSlice, design=None, params: DetectionParams | None = None) -> tuple[float, str | None]:
    """The spot threshold for a CT slice of a design, and a note when rods may be missed.

    +2000 HU unless the design's faintest rod (its most oblique, tilted a further
    ``fiducial_tilt_deg``, in this slice's slab and pixels) peaks lower: then half that
    peak, floored at ``min_threshold_hu`` and ``min_threshold_sigma`` noise standard
    deviations above the image's median. Where even the floor is above the expected peak,
    the note says that tilted rods may be lost.

    Parameters
    ----------
    slc : CTSlice
        A CT slice in HU (its slab thickness and pixel size matter).
    design : Design, optional
        Gives the rods' diameters and tilts (1 mm rods tilted 25° when omitted).
    params : DetectionParams, optional
        The detector's parameters.

    Returns
    -------
    threshold : float
        HU.
    note : str or None
        Why some rods may be missed.

    Examples
    --------
    A thin slab keeps +2000 HU; a 5 mm slab lowers it to the floor (900 HU); in a 10 mm
    slab tilted rods peak below that floor, and the note says so:

    >>> from ctbot.imaging.slice import CTSlice
    >>> from ctbot.fiducial import builtin_design
    >>> noise = np.random.default_rng(0).normal(40.0, 10.0, (128, 128)).astype(np.float32)
    >>> design_threshold(CTSlice(noise, pixel_spacing=(0.5, 0.5), slice_thickness=1.0), builtin_design())
    (2000.0, None)
    >>> design_threshold(CTSlice(noise, pixel_spacing=(0.5, 0.5), slice_thickness=5.0), builtin_design())
    (900.0, None)
    >>> thr, note = design_threshold(CTSlice(noise, pixel_spacing=(0.5, 0.5), slice_thickness=10.0), builtin_design())
    >>> thr, note.startswith("rods tilted 50 deg in this 10 mm slab")
    (900.0, True)
    """
    params = params or _DEFAULT_PARAMS
    thick = slc.slice_thickness if math.isfinite(slc.slice_thickness) and slc.slice_thickness > 0 else 1.0
    if design is not None:
        dirs = np.asarray(design.directions, float)
        rod_tilt = float(np.degrees(np.arccos(np.clip(np.abs(dirs[:, 2]), 0, 1))).max())
        diam = float(np.min(design.diameters))
    else:
        rod_tilt, diam = 25.0, 1.0
    tilt = min(params.max_tilt_deg, rod_tilt + params.fiducial_tilt_deg)
    f = rod_peak_fraction(round(diam, 3), round(thick, 3), round(tilt, 1), round(max(slc.pixel_spacing), 3),
                          round(params.blur_mm, 3))
    peak = f * params.rod_contrast_hu
    want = 0.5 * peak
    if want >= DEFAULT_HU_THRESHOLD:
        return DEFAULT_HU_THRESHOLD, None
    pix = slc.pixels
    floor = max(params.min_threshold_hu, float(np.median(pix[::8, ::8])) + params.min_threshold_sigma * _noise_sigma(pix))
    thr = max(want, floor)
    note = None
    if thr > 0.8 * peak:
        note = (f"rods tilted {tilt:.0f} deg in this {thick:g} mm slab peak near {peak:.0f} HU, close to the image's "
                f"noise-aware floor {floor:.0f} HU: some may be missed; a thinner slab (<= 2 mm) is safer")
    return float(min(thr, DEFAULT_HU_THRESHOLD)), note


def _compress_axis(v: np.ndarray) -> np.ndarray:
    """Map used row (or column) indices to a compact axis that keeps 8-adjacency exactly.

    Consecutive used indices stay consecutive; a run of unused ones becomes one empty
    index, so two pixels are neighbours in the compact grid iff they were in the image.
    (A presence table over the axis: cheaper than sorting for image-sized axes.)
    """
    present = np.zeros(int(v.max()) + 1, bool)
    present[v] = True
    u = np.flatnonzero(present)
    pos = np.zeros(len(present), np.int64)
    pos[u[1:]] = np.cumsum(np.minimum(np.diff(u), 2))
    return pos[v]


def _components(idx: np.ndarray, width: int) -> tuple[np.ndarray, int]:
    """8-connected components of sparse pixel indices (flat, row-major).

    The bright pixels are labelled on a compact grid made of only the rows and columns
    they use (see :func:`_compress_axis`): a 512 × 512 slice with a few hundred bright
    pixels labels a grid of a few thousand cells instead of 262 144.
    """
    n = len(idx)
    if n == 0:
        return np.zeros(0, np.int64), 0
    rows, cols = np.divmod(idx, width)
    r, c = _compress_axis(rows), _compress_axis(cols)
    grid = np.zeros((int(r.max()) + 1, int(c.max()) + 1), bool)
    grid[r, c] = True
    lab, ncomp = ndimage.label(grid, structure=_EIGHT)
    return lab[r, c] - 1, int(ncomp)


@dataclass
class _Comp:
    """Moments of components, in mm about each centroid, vectorised over components."""

    n: np.ndarray
    r: np.ndarray
    c: np.ndarray
    peak: np.ndarray
    length_mm: np.ndarray
    width_mm: np.ndarray


def _moments(rows, cols, vals, lab, ncomp, sp_r, sp_c) -> _Comp:
    n = np.bincount(lab, minlength=ncomp).astype(float)
    r = np.bincount(lab, rows, ncomp) / n
    c = np.bincount(lab, cols, ncomp) / n
    dr = (rows - r[lab]) * sp_r
    dc = (cols - c[lab]) * sp_c
    srr = np.bincount(lab, dr * dr, ncomp) / n + sp_r**2 / 12
    scc = np.bincount(lab, dc * dc, ncomp) / n + sp_c**2 / 12
    src = np.bincount(lab, dr * dc, ncomp) / n
    tr = srr + scc
    det = srr * scc - src**2
    disc = np.sqrt(np.maximum(tr**2 / 4 - det, 0))
    l1 = tr / 2 + disc
    l2 = np.maximum(tr / 2 - disc, 0)
    peak = np.full(ncomp, -np.inf)
    np.maximum.at(peak, lab, vals)
    # uniform ellipse: variance along an axis = (full length)^2 / 16
    return _Comp(n, r, c, peak, 4 * np.sqrt(l1), 4 * np.sqrt(l2))


def _gates(slc: CTSlice, design, params: DetectionParams) -> dict[str, float]:
    if design is not None:
        diam = np.asarray(design.diameters, float)
        d_max, d_min = float(diam.max()), float(diam.min())
    else:
        d_max = d_min = 1.0
    thick = slc.slice_thickness if math.isfinite(slc.slice_thickness) and slc.slice_thickness > 0 else 1.0
    th = math.radians(params.max_tilt_deg)
    blur = params.blur_mm
    length_max = d_max / math.cos(th) + thick * math.tan(th) + 2 * blur
    width_max = d_max + 2 * blur
    pix_area = slc.pixel_spacing[0] * slc.pixel_spacing[1]
    area_max = math.pi / 4 * length_max * width_max / pix_area * 1.3
    rod_area_px = math.pi / 4 * d_min**2 / pix_area
    # a blurred rod covering >= 2 px never makes a lone bright pixel: that is noise
    area_min = max(2.0 if rod_area_px >= 2 else 1.0, params.min_area_frac * rod_area_px)
    # a component of a pixel or two cannot be measured as longer than ~2 px
    length_max = max(length_max, 2.5 * max(slc.pixel_spacing))
    width_max = max(width_max, 2.0 * max(slc.pixel_spacing))
    return dict(length_max=length_max, width_max=width_max, area_max=area_max, area_min=area_min)


def _shape_reason(comp: _Comp, i: int, g: dict[str, float]) -> str | None:
    if comp.n[i] < g["area_min"]:
        return f"too small ({int(comp.n[i])} px) for a rod cut"
    if comp.length_mm[i] > g["length_max"] and comp.width_mm[i] <= g["width_max"]:
        return f"too long ({comp.length_mm[i]:.1f} mm) for a rod cut"
    if comp.n[i] > g["area_max"]:
        return f"too large ({int(comp.n[i])} px) for a rod cut"
    if comp.length_mm[i] > g["length_max"]:
        return f"too long ({comp.length_mm[i]:.1f} mm) for a rod cut"
    if comp.width_mm[i] > g["width_max"]:
        return f"too wide ({comp.width_mm[i]:.1f} mm) for a rod cut"
    return None


def _noise_sigma(pix: np.ndarray) -> float:
    """Robust image noise estimate from adjacent-pixel differences on a sparse grid of rows.

    Every 24th row: about 10 000 differences on a 512² slice, so the MAD's own error is
    about 1.5 %.
    """
    d = np.abs(np.diff(pix[::24, :], axis=1)).ravel()
    return float(1.4826 * np.median(d) / math.sqrt(2)) or 1.0


def _row_median(a: np.ndarray) -> np.ndarray:
    """np.median(a, axis=1) for short rows, by a sort (several times faster there)."""
    s = np.sort(a, axis=1)
    n = a.shape[1]
    return 0.5 * (s[:, (n - 1) // 2] + s[:, n // 2])


def _try_split(pix: np.ndarray, rows, cols, vals, g, sp, noise, max_parts: int,
               depth: int = 0) -> list[np.ndarray] | None:
    """Split one oversized component into touching spots by raising the threshold.

    A split is accepted only where the parts are separated by a real dip: each part's
    peak stands at least 8 noise standard deviations above the level that separates
    them (a flat bright region broken up by noise is not several rods), and there are
    at most ``max_parts`` parts.

    ``noise`` is a function giving the image noise sigma (computed only when a level
    does break the component up: a single blob, the common case, never needs it).

    Returns a list of boolean masks over the component's pixels (one per spot),
    grown back to the original threshold by nearest-seed assignment, or None.
    """
    if depth > 3 or len(vals) < 4:
        return None
    width = pix.shape[1]
    idx = rows * width + cols
    order = np.argsort(idx)
    srt = np.sort(vals)  # quantiles 0.3, 0.5, 0.7, 0.85 (linear interpolation), cheaply
    at = np.array([0.3, 0.5, 0.7, 0.85]) * (len(srt) - 1)
    lo = np.floor(at).astype(int)
    hi = np.minimum(lo + 1, len(srt) - 1)
    levels = srt[lo] + (at - lo) * (srt[hi] - srt[lo])
    for level in levels:
        keep = vals > level
        if keep.sum() < 2:
            continue
        sub = order[keep[order]]
        lab, k = _components(idx[sub], width)
        if k < 2:
            continue
        sizes = np.bincount(lab)
        big = np.flatnonzero(sizes >= max(1, 0.1 * sizes.max()))
        if len(big) < 2:
            continue
        if len(big) > max_parts:
            return None
        peaks = np.full(k, -np.inf)
        np.maximum.at(peaks, lab, vals[sub])
        if peaks[big].min() - level < 8 * noise():
            return None
        seeds_r = np.array([rows[sub][lab == b].mean() for b in big]) * sp[0]
        seeds_c = np.array([cols[sub][lab == b].mean() for b in big]) * sp[1]
        d2 = (rows[:, None] * sp[0] - seeds_r) ** 2 + (cols[:, None] * sp[1] - seeds_c) ** 2
        owner = np.argmin(d2, axis=1)
        parts = [owner == j for j in range(len(big))]
        out = []
        for m in parts:
            comp = _moments(rows[m], cols[m], vals[m], np.zeros(m.sum(), int), 1, *sp)
            if _shape_reason(comp, 0, g) is None:
                out.append(m)
            else:
                again = _try_split(pix, rows[m], cols[m], vals[m], g, sp, noise, max_parts, depth + 1)
                if again is None:
                    return None
                for a in again:
                    mm = np.zeros_like(m)
                    mm[np.flatnonzero(m)[a]] = True
                    out.append(mm)
        return out
    return None


def _lookup(keys_sorted: np.ndarray, values: np.ndarray):
    """A function mapping an array of keys to their values (0 for absent keys)."""
    last = len(keys_sorted) - 1

    def get(q: np.ndarray) -> np.ndarray:
        pos = np.minimum(np.searchsorted(keys_sorted, q), last)
        return np.where(keys_sorted[pos] == q, values[pos], 0)

    return get


def _ring_noise(patch: np.ndarray) -> np.ndarray:
    """Noise standard deviation on the border of each patch (K, n, n), from differences of
    adjacent border pixels: an edge crossing the border (a rod near the block's face) is
    one difference among many, where it would dominate a spread about the median."""
    d = np.concatenate([np.diff(patch[:, 0, :], axis=1), np.diff(patch[:, -1, :], axis=1),
                        np.diff(patch[:, :, 0], axis=1), np.diff(patch[:, :, -1], axis=1)], axis=1)
    return np.maximum(1.4826 * _row_median(np.abs(d)) / math.sqrt(2), 1e-6)


def _weighted_centroids(pix, rc0, half, owner_img, own_label, params):
    """Clip-level weighted centroids in windows of half-size ``half`` around rc0 (K, 2)."""
    H, W = pix.shape
    k = len(rc0)
    d = np.arange(-half, half + 1)
    centre = np.rint(rc0).astype(int)
    est = rc0.astype(float).copy()
    sig = np.full(k, np.nan)
    for _ in range(2):
        gr = centre[:, 0, None, None] + d[None, :, None]
        gc = centre[:, 1, None, None] + d[None, None, :]
        inside = centre.min() >= half and centre[:, 0].max() < H - half and centre[:, 1].max() < W - half
        rr, cc = (gr, gc) if inside else (np.clip(gr, 0, H - 1), np.clip(gc, 0, W - 1))
        patch = pix[rr, cc].astype(np.float64)  # (K, size, size)
        ring = np.concatenate(
            [patch[:, 0, :], patch[:, -1, :], patch[:, 1:-1, 0], patch[:, 1:-1, -1]], axis=1
        )
        bg = _row_median(ring)
        noise = _ring_noise(patch)
        peak = patch.max(axis=(1, 2))
        t = bg + np.maximum(params.clip_sigma * noise, params.clip_frac * (peak - bg))
        w = np.clip(patch - t[:, None, None], 0, None)
        if owner_img is not None:
            other = owner_img(rr * W + cc)
            w[(other != 0) & (other != own_label[:, None, None])] = 0
        tot = w.sum(axis=(1, 2))
        tot_safe = np.where(tot > 0, tot, 1.0)
        er = (w * gr).sum(axis=(1, 2)) / tot_safe
        ec = (w * gc).sum(axis=(1, 2)) / tot_safe
        ok = tot > 0
        est[ok, 0], est[ok, 1] = er[ok], ec[ok]
        support = w > 0
        var_r = noise**2 * (support * (gr - er[:, None, None]) ** 2).sum(axis=(1, 2)) / tot_safe**2
        var_c = noise**2 * (support * (gc - ec[:, None, None]) ** 2).sum(axis=(1, 2)) / tot_safe**2
        sig = np.sqrt(np.maximum(var_r, var_c))
        new_centre = np.rint(est).astype(int)
        if np.array_equal(new_centre, centre):
            break
        centre = new_centre
    return est, sig


_TEXTURE_ANGLES = np.radians(np.arange(0, 360, 30))


# E[mean of the n-2 smallest of n chi-square(1) values], n = 4..12 (400 000 draws each)
_TRIM_FACTOR = {4: 0.2646, 5: 0.3246, 6: 0.3712, 7: 0.413, 8: 0.4474, 9: 0.4775, 10: 0.5032, 11: 0.5272, 12: 0.5479}


_TRIM_TABLE = np.array([_TRIM_FACTOR.get(c, 1.0) for c in range(13)])  # by count of clean windows (0..12)
_TEXTURE_UNIT = np.stack([np.sin(_TEXTURE_ANGLES), np.cos(_TEXTURE_ANGLES)], 1)  # the windows' directions


def _clip_centroid(patch: np.ndarray, params) -> np.ndarray:
    """Clip-level centroids (K, 2) of patches (K, n, n), relative to the patch centre, px."""
    n = patch.shape[-1]
    d = np.arange(n) - (n - 1) / 2
    ring = np.concatenate([patch[:, 0, :], patch[:, -1, :], patch[:, 1:-1, 0], patch[:, 1:-1, -1]], axis=1)
    bg = _row_median(ring)
    noise = _ring_noise(patch)
    peak = patch.max(axis=(1, 2))
    t = bg + np.maximum(params.clip_sigma * noise, params.clip_frac * (peak - bg))
    w = np.clip(patch - t[:, None, None], 0, None)
    tot = np.maximum(w.sum(axis=(1, 2)), 1e-12)
    return np.stack([(w.sum(axis=2) * d).sum(axis=1) / tot, (w.sum(axis=1) * d).sum(axis=1) / tot], axis=1)


def _texture_sigma(pix, rc, half, thr, params) -> np.ndarray:
    """Each spot's centroid standard deviation measured on the image's own background.

    The centroid's error comes from whatever lies under the spot: noise (correlated by
    the reconstruction kernel), anatomy, streaks of nearby metal. The image shows such
    backgrounds right next to the spot: windows of the spot's size at 12 positions around
    it (free of other bright objects). Each is added (its median removed) to the spot's own
    window and the centroid recomputed; the RMS shift is the estimate, per axis (the
    larger is returned). The centroid is nearly linear in a small background, so adding a
    second realisation shifts it as much as the first one did. NaN where fewer than 4
    clean windows exist (the caller falls back to the propagated noise).
    """
    if _compiled.active():  # the same steps compiled, spot by spot (ctbot/_compiled.py)
        return _compiled.texture_sigma(pix, rc, half, thr, _TEXTURE_UNIT, _TRIM_TABLE, params.clip_sigma,
                                       params.clip_frac)
    H, W = pix.shape
    k = len(rc)
    out = np.full(k, np.nan)
    for h in np.unique(half):
        sel = np.flatnonzero(half == h)
        n = 2 * int(h) + 1
        d = np.arange(-int(h), int(h) + 1)
        c0 = np.rint(rc[sel]).astype(int)
        dist = n + 1
        offs = np.rint(_TEXTURE_UNIT * dist).astype(int)
        cen = c0[:, None, :] + offs[None]  # (S, 12, 2)
        okpos = ((cen[..., 0] - h >= 0) & (cen[..., 0] + h < H) & (cen[..., 1] - h >= 0) & (cen[..., 1] + h < W))
        cen = np.where(okpos[..., None], cen, c0[:, None, :])
        rr = np.clip(cen[..., 0, None, None] + d[None, None, :, None], 0, H - 1)
        cc = np.clip(cen[..., 1, None, None] + d[None, None, None, :], 0, W - 1)
        bgw = pix[rr, cc].astype(np.float64)  # (S, 12, n, n)
        clean = okpos & (bgw.max(axis=(2, 3)) < thr)
        # a window with a pixel far beyond its pixel-to-pixel noise holds an edge (the block's
        # face or corner, the skin), not the texture the spot sits on: left out
        flatw = bgw.reshape(len(sel), 12, n * n)
        dev = np.abs(flatw - np.median(flatw, axis=2, keepdims=True)).max(axis=2)
        dnoise = 1.4826 * np.median(np.abs(np.diff(bgw, axis=3)).reshape(len(sel), 12, -1), axis=2) / math.sqrt(2)
        clean &= dev <= 8.0 * dnoise + 30.0
        r0 = np.clip(c0[:, 0, None, None] + d[None, :, None], 0, H - 1)
        q0 = np.clip(c0[:, 1, None, None] + d[None, None, :], 0, W - 1)
        own = pix[r0, q0].astype(np.float64)  # (S, n, n)
        base = _clip_centroid(own, params)
        flat = bgw.reshape(len(sel) * 12, n * n)
        med = np.median(flat, axis=1).reshape(len(sel), 12, 1, 1)
        trial = (own[:, None] + bgw - med).reshape(-1, n, n)
        shift = _clip_centroid(trial, params).reshape(len(sel), 12, 2) - base[:, None, :]
        shift = np.where(clean[..., None], shift, np.nan)
        cnt = clean.sum(axis=1)
        with np.errstate(invalid="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            # trimmed: the two largest of the windows (an edge the spot does not sit on) are
            # left out, the mean of the rest rescaled to an unbiased variance for Gaussian shifts
            sq = np.sort(np.where(np.isfinite(shift), shift**2, np.inf), axis=1)
            keep = np.maximum(cnt - 2, 1)[:, None]
            rank = np.arange(12)[None, :, None]
            var = np.where(rank < keep[..., None], sq, 0.0).sum(axis=1) / keep / _TRIM_TABLE[cnt][:, None]
        est = np.sqrt(np.max(var, axis=1))
        out[sel] = np.where(cnt >= 4, est, np.nan)
    return out


def _refine_crowded(pix, rc, sigma, half, params) -> None:
    """Re-centre spots whose window holds another spot, splitting pixels by the bisector.

    Pixels nearer another spot's centre than this one's get no weight: this cuts this
    spot's own tail on that side and keeps part of the neighbour's tail, two biases of
    opposite sign that largely cancel. Iterated a few times as the centres move. The
    centroid uncertainty of such spots is doubled: they are less reliable.
    """
    dist = np.linalg.norm(rc[:, None] - rc[None], axis=-1)
    np.fill_diagonal(dist, np.inf)
    reach = (half[:, None] + half[None, :]) * 1.0
    crowded = np.flatnonzero((dist < reach).any(axis=1))
    if len(crowded) == 0:
        return
    H, W = pix.shape
    for _ in range(4):
        new = rc.copy()
        for i in crowded:
            h = int(half[i])
            d = np.arange(-h, h + 1)
            r0, c0 = np.rint(rc[i]).astype(int)
            gr = r0 + d[:, None] + 0 * d[None, :]
            gc = c0 + d[None, :] + 0 * d[:, None]
            patch = pix[np.clip(gr, 0, H - 1), np.clip(gc, 0, W - 1)].astype(float)
            ring = np.concatenate([patch[0], patch[-1], patch[1:-1, 0], patch[1:-1, -1]])
            bg = np.median(ring)
            noise = max(1.4826 * np.median(np.abs(ring - bg)), 1e-6)
            t = bg + max(params.clip_sigma * noise, params.clip_frac * (patch.max() - bg))
            w = np.clip(patch - t, 0, None)
            own = (gr - rc[i, 0]) ** 2 + (gc - rc[i, 1]) ** 2
            for j in np.flatnonzero(dist[i] < reach[i]):
                w[(gr - rc[j, 0]) ** 2 + (gc - rc[j, 1]) ** 2 < own] = 0
            tot = w.sum()
            if tot > 0:
                new[i] = [(w * gr).sum() / tot, (w * gc).sum() / tot]
        done = np.allclose(new, rc, atol=1e-4)
        rc[:] = new
        if done:
            break
    sigma[crowded] *= 2


def _gauss_fit(pix, rc0, half, clip_value):
    """Elliptical Gaussian + background least-squares fit per spot (comparison method)."""
    from scipy.optimize import least_squares

    H, W = pix.shape
    out = np.array(rc0, float)
    sig = np.full(len(rc0), np.nan)
    d = np.arange(-half, half + 1)
    for i, (r0, c0) in enumerate(np.rint(rc0).astype(int)):
        rr = np.clip(r0 + d[:, None], 0, H - 1) + 0 * d[None, :]
        cc = np.clip(c0 + d[None, :], 0, W - 1) + 0 * d[:, None]
        z = pix[rr, cc].astype(float).ravel()
        gr, gc = rr.ravel().astype(float), cc.ravel().astype(float)
        use = z < clip_value - 0.5 if clip_value is not None else np.ones_like(z, bool)
        bg0 = np.median(np.concatenate([z[:size_edge(half)], z[-size_edge(half):]]))

        def resid(p):
            a, r, c, s1, s2, rho, b = p
            dr, dc = gr - r, gc - c
            q = (dr / s1) ** 2 + (dc / s2) ** 2 - 2 * rho * dr * dc / (s1 * s2)
            return (b + a * np.exp(-q / (2 * (1 - rho**2))) - z)[use]

        p0 = [max(z.max() - bg0, 1.0), out[i, 0], out[i, 1], 1.0, 1.0, 0.0, bg0]
        try:
            res = least_squares(
                resid, p0,
                bounds=([0, r0 - half, c0 - half, 0.2, 0.2, -0.95, -np.inf],
                        [np.inf, r0 + half, c0 + half, half, half, 0.95, np.inf]),
            )
            out[i] = res.x[1:3]
        except ValueError:
            pass
    return out, sig


def sigma_floor_px(width_mm, design, pixel_spacing, is_hu: bool = True,
                   params: DetectionParams | None = None, base: bool = True, large: bool = True) -> np.ndarray:
    """The floor :func:`detect_spots` adds in quadrature to each spot's measured sigma, px:
    errors no background shows.

    - ``sigma_floor_px`` for every spot (left out with ``base=False``);
    - pixel sampling and 12-bit clipping (``undersampled_floor_px``): it ramps from 0 for
      spots 2.5 px wide to its full value at 1.25 px, the width taken from the rod's own
      diameter in pixels + 1 at most (a bloomed spot's measured width hides that 1 mm at
      0.8 mm pixels is undersampled: physics chain, 0.03-0.11 px there);
    - large spots on CT (thick rods, MR-style frames in CT; ``large_spot_floor_px`` per pixel
      of width beyond 3 px): their centroid averages whatever is asymmetric under them
      (streak bands between metal, a face) over many pixels, which the background windows
      around them do not show.

    Parameters
    ----------
    width_mm : array_like
        The spots' measured widths, mm.
    design : Design or None (1 mm rods)
    pixel_spacing : (row mm, col mm)
    is_hu : bool
        CT in HU (the large-spot part applies).
    params : DetectionParams, optional
    base : bool
        Include the floor every spot gets (``sigma_floor_px``); without it, what pixel
        sampling, clipping and large spots add.
    large : bool
        Include the large-spot part (a re-measured centre leaves it out: the footprint fit's
        misfit measures what is asymmetric under the spot instead).

    Returns
    -------
    ndarray, px

    Examples
    --------
    >>> sigma_floor_px([1.0, 0.5], None, (0.5, 0.5)).round(3).tolist()   # 2 and 1 px: undersampled
    [0.026, 0.061]
    >>> sigma_floor_px([1.0, 1.5], None, (0.5, 0.5), base=False).round(3).tolist()
    [0.024, 0.0]
    >>> from ctbot.fiducial import load_design
    >>> sigma_floor_px([6.0], load_design("zframe"), (0.5, 0.5)).round(3).tolist()
    [0.091]
    >>> sigma_floor_px([6.0], load_design("zframe"), (0.5, 0.5), base=False, large=False).round(3).tolist()
    [0.0]
    """
    params = params or DetectionParams()
    sp = max(pixel_spacing)
    d_px = (float(np.min(design.diameters)) if design is not None else 1.0) / sp
    width_px = np.minimum(np.asarray(width_mm, float) / sp, d_px + 1.0)
    undersampled = np.clip((2.5 - width_px) / 1.25, 0.0, 1.0) * params.undersampled_floor_px
    large = np.clip(width_px - 3.0, 0.0, None) * (params.large_spot_floor_px if is_hu and large else 0.0)
    return np.sqrt((params.sigma_floor_px**2 if base else 0.0) + undersampled**2 + large**2)


def size_edge(half: int) -> int:
    return 2 * half + 1


def detect_spots(
    slc: CTSlice,
    design=None,
    *,
    threshold: float | None = None,
    percentile: float | None = None,
    method: str = "weighted",
    params: DetectionParams | None = None,
) -> Spots:
    """Find the rods' cross-sections in a slice, with sub-pixel centres.

    Parameters
    ----------
    slc : CTSlice
    design : Design, path or built-in name, optional
        Gives the rod diameters for the shape gate and the thick-slab threshold (1 mm
        rods when omitted).
    threshold : float, optional
        Pixel value above which a pixel may belong to a rod (default for CT:
        :func:`design_threshold`, +2000 HU unless the slab is thick).
    percentile : float, optional
        Instead of ``threshold``: the image percentile to use (non-HU images).
    method : {"weighted", "binary", "fit"}
        Sub-pixel estimator (see module docstring); "weighted" is the default and best.
    params : DetectionParams, optional

    Returns
    -------
    Spots
        Sorted by row then column.

    Raises
    ------
    InputError
        No threshold for a non-HU image, an unknown method, pixels that are NaN or infinite,
        or a threshold that selects an implausible share of the image.

    Examples
    --------
    Two discs of 1000 HU above +2000 HU on soft tissue, centred between pixels: their
    centres come back exactly; a third, dimmer than the threshold, is not a rod.

    >>> from ctbot.imaging.slice import CTSlice
    >>> px = np.full((64, 64), 40.0, np.float32)
    >>> yy, xx = np.mgrid[:64, :64]
    >>> for r, c, hu in [(20.5, 30.5, 3000.0), (40.5, 12.5, 3000.0), (50.5, 50.5, 1200.0)]:
    ...     px[(yy - r) ** 2 + (xx - c) ** 2 <= 4.0] = hu
    >>> s = detect_spots(CTSlice(px, pixel_spacing=(0.5, 0.5), slice_thickness=1.0))
    >>> s.rc_img.tolist(), s.threshold
    ([[20.5, 30.5], [40.5, 12.5]], 2000.0)
    >>> detect_spots(CTSlice(px, modality="MR", is_hu=False))  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    ctbot.errors.InputError: this image is MR, not CT in Hounsfield units: give an explicit threshold...
    """
    if not isinstance(slc, CTSlice):
        raise InputError(f"`slc` must be a CTSlice, got {type(slc).__name__}")
    if method not in ("weighted", "binary", "fit"):
        raise InputError(f"`method` must be 'weighted', 'binary' or 'fit', got {method!r}")
    bad = ~np.isfinite(slc.pixels)
    if bad.any():  # a centroid, a median or a noise estimate over such a pixel means nothing
        r, c = np.argwhere(bad)[0]
        raise InputError(f"the image has {int(bad.sum())} pixels that are NaN or infinite (the first at row {r}, "
                         f"col {c}): spots cannot be measured on it")
    params = params or _DEFAULT_PARAMS
    if design is not None:
        from ctbot.fiducial.design import load_design

        design = load_design(design)
    note = None
    if threshold is None and percentile is None and slc.is_hu:
        thr, note = design_threshold(slc, design, params)
    else:
        thr = resolve_threshold(slc, threshold, percentile)
    pix = slc.pixels
    H, W = pix.shape
    idx = np.flatnonzero(pix > thr)
    if len(idx) > params.max_bright_frac * H * W:
        raise InputError(
            f"threshold {thr:g} selects {100 * len(idx) / (H * W):.1f}% of the image, far more than "
            "rod spots can cover: the threshold is too low for this image"
        )
    sp = slc.pixel_spacing
    g = _gates(slc, design, params)
    rows, cols = np.divmod(idx, W)
    vals = pix.ravel()[idx]
    lab, ncomp = _components(idx, W)
    comp = _moments(rows, cols, vals, lab, ncomp, *sp)
    if thr < DEFAULT_HU_THRESHOLD and slc.is_hu and ncomp:
        # Below +2000 HU (a thick slab), a bright rod's blur tail would make its spot look
        # wider than at +2000: the shape is measured at min(+2000, half-way to its peak),
        # where it is at the usual threshold and a faint (diluted) rod still shows.
        lev = np.minimum(DEFAULT_HU_THRESHOLD, 0.5 * (thr + comp.peak))
        m = vals >= lev[lab]
        shape = _moments(rows[m], cols[m], vals[m], lab[m], ncomp, *sp)
        comp = _Comp(shape.n, comp.r, comp.c, comp.peak, shape.length_mm, shape.width_mm)

    groups: list[np.ndarray] = []  # indices into idx, one array per accepted spot
    whole: list[int] = []  # the components accepted as they are
    noise_of_image = functools.cache(lambda: _noise_sigma(pix))  # computed at most once, if needed
    rej_rc, rej_reason = [], []
    order = np.argsort(lab, kind="stable")
    bounds = np.searchsorted(lab[order], np.arange(ncomp + 1))
    for i in range(ncomp):
        members = order[bounds[i] : bounds[i + 1]]
        reason = _shape_reason(comp, i, g)
        if reason is None:
            groups.append(members)
            whole.append(i)
            continue
        if g["area_min"] < comp.n[i] <= params.max_split_spots * g["area_max"] and (
            "large" in reason or "long" in reason or "wide" in reason
        ):
            parts = _try_split(pix, rows[members], cols[members], vals[members], g, sp, noise_of_image,
                               params.max_split_spots)
            if parts is not None and len(parts) <= params.max_split_spots:
                groups.extend(members[m] for m in parts)
                continue
        rej_rc.append((comp.r[i], comp.c[i]))
        rej_reason.append(reason)

    k = len(groups)
    if k == 0:
        return Spots(
            np.zeros((0, 2)), np.zeros(0), np.zeros(0, int), np.zeros(0), np.zeros(0), np.zeros(0), thr,
            np.array(rej_rc, float).reshape(-1, 2), rej_reason, note,
        )
    glab = np.repeat(np.arange(k), [len(m) for m in groups])
    gidx = np.concatenate(groups)
    if len(whole) == k:  # no component was split: the spots' moments are the components'
        gc = _Comp(*(getattr(comp, f)[whole] for f in ("n", "r", "c", "peak", "length_mm", "width_mm")))
    else:
        gc = _moments(rows[gidx], cols[gidx], vals[gidx], glab, k, *sp)
    rc_bin = np.stack([gc.r, gc.c], axis=1)
    sigma = np.full(k, np.nan)
    if method == "binary":
        rc = rc_bin
        sigma = np.full(k, 1 / math.sqrt(12)) / np.sqrt(gc.n)
    else:
        ext_px = np.maximum(gc.length_mm / min(sp), 1.0)
        half = np.ceil(ext_px / 2).astype(int) + params.margin_px
        clip_value = 3071.0 if slc.is_hu else None
        rc = np.empty((k, 2))
        sigma = np.empty(k)
        owner = None
        if k > 1:  # flat pixel index -> 1 + its spot, 0 for no spot
            flat = idx[gidx]
            o = np.argsort(flat)
            owner = _lookup(flat[o], glab[o] + 1)
        for h in np.unique(half):
            sel = np.flatnonzero(half == h)
            if method == "weighted":
                rc[sel], sigma[sel] = _weighted_centroids(
                    pix, rc_bin[sel], int(h), owner, sel + 1, params
                )
            else:
                rc[sel], sigma[sel] = _gauss_fit(pix, rc_bin[sel], int(h), clip_value)
        if method == "weighted":
            tex = _texture_sigma(pix, rc, half, thr, params)
            # a spot whose surroundings cannot be sampled (on a face or corner of the block,
            # among other metal) is trusted no better than the worst centroid measured on
            # independent images for clean spots (0.1 px: physics chain, 0.8 mm pixels)
            sigma = np.where(np.isfinite(tex), np.maximum(sigma, tex), np.maximum(sigma, UNMEASURED_SIGMA_PX))
        if method == "weighted" and k > 1:
            _refine_crowded(pix, rc, sigma, half, params)
    sigma = np.sqrt(sigma**2 + sigma_floor_px(gc.width_mm, design, sp, slc.is_hu, params) ** 2)
    srt = np.lexsort((rc[:, 1], rc[:, 0]))
    return Spots(
        rc[srt], sigma[srt], gc.n[srt].astype(int), gc.peak[srt], gc.length_mm[srt], gc.width_mm[srt], thr,
        np.array(rej_rc, float).reshape(-1, 2), rej_reason, note,
    )
