"""The paper's linear pose solvers from rod/spot correspondences (Eqs. 11-18).

A spot at slice coordinates ``(x, y, 0)`` (mm; anisotropic pixels are already
scaled, so the paper's ``S_I`` is the identity here) lies on rod *i* with Plücker
coordinates ``(y_i, w_i)`` (``fid`` frame) when

    w_i = [y_i]x (x r1 + y r2 + t)                              (paper Eq. 11)

where ``fid_T_slice = [[r1 r2 r1×r2 t], [0 0 0 1]]``. That is linear in the nine
unknowns ``(r1, r2, t)``. ``[y_i]x`` has rank 2, so we use the two equivalent rows
``e_k . (x r1 + y r2 + t) = e_k . o_i`` (``e_1, e_2`` orthonormal and orthogonal to
``y_i``, ``o_i`` any point of the rod): the same equations without the redundant row.

Numerics: spots are centred on their mean and both the slice and the fid
coordinates are divided by one length scale, so the nine unknowns are all of order 1
and singular values compare across columns (without it ``t`` columns, in hundreds of
mm, would dominate the conditioning test).

**4-point minimal solver** (:func:`solve_minimal`, paper §2.4). The 8 × 9 system
has a one-parameter family of solutions ``x(γ) = x0 + γ v`` (SVD: ``x0`` the
minimum-norm solution, ``v`` the null vector). The paper fixes γ with *one* of the
three quadratic constraints (Eq. 18) and picks one of its two roots. That is
fragile: near-degenerate data make that particular quadratic flat or its roots
complex, and the root test ``|x_i| <= 1`` does not separate them in general. We
instead choose γ to satisfy **all three constraints jointly in least squares**:
``f(γ) = (|r1|²-1)² + (|r2|²-1)² + 2 (r1·r2)²`` is a quartic whose stationary
points are the real roots of a cubic; the global minimiser is taken. On exact data
``f = 0`` at the true γ (the common root of all three quadratics), so the choice is
exact; with noise it is the best compromise rather than an arbitrary root of one
equation. Then ``R = [r1 r2 r1×r2]`` is projected on the nearest rotation (SVD,
det +1) and ``t`` re-solved by least squares with ``R`` fixed.

**N-point solver** (:func:`solve_linear`, paper §2.5): least squares for the 9
unknowns, nearest rotation, ``t`` re-solved.

**Degeneracy.** Parallel rods, three coplanar rods or collinear spots drop the
rank. We test the singular values of the normalised system: the 8th (minimal) or
9th (N points) singular value over the largest must exceed ``cond_tol`` (default
1e-6 relative: far below any usable sample, far above round-off), and the null vector
must move the rotation (else γ is unobservable). Failing samples raise
:class:`~ctbot.errors.DegenerateError`.

Examples
--------
>>> import numpy as np
>>> from ctbot.fiducial import builtin_design
>>> from ctbot.registration.linear import solve_linear
>>> d = builtin_design()
>>> fid_T_slice = np.eye(4); fid_T_slice[:3, 3] = [-20.0, -20.0, 18.0]
>>> xy, inside, _ = d.intersect_plane(fid_T_slice)
>>> T = solve_linear(xy, d.starts, d.directions)
>>> bool(np.allclose(T, fid_T_slice, atol=1e-9))
True
"""

from __future__ import annotations


import numpy as np

from ctbot.errors import DegenerateError, InputError
from ctbot import _compiled

__all__ = [
    "solve_minimal",
    "solve_linear",
    "solve_minimal_batch",
    "nearest_rotation",
    "perpendicular_basis",
    "family_rank",
    "family_normal",
    "minimal_set_size",
    "solve_planar_batch",
    "DEFAULT_COND_TOL",
]

DEFAULT_COND_TOL = 1e-6
# a second root of the constraint quartic is a solution too when its violation is this small
# (normalised units; noise of 0.1 mm on a 20 mm spread gives violations ~1e-4)
_SECOND_ROOT_TOL = 1e-3


def nearest_rotation(M) -> np.ndarray:
    """Nearest proper rotation (Frobenius norm) to ``M``, shape (..., 3, 3), by SVD.

    Parameters
    ----------
    M : array_like, shape (..., 3, 3)
        Any real matrices (a noisy rotation estimate).

    Returns
    -------
    ndarray, shape (..., 3, 3)
        Orthonormal with determinant +1.

    Examples
    --------
    >>> R = nearest_rotation([[1.0, 0.1, 0], [-0.1, 1.0, 0], [0, 0, 1.2]])
    >>> bool(np.allclose(R @ R.T, np.eye(3))), round(float(np.linalg.det(R)), 12)
    (True, 1.0)
    >>> nearest_rotation(np.diag([1.0, 1, -1])).round(12).tolist()[2][2] > 0   # never a reflection
    True
    """
    M = np.asarray(M, float)
    U, _, Vt = np.linalg.svd(M)
    d = np.sign(np.linalg.det(U @ Vt))
    d = np.where(d == 0, 1.0, d)
    U = U.copy()
    U[..., :, 2] *= d[..., None]
    return U @ Vt


def cross3(a, b) -> np.ndarray:
    """``np.cross`` for (..., 3) arrays, several times faster on small batches."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def _orthonormal_pairs(r1, r2):
    """Rotations [q1 q2 q1×q2] with (q1, q2) the nearest orthonormal pair to (r1, r2), batched.

    Polar factor of the 3 × 2 matrix M = [r1 r2]: M (MᵀM)^(-1/2), in closed form for
    the 2 × 2 Gram matrix (cheaper than a batched 3 × 3 SVD).
    """
    a = np.sum(r1 * r1, -1)
    b = np.sum(r1 * r2, -1)
    c = np.sum(r2 * r2, -1)
    # inverse square root of [[a, b], [b, c]]: sqrt(G) = (G + sqrt(det) I) / sqrt(tr + 2 sqrt(det))
    det = np.maximum(a * c - b * b, 1e-300)
    sd = np.sqrt(det)
    st = np.sqrt(a + c + 2 * sd)
    # sqrt(G) = [[a + sd, b], [b, c + sd]] / st ; its inverse:
    m11, m12, m22 = (a + sd) / st, b / st, (c + sd) / st
    idet = 1.0 / (m11 * m22 - m12 * m12)
    i11, i12, i22 = m22 * idet, -m12 * idet, m11 * idet
    q1 = r1 * i11[..., None] + r2 * i12[..., None]
    q2 = r1 * i12[..., None] + r2 * i22[..., None]
    return np.stack([q1, q2, cross3(q1, q2)], axis=-1)


def perpendicular_basis(y) -> np.ndarray:
    """Two orthonormal vectors orthogonal to each unit direction ``y`` (M, 3) -> (M, 2, 3).

    Parameters
    ----------
    y : array_like, shape (M, 3) or (3,)
        Unit rod directions (any frame).

    Returns
    -------
    ndarray, shape (M, 2, 3)
        ``e1, e2`` with ``(e1, e2, y)`` orthonormal and right-handed.

    Examples
    --------
    >>> y = np.array([[0, 0, 1.0], [0.6, 0.8, 0]])
    >>> B = perpendicular_basis(y)
    >>> bool(np.allclose(np.einsum("mkj,mj->mk", B, y), 0)), bool(np.allclose(np.cross(B[:, 0], B[:, 1]), y))
    (True, True)
    """
    y = np.asarray(y, float).reshape(-1, 3)
    # pick the coordinate axis least aligned with y
    k = np.argmin(np.abs(y), axis=1)
    a = np.zeros_like(y)
    a[np.arange(len(y)), k] = 1.0
    e1 = cross3(y, a)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = cross3(y, e1)
    return np.stack([e1, e2], axis=1)


def _check_inputs(xy, points, dirs, min_n: int):
    xy = np.asarray(xy, float)
    points = np.asarray(points, float)
    dirs = np.asarray(dirs, float)
    if xy.ndim != 2 or xy.shape[1] != 2:
        raise InputError(f"`xy_slice` must have shape (N, 2), got {xy.shape}")
    n = len(xy)
    if points.shape != (n, 3):
        raise InputError(f"`rod_points` must have shape ({n}, 3) to match `xy_slice`, got {points.shape}")
    if dirs.shape != (n, 3):
        raise InputError(f"`rod_dirs` must have shape ({n}, 3) to match `xy_slice`, got {dirs.shape}")
    if n < min_n:
        raise InputError(f"need at least {min_n} correspondences, got {n}")
    for name, a in (("xy_slice", xy), ("rod_points", points), ("rod_dirs", dirs)):
        if not np.all(np.isfinite(a)):
            raise InputError(f"`{name}` contains NaN or infinite values")
    nd = np.linalg.norm(dirs, axis=1)
    if np.any(nd < 1e-12):
        raise InputError("`rod_dirs` contains a zero vector")
    return xy, points, dirs / nd[:, None]


def _check_batch(xy, rod_points, rod_dirs, min_s: int):
    """Batch inputs as float arrays (K, s, 2), (K, s, 3), (K, s, 3) with s >= ``min_s``."""
    xy = np.asarray(xy, float)
    P = np.asarray(rod_points, float)
    Y = np.asarray(rod_dirs, float)
    K = len(xy)
    ns = xy.shape[1] if xy.ndim == 3 else 0
    if ns < min_s or xy.shape != (K, ns, 2) or P.shape != (K, ns, 3) or Y.shape != (K, ns, 3):
        raise InputError(
            f"batch shapes must be (K, s, 2), (K, s, 3), (K, s, 3) with s >= {min_s}; got {xy.shape}, {P.shape}, "
            f"{Y.shape}"
        )
    return xy, P, Y


def _system(xy, points, dirs):
    """Normalised 2N x 9 system and the normalisation (c_xy, o_fid, s)."""
    c = xy.mean(axis=0)
    o = points.mean(axis=0)
    s = max(np.sqrt(np.mean(np.sum((xy - c) ** 2, axis=1))), 1e-9)
    u = (xy - c) / s
    p = (points - o) / s
    E = perpendicular_basis(dirs)  # (N, 2, 3)
    A = np.concatenate([u[:, 0, None, None] * E, u[:, 1, None, None] * E, E], axis=2).reshape(-1, 9)
    b = np.einsum("nkj,nj->nk", E, p).reshape(-1)
    return A, b, c, o, s


def _denormalise(R, tn, c, o, s) -> np.ndarray:
    """fid_T_slice from rotation and normalised translation.

    Normalised model: (p - o)/s = u r1 + v r2 + tn with u = (x - c)/s, so
    p = x r1 + y r2 + (o + s tn - c_x r1 - c_y r2).
    """
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = o + s * tn - c[0] * R[:, 0] - c[1] * R[:, 1]
    return T


def _solve_t(A, b, R):
    """Least-squares normalised translation with the rotation fixed."""
    r12 = np.concatenate([R[:, 0], R[:, 1]])
    rhs = b - A[:, :6] @ r12
    return np.linalg.lstsq(A[:, 6:], rhs, rcond=None)[0]


_W = np.array([1.0, 1.0, 2.0])  # weights of the constraints |r1|² = 1, |r2|² = 1, r1·r2 = 0
_TARGET = np.array([1.0, 1.0, 0.0])
_II, _JJ = [0, 1, 0], [0, 1, 1]  # the constraints as pairs of columns (r_i · r_j)


def _monic_cubic_roots(a) -> np.ndarray:
    """Real parts of the roots of γ³ + a[:, 0] γ² + a[:, 1] γ + a[:, 2], shape (K, 3) -> (K, 3).

    Cardano / trigonometric closed form, vectorised over all K cubics at once (a
    cluttered slice gives hundreds of hypotheses; per-cubic LAPACK eigenvalue calls cost
    2.4x more there, and about the same for a few). A complex pair contributes its real
    part twice, a harmless extra candidate; the caller polishes every root with Newton
    steps.
    """
    B, C, D = a[:, 0], a[:, 1], a[:, 2]
    p = C - B * B / 3
    q = 2 * (B * B * B) / 27 - B * C / 3 + D
    p3 = p / 3
    disc = (q / 2) ** 2 + p3 * p3 * p3
    shift = -B / 3
    one = disc > 0
    n_one = int(np.count_nonzero(one))
    if n_one == 0:  # (one form only where all the cubics take it: the same numbers, half the calls)
        return _cubic_trig(p, q, shift)
    if n_one == len(disc):
        return _cubic_cardano(q, disc, shift)
    return np.where(one[:, None], _cubic_cardano(q, disc, shift), _cubic_trig(p, q, shift))


def _cubic_trig(p, q, shift):
    """:func:`_monic_cubic_roots` where the three roots are real: the trigonometric form."""
    # three real roots (disc <= 0): trigonometric form
    m = 2 * np.sqrt(np.maximum(-p / 3, 0.0))
    with np.errstate(invalid="ignore", divide="ignore"):
        arg = np.where(m > 0, 3 * q / (np.where(m > 0, m, 1.0) * p), 0.0)
    theta = np.arccos(np.clip(arg, -1, 1)) / 3
    return m[:, None] * np.cos(theta[:, None] - _THIRDS) + shift[:, None]


_THIRDS = 2 * np.pi / 3 * np.arange(3)


def _cubic_cardano(q, disc, shift):
    """:func:`_monic_cubic_roots` with one real root: Cardano, and the complex pair's real part."""
    sd = np.sqrt(np.maximum(disc, 0.0))
    u, w = np.cbrt(-q / 2 + sd), np.cbrt(-q / 2 - sd)
    re = -(u + w) / 2 + shift
    return np.stack([u + w + shift, re, re], axis=1)


def _best_gamma(x0, v):
    """γ minimising the squared violation of all three orthonormality constraints.

    Works on the last axis; x0, v shape (..., 9). Returns the two best local
    minima γ (..., 2) and f(γ) (..., 2), best first (f = inf when there is no
    distinct second minimum). Some samples (e.g. two rods parallel, as in Z-frames)
    have two exact solutions, mirror tilts of the slice: both have f = 0.

    With x = x0 + γ v, each constraint is a quadratic α γ² + β γ + κ in γ, and
    f = Σ w (α γ² + β γ + κ)² a quartic. Its stationary points are the roots of the
    cubic f′, in closed form for all samples at once (:func:`_monic_cubic_roots`), then
    polished by Newton steps on f′.
    """
    shape = x0.shape[:-1]
    x0, v = x0.reshape(-1, 9), v.reshape(-1, 9)
    K = len(x0)
    X = np.concatenate([x0[:, :6], v[:, :6]], axis=1).reshape(K, 4, 3)  # rows x0_r1, x0_r2, v_r1, v_r2
    # all dot products [p][q] x_p,ri · x_q,rj from one Gram matrix, then the 3 constraint pairs (i, j)
    D = (X @ X.transpose(0, 2, 1)).reshape(K, 2, 2, 2, 2).transpose(0, 1, 3, 2, 4)[..., _II, _JJ]  # (K, 2, 2, 3)
    al = D[:, 1, 1]
    be = D[:, 0, 1] + D[:, 1, 0]
    ka = D[:, 0, 0] - _TARGET
    # f = Σ_c w_c (α γ² + β γ + κ)²: quartic coefficients, highest first (K, 5)
    C = np.einsum("kcp,c->kp", np.stack([al * al, 2 * al * be, be * be + 2 * al * ka, 2 * be * ka, ka * ka],
                                        axis=-1), _W)
    good = np.isfinite(C).all(axis=1) & (C[:, 0] > 1e-300)
    # f'/(4 c4) = γ³ + a2 γ² + a1 γ + a0
    mono = C[:, 1:4] * (np.array([3.0, 2.0, 1.0]) / (4 * np.where(good, C[:, 0], 1.0))[:, None])
    mono[~good] = 0.0
    g = _monic_cubic_roots(mono)  # (K, 3); the real part of a complex pair is a harmless extra candidate
    c4, c3, c2, c1, c0 = C[:, :, None].transpose(1, 0, 2)  # each (K, 1)
    for _ in range(3):  # Newton on f': the closed form loses digits near double roots
        d1 = ((4 * c4 * g + 3 * c3) * g + 2 * c2) * g + c1
        d2 = (12 * c4 * g + 6 * c3) * g + 2 * c2
        g = np.where(d2 > 0, g - d1 / np.where(d2 > 0, d2, 1.0), g)
    f = (((c4 * g + c3) * g + c2) * g + c1) * g + c0
    rows = np.arange(K)[:, None]
    order = np.argsort(f, axis=1)[:, :2]
    g, f = g[rows, order], f[rows, order]
    # the second candidate must be a distinct minimum (not a duplicate root of the first)
    dup = np.abs(g[:, 1] - g[:, 0]) < 1e-6 * (1 + np.abs(g[:, 0]))
    f[:, 1] = np.where(dup, np.inf, f[:, 1])
    return g.reshape(shape + (2,)), f.reshape(shape + (2,))


def solve_minimal(
    xy_slice, rod_points, rod_dirs, *, cond_tol: float = DEFAULT_COND_TOL, all_solutions: bool = False
):
    """Pose from exactly 4 spot/rod correspondences (paper §2.4, robust γ).

    Parameters
    ----------
    xy_slice : array_like, shape (4, 2)
        Spot centres in slice coordinates, mm.
    rod_points : array_like, shape (4, 3)
        A point of each matched rod (e.g. its start), ``fid`` frame, mm.
    rod_dirs : array_like, shape (4, 3)
        Direction of each matched rod, ``fid`` frame.
    cond_tol : float
        Relative threshold on the 8th singular value of the normalised system.
    all_solutions : bool
        Return every γ that satisfies the constraints (list of 4x4, best first).
        Some samples have two exact solutions (mirror tilts: typically when two of
        the four rods are parallel); four spots cannot tell them apart, a fifth can.

    Returns
    -------
    fid_T_slice : ndarray, shape (4, 4), or a list of them with ``all_solutions``

    Raises
    ------
    DegenerateError
        Parallel rods, coplanar rods or collinear spots: the sample cannot fix a pose.

    Examples
    --------
    >>> import numpy as np
    >>> from ctbot.fiducial import builtin_design
    >>> d = builtin_design()
    >>> T = np.eye(4); T[:3, 3] = [-30.0, -10.0, 20.0]
    >>> xy, _, _ = d.intersect_plane(T)
    >>> bool(np.allclose(solve_minimal(xy[:4], d.starts[:4], d.directions[:4]), T, atol=1e-9))
    True
    """
    xy, P, Y = _check_inputs(xy_slice, rod_points, rod_dirs, 4)
    if len(xy) != 4:
        raise InputError(f"the minimal solver takes exactly 4 correspondences, got {len(xy)}")
    A, b, c, o, s = _system(xy, P, Y)
    U, sv, Vt = np.linalg.svd(A)  # A: 8 x 9
    if sv[7] < cond_tol * sv[0]:
        raise DegenerateError(
            f"degenerate sample: the 4 correspondences do not fix a pose (singular values "
            f"ratio {sv[7] / sv[0]:.2e} < {cond_tol:g}; parallel or coplanar rods, or collinear spots)"
        )
    x0 = Vt[:8].T @ ((U.T @ b)[:8] / sv[:8])
    v = Vt[8]
    if np.linalg.norm(v[:6]) < 1e-6:
        raise DegenerateError("degenerate sample: the rotation is not observable from these 4 correspondences")
    gammas, fs = _best_gamma(x0, v)
    out = []
    for k, (gamma, f) in enumerate(zip(gammas, fs)):
        if k > 0 and not f < _SECOND_ROOT_TOL:
            break
        x = x0 + gamma * v
        R = nearest_rotation(np.column_stack([x[0:3], x[3:6], np.cross(x[0:3], x[3:6])]))
        tn = _solve_t(A, b, R)
        out.append(_denormalise(R, tn, c, o, s))
    return out if all_solutions else out[0]


def solve_linear(xy_slice, rod_points, rod_dirs, *, cond_tol: float = DEFAULT_COND_TOL) -> np.ndarray:
    """Pose from N >= 4 correspondences by linear least squares (paper §2.5).

    With exactly 4 correspondences this is :func:`solve_minimal`. When the system leaves
    a one-parameter family of solutions for more points — five rods of a design whose rods
    are all perpendicular to one direction (N-wire layers, see :func:`family_rank`) — the
    free parameter is fixed by the orthonormality constraints, as in the minimal solver.

    Parameters
    ----------
    xy_slice : array_like, shape (N, 2)
        Spot centres, slice mm.
    rod_points : array_like, shape (N, 3)
        A point on each matched rod, ``fid`` mm.
    rod_dirs : array_like, shape (N, 3)
        Unit direction of each matched rod, ``fid``.
    cond_tol : float
        Relative singular value below which the system counts as degenerate.

    Returns
    -------
    ndarray, shape (4, 4)
        ``fid_T_slice``.

    Raises
    ------
    DegenerateError
        Two or more free parameters: the 8th singular value of the normalised system is
        below ``cond_tol`` relative.

    Examples
    --------
    All six rods of a tilted slice give the pose back:

    >>> from ctbot.fiducial import builtin_design
    >>> from ctbot.registration.design_check import tilted_plane
    >>> d = builtin_design()
    >>> T = tilted_plane([15.0, 15.0, 20.0], 10.0, 40.0)
    >>> xy, inside, _ = d.intersect_plane(T)
    >>> bool(inside.all()), bool(np.allclose(solve_linear(xy, d.starts, d.directions), T, atol=1e-9))
    (True, True)
    """
    xy, P, Y = _check_inputs(xy_slice, rod_points, rod_dirs, 4)
    if len(xy) == 4:
        return solve_minimal(xy, P, Y, cond_tol=cond_tol)
    A, b, c, o, s = _system(xy, P, Y)
    U, sv, Vt = np.linalg.svd(A, full_matrices=False)
    if sv[7] < cond_tol * sv[0]:
        raise DegenerateError(
            f"degenerate correspondences: the {len(xy)} spots do not fix a pose (singular values "
            f"ratio {sv[7] / sv[0]:.2e} < {cond_tol:g}; parallel or coplanar rods, or collinear spots)"
        )
    if sv[8] >= cond_tol * sv[0]:
        x = Vt.T @ ((U.T @ b) / sv)
    else:  # a one-parameter family: x0 + γ v, γ from the constraints
        x0 = Vt[:8].T @ ((U.T @ b)[:8] / sv[:8])
        v = Vt[8]
        if np.linalg.norm(v[:6]) < 1e-6:
            raise DegenerateError("degenerate correspondences: the rotation is not observable from these spots")
        gammas, _ = _best_gamma(x0, v)
        x = x0 + gammas[0] * v
    R = nearest_rotation(np.column_stack([x[0:3], x[3:6], np.cross(x[0:3], x[3:6])]))
    tn = _solve_t(A, b, R)
    return _denormalise(R, tn, c, o, s)


def family_normal(rod_dirs, tol: float = 1e-6) -> np.ndarray | None:
    """The direction every rod is perpendicular to (unit, ``fid``), or None when there is none
    (:func:`family_rank` 3) or the rods are all parallel.

    Parameters
    ----------
    rod_dirs : array_like, shape (M, 3)
        Rod directions (normalised here), ``fid``.
    tol : float
        Relative singular value below which a direction counts as missing.

    Returns
    -------
    ndarray, shape (3,), or None
        Its largest component positive.

    Examples
    --------
    >>> family_normal([[0, 1, 0], [1, 1, 0], [1, 0, 0]]).tolist()
    [0.0, 0.0, 1.0]
    >>> family_normal([[0, 1, 0], [1, 1, 0], [0, 0, 1]]) is None
    True
    """
    Y = np.asarray(rod_dirs, float).reshape(-1, 3)
    Y = Y / np.linalg.norm(Y, axis=1, keepdims=True)
    _, sv, Vt = np.linalg.svd(Y)
    if family_rank(Y, tol) != 2:
        return None
    n = Vt[2]
    return n * (1.0 if n[int(np.argmax(np.abs(n)))] > 0 else -1.0)


def _quartic_roots_real_parts(co) -> np.ndarray:
    """Real parts of the 4 roots of ``co[:, 0] t⁴ + ... + co[:, 4]`` (K, 5) -> (K, 4), by
    Ferrari's method, vectorised (a batched eigenvalue call costs ~6 µs per quartic).
    Approximate near multiple roots: the caller polishes them by Newton steps."""
    lead = np.where(np.abs(co[:, 0]) > 1e-12, co[:, 0], 1e-12)
    a, b, c, d = (co[:, i] / lead for i in range(1, 5))
    # depressed quartic y⁴ + p y² + q y + r, t = y - a/4
    p = b - 3 * a * a / 8
    a2 = a * a
    q = c - a * b / 2 + a2 * a / 8
    r = d - a * c / 4 + a2 * b / 16 - 3 * (a2 * a2) / 256
    # resolvent cubic 8m³ + 8p m² + (2p² − 8r) m − q² = 0: its largest real root m >= 0
    m = _monic_cubic_roots(np.stack([p, (p * p / 4 - r), -q * q / 8], axis=1)).max(axis=1)
    m = np.maximum(m, 0.0)
    sm = np.sqrt(2 * m)
    with np.errstate(divide="ignore", invalid="ignore"):
        qq = np.where(sm > 1e-12, q / (2 * np.where(sm > 1e-12, sm, 1.0)), 0.0)
    roots = []
    for sign in (1.0, -1.0):
        # y² ∓ sm y + (p/2 + m ± q/(2 sm)) = 0
        B = -sign * sm
        C = p / 2 + m + sign * qq
        disc = B * B - 4 * C
        sq = np.sqrt(np.maximum(disc, 0.0))
        roots += [(-B + sq) / 2, (-B - sq) / 2]
    # biquadratic (q = 0, m = 0): y² = (-p ± sqrt(p² - 4r)) / 2
    bq = sm <= 1e-12
    if np.any(bq):
        dd = np.sqrt(np.maximum(p * p - 4 * r, 0.0))
        y2 = np.maximum(np.stack([(-p + dd) / 2, (-p - dd) / 2], axis=1), 0.0)
        alt = [np.sqrt(y2[:, 0]), -np.sqrt(y2[:, 0]), np.sqrt(y2[:, 1]), -np.sqrt(y2[:, 1])]
        roots = [np.where(bq, x, y) for x, y in zip(alt, roots)]
    return np.stack(roots, axis=1) - a[:, None] / 4


def _circle_minima(h11, h12, h22, g1, g2):
    """The two lowest minima over θ of ``f = zᵀHz − 2gᵀz``, ``z = (cos θ, sin θ)``, batched.

    ``f′(θ) = 0`` is, with ``t = tan(θ/2)``, the quartic
    ``(h12 + g2) t⁴ + 2(g1 − h22 + h11) t³ − 6 h12 t² + 2(g1 + h22 − h11) t + (h12 − g2)``.
    Its roots (:func:`_quartic_roots_real_parts`), θ = π (t = ∞) and the four quarter
    turns are polished by Newton steps on ``f′``; the minima (``f″ > 0``) are kept,
    lowest first. Returns θ (K, 2) and which are distinct minima.
    """
    K = len(h11)
    co = np.stack([h12 + g2, 2 * (g1 - h22 + h11), -6 * h12, 2 * (g1 + h22 - h11), h12 - g2], axis=1)  # (K, 5)
    co = co / np.maximum(np.abs(co).max(axis=1), 1e-300)[:, None]
    t = _quartic_roots_real_parts(co)
    th = np.concatenate([2 * np.arctan(t), np.broadcast_to([np.pi, 0.0, np.pi / 2, -np.pi / 2], (K, 4))], axis=1)
    # f′ = hd sin 2θ + 2 h12 cos 2θ + 2 g1 sin θ − 2 g2 cos θ, f″ its derivative (hd = h22 − h11)
    P, Q2, Q4, G1, G2 = (v[:, None] for v in (h22 - h11, 2 * h12, 4 * h12, 2 * g1, 2 * g2))
    P2 = 2 * P
    # Newton on f′ (the closed form loses digits near double roots): one step on every
    # candidate, then the five others only on those still moving (a step is taken only
    # where f″ > 0, so one that did not move never will; one whose step fell below 1e-13 rad
    # has converged; about a third move) — the same minima (to ~1e-9 rad, then refined) at
    # well under half the sines and cosines
    for _ in range(1):
        c, s = np.cos(th), np.sin(th)
        s2 = 2 * s * c
        c2 = c * c - s * s
        d1 = P * s2 + Q2 * c2 + G1 * s - G2 * c
        d2 = P2 * c2 - Q4 * s2 + G1 * c + G2 * s
        pos = d2 > 0
        step = np.where(pos, np.minimum(np.maximum(d1 / np.where(pos, d2, 1.0), -0.2), 0.2), 0.0)
        th = th - step
    live = np.nonzero(np.abs(step) > 1e-13)
    if len(live[0]):
        tl = th[live]
        rows = live[0]
        Pl, Ql, G1l, G2l = P[rows, 0], Q2[rows, 0], G1[rows, 0], G2[rows, 0]
        for _ in range(5):
            c, s = np.cos(tl), np.sin(tl)
            s2 = 2 * s * c
            c2 = c * c - s * s
            d1 = Pl * s2 + Ql * c2 + G1l * s - G2l * c
            d2 = 2 * Pl * c2 - 2 * Ql * s2 + G1l * c + G2l * s
            pos = d2 > 0
            tn = tl - np.where(pos, np.minimum(np.maximum(d1 / np.where(pos, d2, 1.0), -0.2), 0.2), 0.0)
            if not (tn != tl).any():  # every angle a fixed point of the step: the passes left change nothing
                break
            tl = tn
        th[live] = tl
    c, s = np.cos(th), np.sin(th)
    s2 = 2 * s * c
    c2 = c * c - s * s
    h11c = h11[:, None]
    f = h11c * c * c + Q2 * c * s + (P + h11c) * s * s - G1 * c - G2 * s
    d1 = P * s2 + Q2 * c2 + G1 * s - G2 * c
    d2 = P2 * c2 - Q4 * s2 + G1 * c + G2 * s
    scale = np.abs(P) + np.abs(Q2) / 2 + np.abs(G1) / 2 + np.abs(G2) / 2 + 1e-300
    f = np.where((d2 > 0) & (np.abs(d1) <= 1e-6 * scale), f, np.inf)  # converged minima only
    order = np.argsort(f, axis=1)
    th = np.take_along_axis(th, order, axis=1)
    f = np.take_along_axis(f, order, axis=1)
    # the second minimum: the lowest candidate distinct from the first
    dth = th - th[:, :1]
    far = (np.abs(dth - (2 * np.pi) * np.rint(dth * (0.5 / np.pi))) > 1e-4) & np.isfinite(f)
    j2 = np.argmax(far, axis=1)
    rows = np.arange(K)
    valid = np.stack([np.isfinite(f[:, 0]), far[rows, j2]], axis=1)
    return np.stack([th[:, 0], th[rows, j2]], axis=1), valid


def solve_planar_batch(xy, rod_points, rod_dirs, normal, *, cond_tol: float = 1e-4):
    """Pose hypotheses for rods all perpendicular to one direction ``normal`` (N-wire layers).

    For such designs the 9-unknown linear system of :func:`solve_minimal` loses rank: a
    spot's equation along ``n`` involves only ``(n·r1, n·r2, n·t)`` and the one across
    its rod only the in-plane parts ``(Q = [r1 r2]_⊥n, t_⊥n)``. Four spots leave two
    free parameters, five leave one, and only six fix it linearly — and one seen
    diagonal wire among parallel ones never does. This solver uses the structure:

    1. ``x a + y b + c = h_i`` (``h_i`` the height of rod i along ``n``): linear least
       squares for ``(a, b, c) = (n·r1, n·r2, n·t)``; needs 3 spots not collinear;
    2. orthonormality fixes the Gram matrix of the in-plane parts,
       ``QᵀQ = G = [[1 − a², −ab], [−ab, 1 − b²]]``, so ``Q = U G^½`` with ``U`` a
       rotation by θ or a reflection (two branches);
    3. each spot then gives one equation linear in ``(cos θ, sin θ, t_⊥n)``; ``t_⊥n`` is
       eliminated by least squares and the cost on the circle — a trigonometric
       polynomial of degree 2, at most two minima per branch — is minimised exactly
       (:func:`_circle_minima`: the roots of a quartic).

    Four spots (one of them on a rod not parallel to the others, from two layers) give a
    pose, and so does any larger set, with no search. Batched like
    :func:`solve_minimal_batch`. Compiled (``ctbot/_compiled.py``, sample by sample: no numpy
    fixed cost of ~250 calls per batch, which the matcher's tie search paid for one or two
    samples at a time); the vectorised code below is its reference and fallback
    (``CTBOT_JIT=0``): candidates within 2e-6 mm, flags the same
    (``tests/registration/test_compiled.py``).

    Parameters
    ----------
    xy : array_like, shape (K, s, 2)
        Spot centres, slice mm (s >= 3).
    rod_points, rod_dirs : array_like, shape (K, s, 3)
        A point and the unit direction of each matched rod, ``fid`` mm.
    normal : array_like, shape (3,) or (3, 3)
        The direction all rods are perpendicular to (:func:`family_normal`), ``fid``; or
        a rotation whose third column it is (the caller's cached ``normal_frame``).

    Returns
    -------
    fid_T_slice : ndarray, shape (4K, 4, 4)
        Four candidates per sample (rows 4k..4k+3): the two minima of each branch.
    ok : ndarray of bool, shape (4K,)
        False for degenerate samples and for candidates that are not distinct minima.

    Examples
    --------
    >>> import numpy as np
    >>> from ctbot.fiducial import builtin_design
    >>> from ctbot.registration.design_check import tilted_plane
    >>> d = builtin_design("fcal-2.0")
    >>> T = tilted_plane([45.0, 15.0, 10.0], 8.0, 30.0, normal=[0, 1, 0])
    >>> xy, _, _ = d.intersect_plane(T)
    >>> sub = [0, 1, 3, 6]
    >>> Ts, ok = solve_planar_batch(xy[sub][None], d.starts[sub][None], d.directions[sub][None], [0, 0, 1])
    >>> bool(min(np.abs(Ts[k] - T).max() for k in range(4) if ok[k]) < 1e-9)
    True
    """
    xy, P, Y = _check_batch(xy, rod_points, rod_dirs, 3)
    K, ns = xy.shape[:2]
    if K == 0:
        return np.zeros((0, 4, 4)), np.zeros(0, bool)
    Rn = np.asarray(normal, float)
    if Rn.shape != (3, 3):
        from ctbot.fiducial.analysis import normal_frame

        Rn = normal_frame(normal)  # columns: in-plane e1, e2, n (fid)
    tol2 = cond_tol**2
    if _compiled.active():  # the per-sample algebra below, compiled (ctbot/_compiled.py)
        return _compiled.planar_solve(xy, P @ Rn, Y @ Rn, Rn, tol2)
    # Everything below is per-sample 2 x 2 algebra written out on (K, s) arrays (no batched
    # LAPACK calls, einsums or 4-D intermediates): 1.5-2x faster than the matrix form.
    eps = 1e-12
    c = xy.mean(axis=1)  # (K, 2)
    d = xy - c[:, None]
    sc = np.maximum(np.sqrt(np.einsum("ksi,ksi->k", d, d) / ns), 1e-9)
    isc = 1.0 / sc
    ux, uy = d[..., 0] * isc[:, None], d[..., 1] * isc[:, None]  # (K, s), centred
    Pp = P @ Rn
    o = Pp.mean(axis=1)
    p = (Pp - o[:, None]) * isc[:, None, None]
    px, py, ph = p[..., 0], p[..., 1], p[..., 2]
    Yp = Y @ Rn
    # 1. heights along n: [u v 1] (a b c) = h; its normal matrix is block diagonal (u, v are
    #    centred): the 2 x 2 block's eigenvalues and s, the conditioning test on them
    suu, suv, svv = (ux * ux).sum(1), (ux * uy).sum(1), (uy * uy).sum(1)
    suh, svh, sh = (ux * ph).sum(1), (uy * ph).sum(1), ph.sum(1)
    half = 0.5 * (suu + svv)
    rad = np.sqrt(0.25 * (suu - svv) ** 2 + suv * suv)
    lp = half + rad
    lm = (suu * svv - suv * suv) / np.maximum(lp, 1e-300)
    ok = np.minimum(lm, ns) > tol2 * np.maximum(lp, ns)
    a11, a22 = suu + eps, svv + eps
    det = a11 * a22 - suv * suv
    with np.errstate(divide="ignore", invalid="ignore"):
        a = (a22 * suh - suv * svh) / det
        b = (a11 * svh - suv * suh) / det
    cc = sh / (ns + eps)
    nrm = np.hypot(a, b)
    shrink = np.where(nrm > 1 - 1e-9, (1 - 1e-9) / np.maximum(nrm, 1e-300), 1.0)
    a, b = a * shrink, b * shrink
    # 2. Q = U G^½ (S = G^½, symmetric)
    g11, g12, g22 = 1 - a * a, -a * b, 1 - b * b
    sd = np.sqrt(np.maximum(g11 * g22 - g12 * g12, 0.0))
    st = np.sqrt(np.maximum(g11 + g22 + 2 * sd, 1e-300))
    S00, S01, S11 = (g11 + sd) / st, g12 / st, (g22 + sd) / st
    wx = S00[:, None] * ux + S01[:, None] * uy
    wy = S01[:, None] * ux + S11[:, None] * uy
    # 3. across each rod: m · (U w + t) = m · p; B = m (the coefficients of t_⊥), BᵀB 2 x 2
    mx, my = -Yp[..., 1], Yp[..., 0]
    mn = np.maximum(np.sqrt(mx * mx + my * my), 1e-300)
    mx, my = mx / mn, my / mn
    r = mx * px + my * py
    bxx, bxy, byy = (mx * mx).sum(1), (mx * my).sum(1), (my * my).sum(1)
    hb = 0.5 * (bxx + byy)
    rb = np.sqrt(0.25 * (bxx - byy) ** 2 + bxy * bxy)
    lbp = hb + rb
    lbm = (bxx * byy - bxy * bxy) / np.maximum(lbp, 1e-300)
    ok &= lbm > tol2 * np.maximum(lbp, 1e-300)
    b11, b22 = bxx + eps, byy + eps
    with np.errstate(divide="ignore", invalid="ignore"):
        idet = 1.0 / (b11 * b22 - bxy * bxy)
    i00, i01, i11 = b22 * idet, -bxy * idet, b11 * idet
    Bpx = i00[:, None] * mx + i01[:, None] * my  # (K, s): rows of B⁺
    Bpy = i01[:, None] * mx + i11[:, None] * my
    sgn = np.array([1.0, -1.0])[None, :, None]  # branch: rotation, reflection
    mxb, myb, Bpxb, Bpyb = mx[:, None], my[:, None], Bpx[:, None], Bpy[:, None]
    wyb = wy[:, None] * sgn  # (K, 2, s)
    wxb = wx[:, None]
    A0 = mxb * wxb + myb * wyb
    A1 = myb * wxb - mxb * wyb

    # eliminate t: residual (I - B B⁺)(A z - r), B⁺ = (BᵀB)⁻¹ Bᵀ; A (K, branch, s) per column

    def proj_out(v):  # (I - B B⁺) v along the spot axis
        ex = (Bpxb * v).sum(-1, keepdims=True)
        ey = (Bpyb * v).sum(-1, keepdims=True)
        return v - mxb * ex - myb * ey

    At0, At1 = proj_out(A0), proj_out(A1)
    rt = proj_out(r[:, None])[:, 0]
    H00, H01, H11 = (At0 * At0).sum(-1), (At0 * At1).sum(-1), (At1 * At1).sum(-1)  # (K, 2)
    G0, G1 = (At0 * rt[:, None]).sum(-1), (At1 * rt[:, None]).sum(-1)
    th, valid = _circle_minima(H00.ravel(), H01.ravel(), H11.ravel(), G0.ravel(), G1.ravel())
    th, valid = th.reshape(K, 2, 2), valid.reshape(K, 2, 2)
    c_, s_ = np.cos(th), np.sin(th)  # (K, 2, 2)
    res = r[:, None, None, :] - A0[:, :, None] * c_[..., None] - A1[:, :, None] * s_[..., None]  # (K, 2, 2, s)
    tpx = (Bpx[:, None, None] * res).sum(-1)
    tpy = (Bpy[:, None, None] * res).sum(-1)
    # U = R(θ) (branch 0) or R(θ) diag(1, -1) (branch 1); Q = U S
    sg = np.array([1.0, -1.0])[None, :, None]
    u00, u01, u10, u11 = c_, -s_ * sg, s_, c_ * sg
    S00b, S01b, S11b = S00[:, None, None], S01[:, None, None], S11[:, None, None]
    q00 = u00 * S00b + u01 * S01b
    q01 = u00 * S01b + u01 * S11b
    q10 = u10 * S00b + u11 * S01b
    q11 = u10 * S01b + u11 * S11b
    ab = np.broadcast_to(a[:, None, None], q00.shape)
    bb = np.broadcast_to(b[:, None, None], q00.shape)
    r1 = np.stack([q00, q10, ab], -1)
    r2 = np.stack([q01, q11, bb], -1)
    Rl = _orthonormal_pairs(r1, r2)  # (K, 2, 2, 3, 3)
    tl = (o[:, None, None] + sc[:, None, None, None] * np.stack(
        [tpx, tpy, np.broadcast_to(cc[:, None, None], tpx.shape)], -1)
        - c[:, None, None, 0, None] * Rl[..., 0] - c[:, None, None, 1, None] * Rl[..., 1])
    T = np.zeros((K, 2, 2, 4, 4))
    T[..., :3, :3] = Rn @ Rl
    T[..., :3, 3] = tl @ Rn.T
    T[..., 3, 3] = 1.0
    T = T.reshape(4 * K, 4, 4)
    oks = (ok[:, None, None] & valid).reshape(4 * K) & np.isfinite(T.reshape(4 * K, -1)).all(axis=1)
    return T, oks


def family_rank(rod_dirs, tol: float = 1e-6) -> int:
    """Rank of the rods' direction set: 3 for a general design, 2 when every rod is
    perpendicular to one direction (N-wire layers), 1 when all are parallel.

    A design of rank 2 gives one equation per spot in the three unknowns
    ``(n·r1, n·r2, n·t)`` and one in the other six, so for the linear method 4 spots
    leave two free parameters and 5 leave one (:func:`minimal_set_size`);
    :func:`solve_planar_batch` needs only 4.

    Parameters
    ----------
    rod_dirs : array_like, shape (M, 3)
        Rod directions (normalised here).
    tol : float
        Relative singular value below which a direction counts as missing.

    Returns
    -------
    int
        1, 2 or 3.

    Examples
    --------
    >>> family_rank([[0, 1, 0], [1, 1, 0], [0, 1, 0], [1, 0, 0]])
    2
    >>> family_rank([[0, 1, 0], [1, 1, 0], [0, 0, 1]]), family_rank([[0, 0, 1], [0, 0, -2]])
    (3, 1)
    """
    Y = np.asarray(rod_dirs, float).reshape(-1, 3)
    Y = Y / np.linalg.norm(Y, axis=1, keepdims=True)
    sv = np.linalg.svd(Y, compute_uv=False)
    return int(np.sum(sv > tol * max(sv[0], 1e-300)))


def minimal_set_size(rod_dirs) -> int:
    """Correspondences that leave the *linear* system a one-parameter family: 4, or 5 for
    rods all perpendicular to one direction (:func:`family_rank` 2; the matcher uses
    :func:`solve_planar_batch` there, which needs 4), or 0 when no number does (all rods
    parallel: no pose at all).

    Parameters
    ----------
    rod_dirs : array_like, shape (M, 3)
        Rod directions (normalised here).

    Returns
    -------
    int
        4, 5 or 0.

    Examples
    --------
    >>> minimal_set_size([[0, 1, 0], [1, 1, 0], [0, 1, 0], [1, 0, 0]])
    5
    >>> minimal_set_size([[0, 1, 0], [1, 1, 0], [0, 0, 1]]), minimal_set_size([[0, 0, 1], [0, 0, 1]])
    (4, 0)
    """
    return {3: 4, 2: 5}.get(family_rank(rod_dirs), 0)


def solve_minimal_batch(xy, rod_points, rod_dirs, *, cond_tol: float = 1e-4, perp=None):
    """Many small pose problems at once, for hypothesis generation (no Python loop).

    Same model as :func:`solve_minimal`, for samples of ``s >= 4`` correspondences each
    (4 for a general design, 5 for one whose rods are all perpendicular to one direction:
    :func:`minimal_set_size`). Instead of one SVD per sample (~20 µs) it uses one batched
    2s × 2s solve: with ``G = A Aᵀ + ε I``, ``x0 = Aᵀ G⁻¹ b`` and the null-space
    projector ``P = I − Aᵀ G⁻¹ A``, whose largest column is the null vector. The
    regulariser ``ε = cond_tol² · tr(G) / 8`` doubles as the conditioning test:
    ``tr(P) = 9 − Σ σ_i² / (σ_i² + ε)`` counts the singular values below about
    ``cond_tol`` of the RMS one. ``tr(P) ≈ 1`` is a one-parameter family (γ from the
    constraints), ``≈ 0`` a unique solution (more points than the minimum), ``> 1.5`` two
    or more free parameters: flagged degenerate.

    Parameters
    ----------
    xy : array_like, shape (K, s, 2)
        Spot centres, slice mm.
    rod_points, rod_dirs : array_like, shape (K, s, 3)
        A point and the unit direction of each matched rod, ``fid`` mm.
    perp : array_like, shape (K, s, 2, 3), optional
        ``perpendicular_basis`` of each ``rod_dirs`` when the caller has it already
        (a design's rods are fixed: the matcher computes it once per design).

    Returns
    -------
    fid_T_slice : ndarray, shape (2K, 4, 4)
        Two candidates per sample, sample k at rows 2k (best) and 2k+1 (the second
        root of the constraints, see :func:`solve_minimal`).
    ok : ndarray of bool, shape (2K,)
        False for degenerate samples and for second roots that are not solutions.

    Examples
    --------
    Two samples of 4 rods from one slice: each sample's best candidate is the pose.

    >>> from ctbot.fiducial import builtin_design
    >>> d = builtin_design()
    >>> T = np.eye(4); T[:3, 3] = [-30.0, -10.0, 20.0]
    >>> xy, _, _ = d.intersect_plane(T)
    >>> idx = np.array([[0, 1, 2, 3], [2, 3, 4, 5]])
    >>> cands, ok = solve_minimal_batch(xy[idx], d.starts[idx], d.directions[idx])
    >>> cands.shape, bool(ok[0] and ok[2]), bool(np.allclose(cands[[0, 2]], T, atol=1e-6))
    ((4, 4, 4), True, True)
    """
    xy, P, Y = _check_batch(xy, rod_points, rod_dirs, 4)
    K, ns = xy.shape[:2]
    if K == 0:
        return np.zeros((0, 4, 4)), np.zeros(0, bool)
    c = xy.mean(axis=1)  # (K, 2)
    o = P.mean(axis=1)
    s = np.sqrt(np.mean(np.sum((xy - c[:, None]) ** 2, axis=2), axis=1))
    s = np.maximum(s, 1e-9)
    u = (xy - c[:, None]) / s[:, None, None]
    p = (P - o[:, None]) / s[:, None, None]
    E = perpendicular_basis(Y.reshape(-1, 3)).reshape(K, ns, 2, 3) if perp is None else perp
    A = np.concatenate([u[..., 0, None, None] * E, u[..., 1, None, None] * E, E], axis=3).reshape(K, 2 * ns, 9)
    b = np.einsum("kntj,knj->knt", E, p).reshape(K, 2 * ns)
    G = A @ A.transpose(0, 2, 1)
    eps = cond_tol**2 * np.trace(G, axis1=1, axis2=2) / 8
    G = G + eps[:, None, None] * np.eye(2 * ns)
    rhs = np.concatenate([A, b[:, :, None]], axis=2)  # (K, 2s, 10)
    Z = np.linalg.solve(G, rhs)
    x0 = np.einsum("kij,ki->kj", A, Z[:, :, 9])
    # P = I - Aᵀ Z_A: only its diagonal (for the trace and the largest column) and that column
    diag = 1.0 - np.einsum("kij,kij->kj", A, Z[:, :, :9])
    tr = diag.sum(axis=1)
    kcol = np.argmax(diag, axis=1)
    rows = np.arange(K)
    v = -np.einsum("kij,ki->kj", A, Z[rows, :, kcol])
    v[rows, kcol] += 1.0
    v = v / np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-300)
    unique = tr < 0.5  # more equations than the minimum: x0 is the solution, no free parameter
    v[unique] = 0.0
    ok = (tr < 1.5) & (unique | (np.linalg.norm(v[:, :6], axis=1) > 1e-6))
    gammas, fs = _best_gamma(x0, v)  # (K, 2)
    gammas[unique] = 0.0
    # two candidates per sample: the second only where it satisfies the constraints too
    ok = np.stack([ok, ok & ~unique & (fs[:, 1] < _SECOND_ROOT_TOL)], axis=1)  # (K, 2)
    x = x0[:, None, :] + gammas[:, :, None] * v[:, None, :]  # (K, 2, 9)
    R = _orthonormal_pairs(x[..., 0:3], x[..., 3:6])  # (K, 2, 3, 3)
    # t with R fixed: normal equations on the last 3 columns (shared by both candidates)
    At = A[:, :, 6:]
    M = At.transpose(0, 2, 1) @ At + 1e-12 * np.eye(3)
    r12 = np.concatenate([R[..., :, 0], R[..., :, 1]], axis=-1)  # (K, 2, 6)
    rhs_t = b[:, None, :] - np.einsum("kij,kcj->kci", A[:, :, :6], r12)  # (K, 2, 2s)
    tn = np.linalg.solve(M, At.transpose(0, 2, 1) @ rhs_t.transpose(0, 2, 1)).transpose(0, 2, 1)  # (K, 2, 3)
    T = np.zeros((K, 2, 4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = (o[:, None, :] + s[:, None, None] * tn
                     - c[:, None, 0, None] * R[..., :, 0] - c[:, None, 1, None] * R[..., :, 1])
    T[..., 3, 3] = 1.0
    K = 2 * K
    T = T.reshape(K, 4, 4)
    ok = ok.reshape(K)
    ok &= np.all(np.isfinite(T.reshape(K, -1)), axis=1)
    return T, ok
