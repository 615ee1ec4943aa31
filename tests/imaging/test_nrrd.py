"""Tests for ctbot.imaging.nrrd on the real Z-frame MR volume and on volumes written here."""

from __future__ import annotations

import os

import nrrd
import numpy as np
import pytest

from ctbot.errors import InputError
from ctbot.imaging.nrrd import read_nrrd_slices

ZFRAME = "/work/shared/data/zframe-mr/CoverTemplateMasked.nrrd"
ROD_SLICES = range(5, 12)  # README: slices 5-11 show the 7 rods

needs_zframe = pytest.mark.skipif(not os.path.isfile(ZFRAME), reason="Z-frame test data not present")


@pytest.fixture(scope="module")
def zframe():
    return read_nrrd_slices(ZFRAME)


@needs_zframe
def test_zframe_shape_spacing_and_values(zframe):
    data, header = nrrd.read(ZFRAME)  # independent oracle: pynrrd directly, [i, j, k]
    sizes = header["sizes"]
    assert len(zframe) == sizes[2] == 20
    d = np.asarray(header["space directions"], float)
    for k, s in enumerate(zframe):
        assert s.shape == (sizes[1], sizes[0]) == (256, 256)
        assert s.pixels.dtype == np.float32
        np.testing.assert_array_equal(s.pixels, data[:, :, k].T.astype(np.float32))
        assert s.pixel_spacing == (np.linalg.norm(d[1]), np.linalg.norm(d[0]))
        assert s.modality == "MR" and not s.is_hu
        assert s.frame_index == k and s.source == ZFRAME
    assert zframe[0].pixel_spacing == pytest.approx((0.703, 0.703), abs=5e-4)


@needs_zframe
def test_zframe_geometry_is_a_consistent_stack(zframe):
    T0 = zframe[0].patient_T_slice
    n = T0[:3, 2]
    for k, s in enumerate(zframe):
        T = s.patient_T_slice
        np.testing.assert_allclose(T[:3, :3], T0[:3, :3], atol=1e-12)  # same orientation
        off = T[:3, 3] - T0[:3, 3]
        np.testing.assert_allclose(off, k * 2.4 * n, atol=1e-3 * max(k, 1))  # along the normal
    np.testing.assert_allclose(T0[:3, 3], np.asarray(nrrd.read_header(ZFRAME)["space origin"], float))


@needs_zframe
def test_zframe_rods_are_bright_on_slices_5_to_11(zframe):
    for k, s in enumerate(zframe):
        peak = float(s.pixels.max())
        if k in ROD_SLICES:
            assert 500 <= peak <= 700, (k, peak)
            assert np.count_nonzero(s.pixels > 0.5 * peak) > 7  # several rod spots
        else:
            assert peak < 100, (k, peak)  # masked outside the frame


def write(path, vol, **header):
    h = {"space": "left-posterior-superior"}
    h.update(header)
    nrrd.write(os.fspath(path), vol, h)
    return os.fspath(path)


def oblique_dirs():
    a, b = 0.4, -0.3
    Rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    Rx = np.array([[1, 0, 0], [0, np.cos(b), -np.sin(b)], [0, np.sin(b), np.cos(b)]])
    R = Rz @ Rx
    return np.stack([0.5 * R[:, 0], 0.8 * R[:, 1], 2.5 * R[:, 2]])  # rows: d_i, d_j, d_k


def test_axis_order_and_oblique_geometry(tmp_path):
    rng = np.random.default_rng(4)
    vol = rng.integers(0, 1000, size=(5, 3, 4)).astype(np.int16)  # (i, j, k), all sizes distinct
    dirs = oblique_dirs()
    origin = np.array([12.0, -30.5, 7.25])
    path = write(tmp_path / "v.nrrd", vol, **{"space directions": dirs, "space origin": origin})
    slices = read_nrrd_slices(path)
    assert len(slices) == 4
    i, j = np.meshgrid(np.arange(5), np.arange(3), indexing="ij")
    for k, s in enumerate(slices):
        assert s.shape == (3, 5)  # (rows = j, cols = i)
        assert s.pixel_spacing == pytest.approx((0.8, 0.5))
        # voxel (i, j, k) is pixel (row j, col i), at origin + i d_i + j d_j + k d_k
        np.testing.assert_array_equal(s.pixels[j.ravel(), i.ravel()], vol[i.ravel(), j.ravel(), k])
        rc = np.c_[j.ravel(), i.ravel()].astype(float)
        expected = origin + i.ravel()[:, None] * dirs[0] + j.ravel()[:, None] * dirs[1] + k * dirs[2]
        np.testing.assert_allclose(s.rc_to_patient(rc), expected, atol=1e-9)


def test_ras_is_converted_to_lps(tmp_path):
    vol = np.arange(2 * 3 * 2, dtype=np.uint16).reshape(2, 3, 2)
    dirs = oblique_dirs()
    origin = np.array([12.0, -30.5, 7.25])
    flip = np.array([-1.0, -1.0, 1.0])
    lps = read_nrrd_slices(write(tmp_path / "lps.nrrd", vol, **{"space directions": dirs, "space origin": origin}))
    ras = read_nrrd_slices(write(tmp_path / "ras.nrrd", vol, space="right-anterior-superior",
                                 **{"space directions": dirs * flip, "space origin": origin * flip}))
    for a, b in zip(lps, ras):
        np.testing.assert_allclose(a.patient_T_slice, b.patient_T_slice, atol=1e-12)
        np.testing.assert_array_equal(a.pixels, b.pixels)


def test_modality_is_hu_and_thickness(tmp_path):
    vol = np.zeros((2, 2, 2), np.float32)
    path = write(tmp_path / "ct.nrrd", vol, **{"space directions": np.eye(3), "space origin": [0, 0, 0],
                                               "thicknesses": [np.nan, np.nan, 1.5]})
    s = read_nrrd_slices(path, modality="ct")
    assert s[0].modality == "CT" and s[0].is_hu and s[0].slice_thickness == 1.5
    assert not read_nrrd_slices(path, modality="CT", is_hu=False)[0].is_hu
    mr = read_nrrd_slices(path)
    assert mr[0].modality == "MR" and not mr[0].is_hu
    no_th = write(tmp_path / "nth.nrrd", vol, **{"space directions": np.eye(3), "space origin": [0, 0, 0]})
    assert np.isnan(read_nrrd_slices(no_th)[0].slice_thickness)


def test_missing_origin_defaults_to_zero(tmp_path, caplog):
    path = write(tmp_path / "o.nrrd", np.zeros((2, 2, 2)), **{"space directions": np.eye(3)})
    with caplog.at_level("WARNING"):
        s = read_nrrd_slices(path)
    np.testing.assert_array_equal(s[1].patient_T_slice[:3, 3], [0, 0, 1])
    assert "no 'space origin'" in caplog.text


def test_not_nrrd(tmp_path):
    p = tmp_path / "x.nrrd"
    p.write_text("this is not a volume\n")
    with pytest.raises(InputError, match="not a NRRD file"):
        read_nrrd_slices(p)
    with pytest.raises(InputError, match="no such file"):
        read_nrrd_slices(tmp_path / "missing.nrrd")


def test_corrupt_header(tmp_path):
    p = tmp_path / "h.nrrd"
    p.write_bytes(b"NRRD0004\ntype: float\ndimension: three\n\n")
    with pytest.raises(InputError, match="unreadable NRRD header"):
        read_nrrd_slices(p)


def test_2d_and_4d_refused(tmp_path):
    p2 = tmp_path / "2d.nrrd"
    nrrd.write(os.fspath(p2), np.zeros((4, 4), np.float32))
    with pytest.raises(InputError, match=r"expected a 3-D scalar volume \(dimension 3\), got dimension 2"):
        read_nrrd_slices(p2)
    p4 = tmp_path / "4d.nrrd"
    nrrd.write(os.fspath(p4), np.zeros((3, 4, 4, 2), np.float32))
    with pytest.raises(InputError, match="got dimension 4"):
        read_nrrd_slices(p4)


def test_geometry_required(tmp_path):
    vol = np.zeros((2, 2, 2), np.float32)
    p = tmp_path / "nospace.nrrd"
    nrrd.write(os.fspath(p), vol)
    with pytest.raises(InputError, match="'space' is None; expected 'left-posterior-superior'"):
        read_nrrd_slices(p)
    p = write(tmp_path / "nodirs.nrrd", vol)
    with pytest.raises(InputError, match="no 'space directions'"):
        read_nrrd_slices(p)
    p = tmp_path / "scanner.nrrd"
    nrrd.write(os.fspath(p), vol, {"space": "scanner-xyz", "space directions": np.eye(3)})
    with pytest.raises(InputError, match="'space' is 'scanner-xyz'"):
        read_nrrd_slices(p)


def test_sheared_plane_refused(tmp_path):
    dirs = np.array([[1.0, 0, 0], [0.3, 1.0, 0], [0, 0, 1.0]])  # d_j not orthogonal to d_i
    p = write(tmp_path / "shear.nrrd", np.zeros((2, 2, 2)), **{"space directions": dirs})
    with pytest.raises(InputError, match="not an orthonormal image plane"):
        read_nrrd_slices(p)


def test_bad_modality(tmp_path):
    p = write(tmp_path / "m.nrrd", np.zeros((2, 2, 2)), **{"space directions": np.eye(3)})
    with pytest.raises(InputError, match="`modality` must be a non-empty string"):
        read_nrrd_slices(p, modality="")
