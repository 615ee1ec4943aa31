"""The CT-Bot paper's registration, implemented plainly, as the benchmark's baseline.

Maurin et al. §2.4, §3 (shared/reference/ctbot-paper.md):

1. threshold the slice at +2000 HU; 8-connected components; the centroid of each
   component's thresholded pixels (binary centroid);
2. RANSAC: ``N`` random samples of 4 spots, each tested against *every ordered
   arrangement* of 4 rods (P(m, 4) = 360 for six rods);
3. for each, the 4-point linear solver exactly as published: SVD of the 12 × 9
   system, the one-parameter family, γ from the single quadratic r1·r2 = 0, the root
   with all |x_i| <= 1 (i = 1..6), orthonormalisation by SVD;
4. validation: predict every rod's spot (within its extent) and count the spots
   within the match tolerance; keep the pose with the most matches, then the smallest
   error;
5. the N-point linear least-squares refit on all matched spots, orthonormalised.

One addition, without which the published solver fails on real positions (the
fiducial 100-200 mm from pixel (0, 0) makes the 12 × 9 system so ill-conditioned
that 0.1 mm of centroid error gives garbage): the spot coordinates are centred on
their mean before solving (Hartley's normalisation, from the book the paper cites).

``N`` is chosen as RANSAC prescribes for 99 % confidence, ``log(0.01) / log(1 - w⁴)``
with the inlier ratio ``w = min(1, m / n)`` (generous to the baseline: it is told how
many rods there are), and never more than C(n, 4).
"""

from __future__ import annotations

import itertools
import math

import numpy as np
from scipy import ndimage

HU_THRESHOLD = 2000.0


def detect_binary(pixels, threshold=HU_THRESHOLD):
    """Threshold + 8-connected components + binary centroids. Returns (N, 2) (row, col)."""
    mask = pixels > threshold
    lab, n = ndimage.label(mask, structure=np.ones((3, 3)))
    if n == 0:
        return np.zeros((0, 2))
    return np.array(ndimage.center_of_mass(mask, lab, range(1, n + 1)), float).reshape(-1, 2)


def _skew(v):
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


def _system(xy, y, w):
    A = np.vstack([np.hstack([x[0] * _skew(yi), x[1] * _skew(yi), _skew(yi)]) for x, yi in zip(xy, y)])
    return A, np.concatenate(w)


def _orthonormalise(x, c=(0.0, 0.0)):
    r1, r2, t = x[0:3], x[3:6], x[6:9]
    R = np.column_stack([r1, r2, np.cross(r1, r2)])
    U, _, Vt = np.linalg.svd(R)
    R = U @ Vt
    if np.linalg.det(R) < 0:
        U[:, 2] *= -1
        R = U @ Vt
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t - c[0] * R[:, 0] - c[1] * R[:, 1]  # undo the centring of the spots
    return T


def solve4_paper(xy, y, w):
    """The paper's 4-point method: candidate fid_T_slice poses (0, 1 or 2).

    Both roots of the quadratic are returned when they pass the paper's test
    ``|x_i| <= 1`` (with 2 % slack for noise); validation by predicted spots then
    picks, as a careful reader of the paper would.
    """
    c = xy.mean(axis=0)
    A, b = _system(xy - c, y, w)
    U, d, Vt = np.linalg.svd(A)
    if d[7] < 1e-9 * d[0]:
        return []
    bp = U.T @ b
    z = np.zeros(9)
    z[:8] = bp[:8] / d[:8]
    x0 = Vt.T @ z
    v = Vt[8]
    a1, a2, b1, b2 = x0[0:3], x0[3:6], v[0:3], v[3:6]
    # (a1 + g b1).(a2 + g b2) = 0
    qa, qb, qc = b1 @ b2, a1 @ b2 + a2 @ b1, a1 @ a2
    if abs(qa) < 1e-15:
        roots = [-qc / qb] if abs(qb) > 1e-15 else []
    else:
        disc = qb * qb - 4 * qa * qc
        if disc < 0:
            return []
        s = math.sqrt(disc)
        roots = [(-qb + s) / (2 * qa), (-qb - s) / (2 * qa)]
    out = []
    for g in roots:
        x = x0 + g * v
        if np.all(np.abs(x[:6]) <= 1.02):
            out.append(_orthonormalise(x, c))
    return out


def solveN(xy, y, w):
    c = xy.mean(axis=0)
    A, b = _system(xy - c, y, w)
    x = np.linalg.lstsq(A, b, rcond=None)[0]
    return _orthonormalise(x, c)


def predict(design_arrays, fid_T_slice):
    S, Y, L = design_arrays
    R, t = fid_T_slice[:3, :3], fid_T_slice[:3, 3]
    # slice_T_fid
    p = (S - t) @ R
    d = Y @ R
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = -p[:, 2] / d[:, 2]
    xy = p[:, :2] + lam[:, None] * d[:, :2]
    inside = np.isfinite(lam) & (lam >= 0) & (lam <= L)
    return xy, inside


def _validate(arrays, T, xy, tol_mm):
    pxy, inside = predict(arrays, T)
    D = np.linalg.norm(pxy[:, None, :] - xy[None, :, :], axis=2)
    D[~inside] = np.inf
    j = np.argmin(D, axis=1)
    dj = D[np.arange(len(pxy)), j]
    ok = dj < tol_mm
    return int(ok.sum()), float(np.sum(dj[ok] ** 2)), {r: int(j[r]) for r in np.flatnonzero(ok)}


def ransac_samples(n, m, confidence=0.99):
    """RANSAC's sample count for 99 % confidence, with the inlier ratio m / n, at most C(n, 4)."""
    w_ratio = min(1.0, m / n) if n else 1.0
    if w_ratio >= 1:
        return 1
    k = math.ceil(math.log(1 - confidence) / math.log(max(1e-12, 1 - w_ratio**4)))
    return min(k, math.comb(n, 4))


def ransac_register(xy, design, *, tol_mm=1.0, rng=None, confidence=0.99, max_samples=None):
    """Returns (fid_T_slice or None, matches {rod: spot}, n_hypotheses).

    ``max_samples`` caps the samples (for timing a budget on cluttered slices; the
    result is then not the method's).
    """
    rng = np.random.default_rng(0) if rng is None else rng
    n, m = len(xy), len(design.rods)
    if n < 4:
        return None, {}, 0
    Y, W = design.directions, design.moments
    arrays = (design.starts, Y, design.lengths)
    n_samples = ransac_samples(n, m, confidence)
    if max_samples is not None:
        n_samples = min(n_samples, int(max_samples))
    arrangements = list(itertools.permutations(range(m), 4))
    best = (-1, np.inf, None, {})
    n_hyp = 0
    all_quads = list(itertools.combinations(range(n), 4))
    picks = rng.choice(len(all_quads), size=n_samples, replace=False)
    for qi in picks:
        quad = all_quads[qi]
        pts = xy[list(quad)]
        for arr in arrangements:
            n_hyp += 1
            for T in solve4_paper(pts, Y[list(arr)], W[list(arr)]):
                count, err, matches = _validate(arrays, T, xy, tol_mm)
                if count > best[0] or (count == best[0] and err < best[1]):
                    best = (count, err, T, matches)
    count, _, T, matches = best
    if T is None or count < 4:
        return None, {}, n_hyp
    rods = sorted(matches)
    T = solveN(xy[[matches[r] for r in rods]], Y[rods], W[rods])
    return T, matches, n_hyp


def adaptive_ransac_register(xy, design, *, tol_mm=1.0, rng=None, confidence=0.99, max_samples=2000):
    """A second, harder baseline: the paper's method as a competent engineer would write it.

    The same hypothesise-and-verify scheme (random 4-spot samples × every ordered
    arrangement of 4 rods, validation by predicted spots, N-point refit), but

    - **vectorised**: all P(m, 4) arrangements of a sample are solved in one batch
      (ctbot's batched minimal solver, :func:`ctbot.registration.linear.solve_minimal_batch`:
      the same linear model) and validated in one batch (every rod's predicted spot of
      every candidate pose at once);
    - **adaptive** (Fischler & Bolles; Hartley & Zisserman §4.7): the sample count
      ``log(1 - p) / log(1 - w⁴)`` is re-estimated from the best inlier ratio found so
      far, so a clean slice stops after a handful of samples;
    - it stops at once when every rod is matched.

    Returns (fid_T_slice or None, matches {rod: spot}, n_samples).
    """
    from ctbot.registration.linear import solve_minimal_batch
    from ctbot.registration.refine import predict_spots

    rng = np.random.default_rng(0) if rng is None else rng
    n, m = len(xy), len(design.rods)
    if n < 4:
        return None, {}, 0
    arr = np.array(list(itertools.permutations(range(m), 4)))  # (A, 4)
    S, Y = design.starts, design.directions
    best = (-1, np.inf, None)
    need, k = math.comb(n, 4), 0
    seen = set()
    while k < min(need, max_samples):
        quad = tuple(sorted(rng.choice(n, 4, replace=False)))
        if quad in seen:
            continue
        seen.add(quad)
        k += 1
        pts = np.broadcast_to(xy[list(quad)], (len(arr), 4, 2))
        T, ok = solve_minimal_batch(pts, S[arr], Y[arr])
        T = T[ok]
        if len(T):
            pxy, _, inside = predict_spots(design, invert_batch(T))  # (K, m, 2)
            D = np.linalg.norm(pxy[:, :, None, :] - xy[None, None, :, :], axis=3)  # (K, m, n)
            dmin = np.where(inside, np.nanmin(np.where(np.isfinite(D), D, np.inf), axis=2), np.inf)
            hit = dmin < tol_mm
            count = hit.sum(axis=1)
            err = np.where(hit, dmin**2, 0.0).sum(axis=1)
            i = int(np.lexsort((err, -count))[0])
            if count[i] > best[0] or (count[i] == best[0] and err[i] < best[1]):
                best = (int(count[i]), float(err[i]), T[i])
        if best[0] >= m:
            break
        w = max(best[0], 1) / n
        need = min(math.comb(n, 4), math.ceil(math.log(1 - confidence) / math.log(max(1e-12, 1 - w**4))))
    count, _, T = best
    if T is None or count < 4:
        return None, {}, k
    _, _, matches = _validate((design.starts, Y, design.lengths), T, xy, tol_mm)
    rods = sorted(matches)
    T = solveN(xy[[matches[r] for r in rods]], Y[rods], design.moments[rods])
    return T, matches, k


def invert_batch(T):
    """Inverses of rigid (K, 4, 4) transforms."""
    R, t = T[:, :3, :3], T[:, :3, 3]
    out = np.zeros_like(T)
    out[:, :3, :3] = R.transpose(0, 2, 1)
    out[:, :3, 3] = -np.einsum("kji,kj->ki", R, t)
    out[:, 3, 3] = 1.0
    return out
