import numpy as np
import pytest

from ctbot.errors import InputError
from ctbot.fiducial import builtin_design
from ctbot.transforms import invert
from ctbot.registration.refine import (
    adjoint,
    crb,
    point_covariance,
    predict_spots,
    predicted_tre,
    refine_pose,
    residuals_and_jacobian,
    se3_exp_update,
)


def _pose(synth, seed, tilt=30):
    d = builtin_design()
    rng = np.random.default_rng(seed)
    return d, invert(synth.random_fid_T_slice(d, rng, max_tilt_deg=tilt)), rng


def test_predict_matches_design_intersect(synth):
    d, S, _ = _pose(synth, 0)
    xy, lam, inside = predict_spots(d, S)
    xy2, inside2, lam2 = d.intersect_plane(invert(S))
    assert np.allclose(xy, xy2) and np.allclose(lam, lam2) and (inside == inside2).all()
    # batched poses
    xyb, _, _ = predict_spots(d, np.stack([S, S]))
    assert xyb.shape == (2, 6, 2) and np.allclose(xyb[1], xy)


def test_jacobian_matches_finite_differences(synth):
    for seed in range(5):
        d, S, rng = _pose(synth, seed)
        rods = np.arange(6)
        obs = rng.normal(size=(6, 2))
        r0, J, lam0, Jlam = residuals_and_jacobian(d, S, rods, obs)
        h = 1e-6
        Jn = np.zeros_like(J)
        Jl = np.zeros_like(Jlam)
        for k in range(6):
            e = np.zeros(6)
            e[k] = h
            rp, _, lp, _ = residuals_and_jacobian(d, se3_exp_update(S, e), rods, obs)
            rm, _, lm, _ = residuals_and_jacobian(d, se3_exp_update(S, -e), rods, obs)
            Jn[:, :, k] = (rp - rm) / (2 * h)
            Jl[:, k] = (lp - lm) / (2 * h)
        assert np.allclose(J, Jn, rtol=1e-5, atol=1e-6)
        assert np.allclose(Jlam, Jl, rtol=1e-5, atol=1e-6)


def test_refine_converges_from_perturbed_start(synth):
    d, S, rng = _pose(synth, 3)
    xy, _, inside = predict_spots(d, S)
    idx = np.flatnonzero(inside)
    start = se3_exp_update(S, np.r_[rng.normal(0, 0.05, 3), rng.normal(0, 2.0, 3)])
    r = refine_pose(d, xy[idx], 0.05, idx, start)
    assert r.converged and r.extents_ok
    assert np.abs(r.slice_T_fid - S).max() < 1e-8
    assert r.rms_mm < 1e-8 and r.dof == 2 * len(idx) - 6


def test_covariance_matches_monte_carlo_and_crb(synth):
    d, S, rng = _pose(synth, 4)
    xy, _, inside = predict_spots(d, S)
    idx = np.flatnonzero(inside)
    sig = np.array([0.04, 0.08])  # anisotropic (e.g. 0.4 x 0.8 mm pixels)
    target = d.centre() + [0, 0, 80.0]
    errs, covs = [], []
    for _ in range(300):
        obs = xy[idx] + rng.normal(0, 1, (len(idx), 2)) * sig
        r = refine_pose(d, obs, np.broadcast_to(sig, (len(idx), 2)), idx, S, scale_cov_by_residual=False)
        p_est = r.slice_T_fid @ np.append(target, 1)
        p_true = S @ np.append(target, 1)
        errs.append(p_est[:3] - p_true[:3])
        covs.append(r.cov)
    errs = np.array(errs)
    rms_mc = np.sqrt(np.mean(np.sum(errs**2, axis=1)))
    C = crb(d, S, sig)
    tre_crb = predicted_tre(C, S, [target])[0]
    tre_est = predicted_tre(np.mean(covs, axis=0), S, [target])[0]
    assert rms_mc == pytest.approx(tre_crb, rel=0.15)
    assert tre_est == pytest.approx(tre_crb, rel=0.05)
    # the per-point covariance is consistent: its trace is the squared TRE
    assert np.trace(point_covariance(C, S, [target])[0]) == pytest.approx(tre_crb**2)


def test_extent_penalty_keeps_crossings_on_rods(synth):
    d = builtin_design()
    # slice at the very top: the truth crosses inside; start the refinement above the rods
    fid_T_slice = np.eye(4)
    fid_T_slice[:3, 3] = [-50.0, -50.0, 39.5]
    S = invert(fid_T_slice)
    xy, lam, inside = predict_spots(d, S)
    assert inside.all()
    r = refine_pose(d, xy, 0.05, np.arange(6), S)
    assert r.extents_ok
    # observations consistent only with a plane above the rods' ends: the penalty holds it at the ends
    fid_T_hi = fid_T_slice.copy()
    fid_T_hi[2, 3] = 45.0
    xy_hi, _, _ = predict_spots(d, invert(fid_T_hi))
    r2 = refine_pose(d, xy_hi, 0.05, np.arange(6), S)
    assert np.all(r2.lam <= d.lengths + d.diameters / 2 + 0.05)
    assert r2.rms_mm > 0.1  # cannot fit: the gate will see it


def test_crb_infinite_when_unobservable():
    d = builtin_design()
    fid_T_slice = np.eye(4)
    fid_T_slice[:3, 3] = [0, 0, 100.0]  # above the fiducial: no rod crosses
    assert np.isinf(crb(d, invert(fid_T_slice), 0.05)).all()


def test_adjoint_moves_perturbation_between_frames(synth):
    d, S, rng = _pose(synth, 5)
    P = np.eye(4)
    P[:3, :3] = np.linalg.qr(rng.normal(size=(3, 3)))[0] * np.sign(np.linalg.det(np.linalg.qr(rng.normal(size=(3, 3)))[0]))
    if np.linalg.det(P[:3, :3]) < 0:
        P[:3, 0] *= -1
    P[:3, 3] = rng.normal(0, 100, 3)
    xi = rng.normal(0, 1e-4, 6)
    lhs = P @ se3_exp_update(S, xi)
    rhs = se3_exp_update(P @ S, adjoint(P) @ xi)
    assert np.allclose(lhs, rhs, atol=1e-9)


@pytest.mark.parametrize(
    "kw, message",
    [
        (dict(xy_obs=np.zeros((4, 3))), r"`xy_obs` must have shape \(K, 2\)"),
        (dict(rods=[0, 1, 2]), r"`rods` must have shape \(4,\)"),
        (dict(rods=[0, 0, 1, 2]), "distinct"),
        (dict(rods=[0, 1, 2, 9]), "index the design"),
        (dict(sigma_xy=-1.0), "positive"),
        (dict(xy_obs=np.zeros((2, 2)), rods=[0, 1]), "at least 3"),
    ],
)
def test_validation(kw, message):
    d = builtin_design()
    args = dict(xy_obs=np.zeros((4, 2)), sigma_xy=0.05, rods=[0, 1, 2, 3], slice_T_fid0=np.eye(4))
    args.update(kw)
    with pytest.raises(InputError, match=message):
        refine_pose(d, **args)
