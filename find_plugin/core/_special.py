"""The few special functions the focusing path needs, without scipy (importing ``scipy.stats``
or ``scipy.special`` costs a command ~1 s of start-up): the normal tail, the CDF of a
(non-central) chi-square with 3 degrees of freedom and the quantile of the central one.

With 3 degrees of freedom these are closed forms in the normal distribution: for
X = |Z + mu|^2 (Z standard normal in 3D, nc = |mu|^2, a = |mu|, r = sqrt(x))

    P(X <= x) = Q(a - r) - Q(a + r) - phi(r - a) (1 - exp(-2 r a)) / a,

Q the normal tail and phi its density (the limit a -> 0 is the central chi-square,
erf(r / sqrt 2) - 2 r phi(r)). ``tests/test_special.py`` checks them against scipy.
"""

from __future__ import annotations

import math

import numpy as np

_erfc = np.frompyfunc(math.erfc, 1, 1)
_SQRT2 = math.sqrt(2.0)
_SQRT2PI = math.sqrt(2.0 * math.pi)


def norm_sf(x) -> np.ndarray:
    """Return the standard normal tail P(Z > x), elementwise."""
    x = np.asarray(x, dtype=float)
    return 0.5 * np.asarray(_erfc(x / _SQRT2), dtype=float)


def ncx2_3_cdf(x, nc) -> np.ndarray:
    """Return P(X <= x) for X non-central chi-square, 3 degrees of freedom, non-centrality
    ``nc`` (broadcast against ``x``); x <= 0 gives 0."""
    x, nc = np.broadcast_arrays(np.asarray(x, dtype=float), np.asarray(nc, dtype=float))
    r = np.sqrt(np.maximum(x, 0.0))
    a = np.sqrt(np.maximum(nc, 0.0))
    phi = np.exp(-0.5 * (r - a) ** 2) / _SQRT2PI
    tiny = a < 1e-8
    safe_a = np.where(tiny, 1.0, a)
    # (1 - exp(-2 r a)) / a, and its limit 2 r at a -> 0
    ratio = np.where(tiny, 2.0 * r, -np.expm1(-2.0 * r * safe_a) / safe_a)
    p = norm_sf(a - r) - norm_sf(a + r) - phi * ratio
    return np.where(x > 0, np.clip(p, 0.0, 1.0), 0.0)


def chi2_3_ppf(p: float) -> float:
    """Return the x with P(X <= x) = ``p`` for X central chi-square with 3 degrees of freedom
    (0 < p < 1; bisection to machine precision)."""
    if not 0.0 < p < 1.0:
        raise ValueError(f"p must be in (0, 1), got {p}")
    lo, hi = 0.0, 1.0
    while float(ncx2_3_cdf(hi, 0.0)) < p:
        lo, hi = hi, 2.0 * hi
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if mid in (lo, hi):
            break
        if float(ncx2_3_cdf(mid, 0.0)) < p:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def variance_upper_factor(dof) -> np.ndarray:
    """Return the factor that takes a variance estimated from ``dof`` samples to its one-sigma
    upper bound: ``dof`` over the chi-square's 16 % quantile with ``dof`` degrees of freedom
    (Wilson-Hilferty; 1.56 at 4, 1.16 at 30; ``dof`` >= 1)."""
    n = np.maximum(np.asarray(dof, dtype=float), 1.0)
    wh = 1.0 - 2.0 / (9.0 * n)
    return n / np.maximum(n * (wh - np.sqrt(2.0 / (9.0 * n))) ** 3, 1e-9)
