"""OpenIGTLink codec (versions 1, 2 and 3) and an asyncio transport.

Wire format (big endian), as in the OpenIGTLink specification and reference library
(``Documents/Protocol/header.md``, ``igtl_header.h``, ``igtlMessageBase.cxx``):

=========  =========  ==============================================================
offset     type       field
=========  =========  ==============================================================
0          uint16     header version: 1 (protocol 1 and 2), 2 (protocol 3)
2          char[12]   message type, NUL padded (``TRANSFORM``, ``GET_TRANSFOR``...)
14         char[20]   device name, NUL padded
34         uint64     timestamp: seconds (high 32 bits) . fraction of 2^32 (low 32)
42         uint64     body size
50         uint64     CRC-64 (ECMA-182, polynomial 0x42F0E1EBA9EA3693, init 0) of the body
58         ...        body
=========  =========  ==============================================================

With header version 2 the body is ``extended header | content | metadata``. The extended
header is ``uint16 extended_header_size (12), uint16 metadata_header_size, uint32
metadata_size, uint32 message_id``; the metadata header is ``uint16 count`` then per entry
``uint16 key_size, uint16 value_encoding, uint32 value_size``; the metadata body holds the
keys and values back to back. The CRC covers the whole body.

Content of the types ctbot speaks:

- TRANSFORM (48 bytes): 12 float32, the rotation column by column then the translation.
  An empty body is read as ``matrix=None`` but never sent: the reference library unpacks
  it as uninitialised memory (ctbot answers "no data" with a STATUS instead).
- POSITION (28 bytes): float32 x, y, z, then quaternion ox, oy, oz, w. 12 (position only)
  and 24 (ox, oy, oz; w implied) are accepted on receive.
- STRING: uint16 encoding (IANA MIBenum: 3 US-ASCII, 106 UTF-8), uint16 length, bytes.
- STATUS: uint16 code, int64 subcode, char[20] error name, NUL-terminated status string.
- POINT: N x 136 bytes: char[64] name, char[32] group, uint8 RGBA[4], float32 xyz[3],
  float32 diameter, char[20] owner.
- Queries ``GET_``/``STT_``/``STP_``/``RTS_`` + the type, cut to 12 characters
  (``GET_STATUS``); TRANSFORM queries are sent as the reference library sends them
  (``GET_TRANS``, ``STT_TRANS``...) and both ``GET_TRANS`` and ``GET_TRANSFOR`` are read as
  a TRANSFORM query: GET_/STP_ have an empty body; STT_ may carry ``uint32 resolution
  (ms)``; RTS_ carries ``uint8 status`` (0 ok, 1 error).
- Anything else is kept as a :class:`RawMessage` (type and content bytes) so that a
  receiver can skip it.

Robustness on receive: a header with an unknown version, a type field that is not
printable ASCII, or a declared body larger than ``max_body_size`` (default 1 MiB) is fatal
(:class:`FatalProtocolError`: the stream cannot be trusted; the transport closes the
connection) and nothing larger than the cap is ever allocated; a body with a bad CRC or a
malformed content is skipped (:class:`ProtocolError`) and the stream continues.

Examples
--------
>>> import numpy as np
>>> m = TransformMessage(device_name="CURRENT_POSITION", timestamp=1.5, matrix=np.eye(4))
>>> data = encode(m)
>>> len(data), data[2:11]
(106, b'TRANSFORM')
>>> back = decode_message(data)
>>> back.device_name, back.timestamp, bool(np.allclose(back.matrix, np.eye(4)))
('CURRENT_POSITION', 1.5, True)
"""

from __future__ import annotations

import asyncio
import logging
import math
import socket
import struct
import time
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from ctbot.errors import CtbotError, InputError

__all__ = [
    "HEADER_SIZE", "EXT_HEADER_SIZE", "DEFAULT_MAX_BODY_SIZE", "QUERY_PREFIXES",
    "ProtocolError", "FatalProtocolError", "ConnectionClosed", "ReadTimeout",
    "crc64", "pack_timestamp", "unpack_timestamp", "wire_type",
    "Header", "Message", "TransformMessage", "PositionMessage", "StringMessage", "StatusMessage",
    "PointElement", "PointMessage", "QueryMessage", "RawMessage",
    "encode", "decode", "decode_header", "decode_message", "MessageReader", "Connection",
]

log = logging.getLogger(__name__)

HEADER_SIZE = 58
EXT_HEADER_SIZE = 12
DEFAULT_MAX_BODY_SIZE = 1 << 20
QUERY_PREFIXES = ("GET_", "STT_", "STP_", "RTS_")
ASCII, UTF8 = 3, 106

_HEADER = struct.Struct(">H12s20sQQQ")
_EXT = struct.Struct(">HHII")
_META_ENTRY = struct.Struct(">HHI")
_STATUS = struct.Struct(">Hq20s")
_POINT = struct.Struct(">64s32s4B3ff20s")
_F12 = struct.Struct(">12f")


class ProtocolError(InputError):
    """A message that cannot be decoded; the stream itself is still in step (skip it)."""


class FatalProtocolError(ProtocolError):
    """The byte stream cannot be trusted any more (bad header, oversized body): close it."""


class ConnectionClosed(CtbotError, ConnectionError):
    """The peer closed the connection (or it was closed locally)."""


class ReadTimeout(ConnectionClosed):
    """A peer began a message and did not finish it in time: the connection was dropped."""


# --------------------------------------------------------------------------- CRC, time


def _crc_table() -> list[int]:
    poly, mask = 0x42F0E1EBA9EA3693, (1 << 64) - 1
    table = []
    for i in range(256):
        c = i << 56
        for _ in range(8):
            c = ((c << 1) ^ poly) & mask if c & (1 << 63) else (c << 1) & mask
        table.append(c)
    return table


_CRC_TABLE = _crc_table()


def crc64(data: bytes, crc: int = 0) -> int:
    """CRC-64 of ECMA-182 as OpenIGTLink computes it (MSB first, init 0, no final xor).

    Examples
    --------
    >>> hex(crc64(b"123456789"))
    '0x6c40df5f0b497347'
    """
    t = _CRC_TABLE
    mask = (1 << 64) - 1
    for b in data:
        crc = t[((crc >> 56) ^ b) & 0xFF] ^ ((crc << 8) & mask)
    return crc


def _nanosec_to_frac(ns: int) -> int:
    # Binary expansion of ns / 1e9 exactly as the OpenIGTLink reference library does it
    # (igtl_util.c), so that timestamps are bit-identical with other implementations.
    base, mask, r = 1_000_000_000, 0x80000000, 0
    while mask:
        base = (base + 1) >> 1
        if ns >= base:
            r |= mask
            ns -= base
        mask >>= 1
    return r


def _frac_to_nanosec(frac: int) -> int:
    base, mask, r = 1_000_000_000, 0x80000000, 0
    while mask:
        base = (base + 1) >> 1
        if frac & mask:
            r += base
        mask >>= 1
    return r


def pack_timestamp(t: float) -> int:
    """Seconds since the epoch -> the 64-bit OpenIGTLink timestamp."""
    if not (math.isfinite(t) and 0 <= t < 2**32):
        raise InputError(f"timestamp must be finite seconds in [0, 2^32), got {t}")
    sec = int(t)
    return (sec << 32) | _nanosec_to_frac(int((t - sec) * 1e9))


def unpack_timestamp(ts: int) -> float:
    """The 64-bit OpenIGTLink timestamp -> seconds since the epoch (float)."""
    return (ts >> 32) + _frac_to_nanosec(ts & 0xFFFFFFFF) * 1e-9


def wire_type(name: str) -> str:
    """A type name as it fits the 12-character field: ``GET_TRANSFORM`` -> ``GET_TRANSFOR``."""
    return name[:12]


# --------------------------------------------------------------------------- messages


@dataclass(frozen=True)
class Header:
    """The 58-byte header of one message."""

    version: int
    type: str
    device_name: str
    timestamp: float
    body_size: int
    crc: int


def _utf8(text: str, what: str) -> bytes:
    try:
        return text.encode("utf-8")
    except UnicodeEncodeError as e:
        raise InputError(f"{what} cannot be encoded as UTF-8: {e.reason} at position {e.start}") from None


def _fixed(text: str, n: int, what: str) -> bytes:
    b = _utf8(text, what)
    if len(b) > n:
        raise InputError(f"{what} must be at most {n} bytes, got {len(b)} ({text!r})")
    return b


def _cstr(b: bytes) -> str:
    return b.split(b"\0", 1)[0].decode("utf-8", errors="replace")


@dataclass
class Message:
    """Fields common to every message. Subclasses add the content."""

    TYPE: ClassVar[str] = ""
    device_name: str = ""
    timestamp: float | None = None  #: seconds since the epoch; None = now, when encoded
    header_version: int = 1  #: 1 (OpenIGTLink 1/2) or 2 (OpenIGTLink 3: extended header, metadata)
    message_id: int = 0  #: header version 2 only
    metadata: dict = field(default_factory=dict)  #: header version 2 only; str -> str

    @property
    def type(self) -> str:
        """The type field as sent (at most 12 characters)."""
        return self.TYPE

    def pack_content(self) -> bytes:  # pragma: no cover - overridden
        raise NotImplementedError

    @classmethod
    def unpack_content(cls, content: bytes, **common) -> "Message":  # pragma: no cover - overridden
        raise NotImplementedError


@dataclass
class TransformMessage(Message):
    """TRANSFORM: a 4x4 rigid (or affine) transform; ``matrix=None`` is an empty body."""

    TYPE: ClassVar[str] = "TRANSFORM"
    matrix: np.ndarray | None = None

    def pack_content(self) -> bytes:
        if self.matrix is None:
            return b""
        M = np.asarray(self.matrix, float)
        if M.shape != (4, 4) or not np.all(np.isfinite(M)):
            raise InputError(f"TRANSFORM matrix must be a finite 4x4, got shape {M.shape}")
        return _F12.pack(*M[:3, :3].T.ravel(), *M[:3, 3])

    @classmethod
    def unpack_content(cls, content: bytes, **common) -> "TransformMessage":
        if len(content) == 0:
            return cls(matrix=None, **common)
        if len(content) != 48:
            raise ProtocolError(f"TRANSFORM content must be 48 bytes, got {len(content)}")
        v = np.array(_F12.unpack(content), float)
        M = np.eye(4)
        M[:3, :3] = v[:9].reshape(3, 3).T
        M[:3, 3] = v[9:]
        return cls(matrix=M, **common)


@dataclass
class PositionMessage(Message):
    """POSITION: a position (mm) and a unit quaternion ``(x, y, z, w)``."""

    TYPE: ClassVar[str] = "POSITION"
    position: np.ndarray = field(default_factory=lambda: np.zeros(3))
    quaternion: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 0.0, 1.0]))

    def pack_content(self) -> bytes:
        p, q = np.asarray(self.position, float), np.asarray(self.quaternion, float)
        if p.shape != (3,) or q.shape != (4,):
            raise InputError(f"POSITION needs position (3,) and quaternion (4,), got {p.shape} and {q.shape}")
        return struct.pack(">7f", *p, *q)

    @classmethod
    def unpack_content(cls, content: bytes, **common) -> "PositionMessage":
        n = len(content)
        if n == 28:
            v = struct.unpack(">7f", content)
            return cls(position=np.array(v[:3]), quaternion=np.array(v[3:]), **common)
        if n == 24:
            v = struct.unpack(">6f", content)
            w = math.sqrt(max(0.0, 1.0 - sum(x * x for x in v[3:])))
            return cls(position=np.array(v[:3]), quaternion=np.array([*v[3:], w]), **common)
        if n == 12:
            return cls(position=np.array(struct.unpack(">3f", content)), **common)
        raise ProtocolError(f"POSITION content must be 12, 24 or 28 bytes, got {n}")


@dataclass
class StringMessage(Message):
    """STRING: text in US-ASCII (MIBenum 3) when possible, else UTF-8 (106)."""

    TYPE: ClassVar[str] = "STRING"
    text: str = ""

    def pack_content(self) -> bytes:
        try:
            b, enc = self.text.encode("ascii"), ASCII
        except UnicodeEncodeError:
            b, enc = _utf8(self.text, "STRING text"), UTF8
        if len(b) > 0xFFFF:
            raise InputError(f"STRING text must be at most 65535 bytes, got {len(b)}")
        return struct.pack(">HH", enc, len(b)) + b

    @classmethod
    def unpack_content(cls, content: bytes, **common) -> "StringMessage":
        if len(content) < 4:
            raise ProtocolError(f"STRING content must be at least 4 bytes, got {len(content)}")
        enc, n = struct.unpack(">HH", content[:4])
        if len(content) < 4 + n:
            raise ProtocolError(f"STRING declares {n} bytes of text but carries {len(content) - 4}")
        raw = content[4 : 4 + n]
        try:
            text = raw.decode({ASCII: "ascii", UTF8: "utf-8"}[enc])
        except KeyError:
            raise ProtocolError(f"STRING encoding {enc} not supported (3 US-ASCII, 106 UTF-8)") from None
        except UnicodeDecodeError as e:
            raise ProtocolError(f"STRING text is not valid for its encoding {enc}: {e.reason}") from None
        return cls(text=text, **common)


@dataclass
class StatusMessage(Message):
    """STATUS: ``code`` (1 ok, 13 not ready, ...), device-specific ``subcode``, a short
    ``error_name`` (<= 20 bytes) and a readable ``status_string``."""

    TYPE: ClassVar[str] = "STATUS"
    code: int = 1
    subcode: int = 0
    error_name: str = ""
    status_string: str = ""

    def pack_content(self) -> bytes:
        if not 0 <= int(self.code) <= 0xFFFF:
            raise InputError(f"STATUS code must be in [0, 65535], got {self.code}")
        name = _fixed(self.error_name, 20, "STATUS error_name")
        return _STATUS.pack(int(self.code), int(self.subcode), name) + _utf8(self.status_string, "STATUS status_string") + b"\0"

    @classmethod
    def unpack_content(cls, content: bytes, **common) -> "StatusMessage":
        if len(content) < _STATUS.size:
            raise ProtocolError(f"STATUS content must be at least 30 bytes, got {len(content)}")
        code, sub, name = _STATUS.unpack(content[:30])
        return cls(code=code, subcode=sub, error_name=_cstr(name), status_string=_cstr(content[30:]), **common)


@dataclass(frozen=True)
class PointElement:
    """One point of a POINT message."""

    name: str = ""
    group: str = ""
    rgba: tuple = (255, 255, 0, 255)
    position: tuple = (0.0, 0.0, 0.0)  #: mm
    diameter: float = 0.0  #: mm
    owner: str = ""


@dataclass
class PointMessage(Message):
    """POINT: a list of named points (fiducials)."""

    TYPE: ClassVar[str] = "POINT"
    points: tuple = ()

    def pack_content(self) -> bytes:
        out = []
        for p in self.points:
            out.append(_POINT.pack(_fixed(p.name, 64, "POINT name"), _fixed(p.group, 32, "POINT group"),
                                   *[int(c) for c in p.rgba], *[float(x) for x in p.position], float(p.diameter),
                                   _fixed(p.owner, 20, "POINT owner")))
        return b"".join(out)

    @classmethod
    def unpack_content(cls, content: bytes, **common) -> "PointMessage":
        if len(content) % _POINT.size:
            raise ProtocolError(f"POINT content must be a multiple of 136 bytes, got {len(content)}")
        pts = []
        for off in range(0, len(content), _POINT.size):
            v = _POINT.unpack_from(content, off)
            pts.append(PointElement(_cstr(v[0]), _cstr(v[1]), tuple(v[2:6]), tuple(v[6:9]), v[9], _cstr(v[10])))
        return cls(points=tuple(pts), **common)


@dataclass
class QueryMessage(Message):
    """``GET_``/``STT_``/``STP_``/``RTS_`` + a data type.

    ``prefix`` is one of :data:`QUERY_PREFIXES`; ``data_type`` the full type name
    (``TRANSFORM``). ``resolution_ms`` (STT_) and ``status`` (RTS_: 0 ok, 1 error) are the
    optional one-field contents.
    """

    prefix: str = "GET_"
    data_type: str = "STATUS"
    resolution_ms: int | None = None
    status: int | None = None

    @property
    def type(self) -> str:
        return wire_type(self.prefix + _QUERY_SHORT.get(self.data_type, self.data_type))

    def pack_content(self) -> bytes:
        if self.prefix not in QUERY_PREFIXES:
            raise InputError(f"query prefix must be one of {QUERY_PREFIXES}, got {self.prefix!r}")
        if self.prefix == "STT_" and self.resolution_ms is not None:
            return struct.pack(">I", int(self.resolution_ms))
        if self.prefix == "RTS_":
            return struct.pack(">B", int(self.status or 0))
        return b""

    @classmethod
    def unpack_query(cls, wtype: str, content: bytes, **common) -> "QueryMessage":
        prefix, rest = wtype[:4], wtype[4:]
        full = _QUERY_LONG.get(rest) or next((t for t in _KNOWN_TYPES if wire_type(prefix + t) == wtype), rest)
        res = st = None
        if prefix == "STT_" and len(content) >= 4:
            res = struct.unpack(">I", content[:4])[0]
        if prefix == "RTS_":
            if len(content) < 1:
                raise ProtocolError(f"{wtype} must carry a 1-byte status, got an empty body")
            st = content[0]
        return cls(prefix=prefix, data_type=full, resolution_ms=res, status=st, **common)


@dataclass
class RawMessage(Message):
    """A message of a type this codec does not decode: kept as bytes so it can be skipped."""

    raw_type: str = ""
    content: bytes = b""

    @property
    def type(self) -> str:
        return self.raw_type

    def pack_content(self) -> bytes:
        return bytes(self.content)


#: query types sent in the reference library's short form: igtl::GetTransformMessage sends ``GET_TRANS``
#: (3D Slicer and PLUS use the library); the 12-character cut ``GET_TRANSFOR`` is accepted as well
_QUERY_SHORT = {"TRANSFORM": "TRANS"}
_QUERY_LONG = {v: k for k, v in _QUERY_SHORT.items()}

_CLASSES = {c.TYPE: c for c in (TransformMessage, PositionMessage, StringMessage, StatusMessage, PointMessage)}
_KNOWN_TYPES = tuple(_CLASSES) + ("IMAGE", "TDATA", "QTDATA", "CAPABILITY", "NDARRAY", "TRAJ", "POLYDATA",
                                  "IMGMETA", "LBMETA", "COMMAND", "SENSOR", "VIDEO", "BIND")


# --------------------------------------------------------------------------- encode / decode


def encode(msg: Message) -> bytes:
    """Serialise a message (header + body) for the wire.

    Raises
    ------
    InputError
        Over-long names, non-ASCII type, unsupported header version, bad content.
    """
    wtype = msg.type
    try:
        tb = wtype.encode("ascii")
    except UnicodeEncodeError:
        raise InputError(f"message type must be ASCII, got {wtype!r}") from None
    if not 0 < len(tb) <= 12:
        raise InputError(f"message type must be 1-12 characters, got {wtype!r}")
    name = _fixed(msg.device_name, 20, "device name")
    content = msg.pack_content()
    if msg.header_version == 1:
        if msg.metadata:
            raise InputError("metadata needs header version 2 (OpenIGTLink 3); got header_version=1")
        body = content
    elif msg.header_version == 2:
        keys = sorted(msg.metadata)  # key order of the reference library (std::map)
        mh, mb = [struct.pack(">H", len(keys))], []
        for k in keys:
            kb = _utf8(str(k), "metadata key")
            v = str(msg.metadata[k])
            try:
                vb, ve = v.encode("ascii"), ASCII
            except UnicodeEncodeError:
                vb, ve = _utf8(v, f"metadata value of {k!r}"), UTF8
            if len(kb) > 0xFFFF:
                raise InputError(f"metadata key too long ({len(kb)} bytes)")
            mh.append(_META_ENTRY.pack(len(kb), ve, len(vb)))
            mb += [kb, vb]
        mhb, mbb = b"".join(mh), b"".join(mb)
        body = _EXT.pack(EXT_HEADER_SIZE, len(mhb), len(mbb), int(msg.message_id) & 0xFFFFFFFF) + content + mhb + mbb
    else:
        raise InputError(f"header_version must be 1 or 2, got {msg.header_version}")
    ts = time.time() if msg.timestamp is None else msg.timestamp
    return _HEADER.pack(msg.header_version, tb, name, pack_timestamp(ts), len(body), crc64(body)) + body


def decode_header(data: bytes, *, max_body_size: int = DEFAULT_MAX_BODY_SIZE) -> Header:
    """Parse the 58-byte header.

    Raises
    ------
    FatalProtocolError
        Wrong length, unknown version, non-printable type, body larger than the cap.
    """
    if len(data) != HEADER_SIZE:
        raise FatalProtocolError(f"an OpenIGTLink header is 58 bytes, got {len(data)}")
    ver, tb, nb, ts, size, crc = _HEADER.unpack(data)
    if ver not in (1, 2):
        raise FatalProtocolError(f"unsupported header version {ver} (expected 1 or 2)")
    t = tb.rstrip(b"\0")
    if not t or not all(32 < c < 127 for c in t) or b"\0" in t:
        raise FatalProtocolError(f"message type field is not printable ASCII: {tb!r}")
    if size > max_body_size:
        raise FatalProtocolError(f"declared body size {size} exceeds the limit of {max_body_size} bytes")
    return Header(ver, t.decode("ascii"), _cstr(nb), unpack_timestamp(ts), size, crc)


def decode(header: Header, body: bytes, *, check_crc: bool = True) -> Message:
    """Decode a body given its header.

    Raises
    ------
    ProtocolError
        Bad CRC, inconsistent extended header or metadata, malformed content.
    """
    if len(body) != header.body_size:
        raise ProtocolError(f"body is {len(body)} bytes, header says {header.body_size}")
    if check_crc:
        crc = crc64(body)
        if crc != header.crc:
            raise ProtocolError(f"CRC mismatch on {header.type} '{header.device_name}': "
                                f"header {header.crc:#018x}, body {crc:#018x}")
    common = {"device_name": header.device_name, "timestamp": header.timestamp, "header_version": header.version}
    content = body
    if header.version == 2:
        if len(body) < EXT_HEADER_SIZE:
            raise ProtocolError(f"header version 2 body must hold a 12-byte extended header, got {len(body)} bytes")
        ext, mhs, ms, mid = _EXT.unpack_from(body)
        end = len(body) - mhs - ms
        if ext < EXT_HEADER_SIZE or end < ext:
            raise ProtocolError(f"inconsistent extended header: size {ext}, metadata {mhs}+{ms}, body {len(body)}")
        content = body[ext:end]
        common["message_id"] = mid
        common["metadata"] = _decode_metadata(body[end : end + mhs], body[end + mhs :]) if mhs else {}
    wtype = header.type
    try:
        if wtype in _CLASSES:
            return _CLASSES[wtype].unpack_content(content, **common)
        if wtype[:4] in QUERY_PREFIXES:
            return QueryMessage.unpack_query(wtype, content, **common)
    except struct.error as e:  # pragma: no cover - sizes are checked before unpacking
        raise ProtocolError(f"malformed {wtype} content: {e}") from None
    return RawMessage(raw_type=wtype, content=bytes(content), **common)


def _decode_metadata(mh: bytes, mb: bytes) -> dict:
    if len(mh) < 2:
        raise ProtocolError(f"metadata header must be at least 2 bytes, got {len(mh)}")
    (count,) = struct.unpack_from(">H", mh)
    if len(mh) != 2 + 8 * count:
        raise ProtocolError(f"metadata header of {len(mh)} bytes does not hold {count} entries")
    out, off = {}, 0
    for i in range(count):
        ks, enc, vs = _META_ENTRY.unpack_from(mh, 2 + 8 * i)
        if off + ks + vs > len(mb):
            raise ProtocolError("metadata entries run past the end of the metadata body")
        k = mb[off : off + ks].decode("utf-8", errors="replace")
        try:
            v = mb[off + ks : off + ks + vs].decode({ASCII: "ascii", UTF8: "utf-8"}.get(enc, "latin-1"))
        except UnicodeDecodeError:
            raise ProtocolError(f"metadata value of {k!r} is not valid in encoding {enc}") from None
        out[k] = v
        off += ks + vs
    if off != len(mb):
        raise ProtocolError(f"metadata body has {len(mb) - off} unexplained bytes")
    return out


def decode_message(data: bytes, *, check_crc: bool = True, max_body_size: int = DEFAULT_MAX_BODY_SIZE) -> Message:
    """Decode exactly one complete message (header + body)."""
    h = decode_header(bytes(data[:HEADER_SIZE]), max_body_size=max_body_size)
    if len(data) != HEADER_SIZE + h.body_size:
        raise ProtocolError(f"message is {len(data)} bytes, header says {HEADER_SIZE + h.body_size}")
    return decode(h, bytes(data[HEADER_SIZE:]), check_crc=check_crc)


class MessageReader:
    """Incremental (sans-I/O) parser: feed bytes as they arrive, get messages out.

    :meth:`feed` returns decoded messages and, in place of each skipped message, the
    :class:`ProtocolError` that explains it. It raises :class:`FatalProtocolError` when the
    stream cannot be trusted any more; the reader then refuses further input. The buffer
    never holds more than one header plus ``max_body_size`` plus the last chunk fed.
    """

    def __init__(self, *, max_body_size: int = DEFAULT_MAX_BODY_SIZE, check_crc: bool = True):
        self.max_body_size = max_body_size
        self.check_crc = check_crc
        self._buf = bytearray()
        self._header: Header | None = None
        self.failed: FatalProtocolError | None = None

    def feed(self, data: bytes) -> list:
        if self.failed:
            raise self.failed
        self._buf += data
        out = []
        while True:
            if self._header is None:
                if len(self._buf) < HEADER_SIZE:
                    return out
                try:
                    self._header = decode_header(bytes(self._buf[:HEADER_SIZE]), max_body_size=self.max_body_size)
                except FatalProtocolError as e:
                    self.failed = e
                    self._buf.clear()
                    raise
                del self._buf[:HEADER_SIZE]
            h = self._header
            if len(self._buf) < h.body_size:
                return out
            body = bytes(self._buf[: h.body_size])
            del self._buf[: h.body_size]
            self._header = None
            try:
                out.append(decode(h, body, check_crc=self.check_crc))
            except ProtocolError as e:
                out.append(e)


# --------------------------------------------------------------------------- asyncio transport


class Connection:
    """One OpenIGTLink connection over asyncio streams.

    :meth:`recv` returns the next decodable message: bodies with a bad CRC or a malformed
    content are skipped (logged, counted in :attr:`skipped`); a fatal header closes the
    connection and raises :class:`FatalProtocolError`; end of stream raises
    :class:`ConnectionClosed`. :meth:`send` writes one message and drains.
    """

    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter, *,
                 max_body_size: int = DEFAULT_MAX_BODY_SIZE, check_crc: bool = True,
                 message_timeout_s: float | None = None):
        self.reader, self.writer = reader, writer
        self.max_body_size, self.check_crc = max_body_size, check_crc
        self.message_timeout_s = message_timeout_s
        self.skipped = 0
        self._closed = False
        sock = writer.get_extra_info("socket")
        if sock is not None:
            try:
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            except OSError:  # pragma: no cover - not a TCP socket
                pass
        self.peer = writer.get_extra_info("peername")

    @classmethod
    async def open(cls, host: str, port: int, *, timeout: float = 5.0, **kw) -> "Connection":
        """Connect to ``host:port``."""
        try:
            reader, writer = await asyncio.wait_for(asyncio.open_connection(host, port), timeout)
        except (OSError, asyncio.TimeoutError) as e:
            raise ConnectionClosed(f"cannot connect to {host}:{port}: {e or 'timed out'}") from None
        return cls(reader, writer, **kw)

    @property
    def closed(self) -> bool:
        return self._closed or self.writer.is_closing()

    async def _read_within(self, n: int, what: str) -> bytes:
        """``n`` bytes of a message already begun: within ``message_timeout_s`` or the link is dropped."""
        buffered = getattr(self.reader, "_buffer", None)  # fast path: already here, no timer needed
        if self.message_timeout_s is None or (buffered is not None and len(buffered) >= n):
            return await self.reader.readexactly(n)
        try:
            return await asyncio.wait_for(self.reader.readexactly(n), self.message_timeout_s)
        except asyncio.TimeoutError:
            self.abort()
            raise ReadTimeout(f"{self.peer} sent part of {what} and then nothing for "
                              f"{self.message_timeout_s:.1f} s; connection dropped") from None

    async def recv(self, *, idle_timeout_s: float | None = None) -> Message:
        """The next decodable message.

        ``idle_timeout_s``: raise :class:`asyncio.TimeoutError` (the connection stays open)
        when no message starts within it. Once a message has begun, the rest of it must
        arrive within ``message_timeout_s`` (if set) or :class:`ReadTimeout` is raised and
        the connection dropped: a peer holding half a message cannot stall the reader.
        """
        while True:
            if self._closed:
                raise ConnectionClosed("connection closed")
            try:
                first = (await self.reader.readexactly(1) if idle_timeout_s is None
                         else await asyncio.wait_for(self.reader.readexactly(1), idle_timeout_s))
                hb = first + await self._read_within(HEADER_SIZE - 1, "a header")
            except (asyncio.IncompleteReadError, ConnectionError) as e:
                await self.close()
                raise ConnectionClosed(f"connection closed by peer {self.peer}") from e
            try:
                h = decode_header(hb, max_body_size=self.max_body_size)
            except FatalProtocolError as e:
                log.warning("closing connection to %s: %s", self.peer, e)
                await self.close()
                raise
            try:
                body = await self._read_within(h.body_size, f"a {h.type} body") if h.body_size else b""
            except (asyncio.IncompleteReadError, ConnectionError) as e:
                await self.close()
                raise ConnectionClosed(f"connection closed by peer {self.peer} inside a message") from e
            try:
                return decode(h, body, check_crc=self.check_crc)
            except ProtocolError as e:
                self.skipped += 1
                log.warning("skipping a message from %s: %s", self.peer, e)

    def send_nowait(self, msg: Message) -> None:
        """Queue one message for sending (no drain)."""
        if self.closed:
            raise ConnectionClosed("connection closed")
        self.writer.write(encode(msg))

    async def send(self, msg: Message) -> None:
        """Send one message and wait until the transport buffer drains."""
        self.send_nowait(msg)
        try:
            await self.writer.drain()
        except ConnectionError as e:
            await self.close()
            raise ConnectionClosed(f"connection to {self.peer} lost: {e}") from e

    async def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self.writer.close()
            await self.writer.wait_closed()
        except (ConnectionError, OSError):
            pass

    def abort(self) -> None:
        """Drop the connection at once (no FIN handshake wait)."""
        self._closed = True
        transport = self.writer.transport
        if transport is not None:
            transport.abort()
