"""``ctbot design optimize`` and the vectorised bound it optimises."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("cma")

from ctbot.errors import InputError  # noqa: E402
from ctbot.fiducial import builtin_design, load_design  # noqa: E402
from ctbot.registration.refine import crb as refine_crb  # noqa: E402
from ctbot.registration.refine import predicted_tre  # noqa: E402
from ctbot.study import crb  # noqa: E402
from ctbot.study.optimize import layout_figures, optimize_design, start_from  # noqa: E402
from ctbot.transforms import invert  # noqa: E402


@pytest.mark.parametrize("name", ["ctbot-facecube", "zframe"])
def test_the_vectorised_bound_is_the_registrations_own(name):
    d = builtin_design(name)
    c = d.centre()
    lo, size = d.body_box()
    g = crb.Grid(lo[2] + size[2] * np.array([0.3, 0.6]), (0.0, 15.0), (0.0, 135.0), centre=c)
    r = crb.evaluate(d.starts, d.ends, g, sigma=0.03, spots="cut")
    X = c + 80.0 * np.vstack([np.eye(3), -np.eye(3)])
    compared = 0
    for k in range(len(g)):
        S = invert(g.F[k])
        with np.errstate(all="ignore"):
            ref = float(predicted_tre(refine_crb(d, S, 0.03), S, X).max())
        if np.isfinite(ref):  # (a Z-frame rod in the plane of a slice: no bound from either)
            assert r["tre"][k] == pytest.approx(ref, rel=1e-6)
            compared += 1
    assert compared >= 4


def _run_check(path):
    return subprocess.run([sys.executable, "-m", "ctbot", "design", "check", str(path)], capture_output=True,
                          text=True, timeout=300)


def test_polishing_the_default_design_never_makes_it_worse_and_passes_the_check(tmp_path):
    res = optimize_design(6, (30, 30, 40), budget=48, restarts=1, start="ctbot-facecube", n_check=1, name="polished",
                          seed=3)
    out = res.write(tmp_path / "polished.json")
    assert res.check_passed
    assert res.figures["worst"] <= layout_figures(builtin_design("ctbot-facecube"))["worst"] + 1e-9
    d = load_design(out)
    assert d.name == "polished" and len(d.rods) == 6
    assert np.allclose(d.base_T_fid, builtin_design("ctbot-facecube").base_T_fid)  # the mounting of the start
    chk = _run_check(out)
    assert chk.returncode == 0, chk.stdout + chk.stderr
    assert "PASS" in chk.stdout


def test_a_search_from_scratch_writes_a_valid_design_inside_the_block(tmp_path):
    res = optimize_design(5, (26, 28, 36), budget=160, restarts=1, n_check=1, name="five", seed=2)
    out = res.write(tmp_path / "five.json")
    data = json.loads(out.read_text())
    d = load_design(out)  # CONVENTIONS.md's format, validated by the loader
    assert len(d.rods) == 5 and data["body"]["size"] == [26.0, 28.0, 36.0] and "description" in data
    xy = np.vstack([d.starts[:, :2], d.ends[:, :2]])
    assert xy.min() >= 1.5 and np.all(xy <= np.array([26, 28]) - 1.5)  # straight rods inside the block
    assert np.allclose(d.starts[:, 2], 0) and np.allclose(d.ends[:, 2], 36)
    assert np.allclose(xy * 2, np.round(xy * 2))  # a machinable 0.5 mm grid
    assert res.evaluations >= 160
    # the file's verdict is the design check's: the command's own check agrees with it
    assert (_run_check(out).returncode == 0) == res.check["passed"]


def test_bad_input_is_refused_with_a_clear_message(tmp_path):
    with pytest.raises(InputError, match="--rods must be a whole number from 4 to 12"):
        optimize_design(3, (30, 30, 40))
    with pytest.raises(InputError, match="--block must be 3 sizes"):
        optimize_design(6, (30, 30))
    with pytest.raises(InputError, match=r"between 5 and 500, got \[6, 3, 40\]"):
        optimize_design(6, (6, 3, 40), budget=100)
    with pytest.raises(InputError, match="--budget must be at least"):
        optimize_design(6, (30, 30, 40), budget=5)
    with pytest.raises(InputError, match="--start ctbot-cube: its rods must be 6 .* run from z = 0 to z = 30"):
        start_from("ctbot-cube", 6, (30, 30, 30))
    r = subprocess.run([sys.executable, "-m", "ctbot", "design", "optimize", "--rods", "2", "--block", "30", "30", "40",
                        "--out", str(tmp_path / "x.json")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and r.stderr.startswith("ctbot design optimize: error: --rods")
    assert not (tmp_path / "x.json").exists()
