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
