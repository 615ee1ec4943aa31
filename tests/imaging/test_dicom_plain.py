"""The fast plain-file reader (ctbot.imaging.dicom_plain) gives exactly what pydicom gives.

Every test compares the two paths of :func:`ctbot.imaging.dicom.read_slices` on the same
bytes: the fast one (``parse_plain``) and the general one (pydicom), on every pydicom test
file, on files written here in both little-endian transfer syntaxes, with Bits Stored
< 16, with nested sequences of undefined length, and on truncated copies.
"""

from __future__ import annotations

import glob
import os
import shutil

import numpy as np
import pydicom
import pydicom.uid as puid
import pytest
from pydicom.dataset import Dataset
from pydicom.sequence import Sequence

from ctbot.errors import CtbotError
from ctbot.imaging import dicom as D
from ctbot.imaging.dicom_plain import PlainHeader, parse_plain

from .test_dicom import TEST_FILES, ct_dataset, save

ALL_TEST_FILES = sorted(glob.glob(os.path.join(TEST_FILES, "*.dcm")))


def general(data: bytes, name="x.dcm"):
    """read_slices through pydicom only."""
    ds = D._dataset_from_bytes(data, name)
    return D._build_slices(ds, name, require_hu=False, allow_lossy=True)


def fast(data: bytes, name="x.dcm"):
    hdr = parse_plain(data)
    if hdr is None:
        return None
    return D._build_slices(hdr, name, require_hu=False, allow_lossy=True)


def assert_same(a, b):
    assert len(a) == len(b)
    for s, t in zip(a, b):
        assert s.pixels.dtype == t.pixels.dtype == np.float32
        np.testing.assert_array_equal(s.pixels, t.pixels)
        assert s.pixel_spacing == t.pixel_spacing
        assert (s.slice_thickness == t.slice_thickness
                or (np.isnan(s.slice_thickness) and np.isnan(t.slice_thickness)))
        np.testing.assert_array_equal(s.patient_T_slice, t.patient_T_slice)
        for k in ("modality", "is_hu", "series_uid", "instance_uid", "study_uid", "frame_index", "source"):
            assert getattr(s, k) == getattr(t, k), k


def outcome(fn, data):
    try:
        return fn(data)
    except CtbotError as e:
        return e


@pytest.mark.parametrize("path", ALL_TEST_FILES, ids=os.path.basename)
def test_every_pydicom_test_file_reads_the_same(path):
    data = open(path, "rb").read()
    f = outcome(fast, data)
    if f is None:
        return  # not plain: left to pydicom, nothing to compare
    g = outcome(general, data)
    if isinstance(f, CtbotError) or isinstance(g, CtbotError):
        # both refuse, for the same reason
        assert type(f) is type(g) and str(f) == str(g)
    else:
        assert_same(f, g)


def test_the_fast_path_is_taken_for_real_plain_files():
    """Some of pydicom's scanner files are plain: the fast path must read them, not defer."""
    plain = [os.path.basename(p) for p in ALL_TEST_FILES if parse_plain(open(p, "rb").read()) is not None]
    assert {"CT_small.dcm", "MR_small.dcm", "MR_small_implicit.dcm"} <= set(plain)
    assert "MR_small_bigendian.dcm" not in plain and "MR_small_jp2klossless.dcm" not in plain
    assert "emri_small.dcm" not in plain  # multi-frame


def with_sequences(ds: Dataset) -> Dataset:
    """Add nested sequences of undefined length (items of undefined length), as scanners do."""
    inner = Dataset()
    inner.CodeValue = "113691"
    inner.CodingSchemeDesignator = "DCM"
    ref = Dataset()
    ref.ReferencedSOPClassUID = puid.CTImageStorage
    ref.ReferencedSOPInstanceUID = puid.generate_uid()
    ref.PurposeOfReferenceCodeSequence = Sequence([inner])
    ds.ReferencedImageSequence = Sequence([ref, Dataset()])
    for elem in (ds["ReferencedImageSequence"], ref["PurposeOfReferenceCodeSequence"]):
        elem.is_undefined_length = True
    for item in (ref, inner):
        item.is_undefined_length_sequence_item = True
    ds.add_new(0x00091010, "LO", "PRIVATE")  # a private element before the image group
    return ds


@pytest.mark.parametrize("ts", [puid.ExplicitVRLittleEndian, puid.ImplicitVRLittleEndian])
@pytest.mark.parametrize("bits_stored,signed", [(16, True), (12, False), (12, True)])
def test_written_files_read_the_same_both_ways(tmp_path, ts, bits_stored, signed):
    rng = np.random.default_rng(bits_stored + signed)
    lo, hi = (-(1 << (bits_stored - 1)), 1 << (bits_stored - 1)) if signed else (0, 1 << bits_stored)
    stored = rng.integers(lo, hi, size=(7, 9))
    ds = with_sequences(ct_dataset(stored, spacing=(0.625, 0.5), ipp=(-12.5, 3.25, 101.0),
                                   iop=(0.8, 0.6, 0, -0.6, 0.8, 0), slope=0.5, intercept=-1000,
                                   bits_stored=bits_stored, signed=signed, ts=ts))
    raw = stored.astype(np.int16 if signed else np.uint16)
    if bits_stored < 16:  # junk in the unused high bits: both paths must clear / sign-extend
        raw = (raw.astype(np.uint16) & 0x0FFF) | (rng.integers(0, 16, size=raw.shape) << 12).astype(np.uint16)
    ds.PixelData = raw.tobytes()
    path = tmp_path / "f.dcm"
    ds.save_as(path, enforce_file_format=True, implicit_vr=ts == puid.ImplicitVRLittleEndian)
    data = path.read_bytes()
    hdr = parse_plain(data)
    assert isinstance(hdr, PlainHeader), "the fast path deferred a plain file"
    assert hdr["PixelSpacing"] == [0.625, 0.5] and hdr["Rows"] == 7
    assert_same(fast(data), general(data))
    np.testing.assert_array_equal(fast(data)[0].pixels, (stored * 0.5 - 1000).astype(np.float32))
    # and the public reader takes it
    assert_same(D.read_slices(path), general(data, os.fspath(path)))


def test_simulated_scanner_file_reads_the_same(tmp_path):
    from ctbot.fiducial import builtin_design
    from ctbot.imaging.dicom_write import write_dicom
    from ctbot.imaging.simulate import simulate_slice

    ct, truth = simulate_slice(builtin_design(), seed=3, n_blobs=2)
    data = write_dicom(ct, tmp_path / "s.dcm", truth=truth, sidecar=False).read_bytes()
    assert parse_plain(data) is not None
    assert_same(fast(data), general(data))


def test_truncated_or_damaged_copies_never_read_differently(tmp_path):
    """Cut anywhere (or with a length field damaged): the fast path defers or agrees."""
    ds = with_sequences(ct_dataset(np.arange(30).reshape(5, 6), bits_stored=12, signed=False))
    data = open(save(ds, tmp_path / "f.dcm"), "rb").read()
    ref = general(data)
    rng = np.random.default_rng(0)
    cuts = sorted(set(rng.integers(130, len(data), 120).tolist()) | {132, len(data) - 1})
    for cut in cuts:
        f = outcome(fast, data[:cut])
        assert f is None or isinstance(f, list) and (assert_same(f, ref) or True), cut
    for pos in rng.integers(140, len(data) - 60, 150).tolist():
        bad = bytearray(data)
        bad[pos] ^= 0xFF
        f = outcome(fast, bytes(bad))
        if f is None or isinstance(f, CtbotError):
            continue
        g = outcome(general, bytes(bad))
        if isinstance(g, CtbotError):
            pytest.fail(f"byte {pos}: fast path read a file pydicom refuses ({g})")
        assert_same(f, g)


def test_non_plain_features_are_left_to_pydicom(tmp_path):
    base = ct_dataset(np.zeros((4, 4)))
    cases = {
        "big endian": dict(little_endian=False, implicit_vr=False, ts=puid.ExplicitVRBigEndian),
        "deflated": dict(ts=puid.DeflatedExplicitVRLittleEndian),
    }
    for what, kw in cases.items():
        ds = ct_dataset(np.zeros((4, 4)), ts=kw.pop("ts"))
        ds.PixelData = np.zeros((4, 4), ">i2" if what == "big endian" else "<i2").tobytes()
        path = tmp_path / f"{what}.dcm"
        ds.save_as(path, enforce_file_format=True, **kw)
        assert parse_plain(path.read_bytes()) is None, what
    two = ct_dataset(np.zeros((4, 4)))
    two.NumberOfFrames = 2
    two.PixelData = np.zeros((2, 4, 4), "<i2").tobytes()
    assert parse_plain(open(save(two, tmp_path / "two.dcm"), "rb").read()) is None
    lut = ct_dataset(np.zeros((4, 4)))
    lut.ModalityLUTSequence = Sequence([Dataset()])
    assert parse_plain(open(save(lut, tmp_path / "lut.dcm"), "rb").read()) is None
    assert parse_plain(open(save(base, tmp_path / "ok.dcm"), "rb").read()) is not None
    assert parse_plain(b"") is None and parse_plain(b"\0" * 200) is None


def test_pydicom_reads_what_the_fast_path_refuses_with_its_own_errors(tmp_path):
    ds = ct_dataset(np.zeros((3, 3)), spacing=(0.625, 0.5))
    data = open(save(ds, tmp_path / "ok.dcm"), "rb").read()
    bad = tmp_path / "bad.dcm"
    bad.write_bytes(data.replace(b"0.625\\0.5", b"0.6x5\\0.5"))
    assert parse_plain(bad.read_bytes()) is None
    with pytest.raises(CtbotError, match="PixelSpacing|malformed"):
        D.read_slices(bad)
    pydicom.dcmread(bad)  # the file itself is readable: the error is the value's


@pytest.mark.skipif(shutil.which("dcmconv") is None, reason="dcmtk not installed")
@pytest.mark.parametrize("option", ["+ti", "+te", "+g"])  # implicit LE, explicit LE, explicit LE with group lengths
def test_files_rewritten_by_dcmtk_read_the_same(tmp_path, option):
    """Another writer's encoding (dcmtk's dcmconv: its own element order, padding, group lengths)."""
    import subprocess

    from ctbot.fiducial import builtin_design
    from ctbot.imaging.dicom_write import write_dicom
    from ctbot.imaging.simulate import simulate_slice

    ct, _ = simulate_slice(builtin_design(), seed=5, shape=(128, 128), n_blobs=2)
    src = write_dicom(ct, tmp_path / "src.dcm", sidecar=False)
    out = tmp_path / "dcmtk.dcm"
    subprocess.run(["dcmconv", option, str(src), str(out)], check=True, capture_output=True)
    data = out.read_bytes()
    assert parse_plain(data) is not None, "the fast path deferred a plain file written by dcmtk"
    assert_same(fast(data), general(data))
    assert_same(fast(data), general(src.read_bytes()))  # and the pixels and geometry survived the rewrite
