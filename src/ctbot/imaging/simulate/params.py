"""The fast simulator's rendering parameters (:class:`SliceParams`), its HU constants and checks.

Examples
--------
>>> from ctbot.imaging.simulate import SliceParams
>>> p = SliceParams(noise_hu=0, n_blobs=3)
>>> p.noise_hu, p.replace(n_blobs=5).n_blobs
(0.0, 5)
>>> SliceParams(supersample=6).supersample  # odd, so that pixel centres lie on the fine grid
7
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, fields
from typing import Any, Mapping

import numpy as np

from ctbot.errors import InputError

__all__ = ["SliceParams", "HU_MIN", "HU_MAX", "AIR_HU", "FAT_HU", "TISSUE_HU", "PLASTIC_HU", "ROD_HU", "NEEDLE_HU"]

HU_MIN = -1024.0  #: lowest value a 12-bit scanner stores (intercept -1024)
HU_MAX = 3071.0  #: highest value a 12-bit scanner stores

AIR_HU = -1000.0
FAT_HU = -100.0
TISSUE_HU = 40.0
PLASTIC_HU = 200.0  # POM/PMMA between ~ +120 and +350
ROD_HU = 8000.0  # true attenuation of the metal rods, before blur and clipping
NEEDLE_HU = 12000.0  # steel

_SEED_KINDS = (int, np.integer)


@dataclass(frozen=True)
class SliceParams:
    """How the fast simulator renders a slice: everything but the geometry, pose and seed.

    Validated on construction (``InputError`` naming the parameter and the value) and
    normalised: numbers become ``float``, flags ``bool``, ``missing_rods`` a tuple of
    str, ``supersample`` odd. :meth:`replace` gives a changed copy; :meth:`to_dict` is
    what a truth's ``params`` records. The field order is the truth's key order.

    Attributes
    ----------
    noise_hu : float
        Standard deviation of the Gaussian noise, HU.
    noise_corr_mm : float
        FWHM of the noise correlation (0: white noise).
    blur_mm : float
        FWHM of the Gaussian PSF (mm) applied after integration over the pixel.
    rod_hu, plastic_hu : float
        True attenuation of the rods (before blur and clipping) and of the block.
    streak_hu : float
        Typical amplitude of streaks next to a 1 mm rod, HU.
    min_gap_mm : float
        Clutter keeps this far (surface to surface) from rods and from each other.
    body, fiducial_body, streaks : bool
        Render the patient's body, the fiducial's plastic block, metal streaks.
    n_blobs, n_needles, n_regions : int
        Clutter: small bright blobs (half of them rod-sized rod-like pieces), needle-like
        metal (half across the slab, half lines in it), large bright regions; 0 to 1000.
    clutter_radius_mm : float, optional
        Place clutter within this distance of the fiducial's cut (default: anywhere).
    missing_rods : tuple of str
        Rod ids not rendered (broken or missing rods); any iterable of str (or one str) is
        accepted. Checked against the design when rendering.
    supersample : int
        Sub-pixel samples per axis for metal objects (depth samples adapt to obliquity),
        1 to 31, rounded up to odd.
    quantize : bool
        Round to integer HU as a scanner stores them.

    Examples
    --------
    >>> p = SliceParams()
    >>> q = p.replace(noise_hu=5.0)
    >>> q.noise_hu, p.noise_hu == q.noise_hu, SliceParams(**q.to_dict()) == q
    (5.0, False, True)
    >>> SliceParams(noise_hu=-1)
    Traceback (most recent call last):
    ...
    ctbot.errors.InputError: `noise_hu` must be >= 0, got -1
    """

    noise_hu: float = 15.0
    noise_corr_mm: float = 0.0
    blur_mm: float = 0.7
    rod_hu: float = ROD_HU
    plastic_hu: float = PLASTIC_HU
    streak_hu: float = 25.0
    min_gap_mm: float = 3.0
    body: bool = True
    fiducial_body: bool = True
    streaks: bool = True
    n_blobs: int = 0
    n_needles: int = 0
    n_regions: int = 0
    clutter_radius_mm: float | None = None
    missing_rods: tuple[str, ...] = ()
    supersample: int = 7
    quantize: bool = True

    def __post_init__(self) -> None:
        def put(name, value):
            object.__setattr__(self, name, value)

        for name in ("noise_hu", "noise_corr_mm", "blur_mm"):
            put(name, _check_nonneg(getattr(self, name), name))
        for name in ("rod_hu", "plastic_hu"):
            put(name, _check_finite(getattr(self, name), name))
        for name in ("streak_hu", "min_gap_mm"):
            put(name, _check_nonneg(getattr(self, name), name))
        for name in ("body", "fiducial_body", "streaks", "quantize"):
            put(name, bool(getattr(self, name)))
        for name in ("n_blobs", "n_needles", "n_regions"):
            put(name, _check_int(getattr(self, name), name, 0, 1000))
        if self.clutter_radius_mm is not None:
            put("clutter_radius_mm", _check_positive(self.clutter_radius_mm, "clutter_radius_mm"))
        m = self.missing_rods
        if isinstance(m, str):
            put("missing_rods", (m,))
        else:
            try:
                put("missing_rods", tuple(str(v) for v in m))
            except TypeError:
                raise InputError(f"`missing_rods` must be rod ids (a list of str), got {m!r}") from None
        ss = _check_int(self.supersample, "supersample", 1, 31)
        put("supersample", ss + 1 - ss % 2)  # odd, so that pixel centres lie on the fine grid

    @classmethod
    def build(cls, params: "SliceParams | None" = None, overrides: Mapping[str, Any] | None = None) -> "SliceParams":
        """``params`` (default: the defaults) with the fields in ``overrides`` replaced.

        Raises
        ------
        InputError
            ``params`` is not a SliceParams, or ``overrides`` names no field.
        """
        if params is None:
            params = cls()
        elif not isinstance(params, cls):
            raise InputError(f"`params` must be a SliceParams, got {type(params).__name__}")
        return params.replace(**overrides) if overrides else params

    def replace(self, **changes) -> "SliceParams":
        """A copy with ``changes`` (field names) applied, validated again.

        Examples
        --------
        >>> SliceParams().replace(n_blob=1)  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ctbot.errors.InputError: unknown simulator parameter(s) ['n_blob']; SliceParams fields: noise_hu, ...
        """
        unknown = sorted(set(changes) - set(self.names()))
        if unknown:
            raise InputError(f"unknown simulator parameter(s) {unknown}; SliceParams fields: {', '.join(self.names())}")
        return dataclasses.replace(self, **changes)

    @classmethod
    def names(cls) -> tuple[str, ...]:
        """The field names, in order."""
        return tuple(f.name for f in fields(cls))

    def to_dict(self) -> dict:
        """JSON-ready dict of the fields, in order (``missing_rods`` as a list)."""
        d = {name: getattr(self, name) for name in self.names()}
        d["missing_rods"] = list(self.missing_rods)
        return d


# --------------------------------------------------------------------------- checks


def _rng(seed) -> np.random.Generator:
    if isinstance(seed, np.random.Generator):
        return seed
    if isinstance(seed, bool) or not isinstance(seed, _SEED_KINDS):
        raise InputError(f"`seed` must be an int or a numpy.random.Generator, got {seed!r}")
    if seed < 0:
        raise InputError(f"`seed` must be >= 0, got {seed}")
    return np.random.default_rng(int(seed))


def _check_shape(shape) -> tuple[int, int]:
    try:
        r, c = (int(v) for v in shape)
        ok = all(float(v) == int(v) for v in shape) and len(tuple(shape)) == 2
    except (TypeError, ValueError):
        ok = False
    if not ok or not (8 <= r <= 8192 and 8 <= c <= 8192):
        raise InputError(f"`shape` must be 2 integers (rows, cols) between 8 and 8192, got {shape!r}")
    return r, c


def _check_spacing(sp) -> tuple[float, float]:
    a = np.asarray(sp, float).reshape(-1) if not isinstance(sp, str) else np.array([])
    if a.shape != (2,) or not np.all(np.isfinite(a)) or np.any(a <= 0) or np.any(a > 50):
        raise InputError(f"`pixel_spacing` must be 2 positive numbers [row mm, col mm] (<= 50), got {sp!r}")
    return float(a[0]), float(a[1])


def _check_finite(v, name: str) -> float:
    if isinstance(v, bool):
        raise InputError(f"`{name}` must be a number, got {v!r}")
    try:
        f = float(v)
    except (TypeError, ValueError):
        raise InputError(f"`{name}` must be a number, got {v!r}") from None
    if not math.isfinite(f):
        raise InputError(f"`{name}` must be finite, got {v!r}")
    return f


def _check_positive(v, name: str) -> float:
    f = _check_finite(v, name)
    if f <= 0:
        raise InputError(f"`{name}` must be > 0, got {v!r}")
    return f


def _check_nonneg(v, name: str) -> float:
    f = _check_finite(v, name)
    if f < 0:
        raise InputError(f"`{name}` must be >= 0, got {v!r}")
    return f


def _check_int(v, name: str, lo: int, hi: int) -> int:
    if isinstance(v, bool) or not isinstance(v, _SEED_KINDS):
        raise InputError(f"`{name}` must be an integer, got {v!r}")
    if not lo <= int(v) <= hi:
        raise InputError(f"`{name}` must be between {lo} and {hi}, got {v}")
    return int(v)
