"""What `ctbot register --json` prints can be used as it is: rigid poses, PSD covariances."""

import json

import numpy as np

from ctbot.fiducial import builtin_design
from ctbot.imaging.simulate import simulate_slice
from ctbot.transforms import as_rigid
from ctbot.registration.api import register_slice


def test_json_pose_and_covariance_survive_a_round_trip():
    design = builtin_design()
    for seed in range(4):
        ct, truth = simulate_slice(design, seed=seed)
        res = register_slice(ct, design)
        assert res.ok, res.reason
        d = json.loads(json.dumps(res.to_dict()))
        T = as_rigid(d["patient_T_fid"], "patient_T_fid")  # raises if rounding broke rigidity
        assert np.array_equal(T, res.patient_T_fid)
        C = np.asarray(d["pose_covariance"])
        assert np.array_equal(C, res.pose_cov_patient)
        assert np.linalg.eigvalsh((C + C.T) / 2).min() >= 0


def test_each_match_says_the_sigma_its_centre_was_fitted_with():
    """Per-spot sigma in (SPOTS.json's ``[col, row]``) comes back per match, and it is the
    one the pose's covariance was computed from: doubling one spot's sigma changes both."""
    from ctbot.registration.api import register_spots

    d = builtin_design()
    fid_T_slice = np.eye(4)
    fid_T_slice[:3, 3] = [-90.0, -80.0, 20.0]
    xy, _, _ = d.intersect_plane(fid_T_slice)
    rc = xy[:, ::-1] / 0.5
    sig = np.column_stack([np.linspace(0.04, 0.09, len(rc)), np.linspace(0.09, 0.04, len(rc))])  # [col, row]
    res = register_spots(rc, (0.5, 0.5), d, sigma_px=sig)
    assert res.ok, res.reason
    got = {m["rod"]: m["sigma_px"] for m in res.to_dict()["matches"]}
    spot_of = {m["rod"]: int(np.argmin(np.hypot(rc[:, 0] - m["row"], rc[:, 1] - m["col"]))) for m in res.matches}
    for rod, s in got.items():
        assert s == [round(float(v), 4) for v in sig[spot_of[rod]]], rod
    sig2 = sig.copy()
    sig2[0] *= 2
    res2 = register_spots(rc, (0.5, 0.5), d, sigma_px=sig2)
    rod0 = next(r for r, i in spot_of.items() if i == 0)
    assert next(m["sigma_px"] for m in res2.matches if m["rod"] == rod0) == [float(v) for v in sig2[0]]
    assert not np.allclose(res2.pose_cov_patient, res.pose_cov_patient)
