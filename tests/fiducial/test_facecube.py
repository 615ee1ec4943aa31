"""The built-in ``ctbot-facecube`` (benchmarks/design_study.py): the properties it was chosen for.

Every figure here is recomputed from the design file with ctbot's own functions (``crb``,
``predicted_tre``, ``check_design``, ``intersect_plane``), so each test fails if the rods are
changed for worse ones.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from ctbot.cli import main
from ctbot.fiducial import builtin_design, builtin_names
from ctbot.fiducial.analysis import symmetries
from ctbot.imaging.detect import rod_peak_fraction
from ctbot.registration.design_check import check_design, tilted_plane
from ctbot.registration.refine import crb, predicted_tre
from ctbot.transforms import invert

SIGMA_MM = 0.03  # the study's isotropic centroid noise
SLAB_MM = 1.0


def _frames(heights, tilts, azimuths):
    """fid_T_slice of planes through the block's centre line at height h, normal tilted by t towards a."""
    out = []
    for h in heights:
        for t in tilts:
            for a in (azimuths if t else (0.0,)):
                out.append(tilted_plane([15.0, 15.0, h], t, a))
    return out


def _full_rods(design, F):
    """Rods whose whole cylinder crosses a 1 mm slab (the simulator's 'full' spot)."""
    _, inside, lam = design.intersect_plane(F)
    uz = np.abs(design.directions @ F[:3, 2])
    with np.errstate(divide="ignore", invalid="ignore"):
        reach = (SLAB_MM / 2 + design.diameters / 2 * np.sqrt(np.maximum(0.0, 1 - uz**2))) / uz
    return np.flatnonzero(inside & (lam >= reach) & (lam <= design.lengths - reach))


def _worst_tre80(design, frames):
    X = design.centre() + 80.0 * np.vstack([np.eye(3), -np.eye(3)])
    worst = 0.0
    for F in frames:
        S = invert(F)
        C = crb(design, S, SIGMA_MM, rods=_full_rods(design, F))
        worst = max(worst, float(predicted_tre(C, S, X).max()) if np.all(np.isfinite(C)) else math.inf)
    return worst


OBJ = _frames(np.arange(6.0, 34.1, 1.0), (0.0, 5.0, 10.0, 15.0, 20.0), np.arange(0.0, 360.0, 15.0))
GEO = _frames(np.arange(4.0, 36.1, 1.0), (0.0, 5.0, 10.0, 15.0, 20.0), np.arange(0.0, 360.0, 15.0))


@pytest.fixture(scope="module")
def d():
    return builtin_design("ctbot-facecube")


def test_builtin_same_block_and_mounting(d):
    assert "ctbot-facecube" in builtin_names()
    cube = builtin_design("ctbot-cube")
    assert d.ids == list("abcdef")
    assert np.all(d.diameters == 1.0)
    assert np.allclose(d.body_size, [30, 30, 40]) and np.allclose(d.body_origin, 0)
    assert np.allclose(d.base_T_fid, cube.base_T_fid)
    pts = np.vstack([d.starts, d.ends])
    assert np.all(pts[:, :2] >= 1.5) and np.all(pts[:, :2] <= 28.5)  # axes >= 1.5 mm inside the side faces
    assert np.allclose(d.starts[:, 2], 0) and np.allclose(d.ends[:, 2], 40)


def test_design_check_passes_unambiguous(d):
    rep = check_design(d)
    assert rep.passed, rep.reasons
    assert rep.symmetries == 0 and symmetries(d) == []
    assert rep.margin_mm >= 5 * rep.sigma_mm
    assert main(["design", "check", "ctbot-facecube", "--heights", "3", "--tilts", "0", "20"]) == 0


def test_spots_apart_and_off_lines(d):
    dmin = cmin = math.inf
    for F in GEO:
        xy, inside, _ = d.intersect_plane(F)
        p = xy[inside]
        for i, j in itertools.combinations(range(len(p)), 2):
            dmin = min(dmin, float(np.linalg.norm(p[i] - p[j])))
        for i, j, k in itertools.combinations(range(len(p)), 3):
            sides = [np.linalg.norm(p[j] - p[i]), np.linalg.norm(p[k] - p[i]), np.linalg.norm(p[k] - p[j])]
            u, v = p[j] - p[i], p[k] - p[i]
            area2 = abs(u[0] * v[1] - u[1] * v[0])
            cmin = min(cmin, float(area2 / max(sides)))
    assert dmin >= 8.0  # ctbot-cube: 4.4 mm
    assert cmin >= 2.0


def test_rod_angles_and_spot_brightness(d):
    y = d.directions
    pair = min(math.degrees(math.acos(min(1.0, abs(float(y[i] @ y[j]))))) for i, j in itertools.combinations(range(6), 2))
    tilt = [math.degrees(math.acos(abs(float(v[2])))) for v in y]
    assert pair >= 10.0
    assert max(tilt) <= 40.0
    assert min(rod_peak_fraction(1.0, 3.0, t + 20.0, 0.5) for t in tilt) >= 0.3


def test_spots_for_the_gate(d):
    """Five full spots (the gate's minimum) in every slice of the envelope, six up to 10 deg of tilt."""
    n_full = [len(_full_rods(d, F)) for F in OBJ]
    assert min(n_full) >= 5
    axialish = _frames(np.arange(6.0, 34.1, 1.0), (0.0, 5.0, 10.0), np.arange(0.0, 360.0, 15.0))
    assert min(len(_full_rods(d, F)) for F in axialish) == 6


def test_crb_three_times_better_than_ctbot_cube(d):
    new, old = _worst_tre80(d, OBJ), _worst_tre80(builtin_design("ctbot-cube"), OBJ)
    assert old == pytest.approx(1.85, abs=0.05)  # the reference itself (sigma 0.03 mm)
    assert 3 * new <= old, (new, old)
