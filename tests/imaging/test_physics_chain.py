"""The physics-based CT chain (``ctbot.imaging.simulate.physics``): a second, independent
image chain (spectrum, analytic projections, Poisson noise, water precorrection, FBP).

Geometry of the phantom tests: an 80 mm field of view (160 x 160 px of 0.5 mm) centred
on patient (0, 0); the 300 x 220 mm water body's axis at patient (0, 100) mm, so its
anterior skin runs along y = -10 mm (row 59.5): air above, water below. Pixel (r, c) lies
at patient (x, y) = (0.5 c - 39.75, 0.5 r - 39.75) mm.

Figures measured when the tests were written (default parameters: 120 kVp, 5 mm Al +
0.1 mm Cu, 1000 views / 360 deg, 0.5 mm bins, I0 = 1e5, "standard" kernel, 1 mm slab):

- water 40..50 mm deep: mean 0.1 HU, noise std 29 HU per 0.5 mm pixel (37 HU at the
  body's centre); air above the body: -1000.1 HU mean (std 16 HU before clipping);
- noise-free, the water precorrection keeps water flat within 0.2 HU between 5 mm and
  50 mm depth; without it the same water reads +65 and +29 HU (cupping);
- a 1 mm steel rod in water: peak clipped at 3071 HU, 14 px (3.5 mm²) above +2000 HU
  against a 0.79 mm² cross-section (blooming), centroid 0.1 px from the axis;
- two such rods 10 mm apart, 30 mm deep: the water between them reads -19 HU (0 HU
  without the rods, -2.5 HU 4 mm aside), the beam-hardening dark streak (-70 HU when
  the pair lies 30 mm from the body's axis; -770 HU for tungsten rods, starved).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import ndimage

from ctbot.errors import InputError
from ctbot.fiducial import builtin_design
from ctbot.imaging.dicom import read_slice
from ctbot.imaging.dicom_write import write_dicom
from ctbot.imaging.simulate import slice_geometry
from ctbot.imaging.simulate.physics import (
    HU_MAX,
    PhysicsParams,
    physics_phantom_slice,
    physics_slice,
    water_precorrection,
)
from ctbot.registration.api import register_slice

pytest.importorskip("spekpy")
pytest.importorskip("xraylib")

SHAPE = (160, 160)
SPACING = (0.5, 0.5)
WATER = dict(body_centre_mm=(0.0, 100.0), bone=False)
ROI_WATER = (slice(140, 160), slice(60, 100))  # y 30..40 mm: 40..50 mm deep
ROI_AIR = (slice(5, 40), slice(20, 140))  # y -37..-20 mm: 10..27 mm above the skin
ROD_XY = (0.1, 20.2)  # patient mm, 30 mm deep in the water


def _rc(x: float, y: float) -> tuple[float, float]:
    return (y + 39.75) / SPACING[0], (x + 39.75) / SPACING[1]


def _upright(x: float, y: float, d: float = 1.0):
    return ((x, y, -20.0), (x, y, 20.0), d)


def _bright_blob(px: np.ndarray, rc, thr: float = 2000.0):
    """The connected region above ``thr`` at ``rc``: (mask, weighted centroid (r, c))."""
    lab, _ = ndimage.label(px > thr)
    r, c = int(round(rc[0])), int(round(rc[1]))
    win = lab[r - 2:r + 3, c - 2:c + 3]
    ids = np.unique(win[win > 0])
    assert ids.size == 1, f"no single bright spot near {rc}"
    mask = lab == ids[0]
    w = np.where(mask, px - thr, 0.0)
    rr, cc = np.indices(px.shape)
    return mask, np.array([(w * rr).sum() / w.sum(), (w * cc).sum() / w.sum()])


# --------------------------------------------------------------------------- HU calibration and noise


def test_water_and_air_read_0_and_minus_1000_hu_with_plausible_noise():
    ct, info = physics_phantom_slice(seed=4, shape=SHAPE, pixel_spacing=SPACING,
                                     params=PhysicsParams(clip=False, quantize=False, **WATER))
    water = ct.pixels[ROI_WATER]
    air = ct.pixels[ROI_AIR]
    print(f"water {water.mean():.2f} +- {water.std():.1f} HU, air {air.mean():.2f} +- {air.std():.1f} HU, "
          f"E_eff {info['e_eff_kev']} keV, mu_ref {info['mu_ref_per_mm']:.5f}/mm")
    assert abs(water.mean()) < 5.0
    assert abs(air.mean() + 1000.0) < 10.0
    assert 5.0 < water.std() < 80.0  # quantum noise of a 1 mm slab at I0 = 1e5 per bin per view
    assert air.std() < water.std()  # fewer photons are lost above the body than through it
    assert 60.0 < info["e_eff_kev"] < 75.0


def test_water_precorrection_flattens_water_and_without_it_water_cups():
    rows_shallow, rows_deep = slice(70, 80), slice(140, 160)  # 5..10 mm and 40..50 mm deep
    cols = slice(40, 120)
    out = {}
    for corr in (True, False):
        ct, _ = physics_phantom_slice(shape=SHAPE, pixel_spacing=SPACING, params=PhysicsParams(
            noise=False, clip=False, quantize=False, water_correction=corr, **WATER))
        out[corr] = (float(ct.pixels[rows_shallow, cols].mean()), float(ct.pixels[rows_deep, cols].mean()))
    print("water (shallow, deep) HU with / without precorrection:", out[True], out[False])
    assert abs(out[True][0]) < 3.0 and abs(out[True][1]) < 3.0
    assert abs(out[True][0] - out[True][1]) < 2.0
    assert out[False][0] - out[False][1] > 15.0  # cupping: deeper water reads lower
    assert out[False][0] > 15.0  # mu_ref is the beam's attenuation behind 200 mm: softer beams read higher


def test_precorrection_is_exact_for_water_of_any_thickness():
    from ctbot.imaging.simulate.physics import _spectral

    prm = PhysicsParams()
    sp = _spectral(prm.kvp, prm.filtration, prm.anode_angle_deg, prm.energy_bin_kev, ("water",))
    correct, mu_ref, _ = water_precorrection(prm)
    L = np.array([10.0, 50.0, 150.0, 300.0, 450.0])
    p_poly = -np.log(np.exp(-np.outer(L, sp.mu["water"])) @ sp.weights)
    assert np.all(p_poly < mu_ref * L * 1.2) and np.all(p_poly / L > 0.9 * mu_ref)  # beam hardening is there
    assert np.allclose(correct(p_poly), mu_ref * L, rtol=5e-4)


# --------------------------------------------------------------------------- metal


def test_steel_rod_saturates_blooms_and_its_centroid_is_on_the_axis():
    ct, _ = physics_phantom_slice(rods=[_upright(*ROD_XY)], seed=2, shape=SHAPE, pixel_spacing=SPACING,
                                  params=PhysicsParams(**WATER))
    px = ct.pixels
    rc = _rc(*ROD_XY)
    mask, centroid = _bright_blob(px, rc)
    area_mm2 = mask.sum() * SPACING[0] * SPACING[1]
    geometric = math.pi * 0.5 ** 2
    err = float(np.hypot(*(centroid - rc)))
    print(f"steel 1 mm rod: peak {px[mask].max():.0f} HU, {mask.sum()} px ({area_mm2:.2f} mm2) above +2000 HU "
          f"vs {geometric:.2f} mm2, centroid off by {err:.3f} px")
    assert px[mask].max() == HU_MAX  # steel is far above the 12-bit range at ~ 67 keV
    assert area_mm2 > 2.0 * geometric  # blooming
    assert area_mm2 < 40.0 * geometric  # ... of a spot, not a streak
    assert err < 0.5


def test_two_steel_rods_make_a_dark_beam_hardening_streak_between_them():
    xa, xb, y = -5.0, 5.0, 20.0
    prm = PhysicsParams(noise=False, clip=False, quantize=False, **WATER)
    with_rods, _ = physics_phantom_slice(rods=[_upright(xa, y), _upright(xb, y)], shape=SHAPE, pixel_spacing=SPACING,
                                         params=prm)
    without, _ = physics_phantom_slice(shape=SHAPE, pixel_spacing=SPACING, params=prm)
    r, _ = _rc(0.0, y)
    c_lo, c_hi = _rc(xa + 2.5, y)[1], _rc(xb - 2.5, y)[1]  # 2.5 mm clear of either rod
    seg = (slice(int(r) - 1, int(r) + 2), slice(int(math.ceil(c_lo)), int(c_hi) + 1))
    between, baseline = float(with_rods.pixels[seg].mean()), float(without.pixels[seg].mean())
    # across the streak, 4 mm off the line joining the rods
    off = float(with_rods.pixels[int(r) + 8:int(r) + 11, seg[1]].mean())
    print(f"between the rods {between:.1f} HU, same region without rods {baseline:.1f} HU, 4 mm aside {off:.1f} HU")
    assert abs(baseline) < 3.0
    assert between < baseline - 10.0
    assert between < off - 10.0  # a streak along the line, not a general darkening


def test_tungsten_rods_are_harsher_than_steel():
    xa, xb, y = -5.0, 5.0, 20.0
    vals = {}
    for mat in ("steel", "tungsten"):
        ct, _ = physics_phantom_slice(rods=[_upright(xa, y), _upright(xb, y)], shape=SHAPE, pixel_spacing=SPACING,
                                      params=PhysicsParams(noise=False, clip=False, quantize=False, rod_material=mat,
                                                           **WATER))
        r, _ = _rc(0.0, y)
        vals[mat] = float(ct.pixels[int(r) - 1:int(r) + 2, 75:85].mean())
    print("between two rods (HU):", vals)
    assert vals["tungsten"] < vals["steel"] - 20.0


# --------------------------------------------------------------------------- the fiducial: truth and registration


def _upright_cube_pose(design, z_mid: float = 20.0) -> np.ndarray:
    """The cube upright (fid z along patient z), its centre at patient (2.3, -1.7), cut at fid z = z_mid."""
    c = design.centre()
    T = np.eye(4)
    T[:3, 3] = np.array([2.3, -1.7, 0.0]) - np.array([c[0], c[1], z_mid])
    return T


def test_truth_spots_lie_on_the_bright_spots_of_an_upright_fiducial():
    design = builtin_design()
    ct, truth = physics_slice(design, _upright_cube_pose(design), seed=3, shape=SHAPE, pixel_spacing=SPACING)
    assert len(truth.spots) == 6
    errs = []
    for s in truth.spots:
        _, centroid = _bright_blob(ct.pixels, (s["row"], s["col"]))
        errs.append(float(np.hypot(centroid[0] - s["row"], centroid[1] - s["col"])))
    print("centroid above +2000 HU vs truth (px):", np.round(errs, 3))
    assert max(errs) < 0.5
    # the block reads as POM (~ +340 HU at the effective energy), the body stays out of it
    assert truth.params["body_centre_patient_mm"] is not None
    corner = ct.pixels[49:54, 56:61]  # 17-19 mm from the block's axis: outside the rods' circle
    print(f"block (POM) near its corner: {np.median(corner):.0f} HU")
    assert 200.0 < float(np.median(corner)) < 500.0


def test_auto_body_never_overlaps_the_block_and_an_explicit_overlap_is_refused():
    from ctbot.imaging.simulate import random_pose

    design = builtin_design()
    prm = PhysicsParams(n_views=64, arc_deg=180.0, noise=False, n_subrays=1, n_planes=1)
    lo, size = design.body_box()
    g = (np.stack(np.meshgrid(*[np.linspace(0, 1, 7)] * 3, indexing="ij"), -1).reshape(-1, 3)) * size + lo
    P = slice_geometry((96, 96), (0.8, 0.8))
    a, b = prm.body_semi_axes_mm
    for seed in range(3):
        T = random_pose(design, seed, patient_T_slice=P, shape=(96, 96), pixel_spacing=(0.8, 0.8))
        _, truth = physics_slice(design, T, shape=(96, 96), pixel_spacing=(0.8, 0.8), params=prm)
        cx, cy = truth.params["body_centre_patient_mm"]
        pts = g @ T[:3, :3].T + T[:3, 3]
        rho = ((pts[:, 0] - cx) / a) ** 2 + ((pts[:, 1] - cy) / b) ** 2
        assert rho.min() > 1.0  # every point of the block outside the body
        assert rho.min() < 1.2  # ... and the block lies on the skin, not far away
    centre = tuple((T[:2, :3] @ design.centre() + T[:2, 3]).tolist())
    with pytest.raises(InputError, match="body_centre_mm"):
        physics_slice(design, T, shape=(96, 96), pixel_spacing=(0.8, 0.8),
                      params=PhysicsParams(body_centre_mm=centre, n_views=64, arc_deg=180.0))


def test_register_slice_runs_on_a_physics_slice_of_the_cube():
    design = builtin_design()
    ct, truth = physics_slice(design, seed=0)  # 320 x 320, 0.5 mm, 1 mm slab
    res = register_slice(ct, design)
    by_rod = {s["rod"]: (s["row"], s["col"]) for s in truth.spots}
    errs = [math.hypot(m["row"] - by_rod[m["rod"]][0], m["col"] - by_rod[m["rod"]][1]) for m in res.matches]
    print(f"register_slice: {res.status} ({res.reason}), {len(res.matches)} matched, "
          f"spot errors (px) {np.round(errs, 3).tolist()}")
    assert res.status in ("ok", "failed", "ambiguous")
    assert all(m["rod"] in by_rod for m in res.matches)
    if res.matches:
        assert max(errs) < 0.5


# --------------------------------------------------------------------------- API: determinism, files, errors

SMALL = dict(shape=(96, 96), pixel_spacing=(0.8, 0.8))


def test_same_seed_same_slice_other_seed_other_noise(tmp_path):
    design = builtin_design()
    prm = PhysicsParams(n_views=200, body=False)
    a, ta = physics_slice(design, seed=5, params=prm, **SMALL)
    b, tb = physics_slice(design, seed=5, params=prm, **SMALL)
    c, _ = physics_slice(design, ta.patient_T_fid, seed=6, params=prm, **SMALL)
    assert np.array_equal(a.pixels, b.pixels) and a.instance_uid == b.instance_uid
    assert np.allclose(ta.patient_T_fid, tb.patient_T_fid)
    assert not np.array_equal(a.pixels, c.pixels)  # same pose, other noise
    assert np.all(a.pixels == np.rint(a.pixels)) and a.pixels.min() >= -1024 and a.pixels.max() <= 3071
    path = write_dicom(a, tmp_path / "phys.dcm", truth=ta)
    back = read_slice(path)
    assert np.array_equal(back.pixels, a.pixels)
    assert np.allclose(back.patient_T_slice, a.patient_T_slice, atol=1e-4)


@pytest.mark.parametrize("kwargs, name", [
    (dict(kvp=20.0), "kvp"),
    (dict(kvp="high"), "kvp"),
    (dict(n_views=999), "n_views"),
    (dict(n_views=4), "n_views"),
    (dict(arc_deg=270.0), "arc_deg"),
    (dict(kernel="soft"), "kernel"),
    (dict(rod_material="gold"), "rod_material"),
    (dict(block_material="wood"), "block_material"),
    (dict(i0=-1.0), "i0"),
    (dict(i0=float("nan")), "i0"),
    (dict(bin_mm=0.0), "bin_mm"),
    (dict(n_planes=4), "n_planes"),
    (dict(n_subrays=0), "n_subrays"),
    (dict(body_semi_axes_mm=(0.0, 100.0)), "body_semi_axes_mm"),
    (dict(body_centre_mm=(1.0,)), "body_centre_mm"),
    (dict(filtration="Al"), "filtration"),
    (dict(noise="yes"), "noise"),
    (dict(cortex_mm=30.0), "cortex_mm"),
])
def test_bad_params_raise_input_error_naming_the_parameter(kwargs, name):
    with pytest.raises(InputError, match=name):
        PhysicsParams(**kwargs)


def test_bad_call_arguments_raise_input_error():
    design = builtin_design()
    with pytest.raises(InputError, match="shape"):
        physics_slice(design, shape=(4, 4))
    with pytest.raises(InputError, match="seed"):
        physics_slice(design, seed=-1)
    with pytest.raises(InputError, match="params"):
        physics_slice(design, params={"kvp": 120})
    with pytest.raises(InputError, match="slice_thickness"):
        physics_slice(design, slice_thickness=0.0)
    sagittal = np.array([[0, 0, 1, 0], [1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 0, 1]], float)
    with pytest.raises(InputError, match="axial"):
        physics_slice(design, patient_T_slice=sagittal)
    with pytest.raises(InputError, match="filtration"):
        physics_phantom_slice(shape=(32, 32), params=PhysicsParams(filtration=(("Unobtainium", 1.0),)))
    with pytest.raises(InputError, match=r"rods\[0\]"):
        physics_phantom_slice(rods=[((0, 0, 0), (0, 0, 10))], shape=(32, 32))
