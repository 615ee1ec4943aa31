"""The statistically best pose: Gauss-Newton/LM over SE(3) (Newton near the optimum), covariance, TRE, CRB.

Model. The pose is ``slice_T_fid = (R, t)``. Rod *i* (start ``s_i``, unit
direction ``y_i``, length ``L_i``; ``fid`` frame) maps to the slice frame as
``p = R s_i + t``, ``d = R y_i`` and crosses the plane z = 0 at

    λ_i = -p_z / d_z,        q_i = p + λ_i d          (paper Eq. 10)

so the predicted spot is ``q_i[:2]`` (slice mm) and the rod really makes a spot
only when ``0 <= λ_i <= L_i``. Refinement minimises the whitened in-plane residuals
``(q_i[:2] - xy_i) / σ_i`` (per-axis σ in mm, so anisotropic pixels are weighed
right) plus a hinge penalty that pushes any matched crossing back inside its rod
(the extent constraint; zero inside ``[-m, L_i + m]`` with ``m`` the rod radius).

Perturbation: ``slice_T_fid <- [Exp(ω) R, Exp(ω) t + v]`` with ``ξ = (ω, v)``
(rad, mm), a left perturbation in the slice frame. At the crossing point ``q`` the
Jacobian is, with ``J_q = [-[q]×, I]`` (3 × 6),

    ∂λ/∂ξ = -J_q[2] / d_z,     ∂q/∂ξ = J_q + d ∂λ/∂ξ,

which the tests check against finite differences.

Covariance of ξ: ``(Jᵀ J)⁻¹`` of the whitened Jacobian at the optimum (the
Cramér–Rao bound when evaluated at the true pose with the true noise,
:func:`crb`). For a point ``x`` (fid) mapped to ``p = R x + t``,
``Σ_p = J_p Σ_ξ J_pᵀ`` and the predicted target registration error is
``sqrt(trace Σ_p)`` (RMS 3-D error, mm; frame-independent).

Examples
--------
>>> import numpy as np
>>> from ctbot.fiducial import builtin_design
>>> from ctbot.transforms import invert
>>> d = builtin_design()
>>> fid_T_slice = np.eye(4); fid_T_slice[:3, 3] = [-20.0, -20.0, 18.0]
>>> slice_T_fid = invert(fid_T_slice)
>>> xy, lam, inside = predict_spots(d, slice_T_fid)
>>> r = refine_pose(d, xy + 0.01, np.full((6, 2), 0.05), np.arange(6), slice_T_fid)
>>> bool(r.converged), round(float(r.rms_mm), 3)
(True, 0.0)
>>> # RMS error 82 mm above an axial slice for 0.05 mm centroid noise (tilt dominates)
>>> round(float(predicted_tre(r.cov, r.slice_T_fid, [[15.0, 15.0, 100.0]])[0]), 1)
0.9
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg.lapack import dposv as _dposv, dpotrf as _dpotrf

from ctbot.errors import InputError, RegistrationError
from ctbot.transforms import invert, skew
from ctbot import _compiled
from ctbot.registration.linear import family_normal

__all__ = [
    "predict_spots",
    "residuals_and_jacobian",
    "refine_pose",
    "Refinement",
    "predicted_tre",
    "point_covariance",
    "crb",
    "se3_exp_update",
    "adjoint",
    "levenberg_marquardt",
    "deleted_residuals",
    "block_deleted_residuals",
    "refine_joint",
    "JointRefinement",
    "whitened_terms",
]

log = logging.getLogger(__name__)

_MIN_DZ = 1e-6  # |d_z| below this: the rod lies in the slice plane
_FLIP = np.array([-1.0, 1.0])
_LAST_ROW = np.array([0.0, 0.0, 0.0, 1.0])
_EYES = {n: np.eye(n) for n in range(1, 13)}
# Converged when a step changes the (whitened) cost by less than this fraction of it:
# the pose then moves by ~1e-4 of its own standard deviation or less (statistically
# nothing), and one more iteration would only confirm it.
_CONVERGED = 1e-9


def _exp_so3(w):
    """Rodrigues' formula, in plain floats (it runs at every iteration of every refinement)."""
    w0, w1, w2 = w.tolist() if isinstance(w, np.ndarray) else (float(x) for x in w)
    th2 = w0 * w0 + w1 * w1 + w2 * w2
    th = math.sqrt(th2)
    if th < 1e-12:
        a, b = 1.0, 0.0
    else:
        a, b = math.sin(th) / th, (1 - math.cos(th)) / th2
    # I + a K + b K², K = [w]x, K² = w wᵀ - th² I
    return np.array([
        [1 + b * (w0 * w0 - th2), b * w0 * w1 - a * w2, b * w0 * w2 + a * w1],
        [b * w0 * w1 + a * w2, 1 + b * (w1 * w1 - th2), b * w1 * w2 - a * w0],
        [b * w0 * w2 - a * w1, b * w1 * w2 + a * w0, 1 + b * (w2 * w2 - th2)],
    ])


def se3_exp_update(T, xi) -> np.ndarray:
    """Apply the left perturbation ``ξ = (ω, v)`` to ``T`` (4x4): ``[Exp(ω) R, Exp(ω) t + v]``.

    Parameters
    ----------
    T : array_like, shape (4, 4)
        A rigid pose (mm).
    xi : array_like, shape (6,)
        ``(ω rad, v mm)``, in ``T``'s target frame.

    Returns
    -------
    ndarray, shape (4, 4)

    Examples
    --------
    >>> T = np.eye(4); T[:3, 3] = [1.0, 0, 0]
    >>> U = se3_exp_update(T, [0, 0, np.pi / 2, 0, 0, 5.0])   # 90° about z, then 5 mm up
    >>> U.round(12)[:3, 3].tolist(), U.round(12)[:3, 0].tolist()
    ([0.0, 1.0, 5.0], [0.0, 1.0, 0.0])
    >>> bool(np.allclose(se3_exp_update(U, [0, 0, -np.pi / 2, 0, 0, 0])[:3, :3], np.eye(3)))
    True
    """
    T = np.asarray(T, float)
    xi = np.asarray(xi, float)
    out = np.empty((4, 4))
    np.matmul(_exp_so3(xi[:3]), T[:3, :], out=out[:3])
    out[:3, 3] += xi[3:]
    out[3] = _LAST_ROW
    return out


def adjoint(T) -> np.ndarray:
    """6x6 adjoint of ``T`` for ``ξ = (ω, v)``: maps a left perturbation in T's source frame to its target frame.

    Parameters
    ----------
    T : array_like, shape (4, 4)
        A rigid ``a_T_b`` (mm).

    Returns
    -------
    ndarray, shape (6, 6)
        ``ξ_a = Ad(a_T_b) ξ_b``; a covariance maps as ``Ad C Adᵀ``.

    Examples
    --------
    To first order, perturbing in b is perturbing in a by the mapped ξ:

    >>> T = se3_exp_update(np.eye(4), [0.2, -0.1, 0.3, 10.0, -4.0, 2.0])
    >>> xi_b, eps = np.array([0.1, 0.2, -0.1, 5.0, 1.0, -3.0]), 1e-7
    >>> lhs = T @ se3_exp_update(np.eye(4), eps * xi_b)
    >>> rhs = se3_exp_update(T, adjoint(T) @ (eps * xi_b))
    >>> bool(np.allclose((lhs - T) / eps, (rhs - T) / eps, atol=1e-5))
    True
    """
    T = np.asarray(T, float)
    R, t = T[:3, :3], T[:3, 3]
    Ad = np.zeros((6, 6))
    Ad[:3, :3] = R
    Ad[3:, 3:] = R
    Ad[3:, :3] = skew(t) @ R
    return Ad


def _rod_arrays(design):
    return design.starts, design.directions, design.lengths


def predict_spots(design, slice_T_fid, rods=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where the rods cross the slice plane, for a pose ``slice_T_fid`` (4x4).

    Parameters
    ----------
    design : Design
        The fiducial design (M rods, ``fid`` frame, mm).
    slice_T_fid : array_like, shape (4, 4), or (K, 4, 4) for many poses at once
        Pose of the fiducial in the slice frame (mm).
    rods : array_like of int, optional
        Rod indices (default all).

    Returns
    -------
    xy_slice : ndarray, shape (..., M, 2)
        Crossing points, slice mm (NaN for a rod parallel to the plane).
    lam : ndarray, shape (..., M)
        Distance from the rod's start to the crossing, mm.
    inside : ndarray of bool, shape (..., M)
        The crossing lies on the rod segment (the rod makes a spot).

    Examples
    --------
    The crossings agree with :meth:`Design.intersect_plane`, and a batch of poses gives the
    same as one at a time:

    >>> from ctbot.fiducial import builtin_design
    >>> from ctbot.transforms import invert
    >>> d = builtin_design()
    >>> slice_T_fid = np.eye(4); slice_T_fid[:3, 3] = [20.0, 20.0, -18.0]
    >>> xy, lam, inside = predict_spots(d, slice_T_fid)
    >>> xy2, inside2, _ = d.intersect_plane(invert(slice_T_fid))
    >>> bool(np.allclose(xy, xy2)), bool((inside == inside2).all()), int(inside.sum())
    (True, True, 6)
    >>> xyb, _, _ = predict_spots(d, np.stack([slice_T_fid, slice_T_fid]))
    >>> xyb.shape, bool(np.allclose(xyb[1], xy))
    ((2, 6, 2), True)
    """
    T = np.asarray(slice_T_fid, float)
    S, Y, L = _rod_arrays(design)
    if rods is not None:
        rods = np.asarray(rods, int)
        S, Y, L = S[rods], Y[rods], L[rods]
    R, t = T[..., :3, :3], T[..., :3, 3]
    Rt = np.swapaxes(R, -1, -2)
    p = S @ Rt + t[..., None, :]
    d = Y @ Rt
    dz = d[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = np.where(np.abs(dz) > _MIN_DZ, -p[..., 2] / np.where(np.abs(dz) > _MIN_DZ, dz, 1.0), np.nan)
    xy = p[..., :2] + lam[..., None] * d[..., :2]
    inside = np.isfinite(lam) & (lam >= 0) & (lam <= L)
    return xy, lam, inside


def residuals_and_jacobian(design, slice_T_fid, rods, xy_obs):
    """In-plane residuals (predicted - observed, mm) and their Jacobian w.r.t. ξ.

    Parameters
    ----------
    design : Design
        The fiducial design.
    slice_T_fid : array_like, shape (4, 4)
        The pose, mm.
    rods : array_like of int, shape (K,)
        Rod indices, one per observed spot.
    xy_obs : array_like, shape (K, 2)
        Observed spot centres, slice mm.

    Returns
    -------
    r : ndarray, shape (K, 2)
        Residuals, mm.
    J : ndarray, shape (K, 2, 6)
        ∂r/∂ξ for the left perturbation ξ = (ω rad, v mm), slice frame.
    lam : ndarray, shape (K,)
        Crossing distance along each rod, mm.
    Jlam : ndarray, shape (K, 6)
        ∂λ/∂ξ.

    Raises
    ------
    RegistrationError
        A rod lies in the slice plane at this pose.

    Examples
    --------
    The Jacobian agrees with a finite difference:

    >>> from ctbot.fiducial import builtin_design
    >>> d = builtin_design()
    >>> T = np.eye(4); T[:3, 3] = [20.0, 20.0, -18.0]
    >>> xy, _, _ = predict_spots(d, T)
    >>> r, J, lam, Jlam = residuals_and_jacobian(d, T, np.arange(6), xy)
    >>> float(np.abs(r).max())
    0.0
    >>> h = 1e-6 * np.eye(6)[0]
    >>> r1 = residuals_and_jacobian(d, se3_exp_update(T, h), np.arange(6), xy)[0]
    >>> bool(np.allclose((r1 - r) / 1e-6, J[:, :, 0], atol=1e-4))
    True
    """
    S, Y, _ = _rod_arrays(design)
    rods = np.asarray(rods, int)
    r, J, lam, Jlam = _crossings_and_jacobian(np.asarray(slice_T_fid, float), S[rods], Y[rods],
                                               np.asarray(xy_obs, float))
    if r is None:
        bad = [design.rods[i].id for i in rods[lam]]
        raise RegistrationError(f"rod(s) {', '.join(bad)} lie in the slice plane at this pose: no crossing")
    return r, J, lam, Jlam


def _crossings_and_jacobian(T, S, Y, xy_obs):
    """Core of :func:`residuals_and_jacobian` on the matched rods' arrays (S, Y: (K, 3)).

    A left perturbation ξ = (ω, v) moves a point q to q + ω × q + v. The crossing
    q = p + λ d of rod (p, d) with the plane z = 0 has λ = -p_z / d_z, so with
    a = d_x / d_z, b = d_y / d_z (and q_z = 0):

        ∂(q_x, q_y)/∂ξ = [[-a q_y, a q_x, -q_y, 1, 0, -a],
                          [-b q_y, b q_x,  q_x, 0, 1, -b]],
        ∂λ/∂ξ = [-q_y, q_x, 0, 0, 0, -1] / d_z.

    Returns (None, None, mask of rods in the plane, None) when a rod lies in the plane.
    """
    R, t = T[:3, :3], T[:3, 3]
    p = S @ R.T + t
    d = Y @ R.T
    dz = d[:, 2]
    flat = np.abs(dz) < _MIN_DZ
    if flat.any():
        return None, None, flat, None
    lam = -p[:, 2] / dz
    q = p[:, :2] + lam[:, None] * d[:, :2]  # (K, 2)
    ab = d[:, :2] / dz[:, None]
    qx, qy = q[:, 0], q[:, 1]
    J = np.zeros((len(q), 2, 6))
    J[:, :, 0] = -ab * qy[:, None]
    J[:, :, 1] = ab * qx[:, None]
    J[:, 0, 2] = -qy
    J[:, 1, 2] = qx
    J[:, 0, 3] = J[:, 1, 4] = 1.0
    J[:, :, 5] = -ab
    Jlam = np.zeros((len(q), 6))
    Jlam[:, 0] = -qy / dz
    Jlam[:, 1] = qx / dz
    Jlam[:, 5] = -1.0 / dz
    return q - xy_obs, J, lam, Jlam



def whitened_terms(r, J, lam, Jlam, inv_sig, lo, hi, sig_lam):
    """The refinement's cost, Gauss-Newton Hessian and gradient from in-plane residuals.

    A crossing outside ``[lo, hi]`` along its rod adds the extent hinge
    ``(lam - bound) / sig_lam``.

    Parameters
    ----------
    r : ndarray, shape (K, 2)
        Residuals, slice mm.
    J : ndarray, shape (K, 2, 6)
        Their Jacobian w.r.t. ξ (ω rad, v mm).
    lam : ndarray, shape (K,)
        Crossing distance along each rod, mm.
    Jlam : ndarray, shape (K, 6)
        ∂λ/∂ξ.
    inv_sig : ndarray, shape (K, 2)
        1/σ of each residual, 1/mm.
    lo, hi : float or ndarray, shape (K,)
        Admissible range of ``lam``, mm.
    sig_lam : float
        Scale of the hinge, mm.

    Returns
    -------
    (cost, H, g, w, Jw, r, lam)
        Cost (sum of squares), Gauss-Newton Hessian (6, 6) and gradient (6,) of half the
        cost; ``w``, ``Jw``: the whitened spot rows only, for the covariance.

    Examples
    --------
    >>> r = np.array([[0.1, 0.0], [0.0, -0.2]])
    >>> J = np.zeros((2, 2, 6)); J[0, 0, 3] = J[1, 1, 4] = 1.0
    >>> cost, H, g, *_ = whitened_terms(r, J, np.array([5.0, 50.0]), np.zeros((2, 6)),
    ...                                 np.full((2, 2), 10.0), 0.0, 40.0, 0.5)
    >>> round(cost, 9)        # (0.1·10)² + (0.2·10)² + ((50 − 40) / 0.5)²
    405.0
    >>> np.diag(H)[3:5].tolist(), g[3:5].round(9).tolist()
    ([100.0, 100.0], [10.0, -20.0])
    """
    w = (r * inv_sig).reshape(-1)
    Jw = (J * inv_sig[:, :, None]).reshape(-1, 6)
    out = (lam > hi) | (lam < lo)
    if out.any():  # the extent hinge: a crossing beyond its rod's end is pulled back
        h = np.where(lam > hi, lam - hi, lam - lo)[out] / sig_lam
        Jh = Jlam[out] / sig_lam
        cost = float(w @ w + h @ h)
        H = Jw.T @ Jw + Jh.T @ Jh
        g = Jw.T @ w + Jh.T @ h
    else:
        cost = float(w @ w)
        H = Jw.T @ Jw
        g = Jw.T @ w
    return cost, H, g, w, Jw, r, lam


_NEWTON_NEAR = 1.0  # cost units (chi²): Newton's Hessian once Gauss-Newton predicts less than this decrease


def _curvature_map() -> np.ndarray:
    """The (36, 18) linear map from the sums ``X`` of :func:`_newton_hessian` to the
    residual-curvature term of the Hessian (row-major 6 × 6)."""
    L = np.zeros((36, 18))
    for k in range(18):
        X = np.zeros(18)
        X[k] = 1.0
        X = X.reshape(6, 3)  # rows u_x, u_y, b_z, α_x, α_y, sa; columns against q_x, q_y, 1
        b = np.array([X[1], -X[0], X[2]])  # (3, 3): Σ b_i (q_x, q_y, 1)
        S = np.zeros((6, 6))
        S[:3, 0] = b[:, 1]  # b jᵀ, j = (q_y, -q_x, 0, 0, 0, 1)
        S[:3, 1] = -b[:, 0]
        S[:3, 5] = b[:, 2]
        S += S.T
        P = np.zeros((3, 3))  # Σ β qᵀ, β = (α_x, α_y, -sa), q = (q_x, q_y, 0)
        P[:, :2] = np.array([X[3, :2], X[4, :2], -X[5, :2]])
        S[:3, :3] += 0.5 * (P + P.T) - (P[0, 0] + P[1, 1]) * np.eye(3)
        L[:, k] = S.ravel()
    return L


_CURVATURE = _curvature_map()


def _newton_hessian(H, g, q, ab, alpha, W):
    """Newton's Hessian of half the cost, ``H + Σ wᵢ ∇²wᵢ``, near the optimum; else ``H``.

    Gauss-Newton (``H = JᵀJ``, whitened) drops the residuals' curvature. An N-wire pose
    has one nearly flat direction (rotation about the wires traded against translation
    along them) in which that term is not small next to ``H``: Gauss-Newton then converges
    only linearly (about half the error per iteration, ~8 iterations, and it may stop on
    the flat valley's floor short of the optimum). Newton's step converges quadratically.
    It is taken once Gauss-Newton predicts a decrease below ``_NEWTON_NEAR`` (further
    away the full Hessian is a worse model) and only where ``H + S`` is positive
    definite (else ``H``, as before).

    For the crossing ``q = P + λ D`` of the rod ``P + s D`` (slice frame, ``q_z = 0``)
    under ``x -> Exp(ω) x + v`` and the weights ``α = r / σ²`` (per axis), with
    ``e = (D_x, D_y, D_z) / D_z`` (``ab`` its first two) and ``β = (α_x, α_y, -α·ab)``,
    one rod's term is

        (b jᵀ + j bᵀ)  +  [[½ (β qᵀ + q βᵀ) - (β·q) I, 0], [0, 0]],

    ``b = (β × e, 0)``, ``j = ∂q_z/∂ξ = (q_y, -q_x, 0, 0, 0, 1)``: every sum it needs is one
    product of the rods' (K, 6) rows with ``W = (q_x, q_y, 1)`` (K, 3), mapped by
    ``_CURVATURE``. ``H`` (6, 6), ``g`` (6,), ``q``, ``ab``, ``alpha`` (K, 2), ``W`` (K, 3).
    """
    c_, x_, info = _dposv(H, g, lower=1, overwrite_a=0, overwrite_b=0)
    if info != 0 or float(g @ x_) > _NEWTON_NEAR:
        return H
    M = np.empty((len(q), 6))
    sa = np.add.reduce(alpha * ab, axis=1)  # (np.einsum's products and sum, without its dispatch)
    M[:, 3:5] = alpha
    M[:, 5] = sa
    M[:, :2] = alpha + ab * sa[:, None]  # β × e = (u_y, -u_x, ab_y α_x - ab_x α_y)
    M[:, 2] = ab[:, 1] * alpha[:, 0] - ab[:, 0] * alpha[:, 1]
    W[:, :2] = q
    Hn = H + (_CURVATURE @ (M.T @ W).ravel()).reshape(6, 6)
    if _dpotrf(Hn, lower=1, clean=0, overwrite_a=0)[1] != 0:
        return H
    return Hn


def _damped_step(H, DH, mu, g):
    """``-(H + mu DH)⁻¹ g``, or None when that matrix is singular.

    The damped matrix is symmetric positive definite unless H is degenerate: a Cholesky
    solve (LAPACK ``dposv``, a few µs less per call than ``np.linalg.solve``, which runs
    in every LM iteration of every hypothesis); where Cholesky fails, the LU solve decides
    as before.
    """
    A = H + mu * DH
    c, x, info = _dposv(A, g, lower=1, overwrite_a=1)
    if info == 0:
        return -x
    try:
        return -np.linalg.solve(H + mu * DH, g)
    except np.linalg.LinAlgError:
        return None


def levenberg_marquardt(T, terms, cost_terms, max_iter: int):
    """Levenberg-Marquardt over SE(3) with left perturbations (:func:`se3_exp_update`).

    Shared by the one-slice and the joint refinements.

    Parameters
    ----------
    T : ndarray, shape (4, 4)
        Starting pose.
    terms : tuple
        ``cost_terms(T)`` at the start.
    cost_terms : callable
        ``cost_terms(T)`` returns a tuple ``(cost, H, g, ...)`` (cost, Gauss-Newton Hessian
        and gradient of half the cost, 6 x 6 and 6) or None when ``T`` is not admissible
        (a rod turned into the plane).
    max_iter : int
        Iteration limit.

    Returns
    -------
    (T, terms, converged, n_iter)
        The pose at the optimum, its terms, whether it converged, iterations used.

    Examples
    --------
    From a perturbed start back to the pose that made the spots:

    >>> from ctbot.fiducial import builtin_design
    >>> d = builtin_design()
    >>> T0 = np.eye(4); T0[:3, 3] = [20.0, 20.0, -18.0]
    >>> xy, _, _ = predict_spots(d, T0)
    >>> def cost_terms(T):
    ...     r, J, lam, Jlam = residuals_and_jacobian(d, T, np.arange(6), xy)
    ...     return whitened_terms(r, J, lam, Jlam, np.full((6, 2), 20.0), -0.5, d.lengths + 0.5, 0.05)
    >>> start = se3_exp_update(T0, [0.02, -0.01, 0.03, 0.5, -0.4, 0.3])
    >>> T, terms, converged, n_iter = levenberg_marquardt(start, cost_terms(start), cost_terms, 30)
    >>> converged, bool(np.allclose(T, T0, atol=1e-6))
    (True, True)
    """
    cost, H, g = terms[:3]
    mu = 1e-3
    converged = False
    it = 0
    rel = np.inf
    for it in range(1, max_iter + 1):
        # scale-invariant damping (Marquardt): mu * diag(H)
        dh = np.maximum(H.diagonal(), 1e-12)
        eye = _EYES.get(len(dh))
        DH = np.diag(dh) if eye is None else eye * dh  # (the same matrix, without np.diag's dispatch)
        improved = False
        small_step = False
        for _ in range(10):
            step = _damped_step(H, DH, mu, g)
            if step is None:
                mu *= 10
                continue
            # predicted decrease of the quadratic model; negligible: we are at the optimum
            pred = -(g @ step) - 0.5 * (step @ (H @ step))
            if pred <= _CONVERGED * cost + 1e-300 or 100 * math.sqrt(step[:3] @ step[:3]) + math.sqrt(step[3:] @ step[3:]) < 1e-7:
                small_step = True
                break
            Tn = se3_exp_update(T, step)
            new = cost_terms(Tn)
            if new is None:  # a rod turned into the plane: a smaller step
                mu *= 10
                continue
            if new[0] <= cost:
                rel = (cost - new[0]) / max(cost, 1e-300)
                T, terms = Tn, new
                cost, H, g = terms[:3]
                mu = max(mu / 10, 1e-12)
                improved = True
                break
            mu *= 10
        if small_step or not improved or rel < _CONVERGED:
            converged = True
            break
    return T, terms, converged, it


@dataclass
class Refinement:
    """Result of :func:`refine_pose`.

    Attributes
    ----------
    slice_T_fid : (4, 4) refined pose.
    cov : (6, 6) covariance of the left perturbation ξ = (ω rad, v mm), slice frame.
    residuals_mm : (K, 2) predicted - observed, slice mm.
    whitened : (K, 2) residuals / σ.
    chi2 : float, sum of squared whitened residuals.
    dof : int, 2K - 6.
    rms_mm : float, RMS of the in-plane residual distances, mm.
    lam : (K,) crossing distance along each matched rod, mm.
    extents_ok : bool, every matched crossing within its rod (± margin).
    converged : bool; n_iter : int.

    Examples
    --------
    >>> from ctbot.fiducial import builtin_design
    >>> d = builtin_design()
    >>> T = np.eye(4); T[:3, 3] = [20.0, 20.0, -18.0]
    >>> xy, _, _ = predict_spots(d, T)
    >>> r = refine_pose(d, xy, 0.05, np.arange(6), T)
    >>> r.dof, r.residuals_mm.shape, r.extents_ok, bool(np.allclose(r.whitened, r.residuals_mm / 0.05))
    (6, (6, 2), True, True)
    """

    slice_T_fid: np.ndarray
    cov: np.ndarray
    residuals_mm: np.ndarray
    whitened: np.ndarray
    chi2: float
    dof: int
    rms_mm: float
    lam: np.ndarray
    extents_ok: bool
    converged: bool
    n_iter: int

    @property
    def fid_T_slice(self) -> np.ndarray:
        return invert(self.slice_T_fid)


def refine_pose(
    design,
    xy_obs,
    sigma_xy,
    rods,
    slice_T_fid0,
    *,
    max_iter: int = 30,
    extent_margin_mm: float | None = None,
    scale_cov_by_residual: bool = True,
) -> Refinement:
    """Levenberg-Marquardt refinement of ``slice_T_fid`` on matched spots.

    For designs whose rods are all perpendicular to one direction (N-wire layers) the model
    Hessian near the optimum is Newton's (:func:`_newton_hessian`: Gauss-Newton alone
    converges only linearly along such a pose's flat direction); the covariance is always
    the Gauss-Newton ``(JᵀJ)⁻¹`` at the optimum.

    Parameters
    ----------
    design : Design
        The fiducial design.
    xy_obs : array_like, shape (K, 2)
        Observed spot centres, slice mm.
    sigma_xy : array_like, shape (K, 2) or (K,) or scalar
        Centroid standard deviation along slice x and y, mm.
    rods : array_like of int, shape (K,)
        The rod matched to each spot (distinct).
    slice_T_fid0 : array_like, shape (4, 4)
        Starting pose (e.g. from the linear solver).
    max_iter : int
        Iteration limit.
    extent_margin_mm : float, optional
        How far beyond its ends a crossing may lie (default: the rod's radius).
    scale_cov_by_residual : bool
        Multiply the covariance by ``max(1, chi2/dof)`` so that a detector that
        underestimates its noise does not make the pose look better than it is.

    Returns
    -------
    Refinement

    Raises
    ------
    InputError
        Shapes or values wrong, fewer than 3 correspondences, repeated rods.

    Examples
    --------
    Noisy spots from a known pose: the refined pose lies within its own predicted
    uncertainty of the truth.

    >>> from ctbot.fiducial import builtin_design
    >>> d = builtin_design()
    >>> T = np.eye(4); T[:3, 3] = [20.0, 20.0, -18.0]
    >>> xy, _, _ = predict_spots(d, T)
    >>> noisy = xy + np.random.default_rng(0).normal(scale=0.05, size=xy.shape)
    >>> r = refine_pose(d, noisy, 0.05, np.arange(6), se3_exp_update(T, [0.01, 0, 0, 0.3, 0, 0]))
    >>> err = np.linalg.norm(r.slice_T_fid[:3, 3] - T[:3, 3])
    >>> r.converged, bool(err < 4 * np.sqrt(np.trace(r.cov[3:, 3:])))
    (True, True)
    >>> refine_pose(d, xy[:2], 0.05, [0, 1], T)
    Traceback (most recent call last):
    ...
    ctbot.errors.InputError: refinement needs at least 3 matched spots, got 2
    """
    xy = np.asarray(xy_obs, float)
    if xy.ndim != 2 or xy.shape[1] != 2:
        raise InputError(f"`xy_obs` must have shape (K, 2), got {xy.shape}")
    K = len(xy)
    rods = np.asarray(rods, int).reshape(-1)
    if rods.shape != (K,):
        raise InputError(f"`rods` must have shape ({K},), got {rods.shape}")
    if K < 3:
        raise InputError(f"refinement needs at least 3 matched spots, got {K}")
    if len(set(rods.tolist())) != K:
        raise InputError("`rods` must be distinct: one spot per rod")
    if rods.min() < 0 or rods.max() >= len(design.rods):
        raise InputError(f"`rods` must index the design's {len(design.rods)} rods, got {rods.tolist()}")
    if isinstance(sigma_xy, np.ndarray) and sigma_xy.shape == (K, 2) and sigma_xy.dtype == np.float64:
        sig = sigma_xy  # (the matcher's case: read only here, no copy needed)
    else:
        sig = np.broadcast_to(np.asarray(sigma_xy, float).reshape(-1, 1) if np.ndim(sigma_xy) == 1
                              else np.asarray(sigma_xy, float), (K, 2)).astype(float)
    if not np.isfinite(xy).all() or not np.isfinite(sig).all() or (sig <= 0).any():
        raise InputError("`xy_obs` must be finite and `sigma_xy` finite and positive")
    T = np.asarray(slice_T_fid0, float).copy()
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise InputError(f"`slice_T_fid0` must be a finite (4, 4) transform, got shape {T.shape}")
    # Work in the slice frame shifted to the spots' centroid (still z = 0): rotations then
    # turn about the fiducial, not about pixel (0, 0) 100-200 mm away, which decouples
    # rotation from translation (a well-conditioned problem and a meaningful damping).
    c2 = xy.sum(axis=0) / K  # (np.mean's own arithmetic)
    shift = np.eye(4)
    shift[:2, 3] = c2
    xy = xy - c2
    T[:2, 3] -= c2
    L = design.lengths[rods]
    margin = design.diameters[rods] / 2 if extent_margin_mm is None else np.full(K, float(extent_margin_mm))
    sig_lam = float(sig.min()) / 100  # stiffness of the extent penalty (hinge, 100x the spot weight)

    S, Y = design.starts[rods], design.directions[rods]
    inv_sig = 1.0 / sig
    inv_sig2 = inv_sig * inv_sig
    lo, hi = -margin, L + margin
    Jw = np.zeros((K, 2, 6))  # the whitened Jacobian, filled in place at every evaluation
    Jw[:, 0, 3], Jw[:, 1, 4] = inv_sig[:, 0], inv_sig[:, 1]
    Wq = np.ones((K, 3))  # (q_x, q_y, 1) for _newton_hessian
    # Newton's step only where Gauss-Newton needs it: rods all perpendicular to one direction
    # (N-wire layers) leave a pose one nearly flat direction; elsewhere (the CT cubes, the
    # Z-frame) Gauss-Newton converges in ~4 iterations and the extra terms would only cost
    fam = getattr(design, "family_normal", False)
    newton = (fam is not None) if fam is not False else family_normal(design.directions) is not None

    def cost_terms(T):
        # _crossings_and_jacobian and whitened_terms fused (the same numbers), writing the
        # whitened rows directly; the extent hinge (rare) through whitened_terms
        Rt = T[:3, :3].T
        p = S @ Rt + T[:3, 3]
        d = Y @ Rt
        dz = d[:, 2]
        if np.abs(dz).min() < _MIN_DZ:
            return None
        lam = -p[:, 2] / dz
        q = p[:, :2] + lam[:, None] * d[:, :2]
        if ((lam > hi) | (lam < lo)).any():
            r, J, lam, Jlam = _crossings_and_jacobian(T, S, Y, xy)
            return whitened_terms(r, J, lam, Jlam, inv_sig, lo, hi, sig_lam)
        ab = d[:, :2] / dz[:, None]
        abw = ab * inv_sig
        qv = q[:, ::-1] * _FLIP  # (-q_y, q_x)
        Jw[:, :, :2] = abw[:, :, None] * qv[:, None, :]  # (-a q_y, a q_x), (-b q_y, b q_x), whitened
        Jw[:, :, 2] = qv * inv_sig
        Jw[:, :, 5] = -abw
        r = q - xy
        w = (r * inv_sig).reshape(-1)
        J2 = Jw.reshape(-1, 6).copy()
        H = J2.T @ J2
        g = J2.T @ w
        if newton:
            H = _newton_hessian(H, g, q, ab, r * inv_sig2, Wq)
        return float(w @ w), H, g, w, J2, r, lam

    if _compiled.active():  # the same loop compiled (ctbot/_compiled.py); the numpy one is its reference
        T, status, it, r, lam, w, Jw = _compiled.lm_refine(T, S, Y, xy, inv_sig, lo, hi, sig_lam, newton,
                                                            _NEWTON_NEAR, _CURVATURE, max_iter, _CONVERGED)
        terms = (None, None, None, w, Jw, r, lam) if status >= 0 else None
        converged = status == 1
    else:
        terms = cost_terms(T)
        if terms is not None:
            T, terms, converged, it = levenberg_marquardt(T, terms, cost_terms, max_iter)
    if terms is None:
        raise RegistrationError("a matched rod lies in the slice plane at the starting pose: no crossing")
    cost, H, g, w, Jw, r, lam = terms
    H = Jw.T @ Jw
    try:
        cov = np.linalg.inv(H)
    except np.linalg.LinAlgError:
        cov = np.full((6, 6), np.inf)
    # back to the slice frame: the pose, and the covariance of the perturbation about its origin
    T = shift @ T
    Ad = adjoint(shift)
    cov = Ad @ cov @ Ad.T if np.isfinite(cov).all() else np.full((6, 6), np.inf)  # singular: unknown pose
    dof = 2 * K - 6
    chi2 = float(w @ w)
    if scale_cov_by_residual and dof > 0:
        cov = cov * max(1.0, chi2 / dof)
    extents_ok = bool(((lam >= -margin - 1e-9) & (lam <= L + margin + 1e-9)).all())
    return Refinement(
        slice_T_fid=T,
        cov=cov,
        residuals_mm=r,
        whitened=(r / sig),
        chi2=chi2,
        dof=dof,
        rms_mm=math.sqrt(float(np.einsum("ij,ij->", r, r)) / K),
        lam=lam,
        extents_ok=extents_ok,
        converged=converged,
        n_iter=it,
    )


def deleted_residuals(design, slice_T_fid, rods, xy_obs, sigma_xy) -> np.ndarray:
    """Each matched spot's squared deleted (leave-one-out) residual, in units of its noise.

    For the weighted least-squares fit linearised at ``slice_T_fid`` (whitened Jacobian
    A, hat matrix ``H = A (AᵀA)⁻¹ Aᵀ``), spot i's residual had it been left out of the
    fit is ``(I - H_ii)⁻¹ e_i`` and ``t_i = e_iᵀ (I - H_ii)⁻¹ e_i`` follows χ² with 2
    degrees of freedom when the spot is where the noise model says. A spot biased by a
    merged neighbour or a streak pulls the fit towards itself and hides in its ordinary
    residual, not in this one.

    Parameters
    ----------
    design : Design
        The fiducial design.
    slice_T_fid : array_like, shape (4, 4)
        The fitted pose, mm.
    rods : array_like of int, shape (K,)
        The rod of each spot.
    xy_obs : array_like, shape (K, 2)
        Spot centres, slice mm.
    sigma_xy : array_like, shape (K, 2) or (K,)
        Their standard deviations, mm.

    Returns
    -------
    ndarray, shape (K,)
        ``t_i`` (inf where a spot is needed to determine the pose at all: H_ii ≈ I).

    Examples
    --------
    One spot moved by 1 mm (20 σ) stands out:

    >>> from ctbot.fiducial import builtin_design
    >>> d = builtin_design()
    >>> T = np.eye(4); T[:3, 3] = [20.0, 20.0, -18.0]
    >>> xy, _, _ = predict_spots(d, T)
    >>> xy[2] += [1.0, 0.0]
    >>> fit = refine_pose(d, xy, 0.05, np.arange(6), T)
    >>> t = deleted_residuals(d, fit.slice_T_fid, np.arange(6), xy, np.full(6, 0.05))
    >>> int(np.argmax(t)), bool(t[2] > 100)
    (2, True)
    """
    rods = np.asarray(rods, int)
    K = len(rods)
    sig = np.broadcast_to(np.asarray(sigma_xy, float).reshape(-1, 1) if np.ndim(sigma_xy) == 1 else np.asarray(sigma_xy, float), (K, 2))
    S, Y, _ = _rod_arrays(design)
    S, Y = S[rods], Y[rods]
    T, xy = np.asarray(slice_T_fid, float), np.asarray(xy_obs, float)
    # the matcher tests each refined labelling and register_spots its winner again, on the
    # same numbers: the last few answers are kept, keyed by every input they depend on
    key = b"".join(np.ascontiguousarray(a).tobytes() for a in (S, Y, T, xy, sig)) + bytes(str(xy.shape), "ascii")
    hit = _DELETED.get(key)
    if hit is not None:
        return hit.copy()
    r, J, lam, _ = _crossings_and_jacobian(T, S, Y, xy)
    if r is None:
        bad = [design.rods[i].id for i in rods[lam]]
        raise RegistrationError(f"rod(s) {', '.join(bad)} lie in the slice plane at this pose: no crossing")
    e = (r / sig).reshape(-1)
    A = (J / sig[:, :, None]).reshape(-1, 6)
    out = block_deleted_residuals(A, e, np.repeat(np.arange(K), 2))
    if len(_DELETED) >= 16:
        _DELETED.pop(next(iter(_DELETED)))
    _DELETED[key] = out.copy()
    return out


_DELETED: dict = {}  # deleted_residuals' inputs -> its answer, the last 16


def block_deleted_residuals(A, e, block) -> np.ndarray:
    """Deleted (leave-one-block-out) residual statistic of each block of a linearised fit.

    For whitened rows ``A`` (n, p) and residuals ``e`` (n,), block b (rows ``R_b``) gives
    ``t_b = e_bᵀ (I - H_bb)⁻¹ e_b`` with ``H = A (AᵀA)⁻¹ Aᵀ``: χ² with ``|R_b|``
    degrees of freedom when the block is where the noise model says. A block is one
    spot (2 rows) in :func:`deleted_residuals`, one slice in a joint registration.

    Parameters
    ----------
    A : array_like, shape (n, p)
        Whitened Jacobian.
    e : array_like, shape (n,)
        Whitened residuals.
    block : array_like of int, shape (n,)
        Block label of each row, 0 .. B-1.

    Returns
    -------
    ndarray, shape (B,)
        ``t_b``; inf where the block is needed to determine the fit at all (H_bb ≈ I).

    Examples
    --------
    Fitting a constant to 1, 1, 1, 5: left out, the last point lies 4 / sqrt(1 + 1/3) σ off.

    >>> A = np.ones((4, 1)); y = np.array([1.0, 1, 1, 5])
    >>> e = y - A @ np.linalg.lstsq(A, y, rcond=None)[0]
    >>> t = block_deleted_residuals(A, e, np.arange(4))
    >>> bool(np.isclose(t[3], 16 / (4 / 3))), bool(np.allclose(t[:3], t[0]))
    (True, True)
    """
    A = np.asarray(A, float)
    e = np.asarray(e, float).reshape(-1)
    block = np.asarray(block, int).reshape(-1)
    B = int(block.max()) + 1 if block.size else 0
    try:
        G = np.linalg.inv(A.T @ A)
    except np.linalg.LinAlgError:
        return np.full(B, np.inf)
    out = np.full(B, np.inf)
    n = len(block)
    if B and n % B == 0 and np.array_equal(block, np.repeat(np.arange(B), n // B)):
        # equal, consecutive blocks (a spot's two rows): all blocks in one batched pass
        s = n // B
        Ab = A.reshape(B, s, -1)
        eb = e.reshape(B, s)
        M = np.eye(s) - Ab @ G @ np.swapaxes(Ab, 1, 2)
        if s == 2:
            # a spot's 2 x 2 blocks in closed form (np.linalg.cond's SVD and the batched solve
            # cost ~40 µs of fixed overhead): the singular values from the trace and
            # determinant of MᵀM, and eᵀ M⁻¹ e by the adjugate
            a, b, c, d = M[:, 0, 0], M[:, 0, 1], M[:, 1, 0], M[:, 1, 1]
            det = a * d - b * c
            ss = a * a + b * b + c * c + d * d
            disc = np.sqrt(np.maximum(ss * ss - 4 * det * det, 0.0))
            s_min2, s_max2 = np.maximum(ss - disc, 0.0) / 2, (ss + disc) / 2
            ok = s_max2 < 1e16 * s_min2  # cond < 1e8
            e0, e1 = eb[:, 0], eb[:, 1]
            with np.errstate(divide="ignore", invalid="ignore"):
                t = (e0 * (d * e0 - b * e1) + e1 * (a * e1 - c * e0)) / det
            out[ok] = t[ok]
            return out
        ok = np.linalg.cond(M) < 1e8
        if ok.any():
            out[ok] = np.einsum("bi,bi->b", eb[ok], np.linalg.solve(M[ok], eb[ok][..., None])[..., 0])
        return out
    for b in range(B):
        rows = block == b
        Ab = A[rows]
        M = np.eye(len(Ab)) - Ab @ G @ Ab.T
        if len(Ab) and np.linalg.cond(M) < 1e8:
            out[b] = float(e[rows] @ np.linalg.solve(M, e[rows]))
    return out


def point_covariance(cov, slice_T_fid, points_fid) -> np.ndarray:
    """3x3 covariance (slice frame, mm²) of fid points mapped by the estimated pose.

    Parameters
    ----------
    cov : array_like, shape (6, 6)
        Covariance of ξ (ω rad, v mm), slice frame.
    slice_T_fid : array_like, shape (4, 4)
        The estimated pose, mm.
    points_fid : array_like, shape (P, 3)
        Points, mm, ``fid`` frame.

    Returns
    -------
    ndarray, shape (P, 3, 3)
        mm², slice frame.

    Examples
    --------
    A pure translation uncertainty is the same everywhere; a rotation one grows with the
    distance from the rotation centre:

    >>> C = np.diag([0, 0, 0, 0.04, 0.04, 0.01])
    >>> point_covariance(C, np.eye(4), [[0, 0, 0], [100.0, 0, 0]])[1].diagonal().round(9).tolist()
    [0.04, 0.04, 0.01]
    >>> Cr = np.diag([0, 0, 1e-6, 0, 0, 0])       # 1 mrad about slice z
    >>> point_covariance(Cr, np.eye(4), [[100.0, 0, 0]])[0].diagonal().round(9).tolist()
    [0.0, 0.01, 0.0]
    """
    pts = np.asarray(points_fid, float).reshape(-1, 3)
    T = np.asarray(slice_T_fid, float)
    p = pts @ T[:3, :3].T + T[:3, 3]
    Jp = np.zeros((len(p), 3, 6))  # ∂p/∂ξ = [-[p]x, I]
    Jp[:, :, :3] = -skew(p)
    Jp[:, 0, 3] = Jp[:, 1, 4] = Jp[:, 2, 5] = 1.0
    return Jp @ np.asarray(cov, float) @ Jp.transpose(0, 2, 1)


def predicted_tre(cov, slice_T_fid, points_fid) -> np.ndarray:
    """Predicted RMS target registration error (mm) at fid points, shape (P,).

    ``sqrt(trace Σ_p)``: the root-mean-square 3-D distance between where the point
    truly is and where the estimated pose puts it.

    Parameters
    ----------
    cov : array_like, shape (6, 6)
        Covariance of ξ (ω rad, v mm), slice frame.
    slice_T_fid : array_like, shape (4, 4)
        The estimated pose, mm.
    points_fid : array_like, shape (P, 3)
        Targets, mm, ``fid`` frame.

    Returns
    -------
    ndarray, shape (P,)
        mm.

    Examples
    --------
    >>> predicted_tre(np.diag([0, 0, 0, 0.04, 0.04, 0.01]), np.eye(4), [[0, 0, 0], [5.0, 5, 5]]).round(9).tolist()
    [0.3, 0.3]
    """
    C = point_covariance(cov, slice_T_fid, points_fid)
    return np.sqrt(np.maximum(np.trace(C, axis1=1, axis2=2), 0.0))


def crb(design, slice_T_fid, sigma_xy, *, rods=None) -> np.ndarray:
    """Cramér–Rao bound on the covariance of ξ for a design, a true pose and a noise.

    Every rod that crosses the slice (or the given ``rods``) contributes a spot at
    its true crossing with centroid noise ``sigma_xy``.

    Parameters
    ----------
    design : Design
        The fiducial design.
    slice_T_fid : array_like, shape (4, 4)
        The true pose, mm.
    sigma_xy : float or array_like, shape (2,)
        Centroid noise, mm; scalar or (slice x, slice y).
    rods : array_like of int, optional
        The rods that make spots (default: every rod that crosses the slice).

    Returns
    -------
    ndarray, shape (6, 6)
        The inverse Fisher information (ξ = (ω rad, v mm), slice frame); ``inf`` entries
        when fewer than 3 rods cross or the pose is unobservable.

    Examples
    --------
    The bound scales with the noise variance:

    >>> from ctbot.fiducial import builtin_design
    >>> d = builtin_design()
    >>> T = np.eye(4); T[:3, 3] = [20.0, 20.0, -18.0]
    >>> bool(np.allclose(crb(d, T, 0.1), 4 * crb(d, T, 0.05)))
    True
    >>> bool(np.isinf(crb(d, T, 0.05, rods=[0, 1])).all())
    True
    """
    xy, _, inside = predict_spots(design, slice_T_fid)
    idx = np.flatnonzero(inside) if rods is None else np.asarray(rods, int)
    if len(idx) < 3:
        return np.full((6, 6), np.inf)
    _, J, _, _ = residuals_and_jacobian(design, slice_T_fid, idx, xy[idx])
    sig = np.broadcast_to(np.asarray(sigma_xy, float), (2,))
    Jw = (J / sig[None, :, None]).reshape(-1, 6)
    F = Jw.T @ Jw
    s = np.linalg.svd(F, compute_uv=False)
    if s[-1] < 1e-12 * s[0]:
        return np.full((6, 6), np.inf)
    return np.linalg.inv(F)


@dataclass
class JointRefinement:
    """Result of :func:`refine_joint`.

    Attributes
    ----------
    patient_T_x : (4, 4) refined pose of the design's frame (``fid``, or ``base`` for a set).
    cov : (6, 6) covariance of the left perturbation ξ = (ω rad, v mm), patient frame.
    residuals_mm : list of (K_k, 2) per slice, predicted - observed, slice mm.
    whitened : (2 ΣK_k,) whitened residuals, slice by slice.
    jacobian : (2 ΣK_k, 6) whitened Jacobian w.r.t. ξ about the design's centre.
    chi2, dof (2 ΣK_k - 6), rms_mm; converged, n_iter.

    Examples
    --------
    Two axial slices 4 mm apart, exact spots:

    >>> from ctbot.fiducial import builtin_design
    >>> d = builtin_design()
    >>> truth = np.eye(4); truth[:3, 3] = [-15.0, -15.0, -20.0]      # patient_T_fid
    >>> views = []
    >>> for z in (-2.0, 2.0):
    ...     P = np.eye(4); P[2, 3] = z
    ...     xy, _, inside = predict_spots(d, np.linalg.inv(P) @ truth)
    ...     views.append((P, np.flatnonzero(inside), xy[inside], np.full((int(inside.sum()), 2), 0.02)))
    >>> jr = refine_joint(d, views, truth)
    >>> [r.shape for r in jr.residuals_mm], jr.jacobian.shape, jr.dof == 2 * sum(len(r) for r in jr.residuals_mm) - 6
    ([(6, 2), (6, 2)], (24, 6), True)
    >>> jr.converged, bool(jr.rms_mm < 1e-9)
    (True, True)
    """

    patient_T_x: np.ndarray
    cov: np.ndarray
    residuals_mm: list
    whitened: np.ndarray
    jacobian: np.ndarray
    chi2: float
    dof: int
    rms_mm: float
    converged: bool
    n_iter: int


def refine_joint(design, slices, patient_T_x0, *, max_iter: int = 30,
                 scale_cov_by_residual: bool = True) -> JointRefinement:
    """One pose from matched spots in several slices (Levenberg-Marquardt over SE(3)).

    Slice k has its own geometry ``patient_T_slice`` and its own spots; the rods cut it
    at ``slice_T_x = inv(patient_T_slice) @ patient_T_x``, so every slice's residuals
    (as in :func:`refine_pose`, extent hinge included) depend on the one unknown
    ``patient_T_x``. The covariance is that of the maximum-likelihood estimate from all
    spots together — not an average of per-slice poses.

    Parameters
    ----------
    design : Design
        In the frame ``x`` of the pose (a fiducial set's union design: ``base``).
    slices : list of (patient_T_slice (4, 4), rods (K,) int, xy_obs (K, 2) slice mm,
        sigma_xy (K, 2) mm)
        Slices without spots (K = 0) are allowed and ignored.
    patient_T_x0 : (4, 4) starting pose.

    Raises
    ------
    InputError
        Shapes wrong, fewer than 3 spots in all, a rod matched twice in one slice.
    RegistrationError
        A matched rod lies in a slice plane at the starting pose.

    Examples
    --------
    >>> import numpy as np
    >>> from ctbot.fiducial import builtin_design
    >>> d = builtin_design()
    >>> truth = np.eye(4); truth[:3, 3] = [-15.0, -15.0, -20.0]      # patient_T_fid
    >>> views = []
    >>> for z in (-2.0, 0.0, 2.0):                                     # three axial slices
    ...     P = np.eye(4); P[2, 3] = z
    ...     xy, _, inside = predict_spots(d, np.linalg.inv(P) @ truth)
    ...     views.append((P, np.flatnonzero(inside), xy[inside], np.full((int(inside.sum()), 2), 0.02)))
    >>> start = truth.copy(); start[:3, 3] += [0.3, -0.2, 0.4]
    >>> j = refine_joint(d, views, start)
    >>> bool(np.allclose(j.patient_T_x, truth, atol=1e-6)), j.dof
    (True, 30)
    """
    B = np.asarray(patient_T_x0, float)
    if B.shape != (4, 4) or not np.all(np.isfinite(B)):
        raise InputError(f"`patient_T_x0` must be a finite (4, 4) transform, got shape {B.shape}")
    # perturb about the design's centre in the patient frame: rotation decoupled from translation
    C = np.eye(4)
    C[:3, 3] = B[:3, :3] @ design.centre() + B[:3, 3]
    Cinv = np.eye(4)
    Cinv[:3, 3] = -C[:3, 3]
    groups = []
    for k, item in enumerate(slices):
        try:
            P, rods, xy, sig = item
        except (TypeError, ValueError):
            raise InputError(f"slice {k}: expected (patient_T_slice, rods, xy_obs, sigma_xy)") from None
        P = np.asarray(P, float)
        rods = np.asarray(rods, int).reshape(-1)
        xy = np.asarray(xy, float).reshape(-1, 2)
        sig = np.broadcast_to(np.asarray(sig, float), xy.shape).astype(float)
        if P.shape != (4, 4) or not np.all(np.isfinite(P)):
            raise InputError(f"slice {k}: `patient_T_slice` must be a finite (4, 4) matrix")
        if len(rods) != len(xy):
            raise InputError(f"slice {k}: {len(rods)} rods for {len(xy)} spots")
        if len(set(rods.tolist())) != len(rods):
            raise InputError(f"slice {k}: a rod is matched to two spots")
        if np.any(rods < 0) or np.any(rods >= len(design.rods)):
            raise InputError(f"slice {k}: `rods` must index the design's {len(design.rods)} rods")
        if not np.all(np.isfinite(xy)) or not np.all(np.isfinite(sig)) or np.any(sig <= 0):
            raise InputError(f"slice {k}: spots must be finite and sigma finite and positive")
        if len(rods):
            Q = invert(P) @ C  # slice <- centred patient frame
            groups.append((Q, adjoint(Q), design.starts[rods], design.directions[rods], xy, 1.0 / sig,
                           -design.diameters[rods] / 2, design.lengths[rods] + design.diameters[rods] / 2,
                           float(np.min(sig)) / 100))
    n_spots = sum(len(g[4]) for g in groups)
    if n_spots < 3:
        raise InputError(f"a joint refinement needs at least 3 matched spots, got {n_spots}")

    def cost_terms(Bc):
        parts = []
        for Q, Ad, S, Y, xy, inv_sig, lo, hi, sig_lam in groups:
            r, J, lam, Jlam = _crossings_and_jacobian(Q @ Bc, S, Y, xy)
            if r is None:
                return None
            parts.append(whitened_terms(r, J @ Ad, lam, Jlam @ Ad, inv_sig, lo, hi, sig_lam))
        return (sum(p[0] for p in parts), sum(p[1] for p in parts), sum(p[2] for p in parts),
                np.concatenate([p[3] for p in parts]), np.vstack([p[4] for p in parts]), [p[5] for p in parts])

    Bc = Cinv @ B
    terms = cost_terms(Bc)
    if terms is None:
        raise RegistrationError("a matched rod lies in a slice plane at the starting pose: no crossing")
    Bc, terms, converged, it = levenberg_marquardt(Bc, terms, cost_terms, max_iter)
    _, _, _, w, Jw, r = terms
    try:
        N_inv = np.linalg.inv(Jw.T @ Jw)
    except np.linalg.LinAlgError:
        N_inv = np.full((6, 6), np.inf)
    dof = 2 * n_spots - 6
    chi2 = float(w @ w)
    cov = N_inv * (max(1.0, chi2 / dof) if scale_cov_by_residual and dof > 0 else 1.0)
    Ad = adjoint(C)
    cov = Ad @ cov @ Ad.T if np.all(np.isfinite(cov)) else np.full((6, 6), np.inf)
    dist = np.concatenate([np.linalg.norm(x, axis=1) for x in r])
    res, k = [], 0
    for item in slices:
        if len(np.asarray(item[1]).reshape(-1)):
            res.append(r[k])
            k += 1
        else:
            res.append(np.zeros((0, 2)))
    return JointRefinement(C @ Bc, cov, res, w, Jw, chi2, dof, float(np.sqrt(np.mean(dist**2))), converged, it)

