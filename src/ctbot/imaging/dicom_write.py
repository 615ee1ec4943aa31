"""Write CT slices as DICOM CT Image Storage files, with an optional JSON truth sidecar.

Files are DICOM Part 10 (preamble, file meta), Explicit VR Little Endian, SOP Class CT
Image Storage (1.2.840.10008.5.1.4.1.1.2), with the Patient, General Study, General
Series, Frame of Reference, General Equipment, General Acquisition, General Image, Image
Plane, Image Pixel, CT Image, VOI LUT and SOP Common modules. Pixels are stored as most
scanners do: unsigned 16-bit words holding 12 bits (BitsStored 12, HighBit 11),
RescaleIntercept -1024, RescaleSlope 1, so HU in [-1024, 3071] are stored exactly
(non-integer HU are rounded to the nearest integer).

Geometry (``shared/CONVENTIONS.md``): pixel (r, c) lies at
``IPP + c * PixelSpacing[1] * IOP[0:3] + r * PixelSpacing[0] * IOP[3:6]``, with IPP and
IOP the translation and first two columns of ``CTSlice.patient_T_slice``.

The sidecar ``<file>.json`` (the DICOM file's full name plus ``.json``, e.g.
``slice.dcm.json``) holds a simulator's :class:`~ctbot.imaging.simulate.SliceTruth`:
``patient_T_fid``, ``patient_T_slice``, the true spots (rod id, row, col), the outliers,
the design's name and the simulator parameters, plus the file's UIDs.

Examples
--------
>>> import tempfile, pathlib, numpy as np, pydicom
>>> from ctbot.imaging.slice import CTSlice
>>> ct = CTSlice(np.full((8, 8), 40.0, np.float32), pixel_spacing=(0.5, 0.5), slice_thickness=1.0)
>>> path = write_dicom(ct, pathlib.Path(tempfile.mkdtemp()) / "x.dcm")
>>> ds = pydicom.dcmread(path)
>>> ds.SOPClassUID.name, int(ds.pixel_array[0, 0]) + int(ds.RescaleIntercept)
('CT Image Storage', 40)
"""

from __future__ import annotations

import datetime as _dt
import json
import logging
import math
import os
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ctbot.errors import InputError
from ctbot.imaging.slice import CTSlice
from ctbot.transforms import read_json

__all__ = ["write_dicom", "write_series", "sidecar_path", "read_sidecar", "CT_IMAGE_STORAGE"]

log = logging.getLogger(__name__)

CT_IMAGE_STORAGE = "1.2.840.10008.5.1.4.1.1.2"
RESCALE_INTERCEPT = -1024
STORED_MAX = 4095  # 12 bits


def sidecar_path(path: str | os.PathLike) -> Path:
    """The truth sidecar beside a DICOM file: its full name plus ``.json``.

    Parameters
    ----------
    path : str or os.PathLike
        The DICOM file.

    Returns
    -------
    Path

    Examples
    --------
    >>> sidecar_path("/data/IM0001.dcm").as_posix()
    '/data/IM0001.dcm.json'
    """
    p = Path(path)
    return p.with_name(p.name + ".json")


def read_sidecar(path: str | os.PathLike) -> dict:
    """Read the JSON sidecar of DICOM file ``path`` (or the sidecar itself).

    Parameters
    ----------
    path : str or os.PathLike
        The DICOM file, or its ``.json`` sidecar.

    Returns
    -------
    dict
        The truth written with the file, plus its ``dicom`` UIDs.

    Raises
    ------
    InputError
        The sidecar is missing or not JSON.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> ct = CTSlice(np.zeros((4, 4), np.float32))
    >>> path = write_dicom(ct, pathlib.Path(tempfile.mkdtemp()) / "x.dcm", truth={"seed": 7})
    >>> side = read_sidecar(path)
    >>> side["seed"], side["dicom"]["file"], read_sidecar(sidecar_path(path)) == side
    (7, 'x.dcm', True)
    """
    p = Path(path)
    side = p if p.name.endswith(".json") else sidecar_path(p)
    return read_json(side, "truth sidecar")


def write_dicom(ct: CTSlice, path: str | os.PathLike, *, truth: Any = None, sidecar: bool = True,
                series_uid: str | None = None, study_uid: str | None = None, instance_uid: str | None = None,
                frame_of_reference_uid: str | None = None, instance_number: int = 1, series_number: int = 1,
                patient_id: str = "CTBOT-SIM", patient_name: str = "CTBOT^SIMULATED",
                series_description: str = "ctbot simulated slice", kvp: float = 120.0,
                convolution_kernel: str = "SHARP", when: _dt.datetime | None = None,
                clip: bool = False) -> Path:
    """Write one CT slice as a DICOM CT Image Storage file (and its truth sidecar).

    Parameters
    ----------
    ct : CTSlice
        HU pixels (``is_hu``), geometry from ``pixel_spacing``, ``slice_thickness``,
        ``patient_T_slice``; its UIDs are used unless given here (missing ones are made).
    path : path
        Output file; its directory must exist.
    truth : SliceTruth or dict, optional
        Ground truth; written to ``<path>.json`` when ``sidecar`` is true.
    series_uid, study_uid, instance_uid, frame_of_reference_uid : str, optional
        Override the UIDs. The frame of reference defaults to one derived from the study
        UID, so all slices of a study share it.
    instance_number, series_number : int
    when : datetime, optional
        Study/series/content date and time (default now).
    clip : bool
        Clip values outside [-1024, 3071] HU instead of refusing them.

    Returns
    -------
    Path
        The DICOM file written.

    Raises
    ------
    InputError
        Not a CT slice in HU, values out of the 12-bit range (and not ``clip``),
        non-finite values, bad geometry, or the file cannot be written.

    Examples
    --------
    Written and read back, with the truth in its sidecar:

    >>> import tempfile, pathlib
    >>> from ctbot.imaging.dicom import read_slice
    >>> ct = CTSlice(np.full((8, 8), 40.0, np.float32), pixel_spacing=(0.5, 0.5), slice_thickness=1.0)
    >>> path = write_dicom(ct, pathlib.Path(tempfile.mkdtemp()) / "x.dcm", truth={"note": "flat"})
    >>> float(read_slice(path).pixels.max()), read_sidecar(path)["note"]
    (40.0, 'flat')
    """
    import pydicom
    from pydicom.dataset import Dataset, FileMetaDataset
    from pydicom.uid import ExplicitVRLittleEndian, PYDICOM_IMPLEMENTATION_UID, generate_uid

    from ctbot import __version__

    if not isinstance(ct, CTSlice):
        raise InputError(f"`ct` must be a CTSlice, got {type(ct).__name__}")
    if not ct.is_hu or ct.modality != "CT":
        raise InputError(f"write_dicom writes CT slices in HU, got modality {ct.modality!r} (is_hu={ct.is_hu})")
    px = np.asarray(ct.pixels, np.float64)
    if not np.all(np.isfinite(px)):
        raise InputError("slice pixels contain NaN or infinite values")
    hu = np.rint(px)
    lo, hi = RESCALE_INTERCEPT, RESCALE_INTERCEPT + STORED_MAX
    if hu.min() < lo or hu.max() > hi:
        if not clip:
            raise InputError(
                f"slice values span [{px.min():.1f}, {px.max():.1f}] HU, outside the 12-bit range "
                f"[{lo}, {hi}] HU; pass clip=True to clip them"
            )
        hu = np.clip(hu, lo, hi)
    for name, v in (("instance_number", instance_number), ("series_number", series_number)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not 0 <= int(v) < 2**31:
            raise InputError(f"`{name}` must be a non-negative integer, got {v!r}")
    T = np.asarray(ct.patient_T_slice, float)
    iop = np.concatenate([T[:3, 0], T[:3, 1]])
    ipp = T[:3, 3]
    if not (np.all(np.isfinite(T)) and abs(np.linalg.norm(T[:3, 0]) - 1) < 1e-6 and abs(np.linalg.norm(T[:3, 1]) - 1) < 1e-6
            and abs(T[:3, 0] @ T[:3, 1]) < 1e-6):
        raise InputError("`patient_T_slice` must have orthonormal first two columns (IOP)")
    thickness = float(ct.slice_thickness)

    study = study_uid or ct.study_uid or generate_uid()
    series = series_uid or ct.series_uid or generate_uid()
    sop = instance_uid or ct.instance_uid or generate_uid()
    frame = frame_of_reference_uid or generate_uid(entropy_srcs=[study, "frame-of-reference"])
    for name, uid in (("study", study), ("series", series), ("instance", sop), ("frame of reference", frame)):
        if not pydicom.uid.UID(uid).is_valid:
            raise InputError(f"{name} UID {uid!r} is not a valid DICOM UID")
    when = when or _dt.datetime.now()
    date, time = when.strftime("%Y%m%d"), when.strftime("%H%M%S.%f")

    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = CT_IMAGE_STORAGE
    meta.MediaStorageSOPInstanceUID = sop
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    meta.ImplementationClassUID = PYDICOM_IMPLEMENTATION_UID
    meta.ImplementationVersionName = f"CTBOT_{__version__}"[:16]

    ds = Dataset()
    ds.file_meta = meta
    # SOP Common
    ds.SpecificCharacterSet = "ISO_IR 100"
    ds.SOPClassUID = CT_IMAGE_STORAGE
    ds.SOPInstanceUID = sop
    ds.InstanceCreationDate, ds.InstanceCreationTime = date, time
    # Patient
    ds.PatientName = patient_name
    ds.PatientID = patient_id
    ds.PatientBirthDate = ""
    ds.PatientSex = "O"
    # General Study
    ds.StudyInstanceUID = study
    ds.StudyDate, ds.StudyTime = date, time
    ds.ReferringPhysicianName = ""
    ds.StudyID = "1"
    ds.AccessionNumber = ""
    ds.StudyDescription = "ctbot simulation"
    # General Series
    ds.Modality = "CT"
    ds.SeriesInstanceUID = series
    ds.SeriesNumber = int(series_number)
    ds.SeriesDate, ds.SeriesTime = date, time
    ds.SeriesDescription = series_description[:64]
    ds.PatientPosition = "HFS"
    ds.BodyPartExamined = "ABDOMEN"
    # Frame of Reference
    ds.FrameOfReferenceUID = frame
    ds.PositionReferenceIndicator = ""
    # General Equipment
    ds.Manufacturer = "ctbot"
    ds.ManufacturerModelName = "ctbot CT simulator"
    ds.SoftwareVersions = __version__
    # General Acquisition / General Image
    ds.AcquisitionNumber = 1
    ds.AcquisitionDate, ds.AcquisitionTime = date, time
    ds.ContentDate, ds.ContentTime = date, time
    ds.InstanceNumber = int(instance_number)
    ds.ImageType = ["DERIVED", "SECONDARY", "AXIAL"]
    ds.BurnedInAnnotation = "NO"
    ds.ImageComments = "Simulated image (ctbot); not a patient acquisition"
    # Image Plane
    ds.PixelSpacing = [_ds(ct.pixel_spacing[0]), _ds(ct.pixel_spacing[1])]
    ds.ImageOrientationPatient = [_ds(v) for v in iop]
    ds.ImagePositionPatient = [_ds(v) for v in ipp]
    ds.SliceThickness = _ds(thickness) if math.isfinite(thickness) and thickness > 0 else ""
    ds.SliceLocation = _ds(float(ipp @ T[:3, 2]))
    # Image Pixel
    rows, cols = hu.shape
    ds.SamplesPerPixel = 1
    ds.PhotometricInterpretation = "MONOCHROME2"
    ds.Rows, ds.Columns = rows, cols
    ds.BitsAllocated = 16
    ds.BitsStored = 12
    ds.HighBit = 11
    ds.PixelRepresentation = 0
    stored = (hu - RESCALE_INTERCEPT).astype("<u2")
    ds.PixelData = stored.tobytes()
    ds["PixelData"].VR = "OW"
    # CT Image
    ds.RescaleIntercept = str(RESCALE_INTERCEPT)
    ds.RescaleSlope = "1"
    ds.RescaleType = "HU"
    ds.KVP = _ds(kvp)
    ds.ConvolutionKernel = convolution_kernel[:16]
    tilt = math.degrees(math.atan2(T[2, 1], T[1, 1])) if abs(T[0, 0]) > 0.999 else 0.0
    ds.GantryDetectorTilt = _ds(round(tilt, 6))
    ds.ReconstructionDiameter = _ds(max(rows * ct.pixel_spacing[0], cols * ct.pixel_spacing[1]))
    # VOI LUT: soft tissue and bone windows
    ds.WindowCenter = ["40", "500"]
    ds.WindowWidth = ["400", "2500"]
    ds.WindowCenterWidthExplanation = ["SOFT TISSUE", "BONE"]

    path = Path(path)
    try:
        ds.save_as(path, enforce_file_format=True)
    except OSError as e:
        raise InputError(f"cannot write DICOM file {path}: {e}") from None
    if sidecar and truth is not None:
        record = truth.to_dict() if hasattr(truth, "to_dict") else dict(truth)
        record = dict(record)
        record["dicom"] = {"file": path.name, "sop_instance_uid": sop, "series_instance_uid": series,
                           "study_instance_uid": study, "frame_of_reference_uid": frame,
                           "instance_number": int(instance_number)}
        try:
            sidecar_path(path).write_text(json.dumps(record, indent=1, default=_json_default) + "\n", encoding="utf-8")
        except OSError as e:
            raise InputError(f"cannot write sidecar {sidecar_path(path)}: {e}") from None
    log.debug("wrote %s (%dx%d, series %s)", path, rows, cols, series)
    return path


def write_series(slices: Sequence, directory: str | os.PathLike, *, prefix: str = "IM", sidecar: bool = True,
                 **kwargs) -> list[Path]:
    """Write a series to ``directory`` (created if needed), one numbered file per slice.

    Parameters
    ----------
    slices : sequence of CTSlice or of (CTSlice, truth)
        In order; file k (from 1) is ``<prefix><k:04d>.dcm`` with InstanceNumber k.
    directory : path
    **kwargs
        Passed to :func:`write_dicom` (not ``instance_number``). The series and study UIDs
        of the first slice are used for all of them unless given.

    Returns
    -------
    list of Path

    Examples
    --------
    >>> import tempfile, pathlib
    >>> from ctbot.imaging.dicom import read_slices
    >>> ct = CTSlice(np.full((8, 8), 40.0, np.float32), pixel_spacing=(0.5, 0.5), slice_thickness=1.0)
    >>> paths = write_series([ct, ct], pathlib.Path(tempfile.mkdtemp()) / "series", sidecar=False)
    >>> [p.name for p in paths], len({read_slices(p)[0].series_uid for p in paths})
    (['IM0001.dcm', 'IM0002.dcm'], 1)
    """
    if "instance_number" in kwargs:
        raise InputError("write_series numbers the instances itself; do not pass `instance_number`")
    items = list(slices)
    if not items:
        raise InputError("write_series needs at least one slice")
    d = Path(directory)
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise InputError(f"cannot create directory {d}: {e}") from None
    first = items[0][0] if isinstance(items[0], tuple) else items[0]
    kwargs.setdefault("series_uid", first.series_uid or None)
    kwargs.setdefault("study_uid", first.study_uid or None)
    if kwargs["series_uid"] is None or kwargs["study_uid"] is None:
        from pydicom.uid import generate_uid

        kwargs["series_uid"] = kwargs["series_uid"] or generate_uid()
        kwargs["study_uid"] = kwargs["study_uid"] or generate_uid()
    kwargs.setdefault("when", _dt.datetime.now())
    out = []
    for k, item in enumerate(items, start=1):
        ct, truth = item if isinstance(item, tuple) else (item, None)
        out.append(write_dicom(ct, d / f"{prefix}{k:04d}.dcm", truth=truth, sidecar=sidecar, instance_number=k,
                               **kwargs))
    return out


def _ds(v: float) -> str:
    """A decimal string (DS, at most 16 characters) as precise as fits."""
    from pydicom.valuerep import format_number_as_ds

    v = float(v)
    if v == 0:
        return "0"
    return format_number_as_ds(v)


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.bool_):
        return bool(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
