"""The slice object every step of the pipeline passes around.

Frames (``shared/CONVENTIONS.md``):

- ``img``: pixel index (row, col), pixel centres at integers.
- ``slice``: origin at the centre of pixel (0, 0), x along increasing col, y along
  increasing row, z = x × y; mm. So pixel (r, c) is at slice (c·Δcol, r·Δrow, 0).
- ``patient``: DICOM LPS. ``patient_T_slice`` has columns
  [IOP[0:3], IOP[3:6], IOP[0:3] × IOP[3:6], IPP].

Examples
--------
>>> import numpy as np
>>> s = CTSlice(np.zeros((4, 5), np.float32), pixel_spacing=(0.5, 0.25))
>>> s.rc_to_slice([[2.0, 4.0]]).tolist()
[[1.0, 1.0]]
>>> s.rc_to_patient([[2.0, 4.0]]).tolist()
[[1.0, 1.0, 0.0]]
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ctbot.errors import InputError

__all__ = ["CTSlice", "patient_T_slice_from_dicom"]


#: a slice position farther than this from the patient frame's origin is not a scanner's (mm)
MAX_POSITION_MM = 1.0e5


def patient_T_slice_from_dicom(image_position, image_orientation) -> np.ndarray:
    """``patient_T_slice`` (4x4) from ImagePositionPatient and ImageOrientationPatient.

    Parameters
    ----------
    image_position : array_like, shape (3,)
        IPP, mm, LPS: the centre of pixel (0, 0).
    image_orientation : array_like, shape (6,)
        IOP: direction cosines of the first row (along increasing col), then of the
        first column (along increasing row). They are re-orthonormalised if they are
        slightly off (rounded values in files), refused if far off.

    Examples
    --------
    >>> patient_T_slice_from_dicom([1, 2, 3], [1, 0, 0, 0, 1, 0])[:3].tolist()
    [[1.0, 0.0, 0.0, 1.0], [0.0, 1.0, 0.0, 2.0], [0.0, 0.0, 1.0, 3.0]]
    """
    ipp = np.asarray(image_position, float).reshape(-1)
    iop = np.asarray(image_orientation, float).reshape(-1)
    if ipp.shape != (3,) or not np.all(np.isfinite(ipp)):
        raise InputError(f"ImagePositionPatient must be 3 finite numbers, got {ipp.tolist()}")
    if np.any(np.abs(ipp) > MAX_POSITION_MM):
        raise InputError(f"ImagePositionPatient {ipp.tolist()} lies more than {MAX_POSITION_MM / 1000:g} m from the "
                         "patient frame's origin: not a scanner's slice position")
    if iop.shape != (6,) or not np.all(np.isfinite(iop)):
        raise InputError(f"ImageOrientationPatient must be 6 finite numbers, got {iop.tolist()}")
    # plain floats: this runs once per slice read, where numpy's per-call cost dominates
    u0, u1, u2, v0, v1, v2 = iop.tolist()
    nu, nv = math.sqrt(u0 * u0 + u1 * u1 + u2 * u2), math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
    if abs(nu - 1) > 1e-2 or abs(nv - 1) > 1e-2 or abs(u0 * v0 + u1 * v1 + u2 * v2) > 1e-2:
        raise InputError(
            f"ImageOrientationPatient {iop.tolist()} is not two orthogonal unit vectors"
        )
    u0, u1, u2 = u0 / nu, u1 / nu, u2 / nu
    d = v0 * u0 + v1 * u1 + v2 * u2
    v0, v1, v2 = v0 - d * u0, v1 - d * u1, v2 - d * u2
    nv = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
    v0, v1, v2 = v0 / nv, v1 / nv, v2 / nv
    x, y, z = ipp.tolist()
    return np.array([
        [u0, v0, u1 * v2 - u2 * v1, x],
        [u1, v1, u2 * v0 - u0 * v2, y],
        [u2, v2, u0 * v1 - u1 * v0, z],
        [0.0, 0.0, 0.0, 1.0],
    ])


@dataclass
class CTSlice:
    """One image plane with its geometry.

    Attributes
    ----------
    pixels : ndarray, shape (rows, cols), float32
        Values in HU for CT (``is_hu``), otherwise the modality's stored values after
        rescale.
    pixel_spacing : tuple (row_mm, col_mm)
        DICOM PixelSpacing order: distance between rows, then between columns.
    slice_thickness : float
        Nominal slab thickness, mm (NaN when unknown).
    patient_T_slice : ndarray, shape (4, 4)
    modality : str
    is_hu : bool
        True when ``pixels`` are Hounsfield units (CT with a rescale to HU).

    Examples
    --------
    Pixel (row, col) to patient and back, on an oblique, anisotropic slice:

    >>> P = patient_T_slice_from_dicom([10.0, 20.0, 30.0], [0.0, 1.0, 0.0, 0.6, 0.0, -0.8])
    >>> s = CTSlice(np.zeros((100, 80), np.float32), pixel_spacing=(0.7, 0.5), patient_T_slice=P)
    >>> p = s.rc_to_patient([[10.0, 4.0]])
    >>> p.round(9).tolist()    # IPP + col * 0.5 * IOP[0:3] + row * 0.7 * IOP[3:6]
    [[14.2, 22.0, 24.4]]
    >>> bool(np.allclose(s.slice_to_rc(s.patient_to_slice(p)[:, :2]), [[10.0, 4.0]]))
    True
    >>> CTSlice(np.zeros(5))
    Traceback (most recent call last):
    ...
    ctbot.errors.InputError: `pixels` must be a 2-D array (rows, cols), got shape (5,)
    """

    pixels: np.ndarray
    pixel_spacing: tuple[float, float] = (1.0, 1.0)
    slice_thickness: float = float("nan")
    patient_T_slice: np.ndarray = field(default_factory=lambda: np.eye(4))
    modality: str = "CT"
    is_hu: bool = True
    series_uid: str = ""
    instance_uid: str = ""  # SOP Instance UID
    study_uid: str = ""
    frame_index: int = 0
    source: str = ""

    def __post_init__(self) -> None:
        px = np.asarray(self.pixels)
        if px.ndim != 2:
            raise InputError(f"`pixels` must be a 2-D array (rows, cols), got shape {px.shape}")
        self.pixels = px.astype(np.float32, copy=False)
        sp = np.asarray(self.pixel_spacing, float).reshape(-1)
        if sp.shape != (2,) or not np.all(np.isfinite(sp)) or np.any(sp <= 0):
            raise InputError(f"`pixel_spacing` must be 2 positive numbers [row mm, col mm], got {sp.tolist()}")
        self.pixel_spacing = (float(sp[0]), float(sp[1]))
        T = np.asarray(self.patient_T_slice, float)
        if T.shape != (4, 4):
            raise InputError(f"`patient_T_slice` must have shape (4, 4), got {T.shape}")
        self.patient_T_slice = T

    @property
    def shape(self) -> tuple[int, int]:
        return self.pixels.shape  # type: ignore[return-value]

    @property
    def spacing_xy(self) -> np.ndarray:
        """(col mm, row mm): the scale from (col, row) to slice (x, y)."""
        return np.array([self.pixel_spacing[1], self.pixel_spacing[0]])

    def rc_to_slice(self, rc_img) -> np.ndarray:
        """Pixel (row, col) → slice (x, y) mm. Shape (N, 2) → (N, 2)."""
        rc = _as_n2(rc_img, "rc_img")
        return rc[:, ::-1] * self.spacing_xy

    def slice_to_rc(self, xy_slice) -> np.ndarray:
        """Slice (x, y) mm → pixel (row, col). Shape (N, 2) → (N, 2)."""
        xy = _as_n2(xy_slice, "xy_slice")
        return (xy / self.spacing_xy)[:, ::-1]

    def rc_to_patient(self, rc_img) -> np.ndarray:
        """Pixel (row, col) → patient (LPS) mm. Shape (N, 2) → (N, 3)."""
        xy = self.rc_to_slice(rc_img)
        T = self.patient_T_slice
        return xy[:, :1] * T[:3, 0] + xy[:, 1:2] * T[:3, 1] + T[:3, 3]

    def patient_to_slice(self, p_patient) -> np.ndarray:
        """Patient (LPS) mm → slice (x, y, z) mm; z is the distance off the plane. (N, 3) → (N, 3)."""
        p = np.asarray(p_patient, float).reshape(-1, 3)
        T = self.patient_T_slice
        return (p - T[:3, 3]) @ T[:3, :3]


def _as_n2(a, name: str) -> np.ndarray:
    arr = np.asarray(a, float)
    if arr.ndim == 1 and arr.shape == (2,):
        arr = arr[None]
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise InputError(f"`{name}` must have shape (N, 2), got {arr.shape}")
    return arr
