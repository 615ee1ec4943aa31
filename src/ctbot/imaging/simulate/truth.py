"""Ground truth of a simulated slice (:class:`SliceTruth`), one definition for every image chain.

A rod's truth spot is where its centre line crosses the slab's mid-plane
(``Design.intersect_plane``), inside the rod and the image; :func:`fiducial_truth` gives it
for any renderer, the fast one adds its clutter and needle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Iterable

import numpy as np

from ctbot.errors import InputError
from ctbot.fiducial.design import Design, load_design
from ctbot.transforms import as_rigid
from ctbot.imaging.simulate.params import _check_positive, _check_shape, _check_spacing
from ctbot.imaging.simulate.scene import Needle, _Clutter, _Cyl, _Geom, _rod_status, _Scene, _Sphere

__all__ = ["SliceTruth", "fiducial_truth"]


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

    Examples
    --------
    >>> from ctbot.fiducial import builtin_design
    >>> from ctbot.imaging.simulate import random_pose, slice_geometry
    >>> d = builtin_design()
    >>> P = slice_geometry((128, 128), (0.5, 0.5))
    >>> t = fiducial_truth(d, random_pose(d, 3, patient_T_slice=P, shape=(128, 128)), P, shape=(128, 128),
    ...                    pixel_spacing=(0.5, 0.5), slice_thickness=1.0)
    >>> t.spots_rc.shape, sorted(t.spot_rods) == sorted(d.ids)
    ((6, 2), True)
    >>> SliceTruth.from_dict(t.to_dict()).spots == t.spots
    True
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


def fiducial_truth(design: Design | str | None, patient_T_fid, patient_T_slice, *, shape, pixel_spacing,
                   slice_thickness: float, missing_rods: Iterable[str] = (), params: dict | None = None) -> SliceTruth:
    """The truth of the fiducial's rods in a slab, whatever rendered the image.

    One definition for every image chain: a rod's truth spot is where its centre line
    crosses the slab's mid-plane, inside the rod and the image (see :class:`SliceTruth`).

    Parameters
    ----------
    design : Design, path, built-in name or None
        The fiducial.
    patient_T_fid : array_like, shape (4, 4)
        Its pose, ``fid`` → patient (LPS), mm.
    patient_T_slice : array_like, shape (4, 4)
        The slice plane, ``slice`` → patient, mm.
    shape : (rows, cols)
        The image grid.
    pixel_spacing : (row_mm, col_mm)
        The pixel size.
    slice_thickness : float
        The slab, mm.
    missing_rods : iterable of str
        Rod ids not rendered.
    params : dict, optional
        The simulator's parameters, recorded in the truth.

    Returns
    -------
    SliceTruth

    Examples
    --------
    >>> from ctbot.fiducial import builtin_design
    >>> from ctbot.imaging.simulate import fiducial_truth, random_pose, slice_geometry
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
