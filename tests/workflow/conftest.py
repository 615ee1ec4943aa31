"""Shared helpers of the workflow tests: simulated scans as real DICOM files, received as the SCP would."""

import contextlib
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


@contextlib.contextmanager
def _registered(tmp_path, seed=3, **nav_kw):
    """A store and a started navigator with one registered case: ``r.store, r.nav, r.sc, r.first, r.cid``."""
    from ctbot.workflow.navigator import Navigator
    from ctbot.workflow.store import CaseStore

    store = CaseStore(tmp_path / "st")
    sc, files = _series(tmp_path, seed, n=1)
    nav = Navigator(store, sc["design"], **nav_kw).start()
    try:
        first = _receive(nav, files[0])
        assert nav.wait_idle(30)
        yield SimpleNamespace(store=store, nav=nav, sc=sc, first=first, cid=first["case_id"])
    finally:
        nav.close()
        store.close()


@pytest.fixture
def wf():
    """``wf.series(tmp_path, seed, n)``, ``wf.receive(nav, path)``, ``wf.plan_points(scene)``,
    ``with wf.registered(tmp_path) as r:`` (a navigator with one registered case)."""
    return SimpleNamespace(series=_series, receive=_receive, plan_points=_plan_points, registered=_registered)
