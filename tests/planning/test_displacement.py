"""Point-and-click relative displacement (paper §4.3)."""

import numpy as np
import pytest

from ctbot.errors import InputError
from ctbot.transforms import invert
from ctbot.imaging.simulate import slice_geometry
from ctbot.imaging.slice import CTSlice
from ctbot.planning.displacement import point_and_click, relative_displacement
from ctbot.planning.uncertainty import RobotAccuracy
from ctbot.registration.refine import se3_exp_update


def _slice(z, tilt=0.0, spacing=(0.5, 0.5)):
    return CTSlice(np.zeros((512, 512), np.float32), pixel_spacing=spacing,
                   patient_T_slice=slice_geometry((512, 512), spacing, slice_z=z, gantry_tilt_deg=tilt))


def test_paper_example_across_two_slices_maps_through_rotation_only(rigid):
    rng = np.random.default_rng(0)
    P_F, B_F = rigid(rng), rigid(rng, 20.0)
    B_P = B_F @ invert(P_F)
    # choose the move in base: the paper's [25, 3, -7] mm; find the clicks that give it
    want_b = np.array([25.0, 3.0, -7.0])
    want_p = B_P[:3, :3].T @ want_b
    s1 = _slice(0.0, tilt=10.0, spacing=(0.6, 0.4))
    tip_rc = np.array([250.3, 240.7])
    tip_p = s1.rc_to_patient(tip_rc[None])[0]
    tgt_p = tip_p + want_p
    # the target lies in another (parallel) slice of the series through tgt_p
    z_off = s1.patient_to_slice(tgt_p[None])[0, 2]
    s2 = CTSlice(s1.pixels, pixel_spacing=s1.pixel_spacing,
                 patient_T_slice=s1.patient_T_slice @ np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, z_off], [0, 0, 0, 1.0]]))
    xyz = s2.patient_to_slice(tgt_p[None])[0]
    assert abs(xyz[2]) < 1e-9
    tgt_rc = s2.slice_to_rc(xyz[None, :2])[0]
    m = point_and_click(s1, tip_rc, s2, tgt_rc, P_F, np.diag([1e-6] * 3 + [0.01] * 3), base_T_fid=B_F)
    np.testing.assert_allclose(m.delta_base, want_b, atol=1e-9)
    np.testing.assert_allclose(m.delta_patient, want_p, atol=1e-9)
    assert 0 < m.bound_mm < 1.5


def test_translation_error_cancels_and_rotation_error_is_predicted(rigid):
    rng = np.random.default_rng(5)
    P_true, B_F = rigid(rng), np.eye(4)
    a, b = np.array([10.0, 20.0, 30.0]), np.array([40.0, 10.0, 20.0])
    C = np.diag([1e-4, 4e-4, 2e-4, 1.0, 1.0, 1.0])  # big translation error on purpose
    acc = RobotAccuracy(relative_sigma_mm=0.0)
    ref = relative_displacement(a, b, P_true, C, base_T_fid=B_F, accuracy=acc)
    # a pure translation error changes nothing
    P_shift = P_true.copy()
    P_shift[:3, 3] += [3.0, -2.0, 5.0]
    np.testing.assert_allclose(relative_displacement(a, b, P_shift, C, base_T_fid=B_F).delta_base, ref.delta_base)
    L = np.linalg.cholesky(C)
    deltas = np.array([relative_displacement(a, b, se3_exp_update(P_true, L @ rng.normal(size=6)), C,
                                             base_T_fid=B_F, accuracy=acc).delta_base for _ in range(3000)])
    emp = np.cov(deltas.T)
    np.testing.assert_allclose(np.sqrt(np.diag(emp)), np.sqrt(np.diag(ref.cov_base)), rtol=0.1, atol=1e-3)


def test_click_noise_enters_through_the_pixel_spacing():
    s = _slice(0.0, spacing=(1.0, 0.25))
    cov0 = np.zeros((6, 6))
    m = point_and_click(s, [100, 100], s, [120, 140], np.eye(4), cov0, base_T_fid=np.eye(4), click_sigma_px=1.0,
                        accuracy=RobotAccuracy(relative_sigma_mm=0.0))
    # two clicks: x (columns, 0.25 mm) and y (rows, 1 mm); nothing along z
    np.testing.assert_allclose(m.sigma_base_mm, [0.25 * np.sqrt(2), 1.0 * np.sqrt(2), 0.0], atol=1e-12)
    np.testing.assert_allclose(m.delta_base, [10.0, 20.0, 0.0])


def test_validation():
    s = _slice(0.0)
    with pytest.raises(InputError, match=r"`tip_rc` .* lies outside the 512x512 image"):
        point_and_click(s, [600, 1], s, [2, 2], np.eye(4), np.zeros((6, 6)), base_T_fid=np.eye(4))
    with pytest.raises(InputError, match=r"`target_rc` must be 2 finite numbers"):
        point_and_click(s, [6, 1], s, [2, np.nan], np.eye(4), np.zeros((6, 6)), base_T_fid=np.eye(4))
    with pytest.raises(InputError, match=r"`click_sigma_px` must be a finite number >= 0"):
        point_and_click(s, [6, 1], s, [2, 2], np.eye(4), np.zeros((6, 6)), base_T_fid=np.eye(4), click_sigma_px=-1)
