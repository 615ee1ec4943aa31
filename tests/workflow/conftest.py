"""Shared helpers of the workflow tests: simulated scans as real DICOM files, received as the SCP would."""

from types import SimpleNamespace

import numpy as np
import pytest


def _series(tmp_path, seed, n=3, name="s", offset_mm=0.0):
    """A simulated registration series of ``n`` slices (``offset_mm`` moves the slab along its normal)."""
    from ctbot.cli.demo import SCAN, scene
    from ctbot.imaging.dicom_write import write_series
    from ctbot.imaging.simulate import simulate_series

    sc = scene(seed)
    T = np.array(sc["patient_T_slice"], float)
    T[:3, 3] += offset_mm * T[:3, 2]
    vol = simulate_series(sc["design"], sc["patient_T_fid"], n_slices=n, spacing_mm=1.0, seed=seed, supersample=2,
                          patient_T_slice=T, **SCAN)
    return sc, write_series(vol, tmp_path / f"{name}{seed}", sidecar=False)


def _receive(nav, path, **override):
    """Hand one DICOM file to the navigator as the SCP does (``override``: UIDs to replace)."""
    from pydicom import dcmread

    ds = dcmread(path, stop_before_pixels=True)
    kw = dict(sop_uid=ds.SOPInstanceUID, sop_class_uid=ds.SOPClassUID, study_uid=ds.StudyInstanceUID,
              series_uid=ds.SeriesInstanceUID, instance_number=int(ds.InstanceNumber), calling_ae="TEST")
    kw.update(override)
    return nav.receive_instance(path.read_bytes(), **kw)


def _plan_points(sc):
    T = sc["patient_T_fid"] @ np.linalg.inv(sc["design"].base_T_fid)
    return sc["entry"].tolist(), sc["target"].tolist(), T


@pytest.fixture
def wf():
    """``wf.series(tmp_path, seed, n)``, ``wf.receive(nav, path)``, ``wf.plan_points(scene)``."""
    return SimpleNamespace(series=_series, receive=_receive, plan_points=_plan_points)
