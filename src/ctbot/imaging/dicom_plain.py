"""A fast reader for the plain DICOM file a CT scanner sends: one uncompressed frame.

:func:`ctbot.imaging.dicom.read_slices` tries this first and falls back to pydicom for
everything else. It exists for speed alone: pydicom builds a full ``Dataset`` (every
element converted on first access) where ctbot needs about twenty values, and on a
512 × 512 slice that costs more than the whole detection.

:func:`parse_plain` walks the file's elements with :mod:`struct`, keeps the values
ctbot uses, converted as pydicom converts them (US → int, DS → float or list of
floats, IS → int, CS / LO / UI → stripped str), and views the pixel data in place.
It answers ``None`` — "let pydicom read this one" — for anything outside the plain
case: no ``DICM`` preamble, a transfer syntax other than Explicit or Implicit VR
Little Endian, more than one frame, an Enhanced image (functional groups), a Modality
LUT Sequence, float pixel data, Bits Allocated other than 16, an element whose VR is
not the one expected, an empty or non-ASCII value, or any structural oddity (a length
past the end of the file, a malformed sequence). It never raises: the general path
then reads the file and, if it is bad, says why. Validation is shared: the header
returned goes through the same checks as a pydicom dataset
(:func:`ctbot.imaging.dicom.read_slices`), so both paths accept and refuse the same
files and give the same :class:`~ctbot.imaging.slice.CTSlice` (pinned by
``tests/imaging/test_dicom_plain.py`` on every readable test file).

Pixel values follow pydicom: when Bits Stored < Bits Allocated the unused high bits
are cleared (unsigned) or the sign is extended (signed), by the same shift pair.

Sequences of undefined length (common in scanner files) are skipped item by item,
honouring the rule that an explicit-VR ``UN`` element of undefined length holds
implicit-VR content; only top-level elements are read.
"""

from __future__ import annotations

import struct

import numpy as np

__all__ = ["PlainHeader", "parse_plain", "EXPLICIT_VR_LE", "IMPLICIT_VR_LE"]

EXPLICIT_VR_LE = "1.2.840.10008.1.2.1"
IMPLICIT_VR_LE = "1.2.840.10008.1.2"

_UNDEFINED = 0xFFFFFFFF
_LONG_VRS = frozenset({b"OB", b"OD", b"OF", b"OL", b"OV", b"OW", b"SQ", b"SV", b"UC", b"UN", b"UR",
                       b"UT", b"UV"})
_PIXEL_DATA = 0x7FE00010
_MAX_DEPTH = 16

# tag -> (keyword, kind, the VRs accepted in explicit-VR files)
_WANTED = {
    0x00080018: ("SOPInstanceUID", "uid", (b"UI",)),
    0x00080060: ("Modality", "str", (b"CS",)),
    0x00180050: ("SliceThickness", "ds", (b"DS",)),
    0x0020000D: ("StudyInstanceUID", "uid", (b"UI",)),
    0x0020000E: ("SeriesInstanceUID", "uid", (b"UI",)),
    0x00200032: ("ImagePositionPatient", "ds", (b"DS",)),
    0x00200037: ("ImageOrientationPatient", "ds", (b"DS",)),
    0x00280002: ("SamplesPerPixel", "us", (b"US",)),
    0x00280004: ("PhotometricInterpretation", "str", (b"CS",)),
    0x00280008: ("NumberOfFrames", "is", (b"IS",)),
    0x00280010: ("Rows", "us", (b"US",)),
    0x00280011: ("Columns", "us", (b"US",)),
    0x00280030: ("PixelSpacing", "ds", (b"DS",)),
    0x00280100: ("BitsAllocated", "us", (b"US",)),
    0x00280101: ("BitsStored", "us", (b"US",)),
    0x00280103: ("PixelRepresentation", "us", (b"US",)),
    0x00281052: ("RescaleIntercept", "ds", (b"DS",)),
    0x00281053: ("RescaleSlope", "ds", (b"DS",)),
    0x00281054: ("RescaleType", "str", (b"LO",)),
    0x00282110: ("LossyImageCompression", "str", (b"CS",)),
    _PIXEL_DATA: ("PixelData", "pixels", (b"OW", b"OB")),
}
# their presence means the general path: enhanced (functional groups), non-linear LUT,
# float pixel data
_DEFER = frozenset({0x00283000, 0x52009229, 0x52009230, 0x7FE00008, 0x7FE00009})
# what pydicom's pixel decoder requires, and the geometry
_REQUIRED = ("Rows", "Columns", "SamplesPerPixel", "PhotometricInterpretation", "BitsAllocated",
             "BitsStored", "PixelRepresentation", "PixelSpacing",
             "ImagePositionPatient", "ImageOrientationPatient", "PixelData")

_u16 = struct.Struct("<H").unpack_from
_u32 = struct.Struct("<I").unpack_from
_tag = struct.Struct("<HH").unpack_from


class _NotPlain(Exception):
    """Internal: the file is not in the plain case; pydicom reads it."""


class PlainHeader(dict):
    """The values ctbot reads from a plain file, by DICOM keyword, plus its pixels.

    Quacks like the parts of :class:`pydicom.dataset.Dataset` that
    :mod:`ctbot.imaging.dicom` uses: ``get``, ``in``, ``file_meta["TransferSyntaxUID"]``.

    Attributes
    ----------
    file_meta : dict
        ``{"TransferSyntaxUID": ...}``.
    pixels : ndarray, shape (rows, cols), or None
        Stored pixel values (before rescale), pydicom-corrected.
    filename : None
        As a dataset read from bytes.

    Examples
    --------
    >>> h = PlainHeader("1.2.840.10008.1.2.1")
    >>> h["Rows"] = 8
    >>> h.get("Rows"), "Columns" in h, h.file_meta["TransferSyntaxUID"]
    (8, False, '1.2.840.10008.1.2.1')
    """

    filename = None

    def __init__(self, transfer_syntax: str):
        super().__init__()
        self.file_meta = {"TransferSyntaxUID": transfer_syntax}
        self.pixels: np.ndarray | None = None  # stored values, (rows, cols), pydicom-corrected


def parse_plain(data: bytes) -> PlainHeader | None:
    """Parse a plain single-frame uncompressed file, or None to leave it to pydicom.

    Parameters
    ----------
    data : bytes
        The whole file.

    Returns
    -------
    PlainHeader or None
        The values ctbot uses, by DICOM keyword, and the pixels; None for anything outside
        the plain case (never raises).

    Examples
    --------
    >>> import tempfile, pathlib
    >>> from ctbot.imaging.slice import CTSlice
    >>> from ctbot.imaging.dicom_write import write_dicom
    >>> ct = CTSlice(np.full((8, 8), 40.0, np.float32), pixel_spacing=(0.5, 0.5), slice_thickness=1.0)
    >>> path = write_dicom(ct, pathlib.Path(tempfile.mkdtemp()) / "x.dcm", sidecar=False)
    >>> h = parse_plain(path.read_bytes())
    >>> h["Rows"], h["PixelSpacing"], int(h.pixels[0, 0]) + int(h["RescaleIntercept"])
    (8, [0.5, 0.5], 40)
    >>> parse_plain(b"not a DICOM file") is None
    True
    """
    try:
        return _parse(data)
    except (_NotPlain, struct.error, ValueError, UnicodeDecodeError, IndexError):
        return None


def _header(data: bytes, pos: int, explicit: bool) -> tuple[int, bytes | None, int, int]:
    """(tag, vr, length, value position) of the element at ``pos``."""
    group, elem = _tag(data, pos)
    if not explicit or group == 0xFFFE:  # items and delimiters carry no VR
        return (group << 16) | elem, None, _u32(data, pos + 4)[0], pos + 8
    vr = data[pos + 4:pos + 6]
    if vr in _LONG_VRS:
        return (group << 16) | elem, vr, _u32(data, pos + 8)[0], pos + 12
    if not (vr.isalpha() and vr.isupper()):
        raise _NotPlain
    return (group << 16) | elem, vr, _u16(data, pos + 6)[0], pos + 8


def _skip_sequence(data: bytes, pos: int, explicit: bool, depth: int) -> int:
    """Position after the Sequence Delimitation Item of an undefined-length element."""
    if depth > _MAX_DEPTH:
        raise _NotPlain
    n = len(data)
    while True:
        tag, _, length, pos = _header(data, pos, False)
        if tag == 0xFFFEE0DD:  # sequence delimitation
            return pos
        if tag != 0xFFFEE000:  # not an item
            raise _NotPlain
        if length != _UNDEFINED:
            pos += length
            if pos > n:
                raise _NotPlain
            continue
        while True:  # elements of an undefined-length item, up to its delimitation
            if pos + 8 > n:
                raise _NotPlain
            tag, vr, length, vpos = _header(data, pos, explicit)
            if tag == 0xFFFEE00D:
                pos = vpos
                break
            if length == _UNDEFINED:
                pos = _skip_sequence(data, vpos, explicit and vr != b"UN", depth + 1)
            else:
                pos = vpos + length
                if pos > n:
                    raise _NotPlain


def _value(data: bytes, kind: str, vpos: int, length: int):
    raw = data[vpos:vpos + length]
    if kind == "us":
        if length != 2:
            raise _NotPlain
        return _u16(raw)[0]
    text = raw.decode("ascii").strip(" \0")
    if not text:
        raise _NotPlain  # empty: pydicom's conventions for empty values apply
    if kind == "ds":
        vals = [float(v) for v in text.split("\\")]
        return vals[0] if len(vals) == 1 else vals
    if "\\" in text:
        raise _NotPlain  # multi-valued
    if kind == "is":
        return int(text)
    return text


def _parse(data: bytes) -> PlainHeader | None:
    n = len(data)
    if n < 144 or data[128:132] != b"DICM":
        return None
    pos, ts = 132, None
    while pos + 8 <= n and _tag(data, pos)[0] == 0x0002:  # file meta: explicit VR LE
        tag, _, length, vpos = _header(data, pos, True)
        if length == _UNDEFINED:
            return None
        if tag == 0x00020010:
            ts = data[vpos:vpos + length].decode("ascii").strip(" \0")
        pos = vpos + length
    if ts not in (EXPLICIT_VR_LE, IMPLICIT_VR_LE):
        return None
    explicit = ts == EXPLICIT_VR_LE
    hdr = PlainHeader(ts)
    pixel_at = None
    while pos < n:
        if pos + 8 > n:
            return None
        tag, vr, length, vpos = _header(data, pos, explicit)
        if tag in _DEFER or tag >> 16 == 0xFFFE:
            return None
        if length == _UNDEFINED:
            if tag == _PIXEL_DATA:
                return None  # encapsulated
            pos = _skip_sequence(data, vpos, explicit and vr != b"UN", 0)
            continue
        end = vpos + length
        if end > n:
            return None
        want = _WANTED.get(tag)
        if want is not None:
            key, kind, vrs = want
            if explicit and vr not in vrs:
                return None
            if kind == "pixels":
                pixel_at = (vpos, length)
                hdr[key] = b""  # present; the pixels are in hdr.pixels
            else:
                hdr[key] = _value(data, kind, vpos, length)
        pos = end
    if any(k not in hdr for k in _REQUIRED) or pixel_at is None:
        return None
    rows, cols = hdr["Rows"], hdr["Columns"]
    bits, rep = hdr["BitsAllocated"], hdr["PixelRepresentation"]
    stored = hdr["BitsStored"]
    if (bits != 16 or rep not in (0, 1) or not 1 <= stored <= 16 or rows <= 0 or cols <= 0
            or hdr["SamplesPerPixel"] != 1 or hdr.get("NumberOfFrames", 1) != 1):
        return None
    if hdr["PhotometricInterpretation"] not in ("MONOCHROME1", "MONOCHROME2"):
        return None
    if not rows * cols * 2 <= pixel_at[1] < 2 * rows * cols * 2:
        return None  # truncated (the general path says so), or holding excess frames
    arr = np.frombuffer(data, "<i2" if rep else "<u2", rows * cols, pixel_at[0]).reshape(rows, cols)
    if stored < bits:  # as pydicom: clear the unused bits (unsigned) or extend the sign...
        lo, hi = (-(1 << (stored - 1)), 1 << (stored - 1)) if rep else (0, 1 << stored)
        if not (arr.max() < hi and (rep == 0 or arr.min() >= lo)):  # ...a no-op when they are clean
            shift = bits - stored
            arr = np.left_shift(arr, shift)
            np.right_shift(arr, shift, out=arr)
    hdr.pixels = arr
    return hdr
