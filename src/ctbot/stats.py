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

    Examples
    --------
    >>> bool(abs(radial_quantile(np.diag([4.0, 4.0]), 0.5) - 2 * np.sqrt(2 * np.log(2))) < 0.01)   # Rayleigh median
    True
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
    z2 = _normal_sample(len(lam)) ** 2
    q = np.quantile(z2 @ lam, prob)
    return float(math.sqrt(q * top))


def _normal_sample(k: int) -> np.ndarray:
    if k not in _SAMPLES:
        from scipy.stats import norm, qmc

        u = qmc.Sobol(d=k, scramble=True, seed=20240601).random_base2(16)
        _SAMPLES[k] = norm.ppf(np.clip(u, 1e-12, 1 - 1e-12))
    return _SAMPLES[k]
