"""The 3-D scene of the fast simulator: slice geometry, poses, the primitives and clutter.

A scene is built once per series (:func:`_build_scene`): the body, the fiducial's block
and rods, clutter placed in 3-D around the slab(s), a control needle; every slice of the
series is then rendered from it (``simulate/fast.py``). Frames: ``shared/CONVENTIONS.md``.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from ctbot.errors import InputError
from ctbot.fiducial.design import Design, load_design
from ctbot.transforms import as_rigid, invert
from ctbot.imaging.simulate.params import (
    NEEDLE_HU,
    SliceParams,
    _check_finite,
    _check_positive,
    _check_shape,
    _check_spacing,
    _rng,
)

__all__ = ["Needle", "slice_geometry", "random_pose"]

log = logging.getLogger(__name__)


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

    Examples
    --------
    >>> n = Needle([0.0, 0.0, 50.0], [0.0, 0.0, 0.0])
    >>> n.tip_patient.tolist(), n.diameter_mm, n.shaft_mm
    ([0.0, 0.0, 50.0], 1.2, 40.0)
    >>> Needle([0, 0, 0.0], [0, 0, 0.5])
    Traceback (most recent call last):
    ...
    ctbot.errors.InputError: needle tip and entry point must be at least 1 mm apart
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


# --------------------------------------------------------------------------- geometry and poses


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
    design : Design, path, built-in name or None (the default, ``ctbot-facecube``)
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


# --------------------------------------------------------------------------- primitives and the scene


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


def _build_scene(design: Design, T_fid, geom0: _Geom, normal_extent: float, ndl: Needle | None, prm: SliceParams,
                 gen) -> _Scene:
    """The 3-D scene of a series: ``geom0`` its central plane, ``normal_extent`` the
    distance between its outer planes along the normal (clutter spreads over it)."""
    rows, cols = geom0.shape
    sr, sc = geom0.spacing
    fov = np.array([(cols - 1) * sc, (rows - 1) * sr])
    body_d = None
    if prm.body:
        centre_slice = np.array([fov[0] / 2, fov[1] / 2 + 0.08 * fov[1], 0.0])
        centre_patient = geom0.P[:3, :3] @ centre_slice + geom0.P[:3, 3]
        body_d = dict(centre=centre_patient[:2], a=0.44 * fov[0], b=0.34 * fov[1], fat_mm=min(12.0, 0.04 * fov[0]))
    block = None
    if prm.fiducial_body:
        lo, size = design.body_box()
        block = _Box(T_fid, np.asarray(lo, float), np.asarray(size, float), prm.plastic_hu)
    rods = []
    for r in design.rods:
        if r.id in prm.missing_rods:
            continue
        a = T_fid[:3, :3] @ r.start + T_fid[:3, 3]
        b = T_fid[:3, :3] @ r.end + T_fid[:3, 3]
        rods.append((r.id, _Cyl(a, b, r.diameter / 2, prm.rod_hu)))
    needle_prim = None
    if ndl is not None:
        tail = ndl.entry_patient - ndl.shaft_mm * ndl.axis_patient
        needle_prim = _Cyl(tail, ndl.tip_patient, ndl.diameter_mm / 2, ndl.hu)
    clutter = _place_clutter(design, T_fid, geom0, normal_extent, prm, block, gen)
    return _Scene(body_d, block, rods, clutter, needle_prim, int(gen.integers(0, 2**62)))


def _place_clutter(design: Design, T_fid, geom0: _Geom, normal_extent: float, prm: SliceParams, block: _Box | None,
                   gen) -> list:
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
    gap = prm.min_gap_mm
    clutter_radius = prm.clutter_radius_mm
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
    for i in range(prm.n_blobs):
        rodlike = i % 2 == 0
        if rodlike:
            radius = rod_r * (0.9 + 0.2 * gen.random())
            c = draw_xy(radius + T)
            if c is None:
                continue
            d = _random_cone(normal, 30.0, gen)
            half = T + 2.0 + 3.0 * gen.random()
            hu = prm.rod_hu * (0.8 + 0.4 * gen.random())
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
    for i in range(prm.n_needles):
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
    for _ in range(prm.n_regions):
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
    n_asked = prm.n_blobs + prm.n_needles + prm.n_regions
    if n_asked > len(out):
        log.warning("placed %d of %d clutter objects: no room left (min_gap_mm=%s)", len(out), n_asked, gap)
    return out


# --------------------------------------------------------------------------- small helpers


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


def _in_box(p_patient, box: _Box, margin: float) -> bool:
    B = invert(box.patient_T_box)
    q = B[:3, :3] @ p_patient + B[:3, 3]
    return bool(np.all(q >= box.lo - margin) and np.all(q <= box.lo + box.size + margin))
