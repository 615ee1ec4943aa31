"""The server's control-scan measurement (ctbot.workflow.control_scan: planning.needle's needle
detection, flattened for the case record and the GUI) on simulated scans with known truth."""

import numpy as np
import pytest

from ctbot.cli.demo import control_slice_geometry
from ctbot.errors import InputError
from ctbot.imaging.simulate import simulate_slice
from ctbot.workflow.control_scan import measure_needle


def _needle_scene(seed):
    rng = np.random.default_rng(seed)
    tip = np.array([rng.uniform(-20, 20), rng.uniform(-20, 20), rng.uniform(-5, 5)])
    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
    return tip, tip - 60 * d, d


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_in_plane_needle_tip(seed):
    tip, entry, d = _needle_scene(seed)
    ct, truth = simulate_slice(None, np.eye(4), patient_T_slice=control_slice_geometry(tip, d), seed=seed,
                               supersample=3, needle={"tip": tip.tolist(), "entry": entry.tolist()},
                               shape=(320, 320), pixel_spacing=(0.5, 0.5), fiducial_body=False)
    target = tip + 2.0 * np.cross(d, [0, 0, 1.0]) / np.linalg.norm(np.cross(d, [0, 0, 1.0]))  # 2 mm aside
    m = measure_needle(ct, entry_patient=entry, target_patient=target)
    assert m["status"] == "ok" and m["view"] == "in_plane"
    along = float(np.dot(np.asarray(m["tip_patient"]) - tip, d))
    across = np.linalg.norm(np.asarray(m["tip_patient"]) - tip - along * d)
    assert across < 0.1
    assert -0.1 <= along < 0.6  # the saturated-profile bias, documented: outwards, under 1.2 px
    assert abs(m["lateral_error_mm"] - 2.0) < 0.15
    assert abs(m["angle_deg"] - np.degrees(np.arctan2(2.0, 60.0))) < 0.3  # planned line runs 2 mm aside
    # the tip is marked in the slice's own pixel grid (the GUI draws it there)
    np.testing.assert_allclose(ct.rc_to_patient([m["tip_rc"]])[0], m["tip_patient"], atol=1e-6)
    assert m["frame"] == 0 and 0 < m["tip_sigma_mm"] < 1.0


def test_needle_across_the_slice_gives_the_lateral_offset():
    tip = np.array([5.0, 3.0, 20.0])
    entry = np.array([5.0, 3.0, -40.0])  # along patient z: an axial slice cuts it
    ct, _ = simulate_slice(None, np.eye(4), slice_z=0.0, seed=3, supersample=3, shape=(256, 256),
                           needle={"tip": tip.tolist(), "entry": entry.tolist()}, fiducial_body=False)
    planned_entry, planned_target = entry + [1.5, 0, 0], tip + [1.5, 0, 0]
    m = measure_needle(ct, entry_patient=planned_entry, target_patient=planned_target)
    assert m["status"] == "ok" and m["view"] == "across" and "the tip is not in it" in m["reason"]
    assert abs(m["lateral_error_mm"] - 1.5) < 0.15
    assert "tip_patient" not in m and "tip_error_mm" not in m


def test_series_across_the_needle_gives_the_tip(tmp_path):
    """A series of axial slices over the tip: the tip from the last slab that shows it."""
    from ctbot.imaging.dicom_write import write_dicom
    from ctbot.workflow.control_scan import measure_control

    tip = np.array([5.0, 3.0, 4.2])
    entry = np.array([9.0, -1.0, -50.0])
    paths = []
    for k, z in enumerate(np.arange(-6.0, 9.0, 1.5)):
        ct, _ = simulate_slice(None, np.eye(4), slice_z=float(z), seed=10 + k, supersample=3, shape=(192, 192),
                               pixel_spacing=(0.6, 0.6), slice_thickness=1.5,
                               needle={"tip": tip.tolist(), "entry": entry.tolist()}, fiducial_body=False)
        paths.append(ct)
    m = measure_needle(paths, entry_patient=entry, target_patient=tip + [0.0, 0.0, 1.0])  # planned 1 mm deeper
    assert m["status"] == "ok" and m["view"] == "series"
    assert np.linalg.norm(np.asarray(m["tip_patient"]) - tip) < 1.0
    assert abs(m["depth_error_mm"] + 1.0) < 1.0  # the needle stops short of the target: depth < 0
    # the stored-file path the server uses: a slice across the needle, one beyond its tip
    case = {"data": {"plan": {"entry_patient": entry.tolist(), "target_patient": (tip + [0, 0, 1.0]).tolist()}}}
    across = measure_control(write_dicom(paths[4], tmp_path / "z0.dcm", sidecar=False), case)
    assert across["status"] == "ok" and across["view"] == "across" and across["lateral_error_mm"] < 0.5
    empty, _ = simulate_slice(None, np.eye(4), slice_z=0.0, seed=9, shape=(192, 192), pixel_spacing=(0.6, 0.6),
                              n_blobs=0, fiducial_body=False)
    far = {"data": {"plan": {"entry_patient": [-60.0, -60.0, -50.0], "target_patient": [-60.0, -60.0, 5.0]}}}
    none = measure_control(write_dicom(empty, tmp_path / "empty.dcm", sidecar=False), far)  # rods are not a needle
    assert none["status"] == "failed" and "no needle seen" in none["reason"]
    assert measure_control(tmp_path / "z0.dcm", {"data": {}})["reason"].startswith("the case has no plan")


def test_no_needle_is_a_failure_with_a_reason():
    from ctbot.imaging.slice import CTSlice

    s = CTSlice(np.zeros((64, 64), np.float32), (1.0, 1.0), 1.0, np.eye(4), "CT", True)
    m = measure_needle(s, entry_patient=[0, 0, 0], target_patient=[10, 0, 0])
    assert m["status"] == "failed" and "no needle" in m["reason"]


def test_inputs_are_checked():
    from ctbot.imaging.slice import CTSlice

    s = CTSlice(np.zeros((8, 8), np.float32))
    with pytest.raises(InputError, match="`target_patient` must be 3 finite numbers"):
        measure_needle(s, entry_patient=[0, 0, 0], target_patient=[1, 2])
    with pytest.raises(InputError, match="at least 1 mm apart"):
        measure_needle(s, entry_patient=[0, 0, 0], target_patient=[0, 0, 0.5])
