"""Small statistics shared by registration and planning.

:func:`radial_quantile`: the radius that contains a zero-mean Gaussian error with a
given probability — the "within X mm with 95 % probability" bound a radiologist sees
and the 99 % bound the registration's quality gate checks. :func:`radial_quantiles`: the
same for a stack of covariances at once (the registration's six target points).
"""

from __future__ import annotations

import math

import numpy as np

from ctbot.errors import InputError

__all__ = ["radial_quantile", "radial_quantiles"]

_SAMPLES: dict = {}


def radial_quantile(cov, prob: float = 0.95) -> float:
    """Radius r (mm) with ``P(|e| <= r) = prob`` for ``e ~ N(0, cov)`` (any dimension).

    ``|e|² = Σ λ_i z_i²`` (λ the eigenvalues): one dimension in closed form, otherwise the
    quantile of a fixed scrambled Sobol' sample of 2^16 standard normal vectors
    (deterministic; relative error below 0.3 %, checked against the chi-square law).

    Parameters
    ----------
    cov : array_like, shape (k, k)
        Covariance of the error (mm²), symmetric positive semi-definite; any frame (the
        radius is frame-independent).
    prob : float
        Probability in (0, 1): 0.95 for the bound a radiologist sees, 0.99 for the gate.

    Returns
    -------
    float
        The radius in mm (0 for a zero covariance).

    Raises
    ------
    ctbot.errors.InputError
        ``cov`` not a finite square matrix, or ``prob`` outside (0, 1).

    Examples
    --------
    >>> bool(abs(radial_quantile(np.diag([4.0, 4.0]), 0.5) - 2 * np.sqrt(2 * np.log(2))) < 0.01)   # Rayleigh median
    True
    >>> round(radial_quantile([[1.0]], 0.95), 3)   # one dimension: the two-sided normal quantile
    1.96
    """
    C = np.asarray(cov, float)
    if C.ndim != 2 or C.shape[0] != C.shape[1] or not np.all(np.isfinite(C)):
        raise InputError(f"`cov` must be a finite square matrix, got shape {C.shape}")
    if not 0 < prob < 1:
        raise InputError(f"`prob` must be in (0, 1), got {prob!r}")
    lam = np.linalg.eigvalsh((C + C.T) / 2)
    top = float(lam.max()) if lam.size else 0.0
    if top <= 0:
        return 0.0
    lam = lam[lam > 1e-12 * top] / top  # normalised; the radius scales by sqrt(top)
    if len(lam) == 1:
        from scipy.stats import norm

        return float(norm.ppf(0.5 + prob / 2) * math.sqrt(top))
    z2, n_all, n_below = _upper_tail(len(lam), prob)
    # np.quantile(full sample, prob), linear interpolation, from the rows that can reach it
    h = prob * (n_all - 1) - n_below
    lo = int(math.floor(h))
    if lo < 0:  # cannot happen for the cached tails; kept as a guard
        return float(math.sqrt(np.quantile((_normal_sample(len(lam)) ** 2) @ lam, prob) * top))
    v = np.partition(z2 @ lam, [lo, min(lo + 1, len(z2) - 1)])
    q = v[lo] + (h - lo) * (v[min(lo + 1, len(z2) - 1)] - v[lo])
    return float(math.sqrt(q * top))



def radial_quantiles(covs, prob: float = 0.95) -> np.ndarray:
    """:func:`radial_quantile` of each covariance of a stack, in one pass.

    The same numbers as calling :func:`radial_quantile` on each (the same fixed sample,
    the same interpolation): one batched eigenvalue call, and one product and one
    partition per group of matrices of equal rank instead of one per matrix.

    Parameters
    ----------
    covs : array_like, shape (P, k, k)
        Covariances (mm²), each symmetric positive semi-definite.
    prob : float
        Probability in (0, 1).

    Returns
    -------
    ndarray, shape (P,)
        The radii, mm.

    Raises
    ------
    ctbot.errors.InputError
        ``covs`` not a finite stack of square matrices, or ``prob`` outside (0, 1).

    Examples
    --------
    >>> C = np.stack([np.diag([4.0, 4.0]), np.diag([1.0, 0.0]), np.zeros((2, 2))])   # Rayleigh 95 %: 4.895
    >>> r = radial_quantiles(C, 0.95)
    >>> [round(float(x), 3) for x in r], bool(r[0] == radial_quantile(C[0], 0.95))
    ([4.898, 1.96, 0.0], True)
    """
    C = np.asarray(covs, float)
    if C.ndim != 3 or C.shape[1] != C.shape[2] or not np.all(np.isfinite(C)):
        raise InputError(f"`covs` must be a finite stack of square matrices (P, k, k), got shape {C.shape}")
    if not 0 < prob < 1:
        raise InputError(f"`prob` must be in (0, 1), got {prob!r}")
    out = np.zeros(len(C))
    if not len(C) or not C.shape[1]:
        return out
    lam_all = np.linalg.eigvalsh((C + np.swapaxes(C, 1, 2)) / 2)  # ascending, per matrix
    top = lam_all[:, -1]
    keep = lam_all > 1e-12 * top[:, None]
    rank = np.where(top > 0, keep.sum(axis=1), 0)
    for k in np.unique(rank):
        idx = np.flatnonzero(rank == k)
        if k == 0:
            continue
        if k == 1:
            from scipy.stats import norm

            out[idx] = norm.ppf(0.5 + prob / 2) * np.sqrt(top[idx])
            continue
        # the k largest eigenvalues, in the order radial_quantile keeps them (ascending)
        lam = lam_all[idx][:, -k:] / top[idx, None]
        z2, n_all, n_below = _upper_tail(int(k), prob)
        h = prob * (n_all - 1) - n_below
        lo = int(math.floor(h))
        if lo < 0:  # cannot happen for the cached tails; kept as a guard
            out[idx] = [radial_quantile(c, prob) for c in C[idx]]
            continue
        hi = min(lo + 1, len(z2) - 1)
        v = np.partition(lam @ z2.T, [lo, hi], axis=1)  # (matrices, rows): contiguous rows
        q = v[:, lo] + (h - lo) * (v[:, hi] - v[:, lo])
        out[idx] = np.sqrt(q * top[idx])
    return out


_TAILS: dict = {}


def _upper_tail(k: int, prob: float):
    """The rows of the fixed sample whose |z|² can reach the ``prob`` quantile of
    ``Σ λ_i z_i²`` for any λ normalised to max 1, their squares, the sample size and
    how many rows were left out.

    ``Σ λ_i z_i² <= |z|²`` (λ <= 1) and ``>= z_j²`` for the j with λ_j = 1, so the
    quantile is at least the smallest per-column quantile ``t`` of ``z_j²``: rows with
    ``|z|² < t`` lie below it whatever λ is. Ranking only the others gives the same
    quantile as the whole sample, about 12x faster at 99 % in 3-D.
    """
    key = (k, float(prob))
    if key not in _TAILS:
        z2 = _normal_sample(k) ** 2
        t = float(np.min(np.quantile(z2, prob, axis=0)))
        keep = z2.sum(axis=1) >= t
        if len(_TAILS) > 16:
            _TAILS.clear()
        _TAILS[key] = (np.ascontiguousarray(z2[keep]), len(z2), int(np.sum(~keep)))
    return _TAILS[key]


def _normal_sample(k: int) -> np.ndarray:
    """The fixed sample: 2^16 scrambled Sobol' points in k dimensions mapped to standard normal.

    Computing it needs ``scipy.stats``, whose import alone takes about 1 s (most of a one-shot
    ``ctbot register``): the sample is kept in the user's cache folder (:func:`_cache_dir`) and
    read from there next time, checked against the SHA-256 stored with it (a file that does
    not match is ignored and written anew). The same numbers either way (a test)."""
    if k not in _SAMPLES:
        z = _cached_sample(k)
        if z is None:
            from scipy.stats import norm, qmc

            u = qmc.Sobol(d=k, scramble=True, seed=20240601).random_base2(16)
            z = norm.ppf(np.clip(u, 1e-12, 1 - 1e-12))
            _store_sample(k, z)
        _SAMPLES[k] = z
    return _SAMPLES[k]


def _cache_dir():
    """``$CTBOT_CACHE_DIR``, else ``$XDG_CACHE_HOME/ctbot``, else ``~/.cache/ctbot``."""
    import os
    from pathlib import Path

    if os.environ.get("CTBOT_CACHE_DIR"):
        return Path(os.environ["CTBOT_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "ctbot"


def _sample_path(k: int):
    import scipy

    return _cache_dir() / f"normal-sobol-2e16-k{k}-seed20240601-scipy{scipy.__version__}.npz"


def _cached_sample(k: int):
    import hashlib

    try:
        with np.load(_sample_path(k), allow_pickle=False) as f:
            z, digest = f["z"], str(f["sha256"])
    except (OSError, KeyError, ValueError):
        return None
    if z.shape != (2**16, k) or z.dtype != np.float64 or hashlib.sha256(z.tobytes()).hexdigest() != digest:
        return None
    return z


def _store_sample(k: int, z: np.ndarray) -> None:
    import hashlib
    import os

    path = _sample_path(k)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp.npz")
        np.savez(tmp, z=z, sha256=np.array(hashlib.sha256(z.tobytes()).hexdigest()))
        os.replace(tmp, path)
    except OSError:  # a read-only home: computed again next time, nothing else
        pass
