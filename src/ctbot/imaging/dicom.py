"""Read DICOM images into :class:`~ctbot.imaging.slice.CTSlice` objects.

Every slice from the scanner goes through :func:`read_slices`, so it is strict about what
it accepts and says exactly why it refuses a file. It reads single-frame images (CT Image
Storage, MR Image Storage, ...) and multi-frame *Enhanced* images (Enhanced CT / MR, with
the per-frame and shared functional groups), from a path, a file-like object or an
already-read :class:`pydicom.dataset.Dataset` (as a DICOM server receives it).

What is checked when
--------------------
**At read time** (:func:`read_slices` raises :class:`~ctbot.errors.DicomError`): anything
that makes the file unusable as a located grayscale slice, whatever it is used for —
file missing or unreadable, not DICOM, no pixel data, pixel data truncated or not
decodable with the installed (permissively licensed) decoders, colour images
(Samples per Pixel > 1, or a colour Photometric Interpretation), no Pixel Spacing, no
or invalid Image Position / Orientation (Patient), a classic multi-frame image with no
per-frame geometry, a non-positive or non-finite rescale. Lossy-compressed images
(Lossy Image Compression ``01``, or a lossy transfer syntax such as JPEG baseline) are
refused too, unless ``allow_lossy=True``: lossy compression moves the grey values of a
1 mm rod enough to bias a sub-pixel centre, so using such an image must be a decision.
With ``require_hu=True`` an image whose values are not Hounsfield units is refused as
well.

**At detection time** (:func:`check_hu_or_threshold`): whether the slice may be
thresholded. An image that is not in HU (MR, or CT without a rescale to HU) can be read
(``is_hu`` is False) and used with an explicit intensity threshold; the detector calls
:func:`check_hu_or_threshold` to refuse it when no threshold was given.

``ImagerPixelSpacing`` is *not* accepted in place of ``PixelSpacing``: it is the spacing
at the detector of a projection image (radiography, fluoroscopy), not in the patient
plane of a cross-section, and using it would scale every distance wrongly.

Decoders: pydicom 3 decodes the pixel data with the plugins installed (see
``docs/dicom.md``); ctbot deliberately does not use ``pylibjpeg-libjpeg`` (GPL-3).
Pixel values: pydicom masks or sign-extends the unused high bits when Bits Stored <
Bits Allocated, and corrects the signedness of JPEG 2000 / JPEG-LS codestreams that
disagree with Pixel Representation; ctbot then applies Rescale Slope / Intercept (per
frame for Enhanced images) into float32.

Examples
--------
>>> from pydicom.data import get_testdata_file
>>> s = read_slice(get_testdata_file("CT_small.dcm", download=False))
>>> s.shape, s.modality, s.is_hu, s.pixel_spacing
((128, 128), 'CT', True, (0.661468, 0.661468))
>>> float(s.pixels.min())  # stored 128, intercept -1024
-896.0
>>> mr = read_slice(get_testdata_file("MR_small.dcm", download=False))
>>> mr.modality, mr.is_hu
('MR', False)
>>> check_hu_or_threshold(mr, None)
Traceback (most recent call last):
...
ctbot.errors.DicomError: ...MR_small.dcm: the image is MR, not CT: its values are not Hounsfield units; give an explicit --threshold
>>> check_hu_or_threshold(mr, 1500.0)  # fine with an explicit threshold
"""

from __future__ import annotations

import io
import logging
import math
import os
from collections.abc import Sequence
from typing import Any, BinaryIO, Union

import numpy as np
import pydicom
import pydicom.uid as puid
from pydicom.dataset import Dataset
from pydicom.errors import InvalidDicomError

from ctbot.errors import CtbotError, DicomError, InputError
from ctbot.imaging.dicom_plain import PlainHeader, parse_plain
from ctbot.imaging.slice import CTSlice, patient_T_slice_from_dicom

__all__ = [
    "read_slices",
    "read_slice",
    "read_dataset",
    "read_pixels",
    "header_summary",
    "check_hu_or_threshold",
    "is_lossy",
    "LOSSY_TRANSFER_SYNTAXES",
    "LOSSY_CAPABLE_TRANSFER_SYNTAXES",
]

logger = logging.getLogger(__name__)

Source = Union[str, os.PathLike, BinaryIO, Dataset]

#: Transfer syntaxes that are always lossy (DCT-based JPEG).
LOSSY_TRANSFER_SYNTAXES = frozenset({puid.JPEGBaseline8Bit, puid.JPEGExtended12Bit})

#: Transfer syntaxes that may be lossy; trusted as lossless only when the dataset says
#: Lossy Image Compression ``00``.
LOSSY_CAPABLE_TRANSFER_SYNTAXES = frozenset(
    {puid.JPEGLSNearLossless, puid.JPEG2000, puid.HTJ2K}
)

_COLOUR_PHOTOMETRIC = {"RGB", "PALETTE COLOR", "YBR_FULL", "YBR_FULL_422", "YBR_ICT", "YBR_RCT",
                       "YBR_PARTIAL_420", "YBR_PARTIAL_422", "ARGB", "CMYK", "HSV"}
_ENHANCED_MARKER = "PerFrameFunctionalGroupsSequence"


# --------------------------------------------------------------------------- reading


def read_dataset(source: Source) -> Dataset:
    """Read a DICOM file into a :class:`pydicom.dataset.Dataset`, with clear errors.

    Parameters
    ----------
    source : str, os.PathLike, binary file-like or pydicom.Dataset
        A path, an open binary file, or a dataset (returned as it is).

    Returns
    -------
    pydicom.dataset.Dataset
        With ``file_meta.TransferSyntaxUID`` when the file has a meta header. A file
        without the 128-byte preamble and meta header (a bare dataset, as some old
        systems write) is read too, with its encoding guessed by pydicom; up to 8 stray
        bytes before its first element are skipped, with a warning.

    Raises
    ------
    DicomError
        The file is missing, unreadable, or not DICOM.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> from ctbot.imaging.dicom_write import write_dicom
    >>> ct = CTSlice(np.full((8, 8), 40.0, np.float32), pixel_spacing=(0.5, 0.5), slice_thickness=1.0)
    >>> path = write_dicom(ct, pathlib.Path(tempfile.mkdtemp()) / "x.dcm", sidecar=False)
    >>> ds = read_dataset(path)
    >>> ds.Modality, ds.Rows, read_dataset(ds) is ds
    ('CT', 8, True)
    >>> read_dataset(path.with_name("missing.dcm"))  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    ctbot.errors.DicomError: ...missing.dcm...
    """
    if isinstance(source, Dataset):
        return source
    return _dataset_from_bytes(_read_bytes(source), source)


def _read_bytes(source: Source) -> bytes:
    """The whole file, with clear errors for a missing, unreadable or empty one."""
    name = _source_name(source)
    try:
        if hasattr(source, "read"):
            data = source.read()
        else:
            with open(os.fspath(source), "rb") as f:
                data = f.read()
    except FileNotFoundError as e:
        raise DicomError(f"{name}: no such file") from e
    except IsADirectoryError as e:
        raise DicomError(f"{name}: is a directory, expected a DICOM file") from e
    except OSError as e:
        raise DicomError(f"{name}: cannot read the file: {e}") from e
    except TypeError as e:
        raise InputError(
            f"`source` must be a path, a binary file or a pydicom Dataset, got {type(source).__name__}"
        ) from e
    if isinstance(data, str):
        raise InputError(f"{name}: the file-like object must be opened in binary mode")
    if len(data) == 0:
        raise DicomError(f"{name}: the file is empty, not a DICOM file")
    return data


def _dataset_from_bytes(data: bytes, source: Source) -> Dataset:
    """pydicom's reading of a file's bytes, with clear errors."""
    name = _source_name(source)
    try:
        if data[128:132] == b"DICM":
            ds = pydicom.dcmread(io.BytesIO(data))
        else:
            offset = _bare_dataset_offset(data)
            if offset is None:
                raise DicomError(
                    f"{name}: not a DICOM file (no 'DICM' marker at byte 128 and no DICOM "
                    "data element at its start)"
                )
            if offset:
                logger.warning("%s: no DICOM meta header; skipped %d stray byte(s) before the "
                               "first data element", name, offset)
            ds = pydicom.dcmread(io.BytesIO(data[offset:] if offset else data), force=True)
    except CtbotError:
        raise
    except InvalidDicomError as e:
        raise DicomError(f"{name}: not a DICOM file: {e}") from e
    except Exception as e:  # pydicom raises many kinds on corrupt input
        raise DicomError(f"{name}: not a readable DICOM file ({type(e).__name__}: {e})") from e
    if isinstance(source, (str, os.PathLike)):
        ds.filename = name
    return ds


#: what pydicom raises on a malformed attribute value (a bad VR, an unparsable number...)
_PYDICOM_ERRORS = (ValueError, TypeError, KeyError, AttributeError, IndexError, OverflowError, LookupError)
_PYDICOM_DIR = os.path.dirname(pydicom.__file__)


def _malformed(e: Exception, name: str) -> DicomError | None:
    """A :class:`DicomError` for an exception raised inside pydicom; None if it is ctbot's own (re-raise it).

    Only the malformed input is reported as "malformed DICOM attributes"; an error raised
    in ctbot's own code keeps its type and traceback, so that it surfaces and is logged.
    """
    if isinstance(e, CtbotError):
        return None
    tb = e.__traceback__
    while tb is not None and tb.tb_next is not None:
        tb = tb.tb_next
    where = tb.tb_frame.f_code.co_filename if tb is not None else ""
    if where.startswith(_PYDICOM_DIR):
        return DicomError(f"{name}: malformed DICOM attributes ({type(e).__name__}: {e})")
    return None


def read_pixels(source: Source) -> np.ndarray:
    """Decoded modality values of every frame: Rescale Slope / Intercept applied.

    This is the pixel half of :func:`read_slices`, usable on images without geometry
    (e.g. a secondary capture). Colour images are refused.

    Parameters
    ----------
    source : str, os.PathLike, binary file-like or pydicom.Dataset

    Returns
    -------
    ndarray, shape (frames, rows, cols), float32
        Frame ``i`` rescaled with its own Pixel Value Transformation for Enhanced images.

    Raises
    ------
    DicomError
        Not DICOM, no pixel data, colour, truncated or undecodable pixel data.

    Examples
    --------
    >>> from pydicom.data import get_testdata_file
    >>> read_pixels(get_testdata_file("image_dfl.dcm", download=False)).shape  # deflated
    (1, 512, 512)
    """
    ds = read_dataset(source)
    name = _source_name(source, ds)
    try:
        rescales = [_rescale(ds, i, name) for i in range(_int(ds, "NumberOfFrames", name, 1))]
        raw = _decode(ds, name)
    except _PYDICOM_ERRORS as e:
        if (err := _malformed(e, name)) is None:
            raise
        raise err from e
    return _rescaled_frames(raw, rescales)


def read_slices(
    source: Source,
    *,
    require_hu: bool = False,
    allow_lossy: bool = False,
) -> list[CTSlice]:
    """Read a DICOM image into one :class:`CTSlice` per frame.

    Parameters
    ----------
    source : str, os.PathLike, binary file-like or pydicom.Dataset
        A DICOM file (with or without meta header; any transfer syntax with an
        installed decoder) or a dataset already read (e.g. received by C-STORE).
    require_hu : bool
        Refuse an image whose values are not Hounsfield units (MR, CT whose Rescale
        Type is not HU, CT without rescale). Default False: such an image is read with
        ``is_hu=False`` and the caller decides (see :func:`check_hu_or_threshold`).
    allow_lossy : bool
        Accept lossy-compressed images (default False: refused).

    Returns
    -------
    list of CTSlice
        One per frame, in frame order (``frame_index`` 0, 1, ...). Each has
        ``pixels`` (rows, cols) float32 after rescale, ``pixel_spacing`` (row mm,
        col mm), ``slice_thickness`` mm (NaN when absent), ``patient_T_slice`` (4x4,
        slice → patient LPS, mm), ``modality``, ``is_hu`` (CT with a rescale to HU:
        Rescale Type absent or ``HU``), the study / series / SOP instance UIDs and
        ``source`` (the path, or ``ds.filename``, or ``<dataset SOPInstanceUID>``).
        Frames of one Enhanced image share one pixel buffer (each frame is a
        C-contiguous view).

    Raises
    ------
    DicomError
        For everything listed under "What is checked when" in the module docstring;
        the message names the file, the attribute and what was expected.

    Examples
    --------
    >>> from pydicom.data import get_testdata_file
    >>> [s.frame_index for s in read_slices(get_testdata_file("CT_small.dcm", download=False))]
    [0]
    """
    if isinstance(source, Dataset):
        ds = source
    else:  # a plain uncompressed file is parsed directly (fast), anything else by pydicom
        data = _read_bytes(source)
        ds = parse_plain(data) or _dataset_from_bytes(data, source)
    name = _source_name(source, ds)
    try:
        return _build_slices(ds, name, require_hu=require_hu, allow_lossy=allow_lossy)
    except _PYDICOM_ERRORS as e:
        if (err := _malformed(e, name)) is None:
            raise
        raise err from e


def read_slice(source: Source, *, require_hu: bool = False, allow_lossy: bool = False) -> CTSlice:
    """Read a single-frame DICOM image (see :func:`read_slices` for the parameters).

    Parameters
    ----------
    source : str, os.PathLike, binary file-like or pydicom.Dataset
        The image.
    require_hu : bool
        Refuse an image whose values are not Hounsfield units.
    allow_lossy : bool
        Accept a lossy-compressed image.

    Returns
    -------
    CTSlice
        Pixels in HU for CT, geometry from the DICOM header.

    Raises
    ------
    DicomError
        As :func:`read_slices`, and when the image holds more than one frame.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> from ctbot.imaging.dicom_write import write_dicom
    >>> P = patient_T_slice_from_dicom([10.0, 20.0, 30.0], [1, 0, 0, 0, 1, 0])
    >>> ct = CTSlice(np.full((8, 6), 40.0, np.float32), pixel_spacing=(0.7, 0.5), slice_thickness=1.0, patient_T_slice=P)
    >>> s = read_slice(write_dicom(ct, pathlib.Path(tempfile.mkdtemp()) / "x.dcm", sidecar=False))
    >>> s.shape, s.pixel_spacing, float(s.pixels[0, 0]), s.is_hu, bool(np.allclose(s.patient_T_slice, P))
    ((8, 6), (0.7, 0.5), 40.0, True, True)
    """
    slices = read_slices(source, require_hu=require_hu, allow_lossy=allow_lossy)
    if len(slices) != 1:
        raise DicomError(
            f"{slices[0].source}: holds {len(slices)} frames, expected exactly one; "
            "use read_slices() to get one slice per frame"
        )
    return slices[0]


def check_hu_or_threshold(slice_: CTSlice, threshold: float | None) -> None:
    """Refuse to detect on a non-HU slice without an explicit threshold.

    Parameters
    ----------
    slice_ : CTSlice
    threshold : float or None
        The caller's explicit intensity threshold, in the image's own units; None when
        the default HU threshold would be used.

    Raises
    ------
    DicomError
        ``slice_.is_hu`` is False and ``threshold`` is None.
    InputError
        ``threshold`` is given but not a finite number.

    Examples
    --------
    >>> check_hu_or_threshold(CTSlice(np.zeros((4, 4))), None)     # CT in HU: the default applies
    >>> mr = CTSlice(np.zeros((4, 4)), modality="MR", is_hu=False, source="mr.dcm")
    >>> check_hu_or_threshold(mr, 350.0)
    >>> check_hu_or_threshold(mr, None)
    Traceback (most recent call last):
    ...
    ctbot.errors.DicomError: mr.dcm: the image is MR, not CT: its values are not Hounsfield units; give an explicit --threshold
    """
    if not isinstance(slice_, CTSlice):
        raise InputError(f"`slice_` must be a CTSlice, got {type(slice_).__name__}")
    if threshold is not None:
        try:
            t = float(threshold)
        except (TypeError, ValueError) as e:
            raise InputError(f"`threshold` must be a number or None, got {threshold!r}") from e
        if not math.isfinite(t):
            raise InputError(f"`threshold` must be finite, got {threshold!r}")
        return
    if slice_.is_hu:
        return
    where = slice_.source or "the slice"
    if slice_.modality.upper() != "CT":
        modality = slice_.modality or "of unknown modality"
        raise DicomError(
            f"{where}: the image is {modality}, not CT: its values are not Hounsfield "
            "units; give an explicit --threshold"
        )
    raise DicomError(
        f"{where}: the image is CT but its values are not Hounsfield units (no rescale "
        "to HU); give an explicit --threshold"
    )


def is_lossy(ds: Dataset) -> bool:
    """True when the image is, or may have been, lossy-compressed.

    Lossy Image Compression ``01``, or a DCT JPEG transfer syntax, or a transfer
    syntax that may be lossy (JPEG-LS near-lossless, JPEG 2000, HTJ2K) unless the
    dataset states Lossy Image Compression ``00``.

    Parameters
    ----------
    ds : pydicom.Dataset
        The dataset (with its ``file_meta``).

    Returns
    -------
    bool

    Examples
    --------
    >>> from pydicom.dataset import Dataset, FileMetaDataset
    >>> import pydicom.uid as puid
    >>> ds = Dataset(); ds.file_meta = FileMetaDataset()
    >>> ds.file_meta.TransferSyntaxUID = puid.ExplicitVRLittleEndian
    >>> is_lossy(ds)
    False
    >>> ds.file_meta.TransferSyntaxUID = puid.JPEG2000
    >>> is_lossy(ds)              # may be lossy: unless the file says it is not
    True
    >>> ds.LossyImageCompression = "00"
    >>> is_lossy(ds)
    False
    """
    flag = str(ds.get("LossyImageCompression", "") or "").strip()
    if flag == "01":
        return True
    ts = _transfer_syntax(ds)
    if ts in LOSSY_TRANSFER_SYNTAXES:
        return True
    if ts in LOSSY_CAPABLE_TRANSFER_SYNTAXES:
        return flag != "00"
    return False


# --------------------------------------------------------------------------- internals


def _source_name(source: Any, ds: Dataset | None = None) -> str:
    if isinstance(source, (str, os.PathLike)):
        return os.fspath(source)
    if ds is not None and getattr(ds, "filename", None) and isinstance(ds.filename, str):
        return ds.filename
    if isinstance(source, Dataset) or ds is not None:
        d = ds if ds is not None else source
        return f"<dataset {d.get('SOPInstanceUID', '?')}>"
    return str(getattr(source, "name", "<file-like>"))


def _bare_dataset_offset(data: bytes, max_skip: int = 8) -> int | None:
    """Offset of the first data element of a file with no preamble / meta header.

    A bare dataset starts with a group 0x0008 element (or 0x0002 / 0x0000), explicit
    VR (two upper-case letters of a known VR) or implicit VR (a 4-byte length that fits
    in the file). Returns None when nothing plausible starts in the first ``max_skip``
    bytes.
    """
    from pydicom.valuerep import VR

    known_vr = {v.value.encode() for v in VR}
    for off in range(0, min(max_skip + 1, max(len(data) - 8, 0))):
        group = int.from_bytes(data[off:off + 2], "little")
        if group not in (0x0000, 0x0002, 0x0008):
            continue
        vr = data[off + 4:off + 6]
        if vr in known_vr:
            return off
        length = int.from_bytes(data[off + 4:off + 8], "little")
        if length < len(data) - off:
            return off
    return None


def _transfer_syntax(ds: Dataset) -> puid.UID:
    """The transfer syntax of ``ds``: from its meta header, else from its encoding."""
    fm = getattr(ds, "file_meta", None)
    ts = fm.get("TransferSyntaxUID") if fm is not None else None
    if ts:
        return puid.UID(str(ts))
    implicit, little = getattr(ds, "original_encoding", (None, None))
    if implicit is None:
        # Built in memory: its pixel bytes are native; byte order is the machine's
        # convention pydicom assumes for new datasets (little endian).
        return puid.ExplicitVRLittleEndian
    if implicit:
        return puid.ImplicitVRLittleEndian
    return puid.ExplicitVRLittleEndian if little else puid.ExplicitVRBigEndian


def _decode(ds: Dataset, name: str) -> np.ndarray:
    """Decoded stored values, shape (frames, rows, cols), integer dtype."""
    from pydicom.pixels.decoders.base import get_decoder

    rows, cols, bits = _check_image(ds, name)
    if isinstance(ds, PlainHeader):  # parsed and checked by parse_plain: one frame
        return ds.pixels[None]
    frames = _int(ds, "NumberOfFrames", name, 1)
    if frames < 1:
        raise DicomError(f"{name}: NumberOfFrames must be at least 1, got {frames}")
    ts = _transfer_syntax(ds)
    try:
        decoder = get_decoder(ts)
    except NotImplementedError as e:
        raise DicomError(f"{name}: pixel data in transfer syntax {ts} ({ts.name or 'unknown'}) "
                         "cannot be decoded") from e
    if not decoder.is_native and not decoder.is_available:
        missing = "; ".join(decoder.missing_dependencies) or "no plugin"
        raise DicomError(
            f"{name}: no installed decoder for {ts.name} ({missing}); ctbot ships only "
            "permissively licensed decoders (pylibjpeg-libjpeg, GPL-3, is not used)"
        )
    if decoder.is_native:
        expected = rows * cols * frames * max(bits, 8) // 8 if bits != 1 else (rows * cols * frames + 7) // 8
        got = len(ds.PixelData)
        if got < expected:
            raise DicomError(
                f"{name}: pixel data is truncated: {got} bytes, expected {expected} for "
                f"{frames} frame(s) of {rows} x {cols} at {bits} bits"
            )
    try:
        # A read-only view of the file's bytes saves a copy; pydicom must copy anyway
        # (and would warn) when it has to clear unused high bits.
        view = decoder.is_native and _int(ds, "BitsStored", name, bits) == bits
        arr, _ = decoder.as_array(ds, view_only=view)
    except Exception as e:  # decoders raise ValueError / RuntimeError / KeyError...
        note = ""
        if any("pylibjpeg-libjpeg" in m for m in decoder.missing_dependencies):
            note = " (pylibjpeg-libjpeg, which could decode more JPEG variants, is GPL-3 and deliberately not used)"
        msg = " ".join(str(e).split())
        raise DicomError(f"{name}: cannot decode the {ts.name} pixel data with the installed "
                         f"decoders{note}: {msg}") from e
    if arr.ndim == 2:
        arr = arr[None]
    if arr.shape != (frames, rows, cols):
        raise DicomError(
            f"{name}: decoded pixel data has shape {arr.shape}, expected "
            f"({frames}, {rows}, {cols}) from NumberOfFrames/Rows/Columns"
        )
    return arr


def _check_image(ds: Dataset, name: str) -> tuple[int, int, int]:
    """Refuse what is not a grayscale image; return (rows, cols, bits allocated)."""
    if "PixelData" not in ds:
        other = [k for k in ("FloatPixelData", "DoubleFloatPixelData") if k in ds]
        if other:
            raise DicomError(f"{name}: has {other[0]} (a parametric map), expected integer PixelData")
        raise DicomError(f"{name}: no pixel data (no PixelData element): not an image")
    rows, cols = _int(ds, "Rows", name), _int(ds, "Columns", name)
    spp = _int(ds, "SamplesPerPixel", name, 1)
    pi = str(ds.get("PhotometricInterpretation", "") or "").strip().upper()
    if spp != 1 or pi in _COLOUR_PHOTOMETRIC:
        raise DicomError(
            f"{name}: is a colour image (SamplesPerPixel {spp}, PhotometricInterpretation "
            f"{pi or '?'}); a grayscale image (1 sample per pixel) is needed: colour values "
            "are not Hounsfield units"
        )
    if rows <= 0 or cols <= 0:
        raise DicomError(f"{name}: Rows and Columns must be positive, got {rows} x {cols}")
    bits = _int(ds, "BitsAllocated", name)
    if bits not in (1, 8, 16, 32):
        raise DicomError(f"{name}: BitsAllocated must be 1, 8, 16 or 32, got {bits}")
    return rows, cols, bits


def _int(ds: Dataset, kw: str, name: str, default: int | None = None) -> int:
    """Integer attribute ``kw``; ``default`` when absent (None: it is required)."""
    v = ds.get(kw)
    if v is None or v == "":
        if default is not None:
            return default
        raise DicomError(f"{name}: no {kw}: needed to decode the pixel data")
    try:
        return int(v)
    except (TypeError, ValueError) as e:
        raise DicomError(f"{name}: {kw} must be an integer, got {v!r}") from e


def _fg_item(ds: Dataset, frame: int, seq: str) -> Dataset | None:
    """Item 0 of functional-group ``seq`` for ``frame``: per-frame first, then shared."""
    per = ds.get("PerFrameFunctionalGroupsSequence")
    if per is not None and frame < len(per):
        s = per[frame].get(seq)
        if s:
            return s[0]
    shared = ds.get("SharedFunctionalGroupsSequence")
    if shared:
        s = shared[0].get(seq)
        if s:
            return s[0]
    return None


def _rescale(ds: Dataset, frame: int, name: str) -> tuple[float, float, str | None]:
    """(slope, intercept, rescale type) for ``frame``; (1, 0, None) when absent."""
    src: Dataset = ds
    if _ENHANCED_MARKER in ds:
        item = _fg_item(ds, frame, "PixelValueTransformationSequence")
        if item is not None:
            src = item
    if "ModalityLUTSequence" in src and "RescaleSlope" not in src:
        raise DicomError(f"{name}: uses a non-linear Modality LUT Sequence, which ctbot does not "
                         "support; expected Rescale Slope / Intercept")
    has = "RescaleSlope" in src or "RescaleIntercept" in src
    if not has:
        return 1.0, 0.0, None
    try:
        slope = float(src.get("RescaleSlope", 1.0) if src.get("RescaleSlope") not in (None, "") else 1.0)
        intercept = float(src.get("RescaleIntercept", 0.0) if src.get("RescaleIntercept") not in (None, "") else 0.0)
    except (TypeError, ValueError) as e:
        raise DicomError(f"{name}: Rescale Slope / Intercept must be numbers: {e}") from e
    if not (math.isfinite(slope) and math.isfinite(intercept)) or slope <= 0:
        raise DicomError(
            f"{name}: Rescale Slope must be a positive finite number and Intercept finite, "
            f"got slope {slope}, intercept {intercept}"
        )
    if src.get("RescaleIntercept") in (None, ""):  # a slope alone: the offset to HU is not known
        return slope, intercept, None
    rtype = src.get("RescaleType")
    rtype = str(rtype).strip().upper() if rtype not in (None, "") else ""
    return slope, intercept, rtype


def _rescaled_frames(raw: np.ndarray, rescales) -> np.ndarray:
    """float32(raw[i]) * slope_i + intercept_i for each frame (frames, rows, cols), in float32.

    One pass per frame when the slope is 1 (the usual CT case).
    """
    out = np.empty(raw.shape, np.float32)
    for i in range(raw.shape[0]):
        slope, intercept, _ = rescales[min(i, len(rescales) - 1)]
        if slope != 1.0:
            np.multiply(raw[i], np.float32(slope), out=out[i], dtype=np.float32)
            if intercept != 0.0:
                out[i] += np.float32(intercept)
        else:
            np.add(raw[i], np.float32(intercept), out=out[i], dtype=np.float32)
    return out


def _hu_problem(modality: str, rescale: tuple[float, float, str | None]) -> str | None:
    """Why the values are not HU, or None when they are."""
    _, _, rtype = rescale
    if modality != "CT":
        return f"the image is {modality or 'of unknown modality'}, not CT: its values are not Hounsfield units"
    if rtype is None:
        return ("the image is CT but has no Rescale Intercept (a Type 1 attribute of CT images), so its values are "
                "not known Hounsfield units")
    if rtype not in ("", "HU"):
        return f"the image is CT but its Rescale Type is {rtype!r}, not 'HU'"
    return None


def _floats(value: Any, n: int, kw: str, name: str, frame: int | None) -> list[float]:
    where = f" (frame {frame})" if frame is not None else ""
    try:
        vals = [float(v) for v in (value if isinstance(value, Sequence) and not isinstance(value, str) else [value])]
    except (TypeError, ValueError) as e:
        raise DicomError(f"{name}: {kw}{where} must be {n} numbers, got {value!r}") from e
    if len(vals) != n or not all(math.isfinite(v) for v in vals):
        raise DicomError(f"{name}: {kw}{where} must be {n} finite numbers, got {value!r}")
    return vals


def _geometry(ds: Dataset, frame: int, name: str, enhanced: bool):
    """(pixel_spacing, slice_thickness, IPP, IOP) of one frame."""
    where = f" (frame {frame})" if enhanced else ""
    if enhanced:
        meas = _fg_item(ds, frame, "PixelMeasuresSequence") or Dataset()
        orient = _fg_item(ds, frame, "PlaneOrientationSequence") or Dataset()
        pos = _fg_item(ds, frame, "PlanePositionSequence") or Dataset()
    else:
        meas = orient = pos = ds
    spacing = meas.get("PixelSpacing")
    if spacing is None or spacing == "":
        hint = ""
        if "ImagerPixelSpacing" in ds:
            hint = ("; it has ImagerPixelSpacing, the spacing at the detector of a projection "
                    "image, which is not the spacing in the patient and is not accepted")
        modality = str(ds.get("Modality", "") or "")
        what = "a CT slice must have it" if modality == "CT" else "the pixel size in mm is unknown"
        raise DicomError(f"{name}: no Pixel Spacing{where}: {what}{hint}")
    sp = _floats(spacing, 2, "PixelSpacing", name, frame if enhanced else None)
    if sp[0] <= 0 or sp[1] <= 0:
        raise DicomError(f"{name}: PixelSpacing{where} must be positive [row mm, col mm], got {sp}")
    th = meas.get("SliceThickness")
    try:
        thickness = float(th) if th not in (None, "") else float("nan")
    except (TypeError, ValueError):
        logger.warning("%s: unreadable SliceThickness %r; treated as unknown", name, th)
        thickness = float("nan")
    if not (thickness > 0):
        thickness = float("nan")
    ipp, iop = pos.get("ImagePositionPatient"), orient.get("ImageOrientationPatient")
    if ipp is None or iop is None or ipp == "" or iop == "":
        missing = " and ".join(k for k, v in (("ImagePositionPatient", ipp), ("ImageOrientationPatient", iop))
                               if v is None or v == "")
        raise DicomError(f"{name}: no {missing}{where}: the slice cannot be placed in the patient frame")
    ipp_f = _floats(ipp, 3, "ImagePositionPatient", name, frame if enhanced else None)
    iop_f = _floats(iop, 6, "ImageOrientationPatient", name, frame if enhanced else None)
    try:
        T = patient_T_slice_from_dicom(ipp_f, iop_f)
    except InputError as e:
        raise DicomError(f"{name}{where}: {e}") from e
    return (sp[0], sp[1]), thickness, T


def _build_slices(ds: Dataset, name: str, *, require_hu: bool, allow_lossy: bool) -> list[CTSlice]:
    modality = str(ds.get("Modality", "") or "").strip().upper()
    enhanced = _ENHANCED_MARKER in ds
    frames = _int(ds, "NumberOfFrames", name, 1)
    if frames > 1 and not enhanced:
        raise DicomError(
            f"{name}: {frames} frames but no PerFrameFunctionalGroupsSequence: a classic "
            "multi-frame image has no per-frame position, so its frames cannot be placed in "
            "the patient (expected a single-frame image or an Enhanced multi-frame image)"
        )
    if enhanced and len(ds.PerFrameFunctionalGroupsSequence) != frames:
        raise DicomError(
            f"{name}: PerFrameFunctionalGroupsSequence has {len(ds.PerFrameFunctionalGroupsSequence)} "
            f"items, expected one per frame ({frames})"
        )
    _check_image(ds, name)
    if not allow_lossy and is_lossy(ds):
        ts = _transfer_syntax(ds)
        why = ("Lossy Image Compression is '01'" if str(ds.get("LossyImageCompression", "")).strip() == "01"
               else f"its transfer syntax is {ts.name}")
        raise DicomError(
            f"{name}: the image is lossy-compressed ({why}): its values are not exact and rod "
            "centres cannot be trusted to sub-pixel accuracy; to use it anyway: ctbot register --allow-lossy "
            "(allow_lossy=True); the server stores lossless images only"
        )
    # Geometry and rescale first (cheap), pixels last.
    geoms = [_geometry(ds, i, name, enhanced) for i in range(frames)]
    rescales = [_rescale(ds, i, name) for i in range(frames)]
    hu_problems = [_hu_problem(modality, r) for r in rescales]
    if require_hu and hu_problems[0] is not None:
        raise DicomError(f"{name}: {hu_problems[0]}; give an explicit --threshold")
    if require_hu and any(p is not None for p in hu_problems):
        i = next(i for i, p in enumerate(hu_problems) if p is not None)
        raise DicomError(f"{name}: frame {i}: {hu_problems[i]}")
    raw = _decode(ds, name)
    pixels = _rescaled_frames(raw, rescales)  # the one copy: stored values -> float32, rescaled
    series, study = str(ds.get("SeriesInstanceUID", "") or ""), str(ds.get("StudyInstanceUID", "") or "")
    sop = str(ds.get("SOPInstanceUID", "") or "")
    out = []
    for i in range(frames):
        (spacing, thickness, T) = geoms[i]
        out.append(CTSlice(
            pixels=pixels[i],
            pixel_spacing=spacing,
            slice_thickness=thickness,
            patient_T_slice=T,
            modality=modality,
            is_hu=hu_problems[i] is None,
            series_uid=series,
            instance_uid=sop,
            study_uid=study,
            frame_index=i,
            source=name,
        ))
    if logger.isEnabledFor(logging.DEBUG):
        logger.debug("%s: %d frame(s) %s, %s, %s", name, frames, pixels.shape[1:], modality,
                     _transfer_syntax(ds).name)
    return out


def same_image(data: bytes, path) -> bool:
    """Whether the DICOM file ``data`` (bytes) holds the same image as the file at ``path``:
    every data-set element equal but the pixel data's encoding, and the decoded pixels equal.

    A scanner may send a stored instance again in another (lossless) transfer syntax: the
    bytes differ, the image does not. File meta information (group 0002) is not compared.
    False when either cannot be decoded.
    """
    import io

    import pydicom

    try:
        a = pydicom.dcmread(io.BytesIO(bytes(data)), force=True)
        b = pydicom.dcmread(str(path), force=True)
        for ds in (a, b):
            if ds.file_meta.TransferSyntaxUID.is_compressed:
                ds.decompress(generate_instance_uid=False)  # (pydicom would give it a new UID)
        if set(a.keys()) != set(b.keys()):
            return False
        def norm(v):  # padding (a UI's trailing NUL, a string's space) is encoding, not content
            if isinstance(v, (str, bytes)):
                return v.rstrip(b"\x00 " if isinstance(v, bytes) else "\x00 ")
            return v

        for tag in a.keys():
            if tag == 0x7FE00010:
                continue
            if norm(a[tag].value) != norm(b[tag].value):
                return False
        return bool(np.array_equal(a.pixel_array, b.pixel_array))
    except Exception:  # noqa: BLE001 - undecodable: not shown to be the same
        return False


def _person_name(value: Any) -> str | None:
    """A DICOM PN as a console shows it: "FAMILY, Given Middle" (None when empty)."""
    text = str(value or "").split("=")[0].strip()  # the alphabetic representation only
    if not text:
        return None
    parts = [p.strip() for p in text.split("^")]
    family, given = parts[0], " ".join(p for p in parts[1:3] if p)
    return f"{family}, {given}" if family and given else (family or given or None)


def header_summary(source: Source) -> dict:
    """What a viewer shows of an instance without decoding its pixels.

    Parameters
    ----------
    source : path, binary file-like or pydicom.Dataset

    Returns
    -------
    dict
        ``patient_name`` ("FAMILY, Given", None when absent), ``patient_id`` (None when
        absent), ``series_uid``, ``series_number``, ``series_description``,
        ``position_mm``: the position of the first frame along its slice normal
        (``ImagePositionPatient · (row cosines × column cosines)``, mm, LPS; None when the
        geometry is missing or invalid), ``acquisition_time`` (DICOM TM text or None).
        Never raises on a readable file: a value it cannot read is None.

    Examples
    --------
    >>> from pydicom.data import get_testdata_file
    >>> s = header_summary(get_testdata_file("CT_small.dcm"))
    >>> s["patient_name"], s["patient_id"], round(s["position_mm"], 3)
    ('CompressedSamples, CT1', '1CT1', -75.7)
    """
    ds = source if isinstance(source, Dataset) else pydicom.dcmread(source, stop_before_pixels=True, force=True)
    name = _source_name(source, ds)
    out: dict[str, Any] = {"patient_name": _person_name(ds.get("PatientName")),
                           "patient_id": str(ds.get("PatientID", "") or "").strip() or None,
                           "series_uid": str(ds.get("SeriesInstanceUID", "") or "") or None,
                           "series_description": str(ds.get("SeriesDescription", "") or "").strip() or None,
                           "acquisition_time": str(ds.get("AcquisitionTime", "") or "").strip() or None,
                           "series_number": None, "position_mm": None}
    try:
        out["series_number"] = int(ds.get("SeriesNumber")) if ds.get("SeriesNumber") not in (None, "") else None
    except (TypeError, ValueError):
        pass
    try:
        _, _, T = _geometry(ds, 0, name, _ENHANCED_MARKER in ds)
        T = np.asarray(T, float)
        out["position_mm"] = float(T[:3, 3] @ T[:3, 2])
    except (CtbotError, ValueError, TypeError, AttributeError, IndexError):
        pass
    return out
