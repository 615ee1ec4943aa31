"""Tests for ctbot.imaging.dicom against pydicom's real-scanner test files and files
written here with pydicom (oblique geometry, Bits Stored, Enhanced CT multi-frame)."""

from __future__ import annotations

import io
import json
import os

import numpy as np
import pydicom
import pydicom.uid as puid
import pytest
from pydicom.dataset import Dataset, FileMetaDataset
from pydicom.pixels.decoders.base import get_decoder
from pydicom.sequence import Sequence

from ctbot.errors import CtbotError, DicomError, InputError
from ctbot.imaging.dicom import (
    check_hu_or_threshold,
    is_lossy,
    read_dataset,
    read_pixels,
    read_slice,
    read_slices,
)
from ctbot.imaging.slice import CTSlice

TEST_FILES = os.path.join(os.path.dirname(pydicom.data.__file__), "test_files")


def tf(name: str) -> str:
    """Path of a pydicom test file (local only: never download)."""
    p = os.path.join(TEST_FILES, name)
    assert os.path.isfile(p), f"pydicom test file {name} missing"
    return p


def rescaled(ds: Dataset) -> np.ndarray:
    """Oracle: pydicom's stored values with the file's rescale, in float64."""
    arr = ds.pixel_array.astype(np.float64)
    return arr * float(ds.get("RescaleSlope", 1)) + float(ds.get("RescaleIntercept", 0))


def rotation(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def ct_dataset(pixels, *, spacing=(0.5, 0.5), ipp=(0.0, 0.0, 0.0), iop=(1, 0, 0, 0, 1, 0),
               slope=1.0, intercept=-1024.0, bits_stored=16, signed=True,
               ts=puid.ExplicitVRLittleEndian, modality="CT") -> Dataset:
    """A minimal but complete CT Image Storage dataset holding `pixels` (stored values)."""
    pixels = np.asarray(pixels)
    ds = Dataset()
    ds.file_meta = FileMetaDataset()
    ds.file_meta.TransferSyntaxUID = ts
    ds.file_meta.MediaStorageSOPClassUID = puid.CTImageStorage
    ds.SOPClassUID = puid.CTImageStorage
    ds.SOPInstanceUID = puid.generate_uid()
    ds.file_meta.MediaStorageSOPInstanceUID = ds.SOPInstanceUID
    ds.StudyInstanceUID = puid.generate_uid()
    ds.SeriesInstanceUID = puid.generate_uid()
    ds.Modality = modality
    ds.Rows, ds.Columns = pixels.shape
    ds.SamplesPerPixel = 1
    ds.PhotometricInterpretation = "MONOCHROME2"
    ds.BitsAllocated = 16
    ds.BitsStored = bits_stored
    ds.HighBit = bits_stored - 1
    ds.PixelRepresentation = 1 if signed else 0
    ds.PixelSpacing = [f"{v:.10g}" for v in spacing]
    ds.SliceThickness = "1.0"
    ds.ImagePositionPatient = [f"{v:.10g}" for v in ipp]
    ds.ImageOrientationPatient = [f"{v:.12g}" for v in iop]
    ds.RescaleSlope = f"{slope:.10g}"
    ds.RescaleIntercept = f"{intercept:.10g}"
    ds.PixelData = pixels.astype(np.int16 if signed else np.uint16).tobytes()
    return ds


def save(ds: Dataset, path) -> str:
    ds.save_as(path, enforce_file_format=True)
    return os.fspath(path)


# ------------------------------------------------------------------ real scanner files


def test_ct_small_values_geometry_and_uids():
    path = tf("CT_small.dcm")
    ds = pydicom.dcmread(path)
    s = read_slice(path)
    assert isinstance(s, CTSlice)
    assert s.pixels.dtype == np.float32 and s.shape == (ds.Rows, ds.Columns)
    np.testing.assert_array_equal(s.pixels, rescaled(ds))
    assert s.modality == "CT" and s.is_hu
    assert s.pixel_spacing == tuple(float(v) for v in ds.PixelSpacing)
    assert s.slice_thickness == float(ds.SliceThickness)
    np.testing.assert_allclose(s.patient_T_slice[:3, 3], [float(v) for v in ds.ImagePositionPatient])
    np.testing.assert_allclose(s.patient_T_slice[:3, 0], [float(v) for v in ds.ImageOrientationPatient[:3]])
    assert (s.series_uid, s.study_uid, s.instance_uid) == (
        ds.SeriesInstanceUID, ds.StudyInstanceUID, ds.SOPInstanceUID)
    assert s.source == path and s.frame_index == 0


MR_FAMILY = [
    "MR_small.dcm",                   # explicit VR little endian
    "MR_small_implicit.dcm",          # implicit VR little endian
    "MR_small_bigendian.dcm",         # explicit VR big endian
    "MR_small_expb.dcm",              # explicit VR big endian (other writer)
    "MR_small_padded.dcm",            # odd-length padding
    "MR_small_RLE.dcm",               # RLE lossless
    "MR_small_jpeg_ls_lossless.dcm",  # JPEG-LS lossless
    "MR_small_jp2klossless.dcm",      # JPEG 2000 lossless
]


@pytest.mark.parametrize("name", MR_FAMILY)
def test_mr_family_decodes_to_the_same_array(name):
    ref = pydicom.dcmread(tf("MR_small.dcm")).pixel_array  # uncompressed reference
    s = read_slice(tf(name))
    assert s.pixels.dtype == np.float32
    np.testing.assert_array_equal(s.pixels, ref.astype(np.float32))
    assert s.modality == "MR" and not s.is_hu
    assert s.pixel_spacing == (0.3125, 0.3125)


def test_no_meta_file_reads_like_ct_small():
    a, b = read_slice(tf("no_meta.dcm")), read_slice(tf("CT_small.dcm"))
    np.testing.assert_array_equal(a.pixels, b.pixels)
    np.testing.assert_array_equal(a.patient_T_slice, b.patient_T_slice)
    assert a.is_hu and a.instance_uid == b.instance_uid


def test_deflated_file_pixels_and_missing_spacing():
    path = tf("image_dfl.dcm")
    ds = pydicom.dcmread(path)
    assert ds.file_meta.TransferSyntaxUID == puid.DeflatedExplicitVRLittleEndian
    px = read_pixels(path)
    np.testing.assert_array_equal(px[0], ds.pixel_array.astype(np.float32))
    # It is a secondary capture without Pixel Spacing: not a usable slice.
    with pytest.raises(DicomError, match="no Pixel Spacing"):
        read_slices(path)


def test_deflated_ct_written_here_reads_fully(tmp_path):
    rng = np.random.default_rng(1)
    stored = rng.integers(-1000, 3000, size=(7, 11))
    ds = ct_dataset(stored, ts=puid.DeflatedExplicitVRLittleEndian)
    path = save(ds, tmp_path / "dfl.dcm")
    assert pydicom.dcmread(path).file_meta.TransferSyntaxUID == puid.DeflatedExplicitVRLittleEndian
    s = read_slice(path)
    np.testing.assert_array_equal(s.pixels, stored - 1024.0)


def test_j2k_pixel_representation_mismatch_is_sign_corrected():
    # The codestream says unsigned 13-bit, the dataset says signed (PixelRepresentation 1).
    path = tf("J2K_pixelrep_mismatch.dcm")
    ds = pydicom.dcmread(path)
    raw, _ = get_decoder(ds.file_meta.TransferSyntaxUID).as_array(ds, apply_j2k_sign_correction=False)
    raw = raw.astype(np.int64) & 0x1FFF  # 13 bits as stored in the codestream
    expected = np.where(raw >= 1 << 12, raw - (1 << 13), raw)  # two's complement, 13 bits
    s = read_slice(path)
    assert s.is_hu and expected.min() < 0  # the mismatch matters for this file
    np.testing.assert_array_equal(s.pixels, expected * float(ds.RescaleSlope) + float(ds.RescaleIntercept))
    # Tilted gantry: IOP row 2 is not axial.
    np.testing.assert_allclose(s.patient_T_slice[:3, 1], [float(v) for v in ds.ImageOrientationPatient[3:]],
                               atol=1e-4)


def test_lossy_j2k_refused_by_default_and_read_when_allowed():
    path = tf("693_J2KI.dcm")
    with pytest.raises(DicomError, match=r"lossy-compressed .*allow_lossy=True"):
        read_slice(path)
    ds = pydicom.dcmread(path)
    s = read_slice(path, allow_lossy=True)
    assert s.is_hu  # still HU (Rescale Type HU), only degraded
    np.testing.assert_array_equal(s.pixels, rescaled(ds))
    stored = s.pixels - float(ds.RescaleIntercept)
    bits = int(ds.BitsStored)
    assert stored.min() >= -(1 << (bits - 1)) and stored.max() < (1 << (bits - 1))


COMPRESSED = ["MR_small_RLE.dcm", "MR_small_jpeg_ls_lossless.dcm", "MR_small_jp2klossless.dcm",
              "J2K_pixelrep_mismatch.dcm", "693_J2KI.dcm"]


@pytest.mark.parametrize("name", COMPRESSED)
def test_every_installed_decoder_agrees(name):
    ds = pydicom.dcmread(tf(name))
    dec = get_decoder(ds.file_meta.TransferSyntaxUID)
    plugins = list(dec.available_plugins)
    assert plugins, f"no decoder installed for {ds.file_meta.TransferSyntaxUID.name}"
    arrays = [dec.as_array(ds, decoding_plugin=p)[0] for p in plugins]
    ours = read_slice(tf(name), allow_lossy=True).pixels
    for p, a in zip(plugins, arrays):
        np.testing.assert_array_equal(a * float(ds.get("RescaleSlope", 1)) + float(ds.get("RescaleIntercept", 0)),
                                      ours, err_msg=f"plugin {p}")


def test_gpl_decoder_not_installed():
    import importlib.util

    assert importlib.util.find_spec("libjpeg") is None, "pylibjpeg-libjpeg (GPL-3) must not be installed"


def test_dataset_and_file_like_sources_match_path():
    path = tf("CT_small.dcm")
    ref = read_slice(path)
    ds = pydicom.dcmread(path)
    from_ds = read_slice(ds)
    with open(path, "rb") as f:
        from_file = read_slice(f)
    from_bytes = read_slice(io.BytesIO(open(path, "rb").read()))
    for s in (from_ds, from_file, from_bytes):
        np.testing.assert_array_equal(s.pixels, ref.pixels)
        np.testing.assert_array_equal(s.patient_T_slice, ref.patient_T_slice)
    assert from_ds.source == path  # ds.filename
    # The caller's dataset is not modified.
    assert pydicom.dcmread(path) == ds


def test_in_memory_dataset_without_file_meta():
    stored = np.arange(12).reshape(3, 4) * 100
    ds = ct_dataset(stored)
    del ds.file_meta
    s = read_slice(ds)
    np.testing.assert_array_equal(s.pixels, stored - 1024.0)
    assert s.source.startswith("<dataset ")


# ------------------------------------------------------------------ geometry contract


def test_oblique_anisotropic_geometry_follows_conventions(tmp_path):
    R = rotation([0.3, -0.5, 0.8], 0.6)  # a tilted, rotated plane
    iop = np.concatenate([R[:, 0], R[:, 1]])
    ipp = np.array([-120.25, 33.5, 410.75])
    spacing = (0.7, 0.4)  # [row mm, col mm]
    rows, cols = 6, 9  # non-square, so a row/col swap cannot pass
    stored = np.arange(rows * cols).reshape(rows, cols)
    path = save(ct_dataset(stored, spacing=spacing, ipp=ipp, iop=iop), tmp_path / "oblique.dcm")
    s = read_slice(path)
    np.testing.assert_array_equal(s.pixels, stored - 1024.0)  # pixels[r, c] as written
    assert s.pixel_spacing == spacing
    ds = pydicom.dcmread(path)
    IPP = np.array([float(v) for v in ds.ImagePositionPatient])
    IOP = np.array([float(v) for v in ds.ImageOrientationPatient])
    PS = [float(v) for v in ds.PixelSpacing]
    r, c = np.meshgrid(np.arange(rows, dtype=float), np.arange(cols, dtype=float), indexing="ij")
    rc = np.c_[r.ravel(), c.ravel()]
    rc = np.r_[rc, [[2.25, 7.5], [-0.5, 3.75]]]  # sub-pixel and off-grid points too
    expected = IPP + rc[:, 1:2] * PS[1] * IOP[0:3] + rc[:, 0:1] * PS[0] * IOP[3:6]
    np.testing.assert_allclose(s.rc_to_patient(rc), expected, atol=1e-9)
    # z of the slice frame is the plane normal, right-handed.
    np.testing.assert_allclose(s.patient_T_slice[:3, 2], np.cross(IOP[:3], IOP[3:]), atol=1e-9)


# ------------------------------------------------------------------ stored values


def test_bits_stored_unsigned_masks_unused_high_bits(tmp_path):
    rng = np.random.default_rng(7)
    values = rng.integers(0, 1 << 12, size=(5, 8))
    garbage = rng.integers(0, 16, size=values.shape) << 12  # overlay-like junk in bits 12-15
    ds = ct_dataset(values | garbage, bits_stored=12, signed=False, intercept=-1024)
    s = read_slice(save(ds, tmp_path / "u12.dcm"))
    np.testing.assert_array_equal(s.pixels, values - 1024.0)


def test_bits_stored_signed_is_sign_extended(tmp_path):
    rng = np.random.default_rng(8)
    values = rng.integers(-(1 << 11), 1 << 11, size=(5, 8))
    twelve_bit = values & 0x0FFF  # two's complement in 12 bits, high bits zero
    ds = ct_dataset(np.zeros_like(values), bits_stored=12, signed=True, intercept=0)
    ds.PixelData = twelve_bit.astype(np.uint16).tobytes()
    s = read_slice(save(ds, tmp_path / "s12.dcm"))
    np.testing.assert_array_equal(s.pixels, values.astype(np.float32))


def test_rescale_slope_and_intercept(tmp_path):
    stored = np.array([[0, 1, 2], [100, 1000, 4095]])
    s = read_slice(save(ct_dataset(stored, slope=0.5, intercept=-1000, signed=False),
                        tmp_path / "resc.dcm"))
    np.testing.assert_allclose(s.pixels, stored * 0.5 - 1000)


def test_big_endian_written_here(tmp_path):
    stored = np.arange(-6, 6).reshape(3, 4) * 111
    ds = ct_dataset(stored, ts=puid.ExplicitVRBigEndian)
    ds.PixelData = stored.astype(">i2").tobytes()
    path = tmp_path / "be.dcm"
    ds.save_as(path, enforce_file_format=True, little_endian=False, implicit_vr=False)
    np.testing.assert_array_equal(read_slice(path).pixels, stored - 1024.0)


# ------------------------------------------------------------------ HU or not


def test_rescale_type_not_hu(tmp_path):
    ds = ct_dataset(np.zeros((2, 2)))
    ds.RescaleType = "US"
    path = save(ds, tmp_path / "us.dcm")
    assert not read_slice(path).is_hu
    with pytest.raises(DicomError, match="Rescale Type is 'US', not 'HU'"):
        read_slice(path, require_hu=True)


def test_rescale_type_hu_explicit(tmp_path):
    ds = ct_dataset(np.zeros((2, 2)))
    ds.RescaleType = "HU"
    assert read_slice(save(ds, tmp_path / "hu.dcm"), require_hu=True).is_hu


def test_ct_without_rescale_is_not_hu(tmp_path):
    ds = ct_dataset(np.zeros((2, 2)))
    del ds.RescaleSlope, ds.RescaleIntercept
    path = save(ds, tmp_path / "norescale.dcm")
    assert not read_slice(path).is_hu
    with pytest.raises(DicomError, match="no Rescale Intercept"):
        read_slice(path, require_hu=True)


def test_ct_with_a_slope_but_no_intercept_is_not_hu(tmp_path):
    """Issue 14.2: a slope alone does not say where 0 HU is (it used to be taken as intercept 0)."""
    ds = ct_dataset(np.zeros((2, 2)))
    del ds.RescaleIntercept
    path = save(ds, tmp_path / "nointercept.dcm")
    assert not read_slice(path).is_hu
    with pytest.raises(DicomError, match="no Rescale Intercept"):
        read_slice(path, require_hu=True)


@pytest.mark.skipif(__import__("shutil").which("dcmodify") is None, reason="dcmtk (dcmodify) not installed")
def test_an_absurd_slice_position_is_refused_not_registered(tmp_path):
    """Issue 14.2: ImagePositionPatient = 1e300 used to register ok (translation 1e300)."""
    import subprocess
    import sys

    sim = subprocess.run([sys.executable, "-m", "ctbot", "simulate", str(tmp_path / "s.dcm"), "--seed", "2"],
                         capture_output=True, text=True)
    assert sim.returncode == 0, sim.stderr
    r = subprocess.run(["dcmodify", "-nb", "-m", "(0020,0032)=1e300\\0\\0", str(tmp_path / "s.dcm")],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    with pytest.raises(DicomError, match="ImagePositionPatient .* lies more than 100 m"):
        read_slice(tmp_path / "s.dcm")
    reg = subprocess.run([sys.executable, "-m", "ctbot", "register", str(tmp_path / "s.dcm"), "--json"],
                         capture_output=True, text=True)
    out = [json.loads(line) for line in reg.stdout.splitlines() if line.strip()]
    assert reg.returncode != 0 and out and out[0]["status"] == "failed" and "100 m" in out[0]["reason"]


def test_mr_with_require_hu_refused():
    with pytest.raises(DicomError, match=r"is MR, not CT: its values are not Hounsfield units; "
                                         r"give an explicit --threshold"):
        read_slice(tf("MR_small.dcm"), require_hu=True)


def test_check_hu_or_threshold():
    mr = read_slice(tf("MR_small.dcm"))
    ct = read_slice(tf("CT_small.dcm"))
    with pytest.raises(DicomError, match=r"MR_small\.dcm: the image is MR, not CT: .*--threshold"):
        check_hu_or_threshold(mr, None)
    check_hu_or_threshold(mr, 800)  # an explicit threshold makes it usable
    check_hu_or_threshold(ct, None)
    check_hu_or_threshold(ct, 2000.0)
    with pytest.raises(InputError, match="`threshold` must be finite"):
        check_hu_or_threshold(mr, float("nan"))
    with pytest.raises(InputError, match="`threshold` must be a number or None"):
        check_hu_or_threshold(mr, "high")
    with pytest.raises(InputError, match="`slice_` must be a CTSlice"):
        check_hu_or_threshold(np.zeros((2, 2)), None)
    ct_not_hu = CTSlice(np.zeros((2, 2)), modality="CT", is_hu=False, source="x.dcm")
    with pytest.raises(DicomError, match="x.dcm: the image is CT but its values are not Hounsfield"):
        check_hu_or_threshold(ct_not_hu, None)


# ------------------------------------------------------------------ bad input


def test_missing_file_and_directory(tmp_path):
    with pytest.raises(DicomError, match="nope.dcm: no such file"):
        read_slices(tmp_path / "nope.dcm")
    with pytest.raises(DicomError, match="is a directory"):
        read_slices(tmp_path)


@pytest.mark.parametrize("content,match", [
    (np.random.default_rng(3).bytes(4096), "not a DICOM file"),
    (b"patient: anonymous\nslice: 12\n" * 40, "not a DICOM file"),
    (b"", "the file is empty"),
    (b"\0" * 128 + b"DICM", "not a readable DICOM file|no pixel data"),
])
def test_not_dicom(tmp_path, content, match):
    p = tmp_path / "bad.dcm"
    p.write_bytes(content)
    with pytest.raises(DicomError, match=match):
        read_slices(p)


def test_bad_source_type():
    with pytest.raises(InputError, match="`source` must be a path, a binary file or a pydicom Dataset"):
        read_slices(12)
    with pytest.raises(InputError, match="binary mode"):
        read_slices(io.StringIO("DICM"))


def test_truncated_pixel_data():
    with pytest.raises(DicomError, match=r"pixel data is truncated: 8130 bytes, expected 8192"):
        read_slice(tf("MR_truncated.dcm"))


def test_truncated_compressed_pixel_data(tmp_path):
    ds = pydicom.dcmread(tf("MR_small_jp2klossless.dcm"))
    frag = ds.PixelData
    ds.PixelData = frag[: len(frag) // 2]  # cut the JPEG 2000 codestream
    with pytest.raises(DicomError, match="cannot decode the JPEG 2000"):
        read_slice(ds)


def test_no_pixel_data(tmp_path):
    ds = pydicom.dcmread(tf("CT_small.dcm"))
    del ds.PixelData
    with pytest.raises(DicomError, match="no pixel data"):
        read_slice(ds)
    with pytest.raises(DicomError, match="no pixel data"):
        read_slice(save(ds, tmp_path / "nopix.dcm"))
    with pytest.raises(DicomError, match="no pixel data"):
        read_slice(tf("rtplan.dcm"))  # a real non-image object


def test_no_pixel_spacing(tmp_path):
    ds = ct_dataset(np.zeros((3, 3)))
    del ds.PixelSpacing
    with pytest.raises(DicomError, match="no Pixel Spacing: a CT slice must have it"):
        read_slice(ds)
    ds.ImagerPixelSpacing = [0.5, 0.5]
    with pytest.raises(DicomError, match="ImagerPixelSpacing.*not accepted"):
        read_slice(ds)


@pytest.mark.parametrize("spacing", [["0", "0.5"], ["-0.5", "0.5"], ["0.5"]])
def test_bad_pixel_spacing(spacing):
    ds = ct_dataset(np.zeros((3, 3)))
    ds.PixelSpacing = spacing
    with pytest.raises(DicomError, match="PixelSpacing must be"):
        read_slice(ds)


def test_malformed_number_in_file(tmp_path):
    ds = ct_dataset(np.zeros((3, 3)), spacing=(0.625, 0.5))
    path = save(ds, tmp_path / "ok.dcm")
    data = open(path, "rb").read()
    assert data.count(b"0.625\\0.5") == 1
    bad = tmp_path / "bad.dcm"
    bad.write_bytes(data.replace(b"0.625\\0.5", b"0.6x5\\0.5"))  # as a broken writer would
    with pytest.raises(DicomError, match=r"bad.dcm: .*(PixelSpacing|malformed)"):
        read_slice(bad)


def test_no_position_or_bad_orientation():
    ds = ct_dataset(np.zeros((3, 3)))
    del ds.ImagePositionPatient
    with pytest.raises(DicomError, match="no ImagePositionPatient: the slice cannot be placed"):
        read_slice(ds)
    ds = ct_dataset(np.zeros((3, 3)), iop=(1, 0, 0, 1, 0, 0))
    with pytest.raises(DicomError, match="not two orthogonal unit vectors"):
        read_slice(ds)


def test_colour_refused():
    with pytest.raises(DicomError, match=r"colour image \(SamplesPerPixel 3"):
        read_slices(tf("SC_rgb_small_odd.dcm"))
    ds = ct_dataset(np.zeros((3, 3)))
    ds.PhotometricInterpretation = "PALETTE COLOR"
    with pytest.raises(DicomError, match="colour image .*PALETTE COLOR"):
        read_slice(ds)


def test_lossy_flag_and_lossy_syntax_refused():
    ds = ct_dataset(np.zeros((3, 3)))
    ds.LossyImageCompression = "01"
    assert is_lossy(ds)
    with pytest.raises(DicomError, match=r"lossy-compressed \(Lossy Image Compression is '01'\)"):
        read_slice(ds)
    assert read_slice(ds, allow_lossy=True).is_hu
    # A DCT JPEG (NM image from a real system): lossy by transfer syntax.
    with pytest.raises(DicomError, match="lossy-compressed"):
        read_slice(tf("JPEG-lossy.dcm"))
    assert not is_lossy(pydicom.dcmread(tf("MR_small_jp2klossless.dcm")))  # J2K lossless-only syntax


def test_no_permissive_decoder_for_12_bit_jpeg():
    # 12-bit JPEG Extended needs pylibjpeg-libjpeg (GPL-3), deliberately not installed.
    with pytest.raises(DicomError, match=r"cannot decode the JPEG Extended .*GPL-3 and deliberately not used"):
        read_pixels(tf("JPEG-lossy.dcm"))


def test_negative_slope_refused():
    ds = ct_dataset(np.zeros((3, 3)), slope=-1.0)
    with pytest.raises(DicomError, match="Rescale Slope must be a positive"):
        read_slice(ds)


def test_classic_multiframe_without_geometry_refused():
    with pytest.raises(DicomError, match="15 frames but no PerFrameFunctionalGroupsSequence"):
        read_slices(tf("rtdose.dcm"))


def test_errors_are_ctbot_errors():
    assert issubclass(DicomError, CtbotError) and issubclass(DicomError, InputError)


def test_read_dataset_passes_datasets_through():
    ds = pydicom.dcmread(tf("CT_small.dcm"))
    assert read_dataset(ds) is ds


# ------------------------------------------------------------------ Enhanced CT multi-frame


def _item(**kw) -> Dataset:
    d = Dataset()
    for k, v in kw.items():
        setattr(d, k, v)
    return d


def enhanced_ct_header() -> Dataset:
    """An Enhanced CT Image Storage dataset with its meta header and new UIDs, nothing else."""
    ds = Dataset()
    ds.file_meta = FileMetaDataset()
    ds.file_meta.TransferSyntaxUID = puid.ExplicitVRLittleEndian
    ds.file_meta.MediaStorageSOPClassUID = puid.EnhancedCTImageStorage
    ds.SOPClassUID = puid.EnhancedCTImageStorage
    ds.SOPInstanceUID = puid.generate_uid()
    ds.file_meta.MediaStorageSOPInstanceUID = ds.SOPInstanceUID
    ds.StudyInstanceUID, ds.SeriesInstanceUID = puid.generate_uid(), puid.generate_uid()
    return ds


def enhanced_ct(n_frames=3, *, rows=4, cols=5, seed=0):
    """An Enhanced CT Image Storage dataset with shared and per-frame functional groups."""
    rng = np.random.default_rng(seed)
    R = rotation([1.0, 0.2, 0.0], 0.35)  # gantry tilt
    iop = np.concatenate([R[:, 0], R[:, 1]])
    normal = np.cross(R[:, 0], R[:, 1])
    spacing = (0.7, 0.4)
    ipps = [np.array([-50.0, 20.0, 100.0]) + k * 1.25 * normal for k in range(n_frames)]
    intercepts = [-1024.0, -1024.0, -1000.0][:n_frames] + [-1024.0] * max(0, n_frames - 3)
    stored = rng.integers(0, 4096, size=(n_frames, rows, cols))

    ds = enhanced_ct_header()
    ds.Modality = "CT"
    ds.NumberOfFrames = n_frames
    ds.Rows, ds.Columns = rows, cols
    ds.SamplesPerPixel, ds.PhotometricInterpretation = 1, "MONOCHROME2"
    ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 16, 12, 11, 0
    ds.ImageType = ["ORIGINAL", "PRIMARY", "AXIAL", "NONE"]
    shared = _item(
        PixelMeasuresSequence=Sequence([_item(PixelSpacing=[f"{v:g}" for v in spacing], SliceThickness="1.25")]),
        PlaneOrientationSequence=Sequence([_item(ImageOrientationPatient=[f"{v:.12g}" for v in iop])]),
        PixelValueTransformationSequence=Sequence([_item(RescaleSlope="1", RescaleIntercept="-1024",
                                                         RescaleType="HU")]),
    )
    ds.SharedFunctionalGroupsSequence = Sequence([shared])
    per = []
    for k in range(n_frames):
        it = _item(PlanePositionSequence=Sequence([_item(ImagePositionPatient=[f"{v:.10g}" for v in ipps[k]])]),
                   FrameContentSequence=Sequence([_item(InStackPositionNumber=k + 1)]))
        if intercepts[k] != -1024.0:  # a per-frame override of the shared transformation
            it.PixelValueTransformationSequence = Sequence([_item(
                RescaleSlope="1", RescaleIntercept=f"{intercepts[k]:g}", RescaleType="HU")])
        per.append(it)
    ds.PerFrameFunctionalGroupsSequence = Sequence(per)
    ds.PixelData = stored.astype(np.uint16).tobytes()
    truth = dict(iop=iop, ipps=ipps, spacing=spacing, stored=stored, intercepts=intercepts, normal=normal)
    return ds, truth


def test_enhanced_ct_one_slice_per_frame(tmp_path):
    ds, t = enhanced_ct()
    path = save(ds, tmp_path / "enh.dcm")
    slices = read_slices(path)
    assert [s.frame_index for s in slices] == [0, 1, 2]
    for k, s in enumerate(slices):
        assert s.modality == "CT" and s.is_hu
        assert s.pixel_spacing == t["spacing"] and s.slice_thickness == 1.25
        np.testing.assert_array_equal(s.pixels, t["stored"][k] + t["intercepts"][k])
        exp = (t["ipps"][k] + 3 * t["spacing"][1] * t["iop"][:3] + 2 * t["spacing"][0] * t["iop"][3:])
        np.testing.assert_allclose(s.rc_to_patient([[2, 3]])[0], exp, atol=1e-8)
        assert s.instance_uid == ds.SOPInstanceUID and s.series_uid == ds.SeriesInstanceUID
        assert s.pixels.flags.c_contiguous
    # Frames are stacked 1.25 mm apart along the normal.
    d = slices[2].patient_T_slice[:3, 3] - slices[0].patient_T_slice[:3, 3]
    np.testing.assert_allclose(d, 2 * 1.25 * t["normal"], atol=1e-8)
    with pytest.raises(DicomError, match="holds 3 frames, expected exactly one; use read_slices"):
        read_slice(path)


def test_enhanced_ct_per_frame_orientation_overrides_shared():
    ds, t = enhanced_ct()
    iop2 = [0, 1, 0, 0, 0, -1]  # sagittal, for frame 1 only
    ds.PerFrameFunctionalGroupsSequence[1].PlaneOrientationSequence = Sequence(
        [_item(ImageOrientationPatient=iop2)])
    slices = read_slices(ds)
    np.testing.assert_allclose(slices[1].patient_T_slice[:3, :2].T.ravel(), iop2)
    np.testing.assert_allclose(slices[0].patient_T_slice[:3, 0], t["iop"][:3], atol=1e-9)


def test_enhanced_ct_missing_frame_position():
    ds, _ = enhanced_ct()
    del ds.PerFrameFunctionalGroupsSequence[1].PlanePositionSequence
    with pytest.raises(DicomError, match=r"no ImagePositionPatient \(frame 1\)"):
        read_slices(ds)


def test_enhanced_ct_frame_count_mismatch():
    ds, _ = enhanced_ct()
    ds.NumberOfFrames = 4
    with pytest.raises(DicomError, match="PerFrameFunctionalGroupsSequence has 3 items, expected one per frame"):
        read_slices(ds)


def test_jpeg_lossless_process14_ct(tmp_path):
    """JPEG Lossless (common for CT in archives): only GDCM decodes it among our decoders."""
    gdcm = pytest.importorskip("gdcm")
    src, out = tf("CT_small.dcm"), os.fspath(tmp_path / "ct_jpeg_lossless.dcm")
    reader = gdcm.ImageReader()
    reader.SetFileName(src)
    assert reader.Read()
    change = gdcm.ImageChangeTransferSyntax()
    change.SetTransferSyntax(gdcm.TransferSyntax(gdcm.TransferSyntax.JPEGLosslessProcess14_1))
    change.SetInput(reader.GetImage())
    assert change.Change()
    writer = gdcm.ImageWriter()
    writer.SetFileName(out)
    writer.SetFile(reader.GetFile())
    writer.SetImage(change.GetOutput())
    assert writer.Write()
    assert pydicom.dcmread(out).file_meta.TransferSyntaxUID == puid.JPEGLosslessSV1
    s = read_slice(out)  # lossless: accepted without allow_lossy
    np.testing.assert_array_equal(s.pixels, read_slice(src).pixels)
    # GDCM's writer adds Rescale Type 'US' (unspecified), which per the CT Image module
    # means "not HU": the HU rule must follow the file, not the modality alone.
    rtype = pydicom.dcmread(out).get("RescaleType")
    assert s.is_hu == (rtype in (None, "", "HU"))


def test_a_malformed_attribute_is_a_dicom_error_but_ctbots_own_bugs_surface(monkeypatch):
    """Only what pydicom raises on bad input becomes "malformed DICOM attributes"; our bugs keep their traceback."""
    import ctbot.imaging.dicom as dicom_mod
    from pydicom.dataelem import RawDataElement

    ds = ct_dataset(np.zeros((4, 4), np.int16))
    # a Number of Frames that is not an integer string: named, as ctbot checks it
    ds[0x00280008] = RawDataElement(pydicom.tag.Tag(0x00280008), "IS", 2, b"ab", 0, False, True)
    with pytest.raises(DicomError, match="NumberOfFrames must be an integer, got 'ab'"):
        dicom_mod.read_slices(ds)
    # an error raised inside pydicom (a function whose code lives in pydicom's package) is bad input
    ns: dict = {}
    exec(compile("def deep(*a):\n    raise ValueError('bad value deep in pydicom')\n",
                 os.path.join(os.path.dirname(pydicom.__file__), "_ctbot_test_probe.py"), "exec"), ns)
    monkeypatch.setattr(dicom_mod, "patient_T_slice_from_dicom", ns["deep"])
    with pytest.raises(DicomError, match=r"malformed DICOM attributes \(ValueError: bad value deep in pydicom\)"):
        dicom_mod.read_slices(ct_dataset(np.zeros((4, 4), np.int16)))

    def buggy(ipp, iop):  # a bug in ctbot's geometry code, not bad input
        raise ValueError("a bug in our own code")

    monkeypatch.setattr(dicom_mod, "patient_T_slice_from_dicom", buggy)
    with pytest.raises(ValueError, match="a bug in our own code") as info:
        dicom_mod.read_slices(ct_dataset(np.zeros((4, 4), np.int16)))
    assert not isinstance(info.value, DicomError)


def test_header_summary_patient_series_and_position_along_the_normal(tmp_path):
    """What the viewer shows of an instance without its pixels (issue 14.14): the position is
    ImagePositionPatient along the slice normal, also for an oblique slice; absent values are None."""
    import numpy as np
    from pydicom import dcmread

    from ctbot.imaging.dicom import header_summary
    from ctbot.imaging.dicom_write import write_dicom
    from ctbot.imaging.simulate import simulate_slice

    T = np.eye(4)
    c, s = np.cos(0.4), np.sin(0.4)
    T[:3, 0], T[:3, 1] = [1, 0, 0], [0, c, s]  # a gantry tilt of 0.4 rad
    T[:3, 2] = np.cross(T[:3, 0], T[:3, 1])
    T[:3, 3] = [-40.0, -30.0, 12.5]
    ct, _ = simulate_slice(patient_T_slice=T, seed=1, shape=(64, 64))
    p = write_dicom(ct, tmp_path / "a.dcm", patient_name="DOE^John", patient_id="P-1", series_number=4,
                    series_description="tilted", sidecar=False)
    h = header_summary(p)
    assert (h["patient_name"], h["patient_id"], h["series_number"], h["series_description"]) == \
           ("DOE, John", "P-1", 4, "tilted")
    assert h["position_mm"] == pytest.approx(float(T[:3, 3] @ T[:3, 2]), abs=1e-4)
    assert h["series_uid"] == str(dcmread(p).SeriesInstanceUID)
    ds = dcmread(p)
    ds.PatientName, ds.PatientID = "", ""
    del ds.ImagePositionPatient
    ds.save_as(tmp_path / "b.dcm")
    h = header_summary(tmp_path / "b.dcm")
    assert h["patient_name"] is None and h["patient_id"] is None and h["position_mm"] is None
