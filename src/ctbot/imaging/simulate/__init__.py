"""A CT slice simulator with ground truth: the fiducial's rods, a body, clutter, a needle.

Every test and benchmark of ctbot needs slices whose truth is known exactly. This module
renders them from a fiducial :class:`~ctbot.fiducial.design.Design` and a pose
``patient_T_fid``, modelling what matters for finding the rods' cross-sections to a
fraction of a pixel:

- **Partial volume** over the pixel area *and* the slab thickness: every metal object
  (rods, needles, rod-like blobs) is integrated over ``supersample``² sub-pixel positions
  times 8–64 depths across the slab (rectangular slice-sensitivity profile), so an
  oblique rod makes the elongated spot of an oblique cylinder cut by a slab.
- Metal at its *true* attenuation (default +8000 HU for the rods) before the scanner's
  **blur** (Gaussian PSF, FWHM ``blur_mm``, on top of the pixel aperture), **noise**
  (Gaussian, std ``noise_hu``, white or correlated), 12-bit **clipping** to
  [-1024, 3071] HU and rounding to integer HU (what a scanner stores).
- A soft-tissue **body** (ellipse of fat and soft tissue, a vertebra), air outside; the
  fiducial's **plastic block** (``Design.body_box()``); faint metal **streaks**.
- **Clutter** with its own truth: small bright blobs (some exactly rod-sized), needle-like
  metal (spots across the slab or lines in it), large bright regions (bone, contrast).
- Any slice geometry: anisotropic pixels, gantry tilt, series.

The truth spot of a rod is where its centre line crosses the slab's mid-plane
(``Design.intersect_plane``); a point-symmetric spot's intensity centroid lies exactly
there (tests pin it to 0.005 px without noise).

Frames follow ``shared/CONVENTIONS.md``: ``img`` (row, col), ``slice`` (x along col,
y along row, mm, origin at pixel (0, 0)), ``patient`` (DICOM LPS).

Examples
--------
>>> from ctbot.fiducial import builtin_design
>>> ct, truth = simulate_slice(builtin_design(), seed=1, shape=(128, 128))
>>> ct.pixels.shape, len(truth.spots)
((128, 128), 6)
>>> float(ct.pixels.max()) <= 3071.0
True
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Any, Iterable

import numpy as np
from scipy import ndimage

from ctbot.errors import InputError
from ctbot.fiducial.design import Design, load_design
from ctbot.transforms import as_rigid, invert
from ctbot.imaging.slice import CTSlice

__all__ = [
    "HU_MIN",
    "HU_MAX",
    "Needle",
    "SliceTruth",
    "slice_geometry",
    "random_pose",
    "simulate_slice",
    "simulate_series",
    "fiducial_truth",
]

log = logging.getLogger(__name__)

HU_MIN = -1024.0  #: lowest value a 12-bit scanner stores (intercept -1024)
HU_MAX = 3071.0  #: highest value a 12-bit scanner stores

AIR_HU = -1000.0
FAT_HU = -100.0
TISSUE_HU = 40.0
PLASTIC_HU = 200.0  # POM/PMMA between ~ +120 and +350
ROD_HU = 8000.0  # true attenuation of the metal rods, before blur and clipping
NEEDLE_HU = 12000.0  # steel

_MAX_POINTS_PER_CHUNK = 1_500_000
_SEED_KINDS = (int, np.integer)


# --------------------------------------------------------------------------- public types


@dataclass(frozen=True)
class Needle:
    """A straight needle for control scans: a steel cylinder from the tip backwards.

    Attributes
    ----------
    tip_patient, entry_patient : ndarray, shape (3,)
        Tip and skin entry point, mm, patient frame (LPS).
    diameter_mm : float
        Outer diameter (18 G is 1.2 mm).
    hu : float
        True attenuation (before blur and clipping).
    shaft_mm : float
        Length rendered beyond the entry point, outside the body (towards the guide).
    """

    tip_patient: np.ndarray
    entry_patient: np.ndarray
    diameter_mm: float = 1.2
    hu: float = NEEDLE_HU
    shaft_mm: float = 40.0

    def __post_init__(self) -> None:
        for name in ("tip_patient", "entry_patient"):
            v = np.asarray(getattr(self, name), float).reshape(-1)
            if v.shape != (3,) or not np.all(np.isfinite(v)):
                raise InputError(f"needle `{name}` must be 3 finite numbers (mm, patient), got {getattr(self, name)!r}")
            object.__setattr__(self, name, v)
        if np.linalg.norm(self.tip_patient - self.entry_patient) < 1.0:
            raise InputError("needle tip and entry point must be at least 1 mm apart")
        _check_positive(self.diameter_mm, "needle diameter_mm")
        _check_finite(self.hu, "needle hu")
        if not (math.isfinite(self.shaft_mm) and self.shaft_mm >= 0):
            raise InputError(f"needle shaft_mm must be >= 0, got {self.shaft_mm!r}")

    @property
    def axis_patient(self) -> np.ndarray:
        """Unit vector from the entry point towards the tip."""
        d = self.tip_patient - self.entry_patient
        return d / np.linalg.norm(d)

    @classmethod
    def from_any(cls, value: Any) -> "Needle":
        """A :class:`Needle`, or a mapping with keys ``tip``, ``entry`` (+ optional fields)."""
        if isinstance(value, Needle):
            return value
        if isinstance(value, dict):
            keys = {"tip": "tip_patient", "entry": "entry_patient", "tip_patient": "tip_patient",
                    "entry_patient": "entry_patient", "diameter_mm": "diameter_mm", "diameter": "diameter_mm",
                    "hu": "hu", "shaft_mm": "shaft_mm"}
            unknown = sorted(set(value) - set(keys))
            if unknown:
                raise InputError(f"needle: unknown keys {unknown}; expected tip, entry, diameter_mm, hu, shaft_mm")
            kw = {keys[k]: v for k, v in value.items()}
            if "tip_patient" not in kw or "entry_patient" not in kw:
                raise InputError("needle needs 'tip' and 'entry' (mm, patient frame)")
            return cls(**kw)
        raise InputError(f"`needle` must be a Needle or a dict with 'tip' and 'entry', got {type(value).__name__}")


@dataclass
class SliceTruth:
    """What a simulated slice really contains.

    Attributes
    ----------
    design_name : str
    patient_T_fid, patient_T_slice : ndarray, shape (4, 4)
    pixel_spacing : tuple (row_mm, col_mm)
    slice_thickness : float, mm
    spots : list of dict
        One per rod whose centre line crosses the slab's mid-plane inside the rod's extent
        and inside the image: ``rod`` (id), ``row``, ``col`` (px), ``x_mm``, ``y_mm``
        (slice frame), ``lambda_mm`` (distance from the rod's start), ``partial`` (True when
        the rod ends inside the slab, so its spot is truncated and its centroid biased).
    outliers : list of dict
        Clutter visible in this slice: ``kind`` (``"blob"``, ``"needle"``, ``"region"``),
        ``row``, ``col`` (centre of its cut, px) and kind-specific fields.
    missing_rods : list of str
        Rods left out on purpose (``missing_rods=``).
    other_rods : list of dict
        Rods that make no truth spot: ``rod``, ``reason`` (``"not cut"``, ``"ends in slab"``
        — crosses the slab but not its mid-plane, a faint partial spot — or ``"outside image"``).
    needle : dict or None
        The control needle's truth (tip, entry, axis, where it is seen), if one was given.
    params : dict
        The simulator parameters used (JSON-serialisable).
    """

    design_name: str
    patient_T_fid: np.ndarray
    patient_T_slice: np.ndarray
    pixel_spacing: tuple[float, float]
    slice_thickness: float
    spots: list[dict] = field(default_factory=list)
    outliers: list[dict] = field(default_factory=list)
    missing_rods: list[str] = field(default_factory=list)
    other_rods: list[dict] = field(default_factory=list)
    needle: dict | None = None
    params: dict = field(default_factory=dict)

    @property
    def spots_rc(self) -> np.ndarray:
        """Truth spot centres, shape (N, 2), (row, col) px, in the order of ``spots``."""
        return np.array([[s["row"], s["col"]] for s in self.spots], float).reshape(-1, 2)

    @property
    def spot_rods(self) -> list[str]:
        """Rod ids of ``spots``, in order."""
        return [s["rod"] for s in self.spots]

    def to_dict(self) -> dict:
        """JSON-ready dict (the DICOM sidecar's content)."""
        return {
            "design": self.design_name,
            "patient_T_fid": np.asarray(self.patient_T_fid).tolist(),
            "patient_T_slice": np.asarray(self.patient_T_slice).tolist(),
            "pixel_spacing": list(self.pixel_spacing),
            "slice_thickness": self.slice_thickness,
            "spots": self.spots,
            "outliers": self.outliers,
            "missing_rods": self.missing_rods,
            "other_rods": self.other_rods,
            "needle": self.needle,
            "params": self.params,
        }

    @classmethod
    def from_dict(cls, d: dict) -> "SliceTruth":
        """Inverse of :meth:`to_dict` (reads a sidecar back)."""
        try:
            return cls(
                design_name=d["design"],
                patient_T_fid=np.asarray(d["patient_T_fid"], float),
                patient_T_slice=np.asarray(d["patient_T_slice"], float),
                pixel_spacing=tuple(d["pixel_spacing"]),
                slice_thickness=float(d["slice_thickness"]),
                spots=list(d.get("spots", [])),
                outliers=list(d.get("outliers", [])),
                missing_rods=list(d.get("missing_rods", [])),
                other_rods=list(d.get("other_rods", [])),
                needle=d.get("needle"),
                params=dict(d.get("params", {})),
            )
        except (KeyError, TypeError, ValueError) as e:
            raise InputError(f"not a simulator truth record: {e}") from None


# --------------------------------------------------------------------------- geometry


def slice_geometry(shape=(512, 512), pixel_spacing=(0.5, 0.5), *, slice_z: float = 0.0,
                   gantry_tilt_deg: float = 0.0, centre_patient=(0.0, 0.0)) -> np.ndarray:
    """``patient_T_slice`` of an axial slice, optionally tilted about the patient x axis.

    The image centre lies at patient ``(centre_x, centre_y, slice_z)``; rows run along
    +x (IOP[0:3] = [1, 0, 0]) and columns along ``[0, cos t, sin t]`` (IOP[3:6]), t the
    gantry tilt: a positive tilt moves the image's lower (posterior) rows towards +z (head).

    Parameters
    ----------
    shape : (rows, cols)
    pixel_spacing : (row_mm, col_mm)
    slice_z : float
        Patient z (mm) of the image centre: the table position.
    gantry_tilt_deg : float
        Tilt of the slice plane about the patient x axis, degrees, |t| <= 45.
    centre_patient : (x, y)
        Patient x, y (mm) of the image centre.

    Returns
    -------
    ndarray, shape (4, 4)
        Columns IOP[0:3], IOP[3:6], their cross product, IPP (pixel (0, 0) centre).

    Examples
    --------
    >>> T = slice_geometry((8, 8), (1.0, 1.0), slice_z=10.0)
    >>> T[:3, 3].tolist()
    [-3.5, -3.5, 10.0]
    """
    rows, cols = _check_shape(shape)
    sr, sc = _check_spacing(pixel_spacing)
    t = math.radians(_check_finite(gantry_tilt_deg, "gantry_tilt_deg"))
    if abs(t) > math.radians(45.0):
        raise InputError(f"`gantry_tilt_deg` must be within [-45, 45] degrees, got {gantry_tilt_deg!r}")
    z = _check_finite(slice_z, "slice_z")
    cxy = np.asarray(centre_patient, float).reshape(-1)
    if cxy.shape != (2,) or not np.all(np.isfinite(cxy)):
        raise InputError(f"`centre_patient` must be 2 finite numbers (x, y mm), got {centre_patient!r}")
    u = np.array([1.0, 0.0, 0.0])
    v = np.array([0.0, math.cos(t), math.sin(t)])
    centre = np.array([cxy[0], cxy[1], z])
    T = np.eye(4)
    T[:3, 0] = u
    T[:3, 1] = v
    T[:3, 2] = np.cross(u, v)
    T[:3, 3] = centre - (cols - 1) / 2 * sc * u - (rows - 1) / 2 * sr * v
    return T


def random_pose(design: Design | str | None = None, rng=0, *, patient_T_slice=None,
                shape=(512, 512), pixel_spacing=(0.5, 0.5), slice_thickness: float = 1.0,
                min_rods: int | None = None, tilt_deg_max: float = 30.0, flip: bool = False,
                margin_mm: float = 10.0, max_tries: int = 2000) -> np.ndarray:
    """A seeded random, clinically plausible fiducial pose cut by a given slice.

    The fiducial stands roughly upright in the scanner: its z axis within
    ``tilt_deg_max`` of the patient z axis (uniform over that cap; of -z too when
    ``flip``), turned freely about its own axis, its block anywhere in the field of view
    at least ``margin_mm`` inside the image border. The pose is redrawn until the slab
    cuts at least ``min_rods`` rods (default: all) across its whole thickness, inside the
    image.

    Parameters
    ----------
    design : Design, path, built-in name or None (``ctbot-cube``)
    rng : int or numpy.random.Generator
    patient_T_slice : array_like (4, 4), optional
        The slice plane; default :func:`slice_geometry` of ``shape``, ``pixel_spacing``.
    min_rods : int, optional
        Fewest rods that must make a full spot; default all (heights from 10 % to 90 %
        of the rods' z extent), otherwise any height.

    Returns
    -------
    patient_T_fid : ndarray, shape (4, 4)

    Raises
    ------
    InputError
        Bad parameters, or no pose found in ``max_tries`` (the slice cannot show that many
        rods, e.g. an image too small for the fiducial).

    Examples
    --------
    >>> from ctbot.fiducial import builtin_design
    >>> T = random_pose(builtin_design(), 3)
    >>> bool(abs(T[2, 2]) > np.cos(np.radians(30.0)))
    True
    """
    design = load_design(design)
    gen = _rng(rng)
    rows, cols = _check_shape(shape)
    sr, sc = _check_spacing(pixel_spacing)
    T_slab = _check_positive(slice_thickness, "slice_thickness")
    tilt_max = _check_finite(tilt_deg_max, "tilt_deg_max")
    if not 0 <= tilt_max <= 90:
        raise InputError(f"`tilt_deg_max` must be within [0, 90] degrees, got {tilt_deg_max!r}")
    n_rods = len(design.rods)
    need = n_rods if min_rods is None else int(min_rods)
    if not 1 <= need <= n_rods:
        raise InputError(f"`min_rods` must be between 1 and {n_rods} (the design's rods), got {min_rods!r}")
    P = slice_geometry((rows, cols), (sr, sc)) if patient_T_slice is None else as_rigid(patient_T_slice, "patient_T_slice")
    lo, size = design.body_box()
    centre_fid = lo + size / 2
    zs = np.concatenate([design.starts[:, 2], design.ends[:, 2]])
    zlo, zhi = float(zs.min()), float(zs.max())
    h_lo, h_hi = (0.1, 0.9) if min_rods is None else (0.0, 1.0)
    half_extent = 0.5 * float(np.linalg.norm(size))
    fov = np.array([(cols - 1) * sc, (rows - 1) * sr])
    room = fov / 2 - half_extent - margin_mm
    if np.any(room < 0):
        room = np.maximum(room, 0.0)
        log.debug("field of view %.0f x %.0f mm is tight for the fiducial; spots may fall outside", *fov)
    for _ in range(int(max_tries)):
        # axis within the cap, uniform on the sphere's cap
        cos_t = 1 - gen.random() * (1 - math.cos(math.radians(tilt_max)))
        phi = gen.random() * 2 * math.pi
        sin_t = math.sqrt(max(0.0, 1 - cos_t**2))
        z_axis = np.array([sin_t * math.cos(phi), sin_t * math.sin(phi), cos_t])
        if flip and gen.random() < 0.5:
            z_axis = -z_axis
        spin = gen.random() * 2 * math.pi
        R = _rot_z_to(z_axis) @ _rot_z(spin)
        h = zlo + (h_lo + (h_hi - h_lo) * gen.random()) * (zhi - zlo)
        axis_point_fid = np.array([centre_fid[0], centre_fid[1], h])
        # where on the plane: the image centre plus a random in-plane offset
        offset = (gen.random(2) * 2 - 1) * room
        target_slice = np.array([(cols - 1) * sc / 2 + offset[0], (rows - 1) * sr / 2 + offset[1], 0.0])
        target_patient = P[:3, :3] @ target_slice + P[:3, 3]
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = target_patient - R @ axis_point_fid
        n_full = _count_full_spots(design, T, P, T_slab, (rows, cols), (sr, sc))
        if n_full >= need:
            return T
    raise InputError(
        f"no pose found in {max_tries} tries whose {slice_thickness} mm slice shows {need} rods "
        f"in a {rows}x{cols} image of {sr}x{sc} mm pixels"
    )


# --------------------------------------------------------------------------- simulation


def simulate_slice(design: Design | str | None = None, patient_T_fid=None, *, seed=0,
                   shape=(512, 512), pixel_spacing=(0.5, 0.5), slice_thickness: float = 1.0,
                   slice_z: float | None = None, gantry_tilt_deg: float | None = None,
                   patient_T_slice=None, noise_hu: float = 15.0, noise_corr_mm: float = 0.0,
                   blur_mm: float = 0.7, rod_hu: float = ROD_HU, plastic_hu: float = PLASTIC_HU,
                   body: bool = True, fiducial_body: bool = True, streaks: bool = True,
                   streak_hu: float = 25.0, n_blobs: int = 0, n_needles: int = 0, n_regions: int = 0,
                   clutter_radius_mm: float | None = None, min_gap_mm: float = 3.0,
                   missing_rods: Iterable[str] = (), needle: Needle | dict | None = None,
                   supersample: int = 7, quantize: bool = True,
                   pose_kwargs: dict | None = None) -> tuple[CTSlice, SliceTruth]:
    """Render one CT slice of a fiducial, with its ground truth.

    Parameters
    ----------
    design : Design, path, built-in name or None (``ctbot-cube``)
    patient_T_fid : array_like (4, 4), optional
        Pose of the fiducial; default :func:`random_pose` (all rods cut, ``pose_kwargs``
        passed on).
    seed : int or numpy.random.Generator
        All randomness (pose, clutter, streaks, noise, UIDs) comes from it.
    shape : (rows, cols)
    pixel_spacing : (row_mm, col_mm)
    slice_thickness : float
        Slab thickness T, mm (rectangular profile centred on the plane).
    slice_z, gantry_tilt_deg : float, optional
        Table position (mm) and tilt (degrees) of :func:`slice_geometry`; default 0.
    patient_T_slice : array_like (4, 4), optional
        Any slice plane instead (exclusive with ``slice_z`` / ``gantry_tilt_deg``).
    noise_hu : float
        Standard deviation of the Gaussian noise, HU.
    noise_corr_mm : float
        FWHM of the noise correlation (0: white noise).
    blur_mm : float
        FWHM of the Gaussian PSF (mm) applied after integration over the pixel.
    rod_hu, plastic_hu : float
        True attenuation of the rods (before blur and clipping) and of the block.
    body, fiducial_body, streaks : bool
        Render the patient's body, the fiducial's plastic block, metal streaks.
    streak_hu : float
        Typical amplitude of streaks next to a 1 mm rod, HU.
    n_blobs, n_needles, n_regions : int
        Clutter: small bright blobs (half of them rod-sized rod-like pieces), needle-like
        metal (half across the slab, half lines in it), large bright regions.
    clutter_radius_mm : float, optional
        Place clutter within this distance of the fiducial's cut (default: anywhere).
    min_gap_mm : float
        Clutter keeps this far (surface to surface) from rods and from each other.
    missing_rods : iterable of str
        Rod ids not rendered (broken or missing rods).
    needle : Needle or dict, optional
        A control-scan needle (``{"tip": [...], "entry": [...], "diameter_mm": 1.2}``).
    supersample : int
        Sub-pixel samples per axis for metal objects (depth samples adapt to obliquity).
    quantize : bool
        Round to integer HU as a scanner stores them.

    Returns
    -------
    ct : CTSlice
        Pixels in HU (float32), geometry, UIDs (deterministic from ``seed``).
    truth : SliceTruth

    Examples
    --------
    >>> from ctbot.fiducial import builtin_design
    >>> ct, truth = simulate_slice(builtin_design(), seed=2, shape=(96, 96), n_blobs=2)
    >>> [o["kind"] for o in truth.outliers]
    ['blob', 'blob']
    """
    _rng(seed)  # validated here, used by simulate_series
    if patient_T_slice is not None and (slice_z is not None or gantry_tilt_deg is not None):
        raise InputError("give either `patient_T_slice` or `slice_z`/`gantry_tilt_deg`, not both")
    rows, cols = _check_shape(shape)
    spacing = _check_spacing(pixel_spacing)
    if patient_T_slice is None:
        P = slice_geometry((rows, cols), spacing, slice_z=0.0 if slice_z is None else slice_z,
                           gantry_tilt_deg=0.0 if gantry_tilt_deg is None else gantry_tilt_deg)
    else:
        P = as_rigid(patient_T_slice, "patient_T_slice")
    out = simulate_series(design, patient_T_fid, n_slices=1, spacing_mm=1.0, seed=seed, shape=(rows, cols),
                          pixel_spacing=spacing, slice_thickness=slice_thickness, patient_T_slice=P,
                          noise_hu=noise_hu, noise_corr_mm=noise_corr_mm, blur_mm=blur_mm, rod_hu=rod_hu,
                          plastic_hu=plastic_hu, body=body, fiducial_body=fiducial_body, streaks=streaks,
                          streak_hu=streak_hu, n_blobs=n_blobs, n_needles=n_needles, n_regions=n_regions,
                          clutter_radius_mm=clutter_radius_mm, min_gap_mm=min_gap_mm,
                          missing_rods=missing_rods, needle=needle, supersample=supersample,
                          quantize=quantize, pose_kwargs=pose_kwargs)
    return out[0]


def simulate_series(design: Design | str | None = None, patient_T_fid=None, *, n_slices: int,
                    spacing_mm: float, seed=0, shape=(512, 512), pixel_spacing=(0.5, 0.5),
                    slice_thickness: float = 1.0, slice_z: float | None = None,
                    gantry_tilt_deg: float | None = None, patient_T_slice=None, noise_hu: float = 15.0,
                    noise_corr_mm: float = 0.0, blur_mm: float = 0.7, rod_hu: float = ROD_HU,
                    plastic_hu: float = PLASTIC_HU, body: bool = True, fiducial_body: bool = True,
                    streaks: bool = True, streak_hu: float = 25.0, n_blobs: int = 0, n_needles: int = 0,
                    n_regions: int = 0, clutter_radius_mm: float | None = None, min_gap_mm: float = 3.0,
                    missing_rods: Iterable[str] = (), needle: Needle | dict | None = None,
                    supersample: int = 7, quantize: bool = True,
                    pose_kwargs: dict | None = None) -> list[tuple[CTSlice, SliceTruth]]:
    """Render a series (a volume) of consecutive slices of one 3-D scene.

    The slices are the central plane (from ``slice_z``/``gantry_tilt_deg`` or
    ``patient_T_slice``, as in :func:`simulate_slice`) moved along the table axis
    (patient z) by ``(k - (n_slices - 1) / 2) * spacing_mm``, k = 0..n-1, as a scanner
    moves its table: with a tilted gantry the normal distance between slices is
    ``spacing_mm * cos(tilt)`` and the stack is sheared. Clutter is a 3-D scene spread
    over the series' extent, consistent from slice to slice; each slice has its own noise.
    All slices share the study and series UIDs. Other parameters: :func:`simulate_slice`.

    Returns
    -------
    list of (CTSlice, SliceTruth), in table order (increasing patient z).

    Examples
    --------
    >>> from ctbot.fiducial import builtin_design
    >>> vol = simulate_series(builtin_design(), n_slices=3, spacing_mm=2.0, seed=4, shape=(96, 96))
    >>> [round(float(ct.patient_T_slice[2, 3]), 3) for ct, _ in vol]
    [-2.0, 0.0, 2.0]
    """
    design = load_design(design)
    gen = _rng(seed)
    n = _check_int(n_slices, "n_slices", 1, 10000)
    dz = _check_positive(spacing_mm, "spacing_mm")
    if patient_T_slice is not None and (slice_z is not None or gantry_tilt_deg is not None):
        raise InputError("give either `patient_T_slice` or `slice_z`/`gantry_tilt_deg`, not both")
    rows, cols = _check_shape(shape)
    spacing = _check_spacing(pixel_spacing)
    T_slab = _check_positive(slice_thickness, "slice_thickness")
    p = dict(noise_hu=_check_nonneg(noise_hu, "noise_hu"), noise_corr_mm=_check_nonneg(noise_corr_mm, "noise_corr_mm"),
             blur_mm=_check_nonneg(blur_mm, "blur_mm"), rod_hu=_check_finite(rod_hu, "rod_hu"),
             plastic_hu=_check_finite(plastic_hu, "plastic_hu"), streak_hu=_check_nonneg(streak_hu, "streak_hu"),
             min_gap_mm=_check_nonneg(min_gap_mm, "min_gap_mm"))
    counts = {k: _check_int(v, k, 0, 1000) for k, v in (("n_blobs", n_blobs), ("n_needles", n_needles), ("n_regions", n_regions))}
    ss = _check_int(supersample, "supersample", 1, 31)
    ss += 1 - ss % 2  # odd, so that pixel centres lie on the fine grid
    if clutter_radius_mm is not None:
        _check_positive(clutter_radius_mm, "clutter_radius_mm")
    missing = [str(m) for m in missing_rods] if not isinstance(missing_rods, str) else [missing_rods]
    unknown = sorted(set(missing) - set(design.ids))
    if unknown:
        raise InputError(f"`missing_rods` {unknown} are not rods of design {design.name!r} (rods: {', '.join(design.ids)})")
    ndl = None if needle is None else Needle.from_any(needle)
    if patient_T_slice is None:
        P0 = slice_geometry((rows, cols), spacing, slice_z=0.0 if slice_z is None else slice_z,
                            gantry_tilt_deg=0.0 if gantry_tilt_deg is None else gantry_tilt_deg)
    else:
        P0 = as_rigid(patient_T_slice, "patient_T_slice")
    if n > 1 and abs(P0[2, 2]) < 0.5:
        raise InputError("a series moves the table along patient z; the slice plane must be within 60 degrees of axial")
    if patient_T_fid is None:
        kw = dict(pose_kwargs or {})
        kw.setdefault("slice_thickness", T_slab)
        patient_T_fid = random_pose(design, gen, patient_T_slice=P0, shape=(rows, cols), pixel_spacing=spacing, **kw)
    elif pose_kwargs:
        raise InputError("`pose_kwargs` only applies when `patient_T_fid` is not given")
    T_fid = as_rigid(patient_T_fid, "patient_T_fid")

    offsets = (np.arange(n) - (n - 1) / 2) * dz
    planes = []
    for o in offsets:
        P = P0.copy()
        P[2, 3] += o
        planes.append(P)
    geom0 = _Geom(P0, (rows, cols), spacing, T_slab)
    normal_extent = abs(offsets[-1] - offsets[0]) * abs(P0[2, 2])
    scene = _build_scene(design, T_fid, geom0, normal_extent, missing, ndl, p, counts, clutter_radius_mm,
                         body, fiducial_body, streaks, gen)
    salt = int(gen.integers(0, 2**62))
    params = dict(shape=[rows, cols], pixel_spacing=list(spacing), slice_thickness=T_slab,
                  gantry_tilt_deg=round(math.degrees(math.atan2(P0[2, 1], P0[1, 1])), 9), **p,
                  body=bool(body), fiducial_body=bool(fiducial_body), streaks=bool(streaks), **counts,
                  clutter_radius_mm=clutter_radius_mm, missing_rods=missing, supersample=ss, quantize=bool(quantize),
                  seed=int(seed) if isinstance(seed, _SEED_KINDS) else None, n_slices=n, spacing_mm=dz,
                  hu_range=[HU_MIN, HU_MAX], simulator="ctbot.imaging.simulate")
    study_uid = _uid(salt, "study")
    series_uid = _uid(salt, "series")
    results = []
    for k, P in enumerate(planes):
        geom = _Geom(P, (rows, cols), spacing, T_slab)
        pixels = _render(scene, geom, p, ss, streaks, quantize, gen)
        truth = _truth(design, T_fid, geom, scene, missing, ndl, params)
        ct = CTSlice(pixels, pixel_spacing=spacing, slice_thickness=T_slab, patient_T_slice=P, modality="CT",
                     is_hu=True, series_uid=series_uid, instance_uid=_uid(salt, f"instance{k}"), study_uid=study_uid,
                     source=f"simulated ({design.name}, seed {params['seed']}, slice {k + 1}/{n})")
        results.append((ct, truth))
    return results


# --------------------------------------------------------------------------- internals: scene


@dataclass
class _Geom:
    P: np.ndarray  # patient_T_slice
    shape: tuple[int, int]
    spacing: tuple[float, float]  # row, col mm
    T: float  # slab thickness

    def __post_init__(self) -> None:
        self.S = invert(self.P)  # slice_T_patient

    def to_slice(self, p_patient) -> np.ndarray:
        p = np.asarray(p_patient, float)
        return p @ self.S[:3, :3].T + self.S[:3, 3]

    def rc(self, xy) -> tuple[float, float]:
        return float(xy[1] / self.spacing[0]), float(xy[0] / self.spacing[1])

    def in_image(self, row, col, margin=0.0) -> bool:
        r, c = self.shape
        return -0.5 + margin <= row <= r - 0.5 - margin and -0.5 + margin <= col <= c - 0.5 - margin


@dataclass
class _Cyl:
    """Flat-ended cylinder from p0 to p1 (patient frame)."""
    p0: np.ndarray
    p1: np.ndarray
    radius: float
    hu: float
    metal: bool = True


@dataclass
class _Sphere:
    c: np.ndarray
    radius: float
    hu: float
    metal: bool = False


@dataclass
class _Ellipsoid:
    c: np.ndarray
    axes: np.ndarray  # (3, 3): columns are unit axes, patient frame
    semi: np.ndarray  # (3,) mm
    hu: float
    metal: bool = False


@dataclass
class _Box:
    patient_T_box: np.ndarray
    lo: np.ndarray
    size: np.ndarray
    hu: float
    metal: bool = False


@dataclass
class _Clutter:
    kind: str
    prims: list
    info: dict  # what goes into the truth (JSON-able), besides row/col


@dataclass
class _Scene:
    body: dict | None
    block: _Box | None
    rods: list  # (rod id, _Cyl)
    clutter: list  # _Clutter
    needle: _Cyl | None
    streak_seed: int


def _build_scene(design, T_fid, geom0, normal_extent, missing, ndl, p, counts, clutter_radius, body, fiducial_body,
                 streaks, gen) -> _Scene:
    rows, cols = geom0.shape
    sr, sc = geom0.spacing
    fov = np.array([(cols - 1) * sc, (rows - 1) * sr])
    body_d = None
    if body:
        centre_slice = np.array([fov[0] / 2, fov[1] / 2 + 0.08 * fov[1], 0.0])
        centre_patient = geom0.P[:3, :3] @ centre_slice + geom0.P[:3, 3]
        body_d = dict(centre=centre_patient[:2], a=0.44 * fov[0], b=0.34 * fov[1], fat_mm=min(12.0, 0.04 * fov[0]))
    block = None
    if fiducial_body:
        lo, size = design.body_box()
        block = _Box(T_fid, np.asarray(lo, float), np.asarray(size, float), p["plastic_hu"])
    rods = []
    for r in design.rods:
        if r.id in missing:
            continue
        a = T_fid[:3, :3] @ r.start + T_fid[:3, 3]
        b = T_fid[:3, :3] @ r.end + T_fid[:3, 3]
        rods.append((r.id, _Cyl(a, b, r.diameter / 2, p["rod_hu"])))
    needle_prim = None
    if ndl is not None:
        tail = ndl.entry_patient - ndl.shaft_mm * ndl.axis_patient
        needle_prim = _Cyl(tail, ndl.tip_patient, ndl.diameter_mm / 2, ndl.hu)
    clutter = _place_clutter(design, T_fid, geom0, normal_extent, counts, clutter_radius, p, block, gen)
    return _Scene(body_d, block, rods, clutter, needle_prim, int(gen.integers(0, 2**62)))


def _place_clutter(design, T_fid, geom0, normal_extent, counts, clutter_radius, p, block, gen) -> list:
    rows, cols = geom0.shape
    sr, sc = geom0.spacing
    T = geom0.T
    rod_r = float(np.median(design.diameters)) / 2
    R0 = geom0.P[:3, :3]
    # fiducial cut centre, slice frame (for clutter_radius)
    centre_fid = design.centre()
    c_slice = geom0.to_slice(T_fid[:3, :3] @ centre_fid + T_fid[:3, 3])
    segs = [(T_fid[:3, :3] @ r.start + T_fid[:3, 3], T_fid[:3, :3] @ r.end + T_fid[:3, 3]) for r in design.rods]
    taken: list[tuple[np.ndarray, float]] = []  # (centre patient, radius)
    gap = p["min_gap_mm"]
    out = []

    def draw_xy(size):
        for _ in range(500):
            if clutter_radius is None:
                m = size + 2.0
                x = m + gen.random() * max((cols - 1) * sc - 2 * m, 0.0)
                y = m + gen.random() * max((rows - 1) * sr - 2 * m, 0.0)
            else:
                rr = clutter_radius * math.sqrt(gen.random())
                ang = gen.random() * 2 * math.pi
                x, y = c_slice[0] + rr * math.cos(ang), c_slice[1] + rr * math.sin(ang)
                if not (size <= x <= (cols - 1) * sc - size and size <= y <= (rows - 1) * sr - size):
                    continue
            z = (gen.random() - 0.5) * (normal_extent + 0.5 * T)
            c_pat = R0 @ np.array([x, y, z]) + geom0.P[:3, 3]
            if any(_dist_point_segment(c_pat, a, b) < size + gap + rod_r for a, b in segs):
                continue
            if block is not None and _in_box(c_pat, block, margin=size + 1.0):
                continue
            if any(np.linalg.norm(c_pat - c2) < size + r2 + gap for c2, r2 in taken):
                continue
            taken.append((c_pat, size))
            return c_pat
        return None

    normal = R0[:, 2]
    for i in range(counts["n_blobs"]):
        rodlike = i % 2 == 0
        if rodlike:
            radius = rod_r * (0.9 + 0.2 * gen.random())
            c = draw_xy(radius + T)
            if c is None:
                continue
            d = _random_cone(normal, 30.0, gen)
            half = T + 2.0 + 3.0 * gen.random()
            hu = p["rod_hu"] * (0.8 + 0.4 * gen.random())
            prims = [_Cyl(c - half * d, c + half * d, radius, hu, metal=True)]
            info = dict(shape="rod-like", diameter_mm=round(2 * radius, 4), hu=round(hu, 1))
        else:
            radius = 0.4 + 2.1 * gen.random()
            c = draw_xy(radius)
            if c is None:
                continue
            hu = 1500.0 + 6500.0 * gen.random()
            prims = [_Sphere(c, radius, hu)]
            info = dict(shape="sphere", diameter_mm=round(2 * radius, 4), hu=round(hu, 1))
        out.append(_Clutter("blob", prims, dict(info, centre_patient=c.tolist())))
    for i in range(counts["n_needles"]):
        radius = 0.25 + 0.5 * gen.random()
        hu = NEEDLE_HU * (0.7 + 0.6 * gen.random())
        if i % 2 == 0:  # across the slab: a spot with streaks
            length = 20.0 + 60.0 * gen.random()
            c = draw_xy(radius + 1.0)
            if c is None:
                continue
            d = _random_cone(normal, 45.0, gen)
            shape = "spot"
        else:  # in the slab: a line
            length = 15.0 + 45.0 * gen.random()
            c = draw_xy(length / 2)
            if c is None:
                continue
            ang = gen.random() * 2 * math.pi
            elev = math.radians((gen.random() * 2 - 1) * 2.0)
            d = R0 @ np.array([math.cos(ang) * math.cos(elev), math.sin(ang) * math.cos(elev), math.sin(elev)])
            shape = "line"
        a, b = c - length / 2 * d, c + length / 2 * d
        out.append(_Clutter("needle", [_Cyl(a, b, radius, hu, metal=True)],
                            dict(shape=shape, diameter_mm=round(2 * radius, 4), hu=round(hu, 1),
                                 start_patient=a.tolist(), end_patient=b.tolist())))
    for _ in range(counts["n_regions"]):
        semi_xy = 3.0 + 12.0 * gen.random(2)
        c = draw_xy(float(semi_xy.max()))
        if c is None:
            continue
        ang = gen.random() * 2 * math.pi
        ax = R0 @ np.array([[math.cos(ang), -math.sin(ang), 0.0], [math.sin(ang), math.cos(ang), 0.0], [0, 0, 1.0]])
        semi = np.array([semi_xy[0], semi_xy[1], 10.0 + 30.0 * gen.random()])
        bone = gen.random() < 0.5
        hu = 2300.0 + 2000.0 * gen.random()
        prims = [_Ellipsoid(c, ax, semi, hu)]
        if bone:  # cortical shell, cancellous inside
            shell = 1.5 + 1.5 * gen.random()
            inner = np.maximum(semi - shell, 0.5)
            prims.append(_Ellipsoid(c, ax, inner, 250.0 + 150.0 * gen.random()))
        out.append(_Clutter("region", prims, dict(shape="bone" if bone else "solid", semi_axes_mm=np.round(semi, 4).tolist(),
                                                  hu=round(hu, 1), centre_patient=c.tolist())))
    missing_n = sum(counts.values()) - len(out)
    if missing_n:
        log.warning("placed %d of %d clutter objects: no room left (min_gap_mm=%s)", len(out), sum(counts.values()), gap)
    return out


# --------------------------------------------------------------------------- internals: rendering


def _render(scene: _Scene, geom: _Geom, p: dict, ss: int, streaks: bool, quantize: bool, gen) -> np.ndarray:
    rows, cols = geom.shape
    sr, sc = geom.spacing
    sig = p["blur_mm"] / (2 * math.sqrt(2 * math.log(2)))
    sig_px = (sig / sr, sig / sc)
    # 1. the large, smooth things, box-integrated at pixel resolution
    img = np.full((rows, cols), AIR_HU, np.float64)
    if scene.body is not None:
        _paint_body(img, scene.body, geom)
    if scene.block is not None:
        _paint(img, scene.block, geom, max(2, ss // 3), 4)
    fine, metal_cuts = [], []  # small objects for the fine path; (x, y, strength) for streaks
    prims = [pr for c in scene.clutter for pr in c.prims] + [cyl for _, cyl in scene.rods]
    if scene.needle is not None:
        prims.append(scene.needle)
    for prim in prims:
        if prim.metal or _size(prim) < 6.0:
            fine.append(prim)
        else:
            _paint(img, prim, geom, max(2, ss // 3), None)
        if prim.metal:
            metal_cuts.extend(_metal_cuts(prim, geom, p["rod_hu"]))
    # 2. the small ones (rods, needles, blobs): fine grid, blurred before sampling
    adds = []
    for prim in fine:
        res = _fine_contribution(prim, geom, ss, img, sig_px)
        if res is False:  # too big for the fine grid (a long in-plane needle)
            _paint(img, prim, geom, ss, None)
        elif res is not None:
            adds.append(res)
    if p["blur_mm"] > 0:
        img = ndimage.gaussian_filter(img, sig_px, mode="nearest", truncate=4.0)
    for r0, c0, v in adds:
        img[r0:r0 + v.shape[0], c0:c0 + v.shape[1]] += v
    if streaks and p["streak_hu"] > 0 and metal_cuts:
        _add_streaks(img, metal_cuts, geom, p["streak_hu"], np.random.default_rng([scene.streak_seed, *_plane_key(geom)]))
    if p["noise_hu"] > 0:
        noise = gen.standard_normal((rows, cols))
        if p["noise_corr_mm"] > 0:
            sn = p["noise_corr_mm"] / (2 * math.sqrt(2 * math.log(2)))
            sn_px = (sn / sr, sn / sc)
            noise = ndimage.gaussian_filter(noise, sn_px, mode="wrap")
            delta = np.zeros((int(8 * sn_px[0]) * 2 + 3, int(8 * sn_px[1]) * 2 + 3))
            delta[delta.shape[0] // 2, delta.shape[1] // 2] = 1.0
            noise /= math.sqrt(float(np.sum(ndimage.gaussian_filter(delta, sn_px, mode="constant") ** 2)))
        img += p["noise_hu"] * noise
    np.clip(img, HU_MIN, HU_MAX, out=img)
    if quantize:
        np.rint(img, out=img)
    return img.astype(np.float32)


def _plane_key(geom: _Geom) -> list[int]:
    # streak pattern differs from slice to slice of a series, deterministically
    return [int(abs(round(v * 1000))) % (2**31) for v in geom.P[:3, 3]]


def _size(prim) -> float:
    if isinstance(prim, _Cyl):
        return prim.radius * 2
    if isinstance(prim, _Sphere):
        return prim.radius * 2
    if isinstance(prim, _Ellipsoid):
        return float(prim.semi.min() * 2)
    return 1e9


def _paint_body(img: np.ndarray, body: dict, geom: _Geom) -> None:
    """Elliptic cylinder along patient z: fat layer, soft tissue, a vertebra. Analytic, anti-aliased."""
    rows, cols = geom.shape
    sr, sc = geom.spacing
    P = geom.P
    # patient x, y of every pixel centre (the body is a cylinder along z: z does not matter)
    cc = np.arange(cols) * sc
    rr = np.arange(rows) * sr
    px = P[0, 3] + P[0, 0] * cc[None, :] + P[0, 1] * rr[:, None]
    py = P[1, 3] + P[1, 0] * cc[None, :] + P[1, 1] * rr[:, None]
    x = px - body["centre"][0]
    y = py - body["centre"][1]
    pix = min(sr, sc)

    def cover(a, b, cx=0.0, cy=0.0):
        xx, yy = x - cx, y - cy
        rho = np.sqrt((xx / a) ** 2 + (yy / b) ** 2)
        g = np.sqrt((xx / a**2) ** 2 + (yy / b**2) ** 2) / np.maximum(rho, 1e-9)
        sd = (rho - 1) / np.maximum(g, 1e-9)  # ~ signed distance, mm
        return np.clip(0.5 - sd / pix, 0.0, 1.0)

    a, b, f = body["a"], body["b"], body["fat_mm"]
    layers = [
        (cover(a, b), FAT_HU),
        (cover(a - f, b - f), TISSUE_HU),
        (cover(0.35 * a, 0.3 * b, -0.35 * a, -0.1 * b), 60.0),  # an organ (liver-like)
        (cover(0.10 * a, 0.09 * b, 0.0, 0.62 * b), 900.0),  # vertebral body: cortex
        (cover(0.10 * a - 1.5, 0.09 * b - 1.5, 0.0, 0.62 * b), 250.0),  # cancellous bone
    ]
    for frac, hu in layers:
        img += frac * (hu - img)


def _paint(img: np.ndarray, prim, geom: _Geom, ss: int, nd: int | None) -> None:
    res = _fraction(prim, geom, ss, nd)
    if res is None:
        return
    r0, c0, frac = res
    view = img[r0:r0 + frac.shape[0], c0:c0 + frac.shape[1]]
    view += frac * (prim.hu - view)


def _shape(prim, geom: _Geom, ss: int, nd: int | None):
    """Where and what ``prim`` is in this slab: (ext_lo, ext_hi, inside, seg2d, nd) or None.

    ``ext_lo``/``ext_hi``: its in-plane bounding box (slice x, y mm) within the slab;
    ``inside(x, y, z)``: indicator on slice-frame points (broadcasting); ``seg2d``: for
    cylinders, (a, b, limit) — points farther than ``limit`` from the 2-D segment a-b are
    outside; ``nd``: depth samples across the slab.
    """
    T = geom.T
    sr, sc = geom.spacing
    rows, cols = geom.shape
    half = T / 2
    if isinstance(prim, _Cyl):
        a = geom.to_slice(prim.p0)
        b = geom.to_slice(prim.p1)
        L = float(np.linalg.norm(b - a))
        u = (b - a) / L
        r = prim.radius
        zlo, zhi = -half - r, half + r
        if abs(u[2]) < 1e-12:
            if not zlo <= a[2] <= zhi:
                return None
            t0, t1 = 0.0, L
        else:
            ta, tb = (zlo - a[2]) / u[2], (zhi - a[2]) / u[2]
            t0, t1 = max(0.0, min(ta, tb)), min(L, max(ta, tb))
            if t0 > t1:
                return None
        qa, qb = a + t0 * u, a + t1 * u
        ext_lo = np.minimum(qa[:2], qb[:2]) - r
        ext_hi = np.maximum(qa[:2], qb[:2]) + r
        ref = qa
        lam_lo, lam_hi = -t0, L - t0
        shift_px = T * math.hypot(u[0], u[1]) / max(abs(u[2]), 1e-9) / min(sr, sc)
        if nd is None:
            nd = int(np.clip(math.ceil(max(8.0, ss * shift_px, 4 * T / r)), 8, 64))

        def inside(x, y, z):
            dx, dy, dz = x - ref[0], y - ref[1], z - ref[2]
            lam = dx * u[0] + dy * u[1] + dz * u[2]
            d2 = dx * dx + dy * dy + dz * dz - lam * lam
            return (d2 < r * r) & (lam >= lam_lo) & (lam <= lam_hi)

        seg2d = (qa[:2], qb[:2], r + 0.5 * math.hypot(sr, sc))
    elif isinstance(prim, _Sphere):
        c = geom.to_slice(prim.c)
        R = prim.radius
        if abs(c[2]) > half + R:
            return None
        ext_lo, ext_hi = c[:2] - R, c[:2] + R
        if nd is None:
            nd = int(np.clip(math.ceil(4 * T / R), 8, 32))

        def inside(x, y, z):
            return (x - c[0]) ** 2 + (y - c[1]) ** 2 + (z - c[2]) ** 2 < R * R

        seg2d = None
    elif isinstance(prim, _Ellipsoid):
        c = geom.to_slice(prim.c)
        A = geom.S[:3, :3] @ prim.axes  # columns: axes in slice frame
        s = prim.semi
        half_ext = np.sqrt(((A * s[None, :]) ** 2).sum(axis=1))
        if abs(c[2]) > half + half_ext[2]:
            return None
        ext_lo, ext_hi = c[:2] - half_ext[:2], c[:2] + half_ext[:2]
        if nd is None:
            nd = 4
        M = (A / s[None, :]).T  # rows: axis_k / s_k

        def inside(x, y, z):
            dx, dy, dz = x - c[0], y - c[1], z - c[2]
            acc = 0.0
            for k in range(3):
                acc = acc + (dx * M[k, 0] + dy * M[k, 1] + dz * M[k, 2]) ** 2
            return acc < 1.0

        seg2d = None
    elif isinstance(prim, _Box):
        F = geom.S @ prim.patient_T_box  # slice_T_box
        corners = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], float) * prim.size + prim.lo
        cs = corners @ F[:3, :3].T + F[:3, 3]
        if cs[:, 2].min() > half or cs[:, 2].max() < -half:
            return None
        ext_lo, ext_hi = cs[:, :2].min(axis=0), cs[:, :2].max(axis=0)
        if nd is None:
            nd = 4
        B = invert(F)  # box_T_slice
        lo, hi = prim.lo, prim.lo + prim.size

        def inside(x, y, z):
            ok = True
            for k in range(3):
                q = x * B[k, 0] + y * B[k, 1] + z * B[k, 2] + B[k, 3]
                ok = ok & (q >= lo[k]) & (q <= hi[k])
            return ok

        seg2d = None
    else:  # pragma: no cover
        raise TypeError(prim)
    return ext_lo, ext_hi, inside, seg2d, nd


def _fraction(prim, geom: _Geom, ss: int, nd: int | None):
    """Fraction of each pixel x slab occupied by ``prim``: (r0, c0, frac (h, w)) or None.

    Box integration over the pixel (``ss`` x ``ss`` sub-samples) and the slab (``nd``).
    """
    sh = _shape(prim, geom, ss, nd)
    if sh is None:
        return None
    ext_lo, ext_hi, inside, seg2d, nd = sh
    sr, sc = geom.spacing
    rows, cols = geom.shape
    T = geom.T
    c_lo = max(0, int(math.floor(ext_lo[0] / sc - 0.5)))
    c_hi = min(cols - 1, int(math.ceil(ext_hi[0] / sc + 0.5)))
    r_lo = max(0, int(math.floor(ext_lo[1] / sr - 0.5)))
    r_hi = min(rows - 1, int(math.ceil(ext_hi[1] / sr + 0.5)))
    if c_lo > c_hi or r_lo > r_hi:
        return None
    h, w = r_hi - r_lo + 1, c_hi - c_lo + 1
    rr, cc = np.mgrid[r_lo:r_hi + 1, c_lo:c_hi + 1]
    xs = (cc * sc).ravel().astype(float)
    ys = (rr * sr).ravel().astype(float)
    idx = np.arange(h * w)
    if seg2d is not None:
        pa, pb, lim = seg2d
        keep = _dist_points_segment_2d(xs, ys, pa, pb) <= lim
        idx, xs, ys = idx[keep], xs[keep], ys[keep]
    frac = np.zeros(h * w)
    if idx.size == 0:
        return None
    off = (np.arange(ss) + 0.5) / ss - 0.5
    ox = (off[None, :] * sc + 0 * off[:, None]).ravel()  # (ss*ss,)
    oy = (off[:, None] * sr + 0 * off[None, :]).ravel()
    zs = ((np.arange(nd) + 0.5) / nd - 0.5) * T
    per_px = ss * ss * nd
    chunk = max(1, _MAX_POINTS_PER_CHUNK // per_px)
    for s0 in range(0, idx.size, chunk):
        sl = slice(s0, s0 + chunk)
        x = (xs[sl, None] + ox[None, :])[:, :, None]
        y = (ys[sl, None] + oy[None, :])[:, :, None]
        z = zs[None, None, :]
        frac[idx[sl]] = inside(x, y, z).mean(axis=(1, 2))
    frac = frac.reshape(h, w)
    if not frac.any():
        return None
    return r_lo, c_lo, frac


def _fine_contribution(prim, geom: _Geom, ss: int, I0: np.ndarray, sig_px: tuple[float, float]):
    """Blurred contribution of a small object, rendered on a grid ``ss`` times finer.

    The object's occupancy (integrated over the slab) is computed on the fine grid, turned
    into a contribution ``f * (hu - background)``, integrated over the pixel aperture
    (box of one pixel), blurred by the Gaussian PSF and *then* sampled at the pixel
    centres. Sampling after the blur keeps the centroid of a symmetric spot on its true
    centre (box integration at pixel resolution shifts it by up to ~0.05 px).

    Returns (r0, c0, values (h, w)), None when the object misses the slab, or ``False``
    when it is too large for the fine grid (the caller falls back to box integration).
    """
    sh = _shape(prim, geom, ss, None)
    if sh is None:
        return None
    ext_lo, ext_hi, inside, seg2d, nd = sh
    sr, sc = geom.spacing
    rows, cols = geom.shape
    m = int(math.ceil(4.0 * max(sig_px) + 1.0))
    c_lo = max(0, int(math.floor(ext_lo[0] / sc)) - m)
    c_hi = min(cols - 1, int(math.ceil(ext_hi[0] / sc)) + m)
    r_lo = max(0, int(math.floor(ext_lo[1] / sr)) - m)
    r_hi = min(rows - 1, int(math.ceil(ext_hi[1] / sr)) + m)
    if c_lo > c_hi or r_lo > r_hi:
        return None
    h, w = r_hi - r_lo + 1, c_hi - c_lo + 1
    H, W = h * ss, w * ss
    if H * W * nd > 2 * _MAX_POINTS_PER_CHUNK:
        return False
    half = (ss - 1) / 2
    ys_f = (r_lo + (np.arange(H) - half) / ss) * sr
    xs_f = (c_lo + (np.arange(W) - half) / ss) * sc
    Y, X = np.meshgrid(ys_f, xs_f, indexing="ij")
    xs, ys = X.ravel(), Y.ravel()
    idx = np.arange(H * W)
    if seg2d is not None:
        pa, pb, lim = seg2d
        keep = _dist_points_segment_2d(xs, ys, pa, pb) <= lim
        idx, xs, ys = idx[keep], xs[keep], ys[keep]
    if idx.size == 0:
        return None
    f = np.zeros(H * W)
    zs = ((np.arange(nd) + 0.5) / nd - 0.5) * geom.T
    chunk = max(1, _MAX_POINTS_PER_CHUNK // nd)
    for s0 in range(0, idx.size, chunk):
        sl = slice(s0, s0 + chunk)
        f[idx[sl]] = inside(xs[sl, None], ys[sl, None], zs[None, :]).mean(axis=1)
    if not f.any():
        return None
    bg = np.repeat(np.repeat(I0[r_lo:r_hi + 1, c_lo:c_hi + 1], ss, axis=0), ss, axis=1)
    contrib = f.reshape(H, W) * (prim.hu - bg)
    if ss > 1:
        contrib = ndimage.uniform_filter(contrib, size=ss, mode="constant")
    if max(sig_px) > 0:
        contrib = ndimage.gaussian_filter(contrib, (sig_px[0] * ss, sig_px[1] * ss), mode="constant", truncate=4.0)
    k0 = int(half)
    return r_lo, c_lo, contrib[k0::ss, k0::ss]


def _metal_cuts(cyl: _Cyl, geom: _Geom, rod_hu: float) -> list[tuple[float, float, float, bool]]:
    """Where a metal cylinder crosses the slab, for streaks: [(x_mm, y_mm, strength, across)]."""
    a, b = geom.to_slice(cyl.p0), geom.to_slice(cyl.p1)
    d = b - a
    L = float(np.linalg.norm(d))
    u = d / L
    strength = (cyl.radius / 0.5) ** 2 * cyl.hu / max(rod_hu, 1.0)
    half = geom.T / 2
    if abs(u[2]) > 0.3:  # across the slab: one cut
        t = -a[2] / u[2]
        if -half / abs(u[2]) <= t <= L + half / abs(u[2]):
            q = a + np.clip(t, 0, L) * u
            return [(float(q[0]), float(q[1]), strength, True)]
        return []
    # (nearly) in the slab: a row of weak cuts along the visible part
    ts = np.linspace(0, L, max(2, int(L / 5.0) + 1))
    pts = a[None, :] + ts[:, None] * u[None, :]
    vis = np.abs(pts[:, 2]) <= half + cyl.radius
    return [(float(q[0]), float(q[1]), strength / max(1, vis.sum()), False) for q in pts[vis]]


def _add_streaks(img, cuts, geom: _Geom, amp: float, srng) -> None:
    """Faint radial bright/dark streaks from each metal cut, dark bands between pairs."""
    rows, cols = geom.shape
    sr, sc = geom.spacing
    reach = 45.0  # mm
    for x0, y0, s, _ in cuts:
        c_lo, c_hi = max(0, int((x0 - reach) / sc)), min(cols, int((x0 + reach) / sc) + 1)
        r_lo, r_hi = max(0, int((y0 - reach) / sr)), min(rows, int((y0 + reach) / sr) + 1)
        if c_lo >= c_hi or r_lo >= r_hi:
            continue
        X = np.arange(c_lo, c_hi) * sc - x0
        Y = np.arange(r_lo, r_hi) * sr - y0
        X, Y = np.meshgrid(X, Y)
        rad = np.hypot(X, Y)
        taper = np.exp(-rad / 20.0) * (1 - np.exp(-(rad / 1.5) ** 2))
        acc = np.zeros_like(rad)
        for _ in range(6):
            th = srng.random() * math.pi
            a_k = (srng.random() * 2 - 1) * amp * math.sqrt(s)
            w = 0.4 + 0.6 * srng.random()
            dperp = X * math.sin(th) - Y * math.cos(th)
            acc += a_k * np.exp(-0.5 * (dperp / w) ** 2)
        img[r_lo:r_hi, c_lo:c_hi] += acc * taper
    # beam hardening: a dark band along the line between two metal objects crossing the slab
    across = [c for c in cuts if c[3]]
    for i in range(len(across)):
        for j in range(i + 1, len(across)):
            (xa, ya, sa, _), (xb, yb, sb, _) = across[i], across[j]
            L = math.hypot(xb - xa, yb - ya)
            if L < 2.0 or L > 80.0:
                continue
            c_lo, c_hi = max(0, int((min(xa, xb) - 3) / sc)), min(cols, int((max(xa, xb) + 3) / sc) + 1)
            r_lo, r_hi = max(0, int((min(ya, yb) - 3) / sr)), min(rows, int((max(ya, yb) + 3) / sr) + 1)
            if c_lo >= c_hi or r_lo >= r_hi:
                continue
            X, Y = np.meshgrid(np.arange(c_lo, c_hi) * sc - xa, np.arange(r_lo, r_hi) * sr - ya)
            ux, uy = (xb - xa) / L, (yb - ya) / L
            along = X * ux + Y * uy
            perp = -X * uy + Y * ux
            inside = np.clip(np.minimum(along, L - along) / 1.5, 0, 1)
            band = -0.6 * amp * math.sqrt(sa * sb) * np.exp(-0.5 * (perp / 0.6) ** 2) * inside
            img[r_lo:r_hi, c_lo:c_hi] += band


# --------------------------------------------------------------------------- internals: truth


def _rod_status(design: Design, T_fid, geom: _Geom):
    """Per rod: (xy (2,), lam, status) with status 'full' | 'partial' | 'ends in slab' | 'not cut'."""
    fid_T_slice = invert(T_fid) @ geom.P
    xy, inside, lam = design.intersect_plane(fid_T_slice)
    R = invert(fid_T_slice)[:3, :3]
    d_slice = design.directions @ R.T
    out = []
    half = geom.T / 2
    for i, rod in enumerate(design.rods):
        uz = abs(float(d_slice[i, 2]))
        L = rod.length
        if uz < 1e-9:
            out.append((xy[i], lam[i], "not cut"))
            continue
        # the cylinder (not only its axis) must lie in the slab: its rim reaches r·tanθ further
        reach = half / uz + rod.diameter / 2 * math.sqrt(max(0.0, 1 - uz * uz)) / uz
        lo, hi = lam[i] - reach, lam[i] + reach
        if inside[i]:
            status = "full" if lo >= 0 and hi <= L else "partial"
        elif hi >= 0 and lo <= L:
            status = "ends in slab"
        else:
            status = "not cut"
        out.append((xy[i], lam[i], status))
    return out


def _count_full_spots(design, T_fid, P, T_slab, shape, spacing) -> int:
    geom = _Geom(P, shape, spacing, T_slab)
    n = 0
    for xy, _, status in _rod_status(design, T_fid, geom):
        if status == "full":
            r, c = geom.rc(xy)
            if geom.in_image(r, c, margin=4.0):
                n += 1
    return n


def _truth(design, T_fid, geom: _Geom, scene: _Scene, missing, ndl, params) -> SliceTruth:
    spots, other = [], []
    for rod, (xy, lam, status) in zip(design.rods, _rod_status(design, T_fid, geom)):
        if rod.id in missing:
            continue
        if status in ("full", "partial"):
            r, c = geom.rc(xy)
            if geom.in_image(r, c):
                spots.append(dict(rod=rod.id, row=r, col=c, x_mm=float(xy[0]), y_mm=float(xy[1]),
                                  lambda_mm=float(lam), partial=status == "partial"))
            else:
                other.append(dict(rod=rod.id, reason="outside image"))
        else:
            other.append(dict(rod=rod.id, reason=status))
    outliers = []
    for cl in scene.clutter:
        t = _clutter_truth(cl, geom)
        if t is not None:
            outliers.append(t)
    needle_truth = _needle_truth(ndl, geom) if ndl is not None else None
    return SliceTruth(design.name, np.array(T_fid, float), np.array(geom.P, float), geom.spacing, geom.T,
                      spots, outliers, list(missing), other, needle_truth, dict(params))


def fiducial_truth(design: Design | str | None, patient_T_fid, patient_T_slice, *, shape, pixel_spacing,
                   slice_thickness: float, missing_rods: Iterable[str] = (), params: dict | None = None) -> SliceTruth:
    """The truth of the fiducial's rods in a slab, whatever rendered the image.

    One definition for every image chain: a rod's truth spot is where its centre line
    crosses the slab's mid-plane, inside the rod and the image (see :class:`SliceTruth`).

    Examples
    --------
    >>> from ctbot.fiducial import builtin_design
    >>> d = builtin_design()
    >>> P = slice_geometry((128, 128), (0.5, 0.5))
    >>> T = random_pose(d, 3, patient_T_slice=P, shape=(128, 128))
    >>> len(fiducial_truth(d, T, P, shape=(128, 128), pixel_spacing=(0.5, 0.5), slice_thickness=1.0).spots)
    6
    """
    design = load_design(design)
    geom = _Geom(as_rigid(patient_T_slice, "patient_T_slice"), _check_shape(shape), _check_spacing(pixel_spacing),
                 _check_positive(slice_thickness, "slice_thickness"))
    return _truth(design, as_rigid(patient_T_fid, "patient_T_fid"), geom, _Scene(None, None, [], [], None, 0),
                  set(missing_rods), None, params or {})


def _clutter_truth(cl: _Clutter, geom: _Geom) -> dict | None:
    half = geom.T / 2
    prim = cl.prims[0]
    base = dict(kind=cl.kind, **cl.info)
    if isinstance(prim, _Cyl):
        vis = _cyl_visible(prim, geom)
        if vis is None:
            return None
        qa, qb, mid = vis
        r, c = geom.rc(mid)
        base.update(row=r, col=c)
        if cl.info.get("shape") == "line":
            ra, ca = geom.rc(qa)
            rb, cb = geom.rc(qb)
            base.update(rc_ends=[[ra, ca], [rb, cb]])
    else:
        centre = geom.to_slice(prim.c)
        size = prim.radius if isinstance(prim, _Sphere) else float(np.sqrt(((geom.S[:3, :3] @ prim.axes * prim.semi) ** 2).sum(axis=1))[2])
        if abs(centre[2]) > half + size:
            return None
        r, c = geom.rc(centre)
        base.update(row=r, col=c)
    if not geom.in_image(base["row"], base["col"]):
        return None
    return base


def _cyl_visible(cyl: _Cyl, geom: _Geom):
    """Axis part inside the slab (slice frame): (start, end, centre) or None. Centre: the
    mid-plane crossing when the axis crosses it, else the middle of the visible part."""
    a, b = geom.to_slice(cyl.p0), geom.to_slice(cyl.p1)
    L = float(np.linalg.norm(b - a))
    u = (b - a) / L
    half = geom.T / 2
    if abs(u[2]) < 1e-12:
        if abs(a[2]) > half:
            return None
        return a, b, (a + b) / 2
    ta, tb = (-half - a[2]) / u[2], (half - a[2]) / u[2]
    t0, t1 = max(0.0, min(ta, tb)), min(L, max(ta, tb))
    if t0 > t1:
        return None
    tm = -a[2] / u[2]
    mid = a + tm * u if 0 <= tm <= L else a + (t0 + t1) / 2 * u
    return a + t0 * u, a + t1 * u, mid


def _needle_truth(ndl: Needle, geom: _Geom) -> dict:
    tip_s = geom.to_slice(ndl.tip_patient)
    axis_s = geom.S[:3, :3] @ ndl.axis_patient
    tail = ndl.entry_patient - ndl.shaft_mm * ndl.axis_patient
    vis = _cyl_visible(_Cyl(tail, ndl.tip_patient, ndl.diameter_mm / 2, ndl.hu), geom)
    tr, tc = geom.rc(tip_s)
    out = dict(tip_patient=ndl.tip_patient.tolist(), entry_patient=ndl.entry_patient.tolist(),
               axis_patient=ndl.axis_patient.tolist(), diameter_mm=ndl.diameter_mm, shaft_mm=ndl.shaft_mm,
               tip_rc=[tr, tc], tip_offset_mm=float(tip_s[2]), tip_in_slab=bool(abs(tip_s[2]) <= geom.T / 2),
               angle_to_plane_deg=float(math.degrees(math.asin(min(1.0, abs(axis_s[2]))))))
    if vis is None:
        out.update(seen="none", rc=None, rc_ends=None)
    else:
        qa, qb, mid = vis
        out.update(seen="across" if out["angle_to_plane_deg"] > 20.0 else "in_plane", rc=list(geom.rc(mid)),
                   rc_ends=[list(geom.rc(qa)), list(geom.rc(qb))])
    return out


# --------------------------------------------------------------------------- small helpers


def _uid(salt: int, what: str) -> str:
    from pydicom.uid import generate_uid

    return generate_uid(entropy_srcs=[f"ctbot-sim:{salt}:{what}"])


def _rng(seed) -> np.random.Generator:
    if isinstance(seed, np.random.Generator):
        return seed
    if isinstance(seed, bool) or not isinstance(seed, _SEED_KINDS):
        raise InputError(f"`seed` must be an int or a numpy.random.Generator, got {seed!r}")
    if seed < 0:
        raise InputError(f"`seed` must be >= 0, got {seed}")
    return np.random.default_rng(int(seed))


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rot_z_to(z: np.ndarray) -> np.ndarray:
    """A rotation taking +z to the unit vector ``z`` (minimal rotation)."""
    z = z / np.linalg.norm(z)
    ez = np.array([0.0, 0.0, 1.0])
    v = np.cross(ez, z)
    s, c = np.linalg.norm(v), float(ez @ z)
    if s < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    k = v / s
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * K + (1 - c) * K @ K


def _random_cone(axis: np.ndarray, max_deg: float, gen) -> np.ndarray:
    cos_t = 1 - gen.random() * (1 - math.cos(math.radians(max_deg)))
    sin_t = math.sqrt(max(0.0, 1 - cos_t**2))
    phi = gen.random() * 2 * math.pi
    return _rot_z_to(axis) @ np.array([sin_t * math.cos(phi), sin_t * math.sin(phi), cos_t])


def _dist_point_segment(p, a, b) -> float:
    d = b - a
    t = float(np.clip((p - a) @ d / (d @ d), 0.0, 1.0))
    return float(np.linalg.norm(p - (a + t * d)))


def _dist_points_segment_2d(xs, ys, a, b) -> np.ndarray:
    d = b - a
    dd = float(d @ d)
    if dd < 1e-18:
        return np.hypot(xs - a[0], ys - a[1])
    t = np.clip(((xs - a[0]) * d[0] + (ys - a[1]) * d[1]) / dd, 0.0, 1.0)
    return np.hypot(xs - (a[0] + t * d[0]), ys - (a[1] + t * d[1]))


def _in_box(p_patient, box: _Box, margin: float) -> bool:
    B = invert(box.patient_T_box)
    q = B[:3, :3] @ p_patient + B[:3, 3]
    return bool(np.all(q >= box.lo - margin) and np.all(q <= box.lo + box.size + margin))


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
