import json

import numpy as np
import pytest

from ctbot.cli import main
from ctbot.errors import InputError
from ctbot.fiducial import builtin_design, design_from_dict
from ctbot.registration.design_check import check_design, sample_slices


def test_builtin_cube_passes():
    rep = check_design(builtin_design("ctbot-cube"), n_heights=5, tilts_deg=(0, 20))
    assert rep.passed, rep.reasons
    assert rep.symmetries == 0 and rep.well_conditioned_quads == 15
    assert rep.margin_mm > 5 * rep.sigma_mm
    tre = [r["crb_tre_mm"] for r in rep.rows]
    assert all(np.isfinite(tre)) and max(tre) < 1.5
    # the bound scales with the stated noise
    rep2 = check_design(builtin_design("ctbot-cube"), sigma_px=0.1, n_heights=5, tilts_deg=(0, 20))
    assert rep2.rows[0]["crb_tre_mm"] == pytest.approx(2 * rep.rows[0]["crb_tre_mm"], rel=1e-6)


def test_zframe_fails_as_symmetric():
    rep = check_design(builtin_design("zframe"), n_heights=3, tilts_deg=(0, 20))
    assert not rep.passed
    assert rep.reasons[0].startswith("symmetric") and "prior" in rep.reasons[0]
    assert rep.margin_mm < 1e-6  # the half-turn's rival fits exactly
    assert rep.coplanar and rep.parallel


def test_parallel_rods_degenerate_and_inaccurate():
    rods = [{"id": str(i), "start": [10.0 * (i % 2), 10.0 * (i // 2), 0], "end": [10.0 * (i % 2), 10.0 * (i // 2), 40]}
            for i in range(4)]
    rep = check_design(design_from_dict({"name": "par", "rods": rods}), n_heights=3, tilts_deg=(0, 10))
    assert not rep.passed
    assert any(r.startswith("degenerate") for r in rep.reasons)
    assert rep.well_conditioned_quads == 0


def test_sample_slices_cut_the_body():
    d = builtin_design("ctbot-cube")  # checks the slice sampler on a design that cuts >= 5 rods at 30 deg
    sl = sample_slices(d, n_heights=3, tilts_deg=(0, 30))
    assert len(sl) == 3 * (1 + 4)
    for h, tilt, az, F in sl:
        n = F[:3, 2]
        assert np.degrees(np.arccos(n[2])) == pytest.approx(tilt, abs=1e-9)
        assert np.allclose(F[:3, :3].T @ F[:3, :3], np.eye(3))
        assert d.intersect_plane(F)[1].sum() >= 5


def test_validation():
    with pytest.raises(InputError, match="`sigma_px` must be a positive number"):
        check_design(builtin_design(), sigma_px=0)
    with pytest.raises(InputError, match="`n_heights` must be at least 1"):
        check_design(builtin_design(), n_heights=0)


def test_cli_design_check(capsys, tmp_path):
    assert main(["design", "check", "ctbot-cube", "--heights", "3", "--tilts", "0", "20"]) == 0
    out = capsys.readouterr().out
    assert "PASS" in out and "ambiguity margin" in out and "Cramér-Rao" in out
    assert main(["design", "check", "zframe", "--heights", "3", "--tilts", "0", "--json"]) == 1
    rep = json.loads(capsys.readouterr().out)
    assert rep["passed"] is False and rep["reasons"][0].startswith("symmetric")
    assert main(["design", "check", str(tmp_path / "none.json")]) == 2
    assert "design file not found" in capsys.readouterr().err
    assert main(["design"]) == 2
