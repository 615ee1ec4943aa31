"""ctbot's compiled inner loops (numba), each the same algorithm as the numpy code it stands
in for, step for step: the one-slice Levenberg-Marquardt refinement
(:func:`ctbot.registration.refine.refine_pose`), the planar-family linear solver
(:func:`ctbot.registration.linear.solve_planar_batch`) and each detected spot's texture
sigma (:func:`ctbot.imaging.detect._texture_sigma`).

Why compiled: each works on a handful of numbers at a time (a refinement fits 4-9 spots;
a texture sigma takes medians of 12 windows of 9 x 9 pixels around each spot), so numpy's
fixed cost per call, not arithmetic, was their time: a third of an N-wire frame
(``benchmarks/bench_nwire.py``: 1.7x per frame compiled), and about 1 ms of the 7.5 ms a
CT slice's provisional registration takes in the server (texture sigma 1.2-1.5 ms numpy,
0.4 ms compiled).

The numpy code stays the reference (``CTBOT_JIT=0`` or ``use_compiled(False)`` selects it;
it also runs wherever numba cannot be imported): ``tests/registration/test_compiled.py``
and ``tests/imaging/test_compiled_detect.py`` check that both give the same results
(optima to 1e-7 mm, planar candidates to 2e-6 mm, texture sigmas to 1e-12 relative).
Compiled code is cached beside this file (numba ``cache=True``; where that folder is
read-only, in the user's cache folder): a fresh installation compiles once (20-40 s; `make` does it at setup),
a new process loads it (about 0.8 s with numba's import) — :func:`warm_up` does that at
server start; the one-shot ``ctbot register`` stays on numpy.

The refinement works on the centred problem :func:`refine_pose` sets up: rods ``S``
(starts), ``Y`` (unit directions) in the fid frame, spots ``xy`` in the slice frame
shifted to their centroid, ``inv_sig`` 1/σ per axis, admissible crossing range ``lo``,
``hi`` per rod and the hinge's stiffness ``sig_lam``.
"""

from __future__ import annotations

import os
import threading

import numpy as np

__all__ = ["active", "lm_refine", "planar_solve", "texture_sigma", "use_compiled", "warm_up"]

_KERNELS = (  # callees first
    "_cholesky", "_chol_solve", "_lu_solve", "_rod_in_slice", "_spot_row", "_terms", "_exp_update", "_spot_rows", "_lm",
    "_lm_rows", "_cubic_max_root", "_quartic_roots", "_newton_fp", "_circle_minima", "_orthonormal_pair",
    "_proj_out", "_planar_one", "_planar_batch", "_median_sorted", "_clip_centroid_one", "_texture_one",
    "_texture_all")
_lock = threading.Lock()
_wanted: bool | None = None  # use_compiled's choice; None: CTBOT_JIT's (default on)
_ready: bool | None = None  # compiled and loaded (True), impossible (False), not tried (None)


def use_compiled(flag: bool | None) -> bool | None:
    """Choose the refinement loop for this process: True compiled (when numba is installed),
    False numpy, None back to the default (``CTBOT_JIT``: unset or 1 compiled, 0 numpy).
    Returns the previous choice. The one-shot CLI chooses numpy: loading the compiled code
    (about 0.8 s) costs more than it saves on one frame."""
    global _wanted
    prev, _wanted = _wanted, flag
    return prev


def active() -> bool:
    """Whether refinements run compiled; the first call that wants it imports numba and
    compiles (or loads from the cache) the kernels."""
    global _ready
    want = _wanted if _wanted is not None else os.environ.get("CTBOT_JIT", "1").strip() not in ("0", "no", "off")
    if not want:
        return False
    if _ready is None:
        with _lock:
            if _ready is None:
                _ready = _compile()
    return _ready


def _compile() -> bool:
    try:
        import numba
    except ImportError:
        return False
    g = globals()
    for name in _KERNELS:  # each jitted kernel resolves its callees' jitted versions through these globals
        g[name] = numba.njit(cache=True, nogil=True)(g[name])
    return True


def _cholesky(A, L):
    """Lower Cholesky factor of the 6 x 6 (or n x n) ``A`` into ``L``; False if not positive definite
    (LAPACK dpotrf's test: a pivot <= 0 or not finite)."""
    n = A.shape[0]
    for j in range(n):
        s = A[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if not (s > 0.0):
            return False
        d = np.sqrt(s)
        L[j, j] = d
        for i in range(j + 1, n):
            t = A[i, j]
            for k in range(j):
                t -= L[i, k] * L[j, k]
            L[i, j] = t / d
        for i in range(j):
            L[i, j] = 0.0
    return True


def _chol_solve(L, b, x):
    n = L.shape[0]
    for i in range(n):
        s = b[i]
        for k in range(i):
            s -= L[i, k] * x[k]
        x[i] = s / L[i, i]
    for i in range(n - 1, -1, -1):
        s = x[i]
        for k in range(i + 1, n):
            s -= L[k, i] * x[k]
        x[i] = s / L[i, i]


def _lu_solve(A, b, x):
    """Gaussian elimination with partial pivoting (LAPACK dgesv's algorithm); False when a
    pivot is exactly zero (where ``np.linalg.solve`` raises)."""
    n = A.shape[0]
    M = A.copy()
    y = b.copy()
    for j in range(n):
        p = j
        big = abs(M[j, j])
        for i in range(j + 1, n):
            if abs(M[i, j]) > big:
                big = abs(M[i, j])
                p = i
        if big == 0.0:
            return False
        if p != j:
            for k in range(n):
                M[j, k], M[p, k] = M[p, k], M[j, k]
            y[j], y[p] = y[p], y[j]
        for i in range(j + 1, n):
            f = M[i, j] / M[j, j]
            for k in range(j, n):
                M[i, k] -= f * M[j, k]
            y[i] -= f * y[j]
    for i in range(n - 1, -1, -1):
        s = y[i]
        for k in range(i + 1, n):
            s -= M[i, k] * x[k]
        x[i] = s / M[i, i]
    return True


def _rod_in_slice(T, S, Y, k):
    """Rod ``k``'s start ``p`` and direction ``d`` in the slice frame under ``T``: (p0, p1, p2, d0, d1, d2)."""
    return (T[0, 0] * S[k, 0] + T[0, 1] * S[k, 1] + T[0, 2] * S[k, 2] + T[0, 3],
            T[1, 0] * S[k, 0] + T[1, 1] * S[k, 1] + T[1, 2] * S[k, 2] + T[1, 3],
            T[2, 0] * S[k, 0] + T[2, 1] * S[k, 1] + T[2, 2] * S[k, 2] + T[2, 3],
            T[0, 0] * Y[k, 0] + T[0, 1] * Y[k, 1] + T[0, 2] * Y[k, 2],
            T[1, 0] * Y[k, 0] + T[1, 1] * Y[k, 1] + T[1, 2] * Y[k, 2],
            T[2, 0] * Y[k, 0] + T[2, 1] * Y[k, 1] + T[2, 2] * Y[k, 2])


def _spot_row(aa, s, qx, qy, ax, row):
    """One whitened Jacobian row of a spot's residual along axis ``ax`` (0: x, 1: y) into
    ``row``: ``(-a q_y, a q_x, (-q_y, q_x)[ax], e_ax, -a) * s``, ``a`` the rod's ``d_ax / d_z``,
    ``s`` 1/σ (refine._crossings_and_jacobian's rows, whitened)."""
    row[0] = -aa * s * qy
    row[1] = aa * s * qx
    row[2] = (-qy if ax == 0 else qx) * s
    row[3] = s if ax == 0 else 0.0
    row[4] = s if ax == 1 else 0.0
    row[5] = -aa * s


def _terms(T, S, Y, xy, inv_sig, lo, hi, sig_lam, newton, newton_near, curv, H, g):
    """Cost, Gauss-Newton (or Newton) Hessian ``H`` and gradient ``g`` of half the cost at
    ``T``, written into ``H`` and ``g``; returns the cost, or -1.0 when ``T`` is not
    admissible (a rod within 1e-6 of the plane). refine_pose's ``cost_terms``, hinge included."""
    K = S.shape[0]
    for a in range(6):
        g[a] = 0.0
        for b in range(6):
            H[a, b] = 0.0
    cost = 0.0
    q = np.empty((K, 2))
    ab = np.empty((K, 2))
    alpha = np.empty((K, 2))
    out = False
    row = np.zeros(6)
    for k in range(K):
        p0, p1, p2, d0, d1, d2 = _rod_in_slice(T, S, Y, k)
        if abs(d2) < 1e-6:
            return -1.0
        lam = -p2 / d2
        qx = p0 + lam * d0
        qy = p1 + lam * d1
        q[k, 0], q[k, 1] = qx, qy
        a0, a1 = d0 / d2, d1 / d2
        ab[k, 0], ab[k, 1] = a0, a1
        for ax in range(2):
            aa = a0 if ax == 0 else a1
            s = inv_sig[k, ax]
            r = (qx if ax == 0 else qy) - xy[k, ax]
            alpha[k, ax] = r * s * s
            w = r * s
            _spot_row(aa, s, qx, qy, ax, row)
            cost += w * w
            for i in range(6):
                g[i] += row[i] * w
                for j in range(6):
                    H[i, j] += row[i] * row[j]
        if lam > hi[k] or lam < lo[k]:
            out = True
            # the hinge: h = (λ - bound) / σ_λ, ∂λ/∂ξ = -(q_y, -q_x, 0, 0, 0, 1) / d_z
            h = ((lam - hi[k]) if lam > hi[k] else (lam - lo[k])) / sig_lam
            row[0] = -qy / d2 / sig_lam
            row[1] = qx / d2 / sig_lam
            row[2] = 0.0
            row[3] = 0.0
            row[4] = 0.0
            row[5] = -1.0 / d2 / sig_lam
            cost += h * h
            for i in range(6):
                g[i] += row[i] * h
                for j in range(6):
                    H[i, j] += row[i] * row[j]
    if out or not newton:
        return cost
    # Newton's Hessian near the optimum (refine._newton_hessian, the same sums)
    L = np.empty((6, 6))
    if not _cholesky(H, L):
        return cost
    x = np.empty(6)
    _chol_solve(L, g, x)
    gx = 0.0
    for i in range(6):
        gx += g[i] * x[i]
    if gx > newton_near:
        return cost
    X = np.zeros(18)  # (M.T @ W).ravel(): rows u_x, u_y, b_z, α_x, α_y, sa against (q_x, q_y, 1)
    for k in range(K):
        ax_, ay_ = alpha[k, 0], alpha[k, 1]
        sa = ax_ * ab[k, 0] + ay_ * ab[k, 1]
        m0 = ax_ + ab[k, 0] * sa
        m1 = ay_ + ab[k, 1] * sa
        m2 = ab[k, 1] * ax_ - ab[k, 0] * ay_
        mk = (m0, m1, m2, ax_, ay_, sa)
        wk = (q[k, 0], q[k, 1], 1.0)
        for i in range(6):
            for j in range(3):
                X[3 * i + j] += mk[i] * wk[j]
    Hn = H.copy()
    for i in range(6):
        for j in range(6):
            s = 0.0
            for c in range(18):
                s += curv[6 * i + j, c] * X[c]
            Hn[i, j] += s
    if not _cholesky(Hn, L):
        return cost
    for i in range(6):
        for j in range(6):
            H[i, j] = Hn[i, j]
    return cost


def _exp_update(T, step, out):
    w0, w1, w2 = step[0], step[1], step[2]
    th2 = w0 * w0 + w1 * w1 + w2 * w2
    th = np.sqrt(th2)
    if th < 1e-12:
        a, b = 1.0, 0.0
    else:
        a, b = np.sin(th) / th, (1 - np.cos(th)) / th2
    E = np.empty((3, 3))
    E[0, 0] = 1 + b * (w0 * w0 - th2)
    E[0, 1] = b * w0 * w1 - a * w2
    E[0, 2] = b * w0 * w2 + a * w1
    E[1, 0] = b * w0 * w1 + a * w2
    E[1, 1] = 1 + b * (w1 * w1 - th2)
    E[1, 2] = b * w1 * w2 - a * w0
    E[2, 0] = b * w0 * w2 - a * w1
    E[2, 1] = b * w1 * w2 + a * w0
    E[2, 2] = 1 + b * (w2 * w2 - th2)
    for i in range(3):
        for j in range(4):
            out[i, j] = E[i, 0] * T[0, j] + E[i, 1] * T[1, j] + E[i, 2] * T[2, j]
        out[i, 3] += step[3 + i]
    out[3, 0], out[3, 1], out[3, 2], out[3, 3] = 0.0, 0.0, 0.0, 1.0


def _spot_rows(T, S, Y, xy, inv_sig, r, lam, w, Jw):
    """At an admissible ``T``: residuals ``r`` (K, 2), crossings ``lam`` (K,), whitened
    residuals ``w`` (2K,) and Jacobian ``Jw`` (2K, 6) of the spots (no hinge) — what
    refine_pose reports and its covariance is made of."""
    for k in range(S.shape[0]):
        p0, p1, p2, d0, d1, d2 = _rod_in_slice(T, S, Y, k)
        lk = -p2 / d2
        lam[k] = lk
        qx = p0 + lk * d0
        qy = p1 + lk * d1
        for ax in range(2):
            aa = (d0 if ax == 0 else d1) / d2
            s = inv_sig[k, ax]
            rr = (qx if ax == 0 else qy) - xy[k, ax]
            r[k, ax] = rr
            i = 2 * k + ax
            w[i] = rr * s
            _spot_row(aa, s, qx, qy, ax, Jw[i])


def _lm(T0, S, Y, xy, inv_sig, lo, hi, sig_lam, newton, newton_near, curv, max_iter, converged_rel):
    """refine.levenberg_marquardt on refine_pose's cost: (T, status, n_iter), status 1
    converged, 0 not, -1 the start is not admissible."""
    T = T0.copy()
    H = np.empty((6, 6))
    g = np.empty(6)
    cost = _terms(T, S, Y, xy, inv_sig, lo, hi, sig_lam, newton, newton_near, curv, H, g)
    if cost < 0:
        return T, -1, 0
    Hn = np.empty((6, 6))
    gn = np.empty(6)
    A = np.empty((6, 6))
    L = np.empty((6, 6))
    step = np.empty(6)
    Tn = np.empty((4, 4))
    mu = 1e-3
    converged = False
    it = 0
    rel = np.inf
    dh = np.empty(6)
    for it in range(1, max_iter + 1):
        for i in range(6):
            dh[i] = max(H[i, i], 1e-12)
        improved = False
        small_step = False
        for _ in range(10):
            for i in range(6):
                for j in range(6):
                    A[i, j] = H[i, j]
                A[i, i] += mu * dh[i]
            if _cholesky(A, L):
                _chol_solve(L, g, step)
            elif not _lu_solve(A, g, step):
                mu *= 10
                continue
            for i in range(6):
                step[i] = -step[i]
            gs = 0.0
            sHs = 0.0
            for i in range(6):
                gs += g[i] * step[i]
                hs = 0.0
                for j in range(6):
                    hs += H[i, j] * step[j]
                sHs += step[i] * hs
            pred = -gs - 0.5 * sHs
            rot = np.sqrt(step[0] * step[0] + step[1] * step[1] + step[2] * step[2])
            tra = np.sqrt(step[3] * step[3] + step[4] * step[4] + step[5] * step[5])
            if pred <= converged_rel * cost + 1e-300 or 100 * rot + tra < 1e-7:
                small_step = True
                break
            _exp_update(T, step, Tn)
            new = _terms(Tn, S, Y, xy, inv_sig, lo, hi, sig_lam, newton, newton_near, curv, Hn, gn)
            if new < 0:  # a rod turned into the plane: a smaller step
                mu *= 10
                continue
            if new <= cost:
                rel = (cost - new) / max(cost, 1e-300)
                T[:, :] = Tn
                H[:, :] = Hn
                g[:] = gn
                cost = new
                mu = max(mu / 10, 1e-12)
                improved = True
                break
            mu *= 10
        if small_step or not improved or rel < converged_rel:
            converged = True
            break
    return T, 1 if converged else 0, it


def _lm_rows(T0, S, Y, xy, inv_sig, lo, hi, sig_lam, newton, newton_near, curv, max_iter, converged_rel):
    K = S.shape[0]
    r = np.zeros((K, 2))
    lam = np.zeros(K)
    w = np.zeros(2 * K)
    Jw = np.zeros((2 * K, 6))
    T, status, it = _lm(T0, S, Y, xy, inv_sig, lo, hi, sig_lam, newton, newton_near, curv, max_iter, converged_rel)
    if status >= 0:
        _spot_rows(T, S, Y, xy, inv_sig, r, lam, w, Jw)
    return T, status, it, r, lam, w, Jw


# ------------------------------------------------- the planar-family linear solver, per sample
# linear.solve_planar_batch's per-sample algebra (the same formulas), one sample at a time


def _cubic_max_root(B, C, D):
    p = C - B * B / 3
    q = 2 * (B * B * B) / 27 - B * C / 3 + D
    p3 = p / 3
    disc = (q / 2) ** 2 + p3 * p3 * p3
    shift = -B / 3
    if disc > 0:
        sd = np.sqrt(max(disc, 0.0))
        u, w = np.cbrt(-q / 2 + sd), np.cbrt(-q / 2 - sd)
        return max(u + w + shift, -(u + w) / 2 + shift)
    m = 2 * np.sqrt(max(-p / 3, 0.0))
    arg = 3 * q / (m * p) if m > 0 else 0.0
    theta = np.arccos(min(max(arg, -1.0), 1.0)) / 3
    best = -np.inf
    for k in range(3):
        v = m * np.cos(theta - 2 * np.pi / 3 * k) + shift
        if v > best:
            best = v
    return best


def _quartic_roots(c0, c1, c2, c3, c4, out):
    lead = c0 if abs(c0) > 1e-12 else 1e-12
    a, b, c, d = c1 / lead, c2 / lead, c3 / lead, c4 / lead
    p = b - 3 * a * a / 8
    a2 = a * a
    q = c - a * b / 2 + a2 * a / 8
    r = d - a * c / 4 + a2 * b / 16 - 3 * (a2 * a2) / 256
    m = max(_cubic_max_root(p, (p * p / 4 - r), -q * q / 8), 0.0)
    sm = np.sqrt(2 * m)
    if sm <= 1e-12:  # biquadratic
        dd = np.sqrt(max(p * p - 4 * r, 0.0))
        y0, y1 = np.sqrt(max((-p + dd) / 2, 0.0)), np.sqrt(max((-p - dd) / 2, 0.0))
        out[0], out[1], out[2], out[3] = y0, -y0, y1, -y1
    else:
        qq = q / (2 * sm)
        for i in range(2):
            sign = 1.0 if i == 0 else -1.0
            B = -sign * sm
            C = p / 2 + m + sign * qq
            sq = np.sqrt(max(B * B - 4 * C, 0.0))
            out[2 * i] = (-B + sq) / 2
            out[2 * i + 1] = (-B - sq) / 2
    for i in range(4):
        out[i] -= a / 4


def _newton_fp(th, P, Q2, G1, G2):
    c, s = np.cos(th), np.sin(th)
    s2 = 2 * s * c
    c2 = c * c - s * s
    d1 = P * s2 + Q2 * c2 + G1 * s - G2 * c
    d2 = 2 * P * c2 - 2 * Q2 * s2 + G1 * c + G2 * s
    return min(max(d1 / d2, -0.2), 0.2) if d2 > 0 else 0.0


def _circle_minima(h11, h12, h22, g1, g2, th_out, valid_out):
    co = np.empty(5)
    co[0], co[1], co[2], co[3], co[4] = h12 + g2, 2 * (g1 - h22 + h11), -6 * h12, 2 * (g1 + h22 - h11), h12 - g2
    top = 1e-300
    for i in range(5):
        top = max(top, abs(co[i]))
    for i in range(5):
        co[i] /= top
    t4 = np.empty(4)
    _quartic_roots(co[0], co[1], co[2], co[3], co[4], t4)
    th = np.empty(8)
    for i in range(4):
        th[i] = 2 * np.arctan(t4[i])
    th[4], th[5], th[6], th[7] = np.pi, 0.0, np.pi / 2, -np.pi / 2
    P, Q2, G1, G2 = h22 - h11, 2 * h12, 2 * g1, 2 * g2
    for i in range(8):
        t = th[i]
        step = _newton_fp(t, P, Q2, G1, G2)
        t = t - step
        if abs(step) > 1e-13:
            for _ in range(5):
                tn = t - _newton_fp(t, P, Q2, G1, G2)
                if tn == t:
                    break
                t = tn
        th[i] = t
    scale = abs(P) + abs(Q2) / 2 + abs(G1) / 2 + abs(G2) / 2 + 1e-300
    fs = np.empty(8)
    for i in range(8):
        t = th[i]
        c, s = np.cos(t), np.sin(t)
        s2 = 2 * s * c
        c2 = c * c - s * s
        f = h11 * c * c + Q2 * c * s + (P + h11) * s * s - G1 * c - G2 * s
        d1 = P * s2 + Q2 * c2 + G1 * s - G2 * c
        d2 = 2 * P * c2 - 2 * Q2 * s2 + G1 * c + G2 * s
        fs[i] = f if (d2 > 0 and abs(d1) <= 1e-6 * scale) else np.inf
    for i in range(1, 8):  # stable insertion sort by f
        fi, ti = fs[i], th[i]
        j = i - 1
        while j >= 0 and fs[j] > fi:
            fs[j + 1], th[j + 1] = fs[j], th[j]
            j -= 1
        fs[j + 1], th[j + 1] = fi, ti
    j2 = 0
    for j in range(8):
        dth = th[j] - th[0]
        if abs(dth - (2 * np.pi) * np.rint(dth * (0.5 / np.pi))) > 1e-4 and np.isfinite(fs[j]):
            j2 = j
            break
    th_out[0], th_out[1] = th[0], th[j2]
    valid_out[0], valid_out[1] = np.isfinite(fs[0]), j2 > 0


def _orthonormal_pair(r1, r2, R):
    a = r1[0] * r1[0] + r1[1] * r1[1] + r1[2] * r1[2]
    b = r1[0] * r2[0] + r1[1] * r2[1] + r1[2] * r2[2]
    c = r2[0] * r2[0] + r2[1] * r2[1] + r2[2] * r2[2]
    sd = np.sqrt(max(a * c - b * b, 1e-300))
    st = np.sqrt(a + c + 2 * sd)
    m11, m12, m22 = (a + sd) / st, b / st, (c + sd) / st
    idet = 1.0 / (m11 * m22 - m12 * m12)
    i11, i12, i22 = m22 * idet, -m12 * idet, m11 * idet
    for i in range(3):
        R[i, 0] = r1[i] * i11 + r2[i] * i12
        R[i, 1] = r1[i] * i12 + r2[i] * i22
    R[0, 2] = R[1, 0] * R[2, 1] - R[2, 0] * R[1, 1]
    R[1, 2] = R[2, 0] * R[0, 1] - R[0, 0] * R[2, 1]
    R[2, 2] = R[0, 0] * R[1, 1] - R[1, 0] * R[0, 1]


def _planar_one(xy, Pp, Yp, Rn, tol2, T, oks):
    """One sample: xy (s, 2), Pp, Yp (s, 3) in the normal's frame; T (4, 4, 4), oks (4,) filled."""
    eps = 1e-12
    ns = xy.shape[0]
    for k in range(4):
        oks[k] = False
        for i in range(4):
            for j in range(4):
                T[k, i, j] = 0.0
    cx = 0.0
    cy = 0.0
    for i in range(ns):
        cx += xy[i, 0]
        cy += xy[i, 1]
    cx /= ns
    cy /= ns
    ss = 0.0
    for i in range(ns):
        ss += (xy[i, 0] - cx) ** 2 + (xy[i, 1] - cy) ** 2
    sc = max(np.sqrt(ss / ns), 1e-9)
    isc = 1.0 / sc
    ux = np.empty(ns)
    uy = np.empty(ns)
    px = np.empty(ns)
    py = np.empty(ns)
    ph = np.empty(ns)
    o = np.zeros(3)
    for i in range(ns):
        ux[i] = (xy[i, 0] - cx) * isc
        uy[i] = (xy[i, 1] - cy) * isc
        for j in range(3):
            o[j] += Pp[i, j]
    for j in range(3):
        o[j] /= ns
    suu = suv = svv = suh = svh = sh = 0.0
    for i in range(ns):
        px[i] = (Pp[i, 0] - o[0]) * isc
        py[i] = (Pp[i, 1] - o[1]) * isc
        ph[i] = (Pp[i, 2] - o[2]) * isc
        suu += ux[i] * ux[i]
        suv += ux[i] * uy[i]
        svv += uy[i] * uy[i]
        suh += ux[i] * ph[i]
        svh += uy[i] * ph[i]
        sh += ph[i]
    half = 0.5 * (suu + svv)
    rad = np.sqrt(0.25 * (suu - svv) ** 2 + suv * suv)
    lp = half + rad
    lm = (suu * svv - suv * suv) / max(lp, 1e-300)
    ok = min(lm, ns) > tol2 * max(lp, ns)
    a11, a22 = suu + eps, svv + eps
    det = a11 * a22 - suv * suv
    if det == 0:
        return
    a = (a22 * suh - suv * svh) / det
    b = (a11 * svh - suv * suh) / det
    cc = sh / (ns + eps)
    nrm = np.hypot(a, b)
    if nrm > 1 - 1e-9:
        shrink = (1 - 1e-9) / max(nrm, 1e-300)
        a, b = a * shrink, b * shrink
    g11, g12, g22 = 1 - a * a, -a * b, 1 - b * b
    sd = np.sqrt(max(g11 * g22 - g12 * g12, 0.0))
    st = np.sqrt(max(g11 + g22 + 2 * sd, 1e-300))
    S00, S01, S11 = (g11 + sd) / st, g12 / st, (g22 + sd) / st
    wx = np.empty(ns)
    wy = np.empty(ns)
    mx = np.empty(ns)
    my = np.empty(ns)
    r = np.empty(ns)
    bxx = bxy = byy = 0.0
    for i in range(ns):
        wx[i] = S00 * ux[i] + S01 * uy[i]
        wy[i] = S01 * ux[i] + S11 * uy[i]
        x, y = -Yp[i, 1], Yp[i, 0]
        n_ = max(np.sqrt(x * x + y * y), 1e-300)
        mx[i] = x / n_
        my[i] = y / n_
        r[i] = mx[i] * px[i] + my[i] * py[i]
        bxx += mx[i] * mx[i]
        bxy += mx[i] * my[i]
        byy += my[i] * my[i]
    hb = 0.5 * (bxx + byy)
    rb = np.sqrt(0.25 * (bxx - byy) ** 2 + bxy * bxy)
    lbp = hb + rb
    lbm = (bxx * byy - bxy * bxy) / max(lbp, 1e-300)
    ok = ok and lbm > tol2 * max(lbp, 1e-300)
    b11, b22 = bxx + eps, byy + eps
    dd = b11 * b22 - bxy * bxy
    if dd == 0:
        return
    idet = 1.0 / dd
    i00, i01, i11 = b22 * idet, -bxy * idet, b11 * idet
    Bpx = np.empty(ns)
    Bpy = np.empty(ns)
    for i in range(ns):
        Bpx[i] = i00 * mx[i] + i01 * my[i]
        Bpy[i] = i01 * mx[i] + i11 * my[i]
    rt = _proj_out(r, Bpx, Bpy, mx, my)
    A0 = np.empty(ns)
    A1 = np.empty(ns)
    ths = np.empty(2)
    valid = np.empty(2, np.bool_)
    r1 = np.empty(3)
    r2 = np.empty(3)
    Rl = np.empty((3, 3))
    tl = np.empty(3)
    for br in range(2):
        sg = 1.0 if br == 0 else -1.0
        for i in range(ns):
            wyb = wy[i] * sg
            A0[i] = mx[i] * wx[i] + my[i] * wyb
            A1[i] = my[i] * wx[i] - mx[i] * wyb
        At0 = _proj_out(A0, Bpx, Bpy, mx, my)
        At1 = _proj_out(A1, Bpx, Bpy, mx, my)
        H00 = H01 = H11 = G0 = G1 = 0.0
        for i in range(ns):
            H00 += At0[i] * At0[i]
            H01 += At0[i] * At1[i]
            H11 += At1[i] * At1[i]
            G0 += At0[i] * rt[i]
            G1 += At1[i] * rt[i]
        _circle_minima(H00, H01, H11, G0, G1, ths, valid)
        for j in range(2):
            th = ths[j]
            c_, s_ = np.cos(th), np.sin(th)
            tpx = tpy = 0.0
            for i in range(ns):
                res = r[i] - A0[i] * c_ - A1[i] * s_
                tpx += Bpx[i] * res
                tpy += Bpy[i] * res
            u00, u01, u10, u11 = c_, -s_ * sg, s_, c_ * sg
            r1[0] = u00 * S00 + u01 * S01
            r2[0] = u00 * S01 + u01 * S11
            r1[1] = u10 * S00 + u11 * S01
            r2[1] = u10 * S01 + u11 * S11
            r1[2], r2[2] = a, b
            _orthonormal_pair(r1, r2, Rl)
            tl[0] = o[0] + sc * tpx - cx * Rl[0, 0] - cy * Rl[0, 1]
            tl[1] = o[1] + sc * tpy - cx * Rl[1, 0] - cy * Rl[1, 1]
            tl[2] = o[2] + sc * cc - cx * Rl[2, 0] - cy * Rl[2, 1]
            k = 2 * br + j
            fin = True
            for i in range(3):
                for jj in range(3):
                    v = 0.0
                    for m in range(3):
                        v += Rn[i, m] * Rl[m, jj]
                    T[k, i, jj] = v
                v = 0.0
                for m in range(3):
                    v += tl[m] * Rn[i, m]
                T[k, i, 3] = v
            T[k, 3, 3] = 1.0
            for i in range(4):
                for jj in range(4):
                    if not np.isfinite(T[k, i, jj]):
                        fin = False
            oks[k] = ok and valid[j] and fin


def _proj_out(v, Bpx, Bpy, mx, my):
    ex = 0.0
    ey = 0.0
    for i in range(v.shape[0]):
        ex += Bpx[i] * v[i]
        ey += Bpy[i] * v[i]
    out = np.empty(v.shape[0])
    for i in range(v.shape[0]):
        out[i] = v[i] - mx[i] * ex - my[i] * ey
    return out


def _planar_batch(xy, Pp, Yp, Rn, tol2):
    K = xy.shape[0]
    T = np.zeros((4 * K, 4, 4))
    oks = np.zeros(4 * K, np.bool_)
    for k in range(K):
        _planar_one(xy[k], Pp[k], Yp[k], Rn, tol2, T[4 * k:4 * k + 4], oks[4 * k:4 * k + 4])
    return T, oks


def planar_solve(xy, Pp, Yp, Rn, tol2):
    """linear.solve_planar_batch compiled: xy (K, s, 2), Pp, Yp (K, s, 3) already in the
    normal's frame (``@ Rn``); returns fid_T_slice (4K, 4, 4) and ok (4K,)."""
    c = np.ascontiguousarray
    return _planar_batch(c(xy, float), c(Pp, float), c(Yp, float), c(Rn, float), float(tol2))


# ------------------------------------------------- detection: each spot's texture sigma
# imaging.detect._texture_sigma and _clip_centroid (the same steps), one spot at a time


def _median_sorted(v):
    """Median of a 1-D array, as np.median gives it (the mean of the two middle values for an
    even count), by selection on a copy (Hoare's quickselect): O(n), where a sort of each
    of a spot's ~100 small windows was most of the time."""
    a = v.copy()
    n = a.shape[0]
    k = (n - 1) // 2
    lo, hi = 0, n - 1
    while lo < hi:
        pivot = a[(lo + hi) // 2]
        i, j = lo, hi
        while i <= j:
            while a[i] < pivot:
                i += 1
            while a[j] > pivot:
                j -= 1
            if i <= j:
                a[i], a[j] = a[j], a[i]
                i += 1
                j -= 1
        if k <= j:
            hi = j
        elif k >= i:
            lo = i
        else:
            break
    lower = a[k]
    if n % 2 == 1:
        return lower
    upper = a[k + 1]  # the smallest of what lies above position k
    for i in range(k + 2, n):
        if a[i] < upper:
            upper = a[i]
    return 0.5 * (lower + upper)


def _clip_centroid_one(patch, clip_sigma, clip_frac, out):
    """detect._clip_centroid of one n x n patch: (row, col) relative to its centre into ``out``."""
    n = patch.shape[0]
    ring = np.empty(4 * n - 4)
    k = 0
    for j in range(n):
        ring[k] = patch[0, j]
        k += 1
    for j in range(n):
        ring[k] = patch[n - 1, j]
        k += 1
    for i in range(1, n - 1):
        ring[k] = patch[i, 0]
        k += 1
    for i in range(1, n - 1):
        ring[k] = patch[i, n - 1]
        k += 1
    bg = _median_sorted(ring)
    dd = np.empty(4 * (n - 1))
    k = 0
    for j in range(n - 1):
        dd[k] = abs(patch[0, j + 1] - patch[0, j])
        dd[k + (n - 1)] = abs(patch[n - 1, j + 1] - patch[n - 1, j])
        dd[k + 2 * (n - 1)] = abs(patch[j + 1, 0] - patch[j, 0])
        dd[k + 3 * (n - 1)] = abs(patch[j + 1, n - 1] - patch[j, n - 1])
        k += 1
    noise = max(1.4826 * _median_sorted(dd) / np.sqrt(2.0), 1e-6)
    peak = -np.inf
    for i in range(n):
        for j in range(n):
            if patch[i, j] > peak:
                peak = patch[i, j]
    t = bg + max(clip_sigma * noise, clip_frac * (peak - bg))
    tot = 0.0
    sr = np.zeros(n)
    sc = np.zeros(n)
    for i in range(n):
        for j in range(n):
            w = patch[i, j] - t
            if w > 0:
                sr[i] += w
                sc[j] += w
                tot += w
    tot = max(tot, 1e-12)
    cr = 0.0
    cc = 0.0
    for i in range(n):
        d = i - (n - 1) / 2
        cr += sr[i] * d
        cc += sc[i] * d
    out[0] = cr / tot
    out[1] = cc / tot


def _texture_one(pix, r0, c0, h, thr, unit, trim, clip_sigma, clip_frac):
    H, W = pix.shape
    n = 2 * h + 1
    nw = unit.shape[0]
    dist = n + 1
    own = np.empty((n, n))
    for a in range(n):
        rr = min(max(r0 - h + a, 0), H - 1)
        for b in range(n):
            own[a, b] = pix[rr, min(max(c0 - h + b, 0), W - 1)]
    base = np.empty(2)
    _clip_centroid_one(own, clip_sigma, clip_frac, base)
    bgw = np.empty((n, n))
    trial = np.empty((n, n))
    diffs = np.empty(n * (n - 1))
    cen = np.empty(2)
    sq = np.full((2, nw), np.inf)
    cnt = 0
    for j in range(nw):
        orr = int(np.rint(unit[j, 0] * dist))
        occ = int(np.rint(unit[j, 1] * dist))
        cr, ccn = r0 + orr, c0 + occ
        okpos = cr - h >= 0 and cr + h < H and ccn - h >= 0 and ccn + h < W
        if not okpos:
            continue  # (not clean: its shift is not used)
        top = -np.inf
        for a in range(n):
            for b in range(n):
                v = pix[cr - h + a, ccn - h + b]
                bgw[a, b] = v
                if v > top:
                    top = v
        if not (top < thr):
            continue
        med = _median_sorted(bgw.ravel())
        dev = 0.0
        for a in range(n):
            for b in range(n):
                dev = max(dev, abs(bgw[a, b] - med))
        k = 0
        for a in range(n):
            for b in range(n - 1):
                diffs[k] = abs(bgw[a, b + 1] - bgw[a, b])
                k += 1
        dnoise = 1.4826 * _median_sorted(diffs) / np.sqrt(2.0)
        if not (dev <= 8.0 * dnoise + 30.0):
            continue
        for a in range(n):
            for b in range(n):
                trial[a, b] = own[a, b] + bgw[a, b] - med
        _clip_centroid_one(trial, clip_sigma, clip_frac, cen)
        for ax in range(2):
            sh = cen[ax] - base[ax]
            sq[ax, cnt] = sh * sh if np.isfinite(sh) else np.inf
        cnt += 1
    if cnt < 4:
        return np.nan
    keep = max(cnt - 2, 1)
    f = trim[cnt] if cnt < trim.shape[0] else 1.0
    best = -np.inf
    for ax in range(2):
        v = np.sort(sq[ax, :cnt])
        tot = 0.0
        for i in range(keep):
            tot += v[i]
        best = max(best, tot / keep / f)
    return np.sqrt(best)


def _texture_all(pix, rr, cc, half, thr, unit, trim, clip_sigma, clip_frac):
    out = np.empty(rr.shape[0])
    for i in range(rr.shape[0]):
        out[i] = _texture_one(pix, rr[i], cc[i], half[i], thr, unit, trim, clip_sigma, clip_frac)
    return out


def texture_sigma(pix, rc, half, thr, unit, trim, clip_sigma, clip_frac):
    """imaging.detect._texture_sigma compiled: ``pix`` (H, W) (any real dtype), ``rc`` (k, 2) spot
    centres, ``half`` (k,) window half-sizes, ``unit`` (12, 2) the window directions
    (sin, cos), ``trim`` the trimmed-mean factor by count (1.0 where none)."""
    c = np.ascontiguousarray
    centre = np.rint(np.asarray(rc, float)).astype(np.int64)
    return _texture_all(c(pix), c(centre[:, 0]), c(centre[:, 1]), c(half, np.int64), float(thr), c(unit, float), c(trim, float),
                        float(clip_sigma), float(clip_frac))


def lm_refine(T0, S, Y, xy, inv_sig, lo, hi, sig_lam, newton, newton_near, curv, max_iter, converged_rel):
    """The compiled refinement: ``(T, status, n_iter, r, lam, w, Jw)``, status 1 converged,
    0 not, -1 the start is not admissible; at ``T`` the spots' residuals ``r`` (K, 2),
    crossings ``lam`` (K,), whitened residuals ``w`` (2K,) and Jacobian ``Jw`` (2K, 6).
    Arrays are float64 and C-contiguous (copied if not)."""
    c = np.ascontiguousarray
    return _lm_rows(c(T0, float), c(S, float), c(Y, float), c(xy, float), c(inv_sig, float), c(lo, float),
                    c(hi, float), float(sig_lam), bool(newton), float(newton_near), c(curv, float), int(max_iter),
                    float(converged_rel))


def warm_up() -> bool:
    """Compile (or load from the cache) every kernel before the first registration needs it,
    by running each once on a small made-up problem (this module imports nothing of ctbot's:
    it sits below every layer). True when the compiled code is in use."""
    if not active():
        return False
    # a refinement: four rods along z crossing the plane at the corners of a square
    S = np.array([[0.0, 0, -5], [10.0, 0, -5], [0.0, 10, -5], [10.0, 10, -5]])
    Y = np.tile([0.0, 0.0, 1.0], (4, 1))
    xy = S[:, :2] - 5.0 + 0.01
    sig = np.full((4, 2), 20.0)
    lm_refine(np.eye(4), S, Y, xy, sig, np.full(4, -1.0), np.full(4, 11.0), 1e-3, True, 1.0,
              np.zeros((36, 18)), 5, 1e-9)
    # a planar solve: four rods perpendicular to z, in two layers
    Pp = np.array([[[0.0, 0, 0], [10.0, 0, 0], [0.0, 0, 10], [10.0, 5, 10]]])
    Yp = np.array([[[0.0, 1, 0], [0.0, 1, 0], [0.0, 1, 0], [0.6, 0.8, 0]]])
    planar_solve(np.array([[[0.0, 0], [10.0, 0], [0.0, 10], [10.0, 10]]]), Pp, Yp, np.eye(3), 1e-8)
    angles = np.radians(np.arange(0, 360, 30))
    unit = np.stack([np.sin(angles), np.cos(angles)], 1)
    for dtype in (np.float32, np.float64):  # the detector's pixels (HU as float32; float64 from arrays)
        texture_sigma(np.zeros((64, 64), dtype), np.array([[32.0, 32.0]]), np.array([4]), 2000.0, unit,
                      np.ones(13), 4.0, 0.1)
    return True
