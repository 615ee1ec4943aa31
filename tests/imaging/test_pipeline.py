"""Simulator → DICOM file → reader → detector, against the simulator's ground truth."""

import subprocess

import numpy as np
import pydicom
import pytest

from ctbot.fiducial import builtin_design
from ctbot.imaging.detect import detect_spots
from ctbot.imaging.dicom import read_slice
from ctbot.imaging.dicom_write import read_sidecar, write_dicom
from ctbot.imaging.simulate import simulate_slice


def nearest_errors(found, truth):
    d = np.linalg.norm(truth[:, None] - found[None], axis=-1)
    return d.min(axis=1)


@pytest.mark.parametrize("tilt, spacing", [(0.0, (0.5, 0.5)), (15.0, (0.7, 0.45))])
def test_roundtrip_detects_every_rod(tmp_path, tilt, spacing):
    design = builtin_design()
    ct, truth = simulate_slice(design, seed=11, gantry_tilt_deg=tilt, pixel_spacing=spacing, n_blobs=3, n_needles=1)
    path = write_dicom(ct, tmp_path / "s.dcm", truth=truth)
    slc = read_slice(path)
    assert slc.is_hu and slc.pixel_spacing == pytest.approx(spacing)
    assert np.allclose(slc.patient_T_slice, ct.patient_T_slice, atol=1e-4)
    assert np.allclose(slc.pixels, ct.pixels, atol=0.5)
    spots = detect_spots(slc, design)
    full = [i for i, s in enumerate(truth.spots) if not s.get("partial")]
    err = nearest_errors(spots.rc_img, truth.spots_rc[full])
    # measured: max 0.023 px (axial, 0.5 mm) and 0.065 px (15 deg tilt, 0.7 x 0.45 mm); 1.5x the worst allowed
    assert len(full) >= 5 and np.all(err < 0.10), err
    # true spots in patient coordinates agree with the sidecar's patient_T_fid
    side = read_sidecar(path)
    assert np.allclose(side["patient_T_fid"], truth.patient_T_fid)


def test_accuracy_on_simulated_paper_setting():
    design = builtin_design()
    errs = []
    for seed in range(6):
        ct, truth = simulate_slice(design, seed=100 + seed)
        full = [i for i, s in enumerate(truth.spots) if not s.get("partial")]
        errs.extend(nearest_errors(detect_spots(ct, design).rc_img, truth.spots_rc[full]))
    rms = float(np.sqrt(np.mean(np.square(errs))))
    assert rms <= 0.025, rms  # measured 0.017 px (the README's figure) over these 36 spots; 1.5x allowed


def test_dcmdump_reads_simulated_file(tmp_path):
    import shutil

    if shutil.which("dcmdump") is None:
        pytest.skip("dcmtk not installed")
    ct, truth = simulate_slice(builtin_design(), seed=3, shape=(128, 128))
    path = write_dicom(ct, tmp_path / "s.dcm", truth=truth)
    out = subprocess.run(["dcmdump", str(path)], capture_output=True, text=True)
    assert out.returncode == 0 and "CTImageStorage" in out.stdout
    assert pydicom.dcmread(path).Modality == "CT"
