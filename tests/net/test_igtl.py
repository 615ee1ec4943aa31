import asyncio
import struct

import numpy as np
import pyigtl
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ctbot.errors import InputError
from ctbot.net.igtl import (HEADER_SIZE, ConnectionClosed, Connection, FatalProtocolError, MessageReader,
                            PointElement, PointMessage, PositionMessage, ProtocolError, QueryMessage, RawMessage,
                            StatusMessage, StringMessage, TransformMessage, crc64, decode_header, decode_message,
                            encode, pack_timestamp, unpack_timestamp)

TS = 1700000000.123456  # fixed timestamps: pyigtl would otherwise stamp time.time()


def rigid(seed):
    rng = np.random.default_rng(seed)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = q, rng.uniform(-200, 200, 3)
    return M


def run(coro, timeout=20):
    return asyncio.run(asyncio.wait_for(coro, timeout))


# ------------------------------------------------------------------ byte-for-byte with pyigtl


@pytest.mark.parametrize("seed", range(5))
def test_transform_bytes_equal_pyigtl(seed):
    M = rigid(seed)
    ref = pyigtl.TransformMessage(M, timestamp=TS + seed, device_name=f"TGT_{seed:04d}").pack()
    ours = encode(TransformMessage(device_name=f"TGT_{seed:04d}", timestamp=TS + seed, matrix=M))
    assert ours == ref
    # and pyigtl reads ours back
    h = pyigtl.MessageBase.parse_header(ours[:HEADER_SIZE])
    m = pyigtl.TransformMessage()
    m.unpack(h, ours[HEADER_SIZE:])
    assert np.allclose(m.matrix, M, atol=1e-4) and h["device_name"] == f"TGT_{seed:04d}"


@pytest.mark.parametrize("text", ["START_UP", "", "MOVE_TO_TARGET", "x" * 1000])
def test_string_bytes_equal_pyigtl(text):
    ref = pyigtl.StringMessage(text, timestamp=TS, device_name="CMD_0001").pack()
    assert encode(StringMessage(device_name="CMD_0001", timestamp=TS, text=text)) == ref


def test_point_bytes_equal_pyigtl():
    pos = [[1.5, -2, 3], [40, 50.25, -60]]
    ref = pyigtl.PointMessage(positions=pos, names=["entry", "target"], rgba_colors=[[255, 0, 0, 255], [0, 255, 0, 128]],
                              diameters=[1.0, 2.5], groups="Fiducial", owners="IMAGE_01", timestamp=TS,
                              device_name="PLAN").pack()
    ours = encode(PointMessage(device_name="PLAN", timestamp=TS, points=(
        PointElement("entry", "Fiducial", (255, 0, 0, 255), tuple(pos[0]), 1.0, "IMAGE_01"),
        PointElement("target", "Fiducial", (0, 255, 0, 128), tuple(pos[1]), 2.5, "IMAGE_01"))))
    assert ours == ref


@pytest.mark.parametrize("cls_ours, make_ref", [
    (lambda **k: StringMessage(text="hello", **k), lambda: pyigtl.StringMessage("hello", timestamp=TS, device_name="D")),
    (lambda **k: TransformMessage(matrix=rigid(9), **k), lambda: pyigtl.TransformMessage(rigid(9), timestamp=TS, device_name="D")),
])
def test_header_v2_metadata_bytes_equal_pyigtl(cls_ours, make_ref):
    ref = make_ref()
    ref.header_version = 2
    ref.message_id = 4242
    ref.metadata = {"Patient": "anon", "frame": "LPS", "unit": "mm"}  # sorted keys: the reference library's order
    ours = encode(cls_ours(device_name="D", timestamp=TS, header_version=2, message_id=4242,
                           metadata={"unit": "mm", "frame": "LPS", "Patient": "anon"}))
    assert ours == ref.pack()
    back = decode_message(ours)
    assert back.metadata == {"Patient": "anon", "frame": "LPS", "unit": "mm"} and back.message_id == 4242
    h = pyigtl.MessageBase.parse_header(ours[:HEADER_SIZE])
    m = type(ref)()
    m.unpack(h, ours[HEADER_SIZE:])
    assert m.metadata == back.metadata


def test_timestamps_agree_with_pyigtl_and_reference_fraction():
    for t in [0.0, 1.0, TS, 1234.999999999, 4294967295.5]:
        ts = pack_timestamp(t)
        assert ts >> 32 == int(t)
        assert abs(unpack_timestamp(ts) - t) < 1e-6
        ref = pyigtl.StringMessage("", timestamp=t, device_name="").pack()
        assert ref[34:42] == struct.pack(">Q", ts)
    with pytest.raises(InputError, match=r"timestamp must be finite seconds in \[0, 2\^32\), got -1"):
        pack_timestamp(-1)


# ------------------------------------------------------------------ layouts pyigtl lacks


def test_status_layout():
    m = StatusMessage(device_name="TARGET", timestamp=TS, code=13, subcode=-2, error_name="NOT_READY",
                      status_string="not calibrated")
    data = encode(m)
    body = data[HEADER_SIZE:]
    assert data[2:8] == b"STATUS" and data[8:14] == b"\0" * 6
    assert body == struct.pack(">Hq20s", 13, -2, b"NOT_READY") + b"not calibrated\0"
    assert struct.unpack(">Q", data[42:50])[0] == 30 + 15
    assert struct.unpack(">Q", data[50:58])[0] == crc64(body)
    back = decode_message(data)
    assert (back.code, back.subcode, back.error_name, back.status_string) == (13, -2, "NOT_READY", "not calibrated")
    with pytest.raises(InputError, match="STATUS error_name must be at most 20 bytes, got 21"):
        encode(StatusMessage(error_name="x" * 21))


def test_position_layout_and_short_forms():
    m = PositionMessage(device_name="P", timestamp=TS, position=np.array([1.0, 2, 3]),
                        quaternion=np.array([0.0, 0.0, 0.6, 0.8]))
    data = encode(m)
    assert data[HEADER_SIZE:] == struct.pack(">7f", 1, 2, 3, 0, 0, 0.6, 0.8)
    back = decode_message(data)
    assert np.allclose(back.quaternion, [0, 0, 0.6, 0.8]) and np.allclose(back.position, [1, 2, 3])
    # 24-byte form: w implied
    h = decode_header(data[:HEADER_SIZE])
    from ctbot.net.igtl import decode
    short = struct.pack(">6f", 1, 2, 3, 0, 0.6, 0)
    p24 = decode(type(h)(1, "POSITION", "P", TS, 24, crc64(short)), short)
    assert np.allclose(p24.quaternion, [0, 0.6, 0, 0.8])
    only = struct.pack(">3f", 1, 2, 3)
    p12 = decode(type(h)(1, "POSITION", "P", TS, 12, crc64(only)), only)
    assert np.allclose(p12.quaternion, [0, 0, 0, 1])
    bad = b"\0" * 20
    with pytest.raises(ProtocolError, match="POSITION content must be 12, 24 or 28 bytes, got 20"):
        decode(type(h)(1, "POSITION", "P", TS, 20, crc64(bad)), bad)


def test_transform_queries_use_the_reference_librarys_names_and_both_forms_are_read():
    # igtl::GetTransformMessage (OpenIGTLink C++ library, hence 3D Slicer and PLUS) sends GET_TRANS
    g = encode(QueryMessage(prefix="GET_", data_type="TRANSFORM", device_name="CURRENT_POSITION", timestamp=TS))
    assert g[2:14] == b"GET_TRANS\0\0\0" and len(g) == HEADER_SIZE
    back = decode_message(g)
    assert isinstance(back, QueryMessage) and back.data_type == "TRANSFORM" and back.device_name == "CURRENT_POSITION"
    # the 12-character cut of "GET_TRANSFORM" is a TRANSFORM query too
    cut = bytearray(g)
    cut[2:14] = b"GET_TRANSFOR"
    assert decode_message(bytes(cut)).data_type == "TRANSFORM"
    stt = decode_message(encode(QueryMessage(prefix="STT_", data_type="TRANSFORM", resolution_ms=20)))
    assert stt.type == "STT_TRANS" and stt.data_type == "TRANSFORM" and stt.resolution_ms == 20
    rts = decode_message(encode(QueryMessage(prefix="RTS_", data_type="TRANSFORM", status=1)))
    assert rts.status == 1 and rts.type == "RTS_TRANS"
    assert decode_message(encode(QueryMessage(prefix="GET_", data_type="STATUS"))).type == "GET_STATUS"
    assert decode_message(encode(QueryMessage(prefix="GET_", data_type="IMAGE"))).type == "GET_IMAGE"


def test_empty_transform_means_no_data():
    data = encode(TransformMessage(device_name="CURRENT_POSITION", timestamp=TS))
    assert len(data) == HEADER_SIZE
    assert decode_message(data).matrix is None


def test_encode_validation():
    with pytest.raises(InputError, match=r"device name must be at most 20 bytes, got 21"):
        encode(StringMessage(device_name="y" * 21))
    with pytest.raises(InputError, match="metadata needs header version 2"):
        encode(StringMessage(metadata={"a": "b"}))
    with pytest.raises(InputError, match=r"TRANSFORM matrix must be a finite 4x4, got shape \(3, 3\)"):
        encode(TransformMessage(matrix=np.eye(3)))
    with pytest.raises(InputError, match="header_version must be 1 or 2, got 3"):
        encode(StringMessage(header_version=3))


def test_unencodable_text_is_an_input_error():
    for m in [StringMessage(text="\ud800"), StatusMessage(status_string="\ud800"), StringMessage(device_name="\ud800"),
              StringMessage(header_version=2, metadata={"k": "\ud800"})]:
        with pytest.raises(InputError, match="cannot be encoded"):
            encode(m)


def test_utf8_strings():
    m = decode_message(encode(StringMessage(text="aiguille à 30°", timestamp=TS)))
    assert m.text == "aiguille à 30°"


# ------------------------------------------------------------------ malformed input


def good(text="ok", name="D"):
    return encode(StringMessage(device_name=name, timestamp=TS, text=text))


def test_bad_crc_is_skipped_and_stream_continues():
    a = bytearray(good("first"))
    a[-1] ^= 0x01
    out = MessageReader().feed(bytes(a) + good("second"))
    assert isinstance(out[0], ProtocolError) and "CRC mismatch" in str(out[0])
    assert isinstance(out[1], StringMessage) and out[1].text == "second"


def test_huge_declared_body_is_fatal_without_allocating():
    h = bytearray(good())[:HEADER_SIZE]
    h[42:50] = struct.pack(">Q", 2**63)
    r = MessageReader(max_body_size=4096)
    with pytest.raises(FatalProtocolError, match=r"declared body size 9223372036854775808 exceeds the limit of 4096"):
        r.feed(bytes(h) + b"x" * 100)
    assert len(r._buf) == 0
    with pytest.raises(FatalProtocolError):
        r.feed(good())  # a failed stream stays failed


def test_unknown_version_and_garbage_type_are_fatal():
    d = bytearray(good())
    d[0:2] = b"\x00\x07"
    with pytest.raises(FatalProtocolError, match="unsupported header version 7"):
        decode_message(bytes(d))
    d = bytearray(good())
    d[2:14] = b"\xff" * 12
    with pytest.raises(FatalProtocolError, match="not printable ASCII"):
        decode_message(bytes(d))


def test_unknown_type_is_kept_raw_for_skipping():
    raw = encode(RawMessage(raw_type="IMAGE", device_name="CT", content=b"\1\2\3", timestamp=TS))
    m = decode_message(raw)
    assert isinstance(m, RawMessage) and m.type == "IMAGE" and m.content == b"\1\2\3"


def test_wrong_sizes_are_protocol_errors():
    for typ, content, match in [("TRANSFORM", b"\0" * 47, "TRANSFORM content must be 48 bytes, got 47"),
                                ("STRING", struct.pack(">HH", 3, 10) + b"abc", "declares 10 bytes of text but carries 3"),
                                ("STRING", struct.pack(">HH", 99, 1) + b"a", "STRING encoding 99 not supported"),
                                ("STATUS", b"\0" * 10, "at least 30 bytes, got 10"),
                                ("POINT", b"\0" * 100, "multiple of 136 bytes, got 100"),
                                ("RTS_TRANSFOR", b"", "must carry a 1-byte status")]:
        data = encode(RawMessage(raw_type=typ, content=content, timestamp=TS))
        with pytest.raises(ProtocolError, match=match):
            decode_message(data)


def test_inconsistent_extended_header_is_protocol_error():
    d = bytearray(encode(StringMessage(text="abc", header_version=2, timestamp=TS)))
    body = bytearray(d[HEADER_SIZE:])
    body[2:4] = struct.pack(">H", 500)  # metadata header larger than the body
    d[50:58] = struct.pack(">Q", crc64(bytes(body)))
    with pytest.raises(ProtocolError, match="inconsistent extended header"):
        decode_message(bytes(d[:HEADER_SIZE]) + bytes(body))


# ------------------------------------------------------------------ property / fuzz

names = st.text(st.characters(min_codepoint=33, max_codepoint=126), max_size=20)
finite = st.floats(-1e4, 1e4, allow_nan=False, width=32)
texts = st.text(st.characters(blacklist_categories=("Cs",)), max_size=200)  # encodable text
meta = st.dictionaries(st.text(st.characters(min_codepoint=97, max_codepoint=122), min_size=1, max_size=8),
                       st.text(st.characters(blacklist_categories=("Cs",)), max_size=30), max_size=4)


@st.composite
def messages(draw):
    kind = draw(st.sampled_from(["T", "S", "St", "P", "Pt", "Q"]))
    common = {"device_name": draw(names), "timestamp": draw(st.floats(0, 4e9)),
              "header_version": draw(st.sampled_from([1, 2]))}
    if common["header_version"] == 2:
        common["metadata"] = draw(meta)
        common["message_id"] = draw(st.integers(0, 2**32 - 1))
    if kind == "T":
        return TransformMessage(matrix=np.r_[np.array(draw(st.lists(finite, min_size=12, max_size=12))).reshape(3, 4),
                                             [[0, 0, 0, 1]]], **common)
    if kind == "S":
        return StringMessage(text=draw(texts), **common)
    if kind == "St":
        return StatusMessage(code=draw(st.integers(0, 20)), subcode=draw(st.integers(-2**63, 2**63 - 1)),
                             error_name=draw(names), status_string=draw(st.text(st.characters(blacklist_characters="\0",
                                                                                                blacklist_categories=("Cs",)),
                                                                                max_size=100)), **common)
    if kind == "P":
        return PositionMessage(position=np.array(draw(st.lists(finite, min_size=3, max_size=3))),
                               quaternion=np.array(draw(st.lists(finite, min_size=4, max_size=4))), **common)
    if kind == "Pt":
        pts = draw(st.lists(st.builds(PointElement, names, names, st.tuples(*[st.integers(0, 255)] * 4),
                                      st.tuples(finite, finite, finite), finite, names), max_size=4))
        return PointMessage(points=tuple(pts), **common)
    return QueryMessage(prefix=draw(st.sampled_from(["GET_", "STP_"])),
                        data_type=draw(st.sampled_from(["TRANSFORM", "STATUS", "POSITION", "POINT"])), **common)


def same(a, b):
    assert type(a) is type(b) and a.type == b.type and a.device_name == b.device_name
    assert abs(a.timestamp - b.timestamp) < 1e-6 and a.header_version == b.header_version
    if a.header_version == 2:
        assert a.metadata == b.metadata and a.message_id == b.message_id
    if isinstance(a, TransformMessage):
        assert np.allclose(a.matrix, b.matrix, rtol=1e-6, atol=1e-3)
    if isinstance(a, StringMessage):
        assert a.text == b.text
    if isinstance(a, StatusMessage):
        assert (a.code, a.subcode, a.error_name, a.status_string) == (b.code, b.subcode, b.error_name, b.status_string)
    if isinstance(a, PointMessage):
        assert [p.name for p in a.points] == [p.name for p in b.points]
        assert [p.rgba for p in a.points] == [p.rgba for p in b.points]


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(messages(), min_size=1, max_size=5), st.integers(1, 97))
def test_roundtrip_any_chunking(msgs, chunk):
    stream = b"".join(encode(m) for m in msgs)
    r = MessageReader()
    out = []
    for i in range(0, len(stream), chunk):
        out += r.feed(stream[i : i + chunk])
    assert len(out) == len(msgs)
    for a, b in zip(msgs, out):
        same(a, b)


@settings(max_examples=500, deadline=None)
@given(st.binary(max_size=600))
def test_random_bytes_never_crash(data):
    r = MessageReader(max_body_size=1024)
    try:
        out = r.feed(data)
    except FatalProtocolError:
        return
    assert all(isinstance(x, (ProtocolError,)) or hasattr(x, "device_name") for x in out)


@settings(max_examples=500, deadline=None)
@given(st.lists(messages(), min_size=1, max_size=3), st.data())
def test_mutated_streams_never_crash(msgs, data):
    stream = bytearray(b"".join(encode(m) for m in msgs))
    for _ in range(data.draw(st.integers(1, 6))):
        i = data.draw(st.integers(0, len(stream) - 1))
        stream[i] = data.draw(st.integers(0, 255))
    r = MessageReader(max_body_size=1 << 16)
    try:
        out = r.feed(bytes(stream))
    except FatalProtocolError:
        return
    assert len(r._buf) <= len(stream)
    for x in out:
        assert isinstance(x, ProtocolError) or hasattr(x, "device_name")


# ------------------------------------------------------------------ asyncio transport over real sockets


async def serve_bytes(payload: bytes):
    """A TCP server that writes ``payload`` to whoever connects, then waits."""
    async def handle(reader, writer):
        writer.write(payload)
        await writer.drain()
        await asyncio.sleep(0.5)
        writer.close()
    server = await asyncio.start_server(handle, "127.0.0.1", 0)
    return server, server.sockets[0].getsockname()[1]


def test_connection_skips_bad_crc_then_delivers():
    bad = bytearray(good("corrupt"))
    bad[-2] ^= 0xFF

    async def main():
        server, port = await serve_bytes(bytes(bad) + good("fine"))
        async with server:
            c = await Connection.open("127.0.0.1", port)
            m = await c.recv()
            assert m.text == "fine" and c.skipped == 1
            await c.close()
    run(main())


def test_connection_closes_on_oversized_body():
    h = bytearray(good())[:HEADER_SIZE]
    h[42:50] = struct.pack(">Q", 50 * 2**20)

    async def main():
        server, port = await serve_bytes(bytes(h) + b"\0" * 1000)
        async with server:
            c = await Connection.open("127.0.0.1", port, max_body_size=2**20)
            with pytest.raises(FatalProtocolError, match="exceeds the limit"):
                await c.recv()
            assert c.closed
            with pytest.raises(ConnectionClosed):
                await c.recv()
    run(main())


def test_connection_roundtrip_and_eof():
    async def main():
        got = []

        async def handle(reader, writer):
            conn = Connection(reader, writer)
            m = await conn.recv()
            got.append(m)
            await conn.send(TransformMessage(device_name="ACK_1", matrix=m.matrix))
            await conn.close()
        server = await asyncio.start_server(handle, "127.0.0.1", 0)
        async with server:
            c = await Connection.open("127.0.0.1", server.sockets[0].getsockname()[1])
            await c.send(TransformMessage(device_name="CLB_1", matrix=rigid(1)))
            back = await c.recv()
            assert back.device_name == "ACK_1" and np.allclose(back.matrix, rigid(1), atol=1e-4)
            with pytest.raises(ConnectionClosed):
                await c.recv()
        assert got[0].device_name == "CLB_1"
    run(main())
