"""The real Z-frame MR (shared/data/zframe-mr): slices 5-11 must give one and the same frame pose."""

from pathlib import Path

import numpy as np
import pytest

from ctbot.fiducial import builtin_design
from ctbot.registration import QualityGate, register_slice

# The MR Z-frame guides prostate biopsies with millimetre-scale tolerances and is seen
# through 0.7 mm MR pixels: its 99 % bound at 80 mm is 3-5 mm (RMS 1-2 mm), over the CT defaults of 2 and 1.5.
MR_GATE = QualityGate(max_tre99_mm=6.0, max_tre_mm=2.5)

DATA = Path(__file__).resolve().parents[3] / "shared" / "data" / "zframe-mr" / "CoverTemplateMasked.nrrd"
if not DATA.exists():
    DATA = Path("/work/shared/data/zframe-mr/CoverTemplateMasked.nrrd")


@pytest.fixture(scope="module")
def results():
    if not DATA.exists():
        pytest.skip("Z-frame MR test data not available")
    from ctbot.imaging.nrrd import read_nrrd_slices

    d = builtin_design("zframe")
    slices = read_nrrd_slices(DATA)
    out = {}
    for k in range(5, 12):
        out[k] = (register_slice(slices[k], d, threshold=300, gate=MR_GATE),
                  register_slice(slices[k], d, threshold=300, prior_z="normal", gate=MR_GATE))
    return d, out


def test_symmetric_frame_is_ambiguous_without_prior(results):
    _, out = results
    n_amb = 0
    for k, (plain, _) in out.items():
        assert plain.status != "ok", (k, "a symmetric frame must never be guessed")
        if plain.status == "ambiguous":
            n_amb += 1
            assert len(plain.candidates) == 2
            a, b = plain.candidates
            assert a[:3, 2] @ b[:3, 2] < -0.9  # the half-turn about y flips the z axis
    assert n_amb >= 6


def test_poses_from_slices_5_to_11_agree(results):
    d, out = results
    ok = {k: r for k, (_, r) in out.items() if r.ok}
    assert len(ok) >= 6, {k: r.reason for k, (_, r) in out.items()}
    for r in ok.values():
        assert r.n_rods == 7 and r.rms_mm < 0.5  # the gate's own residual limit
    T = np.array([r.patient_T_fid for r in ok.values()])
    centre = np.append(d.centre(), 1.0)
    c = T @ centre
    spread = np.linalg.norm(c[:, :3] - c[:, :3].mean(axis=0), axis=1)
    assert spread.max() < 0.6  # mm: the same frame seen from slices 2.4 mm apart
    z = T[:, :3, 2]
    ang = np.degrees(np.arccos(np.clip(z @ z.mean(axis=0) / np.linalg.norm(z.mean(axis=0)), -1, 1)))
    assert ang.max() < 1.5
    # each slice's own uncertainty covers the spread
    assert spread.max() < 3 * max(r.predicted_tre_mm for r in ok.values())
