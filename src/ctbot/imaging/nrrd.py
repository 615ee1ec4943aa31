"""Read 3-D NRRD volumes (3D Slicer's format) as a stack of :class:`CTSlice`.

NRRD stores a volume with its first axis fastest; with pynrrd's default
``index_order='F'`` the array is indexed ``data[i, j, k]`` and voxel (i, j, k) lies at
``space origin + i·d_i + j·d_j + k·d_k`` where ``d_i, d_j, d_k`` are the rows of
``space directions``. Slice ``k`` becomes a :class:`CTSlice` with
``pixels[row, col] = data[col, row, k]``: columns run along the first axis (i), rows
along the second (j), exactly as DICOM stores an image whose IOP is
``[d_i/|d_i|, d_j/|d_j|]``, IPP ``origin + k·d_k`` and PixelSpacing ``[|d_j|, |d_i|]``.

Patient frame: ``left-posterior-superior`` (LPS, DICOM's) is used as is;
``right-anterior-superior`` (RAS) is converted to LPS by negating x and y. Other spaces
(``scanner-xyz``, ``3D-right-handed``, none) carry no patient frame and are refused.

Examples
--------
>>> import numpy as np, nrrd, tempfile, os
>>> vol = np.zeros((4, 3, 2), np.uint16); vol[3, 1, 1] = 500     # (i, j, k)
>>> path = os.path.join(tempfile.mkdtemp(), "v.nrrd")
>>> nrrd.write(path, vol, {"space": "left-posterior-superior",
...     "space directions": np.diag([0.5, 0.7, 2.0]), "space origin": [10.0, 0, 0]})
>>> s = read_nrrd_slices(path)
>>> len(s), s[1].shape, s[1].pixel_spacing, s[1].is_hu
(2, (3, 4), (0.7, 0.5), False)
>>> float(s[1].pixels[1, 3]), s[1].rc_to_patient([1, 3]).tolist()
(500.0, [[11.5, 0.7, 2.0]])
"""

from __future__ import annotations

import logging
import math
import os

import numpy as np

from ctbot.errors import InputError
from ctbot.imaging.slice import CTSlice, patient_T_slice_from_dicom

__all__ = ["read_nrrd_slices"]

logger = logging.getLogger(__name__)

_LPS = {"left-posterior-superior", "lps"}
_RAS = {"right-anterior-superior", "ras"}


def read_nrrd_slices(path, *, modality: str = "MR", is_hu: bool | None = None) -> list[CTSlice]:
    """Read a 3-D scalar NRRD volume into one slice per index along its third axis.

    Parameters
    ----------
    path : str or os.PathLike
        A ``.nrrd`` (or detached ``.nhdr``) file.
    modality : str
        Modality to record (NRRD does not say): ``"MR"`` by default.
    is_hu : bool or None
        Whether the values are Hounsfield units. None (default): True only when
        ``modality == "CT"``.

    Returns
    -------
    list of CTSlice
        ``len == sizes[2]``; slice ``k`` has ``frame_index == k``, ``pixels`` of shape
        (sizes[1], sizes[0]) float32, ``pixel_spacing`` (|d_j|, |d_i|) mm,
        ``patient_T_slice`` (4x4, slice → LPS mm) with origin ``origin + k·d_k``,
        ``slice_thickness`` from the ``thicknesses`` field (NaN when absent), and
        ``source`` the path. The slices are views into one float32 copy of the
        volume (one conversion, no further copy).

    Raises
    ------
    InputError
        File missing or not NRRD, not 3-D (2-D images and 4-D / vector volumes are
        refused), no usable geometry (``space`` / ``space directions`` missing, a
        non-patient space, in-plane axes not orthogonal), or bad keywords.

    Examples
    --------
    A RAS volume is read into LPS: x and y change sign.

    >>> import nrrd, tempfile
    >>> path = os.path.join(tempfile.mkdtemp(), "ras.nrrd")
    >>> nrrd.write(path, np.zeros((4, 3, 2), np.int16), {"space": "right-anterior-superior",
    ...     "space directions": np.diag([0.5, 0.5, 1.0]), "space origin": [10.0, 20.0, 30.0]})
    >>> s = read_nrrd_slices(path, modality="CT")
    >>> len(s), s[1].is_hu, s[1].patient_T_slice[:3, 3].tolist()
    (2, True, [-10.0, -20.0, 31.0])
    >>> read_nrrd_slices(path + ".missing")  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    ctbot.errors.InputError: ...ras.nrrd.missing: no such file
    """
    import nrrd

    name = os.fspath(path)
    if not isinstance(modality, str) or not modality.strip():
        raise InputError(f"`modality` must be a non-empty string such as 'MR' or 'CT', got {modality!r}")
    modality = modality.strip().upper()
    if is_hu is None:
        is_hu = modality == "CT"
    if not os.path.isfile(name):
        raise InputError(f"{name}: no such file")
    try:
        with open(name, "rb") as f:
            magic = f.read(8)
    except OSError as e:
        raise InputError(f"{name}: cannot read the file: {e}") from e
    if not magic.startswith(b"NRRD000"):
        raise InputError(f"{name}: not a NRRD file (it does not start with 'NRRD000x')")
    try:
        header = nrrd.read_header(name)
    except Exception as e:  # pynrrd raises NRRDError, ValueError... on bad headers
        raise InputError(f"{name}: unreadable NRRD header: {e}") from e
    dim = int(header.get("dimension", 0))
    sizes = [int(v) for v in np.atleast_1d(header.get("sizes", []))]
    if dim != 3 or len(sizes) != 3:
        raise InputError(
            f"{name}: expected a 3-D scalar volume (dimension 3), got dimension {dim} with sizes "
            f"{sizes}" + (" (a single 2-D image has no slice stacking)" if dim == 2 else "")
        )
    space = str(header.get("space", "") or "").strip().lower()
    if space not in _LPS | _RAS:
        raise InputError(
            f"{name}: 'space' is {header.get('space')!r}; expected 'left-posterior-superior' "
            "or 'right-anterior-superior' (the volume must be placed in the patient frame)"
        )
    dirs = header.get("space directions")
    if dirs is None:
        raise InputError(f"{name}: no 'space directions': the voxel geometry is unknown")
    dirs = np.asarray(dirs, float)
    if dirs.shape != (3, 3) or not np.all(np.isfinite(dirs)):
        raise InputError(f"{name}: 'space directions' must be three 3-vectors, got {dirs.tolist()}")
    origin = header.get("space origin")
    if origin is None:
        logger.warning("%s: no 'space origin'; using [0, 0, 0]", name)
        origin = np.zeros(3)
    origin = np.asarray(origin, float).reshape(-1)
    if origin.shape != (3,) or not np.all(np.isfinite(origin)):
        raise InputError(f"{name}: 'space origin' must be 3 finite numbers, got {origin.tolist()}")
    if space in _RAS:
        flip = np.array([-1.0, -1.0, 1.0])
        dirs = dirs * flip
        origin = origin * flip
    di, dj, dk = dirs
    si, sj = float(np.linalg.norm(di)), float(np.linalg.norm(dj))
    if si <= 0 or sj <= 0 or np.linalg.norm(dk) <= 0:
        raise InputError(f"{name}: 'space directions' has a zero-length axis: {dirs.tolist()}")
    iop = np.concatenate([di / si, dj / sj])
    try:
        patient_T_slice_from_dicom(origin, iop)
    except InputError as e:
        raise InputError(f"{name}: the first two axes are not an orthonormal image plane: {e}") from e
    thickness = float("nan")
    th = header.get("thicknesses")
    if th is not None:
        th = np.atleast_1d(np.asarray(th, float))
        if th.shape == (3,) and math.isfinite(th[2]) and th[2] > 0:
            thickness = float(th[2])

    try:
        data, _ = nrrd.read(name, index_order="F")
    except Exception as e:
        raise InputError(f"{name}: cannot read the NRRD data: {e}") from e
    if data.shape != tuple(sizes):
        raise InputError(f"{name}: data has shape {data.shape}, expected sizes {sizes}")
    if not np.issubdtype(data.dtype, np.number) or np.iscomplexobj(data):
        raise InputError(f"{name}: voxel type {data.dtype} is not a real scalar type")
    # [i, j, k] -> [k, j, i] = (slice, row, col); one C-contiguous float32 copy.
    vol = np.ascontiguousarray(np.transpose(data, (2, 1, 0)), dtype=np.float32)
    out = []
    for k in range(sizes[2]):
        T = patient_T_slice_from_dicom(origin + k * dk, iop)
        out.append(CTSlice(
            pixels=vol[k],
            pixel_spacing=(sj, si),
            slice_thickness=thickness,
            patient_T_slice=T,
            modality=modality,
            is_hu=bool(is_hu),
            frame_index=k,
            source=name,
        ))
    logger.debug("%s: %d slices of %s, spacing %s mm", name, len(out), vol.shape[1:], (sj, si))
    return out
