"""The compiled refinement and planar solver (ctbot/_compiled.py) against their numpy
references: the same optima, the same candidates and flags, and the switch that selects them."""

import os
import subprocess
import sys

import numpy as np
import pytest

from ctbot.errors import RegistrationError
from ctbot.fiducial import builtin_design
from ctbot import _compiled
from ctbot.registration.design_check import tilted_plane
from ctbot.registration.linear import solve_planar_batch
from ctbot.registration.refine import predict_spots, refine_pose, se3_exp_update


@pytest.fixture
def loop():
    """``loop(flag)`` selects the compiled (True) or numpy (False) code for the test; restored after."""
    prev = _compiled.use_compiled(None)
    yield _compiled.use_compiled
    _compiled.use_compiled(prev)


def test_the_compiled_code_is_in_use_where_numba_is_installed(loop):
    """numba is a dependency: the default process compiles (a missing numba fails this test
    rather than silently running 1.3x slower)."""
    loop(None)
    assert _compiled.active()
    loop(False)
    assert not _compiled.active()


def _cases(rng, design, n):
    """Random refinements of ``design``: a pose cutting it, its spots with noise, and a start
    off by up to 3 mm and 6 degrees (some starts push crossings beyond the rods' ends: the
    extent hinge; some are rejected steps)."""
    out = []
    while len(out) < n:
        if design.name == "fcal-2.0":
            T = tilted_plane([45.0, rng.uniform(8, 32), 10.0], rng.uniform(0, 20), rng.uniform(0, 360),
                             normal=[0, 1, 0])
            S = np.linalg.inv(T)
        else:
            S = np.eye(4)
            S[:3, 3] = -design.centre() + [0, 0, rng.uniform(-15, 15)]
            S = se3_exp_update(S, np.r_[rng.normal(0, 0.15, 3), 0, 0, 0])
        xy, _, inside = predict_spots(design, S)
        rods = np.flatnonzero(inside)
        if len(rods) < 4:
            continue
        rods = rng.choice(rods, size=int(rng.integers(4, len(rods) + 1)), replace=False)
        sig = rng.uniform(0.03, 0.3, (len(rods), 2))
        obs = xy[rods] + rng.normal(0, 1, (len(rods), 2)) * sig
        start = se3_exp_update(S, np.r_[rng.normal(0, 0.05, 3), rng.normal(0, 1.5, 3)])
        out.append((obs, sig, rods, start))
    return out


@pytest.mark.parametrize("name", ["ctbot-facecube", "ctbot-cube", "zframe", "fcal-2.0"])
def test_the_compiled_refinement_reaches_the_numpy_refinements_optimum(loop, name):
    d = builtin_design(name)
    rng = np.random.default_rng(11)
    P = np.vstack([d.starts.T, np.ones(len(d.rods))])
    worst_T, worst_cov, n, n_weak = 0.0, 0.0, 0, 0
    for obs, sig, rods, start in _cases(rng, d, 60):
        res = []
        for flag in (False, True):
            loop(flag)
            try:
                res.append(refine_pose(d, obs, sig, rods, start, extent_margin_mm=0.2))
            except RegistrationError as e:
                res.append(str(e))
        a, b = res
        assert type(a) is type(b), (a, b)
        if isinstance(a, str):
            assert a == b
            continue
        assert a.converged == b.converged and a.extents_ok == b.extents_ok and a.dof == b.dof
        assert abs(a.chi2 - b.chi2) <= 1e-7 * max(a.chi2, 1.0)
        # a pose the spots do not determine (4 spots of a Z-frame or an N-wire: JᵀJ's condition
        # number 1e19-1e23) or a refinement stopped by its iteration limit in a flat valley:
        # the same cost, but the point where each stops is arbitrary along the valley
        if not (a.converged and np.isfinite(a.cov).all() and np.linalg.cond(a.cov) < 1e10):
            n_weak += 1
            continue
        n += 1
        worst_T = max(worst_T, float(np.abs((a.slice_T_fid - b.slice_T_fid)[:3] @ P).max()))
        assert np.allclose(a.residuals_mm, b.residuals_mm, atol=1e-8) and np.allclose(a.lam, b.lam, atol=1e-8)
        worst_cov = max(worst_cov, float(np.abs(a.cov - b.cov).max() / np.abs(a.cov).max()))
        assert abs(a.n_iter - b.n_iter) <= 2
    assert n >= 45 and worst_T < 1e-7 and worst_cov < 1e-6, (n, n_weak, worst_T, worst_cov)


def test_the_hinge_and_an_inadmissible_start_behave_the_same(loop):
    """A start that puts a crossing 5 mm beyond its rod's end (the hinge pulls it back), and a
    start with a rod in the slice plane (refused with the same message)."""
    d = builtin_design("ctbot-cube")
    S = np.eye(4)
    S[:3, 3] = -d.centre()
    xy, _, _ = predict_spots(d, S)
    rods = np.arange(6)
    far = S.copy()
    far[2, 3] += d.lengths.min() / 2 + 5.0  # every crossing beyond the rods' far end
    y0 = d.directions[0]  # rod 0 turned into the plane: its direction onto x
    axis = np.cross(y0, [1.0, 0, 0])
    flat = se3_exp_update(S, np.r_[axis / np.linalg.norm(axis) * np.arccos(y0[0]), 0, 0, 0])
    out = {}
    for flag in (False, True):
        loop(flag)
        r = refine_pose(d, xy + 0.01, 0.05, rods, far)
        with pytest.raises(RegistrationError, match="lies in the slice plane") as e:
            refine_pose(d, xy, 0.05, rods, flat)
        out[flag] = (r, str(e.value))
    (a, ea), (b, eb) = out[False], out[True]
    assert ea == eb
    assert np.allclose(a.slice_T_fid, b.slice_T_fid, atol=1e-8) and a.extents_ok == b.extents_ok


def test_the_compiled_planar_solver_gives_the_numpy_candidates(loop):
    """Same candidates (to 2e-6 mm) and the same flags as the vectorised numpy solver, on 4 to 9
    wires of random slices across fCal 2.0, one sample and a batch of five."""
    d = builtin_design("fcal-2.0")
    rng = np.random.default_rng(5)
    batch = []
    for _ in range(200):
        T = tilted_plane([45.0, rng.uniform(8, 32), 10.0], rng.uniform(0, 20), rng.uniform(0, 360), normal=[0, 1, 0])
        xy, inside, _ = d.intersect_plane(T)
        vis = np.flatnonzero(inside)
        sub = rng.choice(vis, size=int(rng.integers(4, len(vis) + 1)), replace=False)
        batch.append((xy[sub] + rng.normal(0, 0.05, (len(sub), 2)), d.starts[sub], d.directions[sub]))
    worst, n_ok = 0.0, 0
    batch.sort(key=lambda g: len(g[0]))  # a batch has one sample size
    for k in range(0, len(batch), 5):
        group = [g for g in batch[k:k + 5] if len(g[0]) == len(batch[k][0])]
        args = [np.stack([g[i] for g in group]) for i in range(3)]
        loop(False)
        Tn, okn = solve_planar_batch(*args, [0, 0, 1])
        loop(True)
        Tc, okc = solve_planar_batch(*args, [0, 0, 1])
        T1, ok1 = solve_planar_batch(*(a[:1] for a in args), [0, 0, 1])
        assert np.array_equal(okn, okc) and np.array_equal(ok1, okc[:4])
        if okn.any():
            n_ok += int(okn.sum())
            worst = max(worst, float(np.abs(Tn[okn] - Tc[okn]).max()), float(np.abs(T1[ok1] - Tc[:4][ok1]).max()))
    assert n_ok > 300 and worst < 2e-6, (n_ok, worst)


def test_ctbot_jit_0_runs_the_numpy_loop_and_registers_the_same():
    """The environment switch, in a fresh process: CTBOT_JIT=0 never imports numba, and an
    N-wire frame registers to the same pose as in this (compiled) process."""
    code = (
        "import sys, json, numpy as np\n"
        "from ctbot.fiducial import builtin_design\n"
        "from ctbot import _compiled\n"
        "from ctbot.registration import register_spots\n"
        "from ctbot.registration.design_check import tilted_plane\n"
        "d = builtin_design('fcal-2.0')\n"
        "T = tilted_plane([45.0, 20.0, 10.0], 8.0, 30.0, normal=[0, 1, 0])\n"
        "xy, inside, _ = d.intersect_plane(T)\n"
        "rc = (xy[inside] / 0.08)[:, ::-1] + np.array([[0.03, -0.02]])\n"
        "from ctbot.registration.result import QualityGate\n"
        "gate = QualityGate(max_rms_px=1000.0, max_tre_mm=5.0, max_tre99_mm=10.0)  # bench_nwire's ultrasound gate\n"
        "r = register_spots(rc, (0.08, 0.08), d, sigma_px=0.8, gate=gate, check_unseen=False)\n"
        "print(json.dumps({'active': _compiled.active(), 'numba': 'numba' in sys.modules, 'status': r.status,\n"
        "                  'T': np.asarray(r.fid_T_slice).tolist()}))\n")
    out = {}
    for value in ("0", "1"):
        env = dict(os.environ, CTBOT_JIT=value)
        p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
        assert p.returncode == 0, p.stderr
        import json

        out[value] = json.loads(p.stdout.strip().splitlines()[-1])
    assert out["0"]["active"] is False and out["0"]["numba"] is False
    assert out["1"]["active"] is True
    assert out["0"]["status"] == out["1"]["status"] == "ok"
    assert np.allclose(out["0"]["T"], out["1"]["T"], atol=1e-7)
