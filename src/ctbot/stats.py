"""Small statistics shared by registration and planning.

:func:`radial_quantile`: the radius that contains a zero-mean Gaussian error with a
given probability — the "within X mm with 95 % probability" bound a radiologist sees
and the 99 % bound the registration's quality gate checks.
"""

from __future__ import annotations

import math

import numpy as np

from ctbot.errors import InputError

__all__ = ["radial_quantile"]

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
    if k not in _SAMPLES:
        from scipy.stats import norm, qmc

        u = qmc.Sobol(d=k, scramble=True, seed=20240601).random_base2(16)
        _SAMPLES[k] = norm.ppf(np.clip(u, 1e-12, 1 - 1e-12))
    return _SAMPLES[k]
