"""Cramér-Rao lower bound on the number of measurements needed to reach the target zone.

Normalised units: positions in PSF sigmas per axis, intensity 1 at the emitter. A sample at
offset u = x - mu from the emitter measures A g(u), g(u) = exp(-|u|^2 / 2), with the amplitude A
(= 1) known. Its Fisher information about the emitter position mu is

    J(u) = (dg/dmu)(dg/dmu)^T / var = g(u)^2 u u^T / var(u)

- paper's noise (additive Gaussian, var = nbar^2 = 1/SNR^2): trace J = |u|^2 exp(-|u|^2) SNR^2,
  largest at |u| = 1: J_max = SNR^2 / e;
- shot noise (k ~ Poisson(N g + B), s = (k - B)/N, var = (N g + B)/N^2):
  trace J = N^2 |u|^2 g^2 / (N g + B); without background J_max = 2 N / e at |u| = sqrt(2),
  with background the maximum is found numerically.

K samples give a Fisher matrix F with trace F <= K J_max. Spreading it evenly over the three
axes (the symmetric allocation; any efficient stencil such as the six-point or tetrahedral one
centred on the emitter achieves it) the covariance of an efficient unbiased estimator is
F^-1 = 3 / (K J_max) I, so |error|^2 (3 / (K J_max))^-1 follows chi^2 with 3 degrees of freedom.
The estimate lies in the target zone (radius r_eps = sqrt(2 eps)) with probability p when

    K >= K_CR = 3 chi2_3(p) / (r_eps^2 J_max)          (at least 3: three unknowns)

e.g. Gaussian noise, eps = 0.1, p = 0.95: K_CR = 3 * 7.815 * e / (0.2 SNR^2) = 318.6 / SNR^2
(SNR 1: 319, SNR 5: 12.7, SNR 20: 0.8 -> 3); Poisson without background: K_CR = 159.3 / N.
It is a lower bound for any placement strategy (J_max is the best any single sample can give)
and any unbiased estimator; it ignores the cost of first finding the emitter.

Two caveats when comparing a method's fix95 with it (neither changes the formula):

- fix95 asks that the focus *stays* in the zone from K on, which is stricter than being in it at
  K: for an efficient running estimate (error ~ W(K)/K, W a 3D random walk) the 95 % quantile of
  sup_{K' >= K} |error| is about 1.08 times that of |error(K)|, i.e. ~1.17 K_CR measurements.
- K_CR counts only the information of the samples. A method that is also told where the
  emitter can be (a prior, e.g. the start-intensity shell |mu - start| = r0 +- sd used by
  :func:`~find_plugin.core.methods.ml_placed.ml_placed` when the knowledge has
  ``start_distance_sd``) carries extra information and may come close to or below K_CR; the
  Bayesian version adds the prior's information to F (for the shell: 1 / sd^2 along the radial
  direction).
"""

from __future__ import annotations

import math

import numpy as np

from . import _validate
from .zone import TargetZone


def information_per_sample(u, snr: float | None = None, photons: float | None = None,
                           background: float = 0.0) -> np.ndarray:
    """Return the trace of the Fisher information of one sample at offsets ``u`` (..., 3)."""
    u = np.asarray(u, dtype=float)
    rho2 = np.einsum("...i,...i->...", u, u)
    g = np.exp(-0.5 * rho2)
    if (snr is None) == (photons is None):
        raise ValueError("give exactly one of snr (Gaussian noise) or photons (Poisson)")
    if snr is not None:
        snr = float(_validate.positive("snr", snr))
        return rho2 * g**2 * snr**2
    n = float(_validate.positive("photons", photons))
    b = float(_validate.non_negative("background", background))
    return n**2 * rho2 * g**2 / (n * g + b)


def max_information_per_sample(snr: float | None = None, photons: float | None = None,
                               background: float = 0.0) -> tuple[float, float]:
    """Return (J_max, best |u|): the largest single-sample information and where it is."""
    from scipy import optimize
    if snr is not None and photons is None:
        snr = float(_validate.positive("snr", snr))
        return snr**2 / math.e, 1.0

    def neg(rho: float) -> float:
        return -float(information_per_sample(np.array([rho, 0.0, 0.0]), snr, photons, background))

    res = optimize.minimize_scalar(neg, bounds=(0.05, 4.0), method="bounded",
                                   options={"xatol": 1e-8})
    return float(-res.fun), float(res.x)


def crb_measurements(snr: float | None = None, photons: float | None = None,
                     background: float = 0.0, eps: float = 0.1, probability: float = 0.95
                     ) -> float:
    """Return K_CR = max(3, 3 chi2_3(p) / (r_eps^2 J_max)), the bound (not rounded up)."""
    from scipy import stats
    if not 0.0 < probability < 1.0:
        raise ValueError(f"probability must be in (0, 1), got {probability!r}")
    radius = TargetZone(eps).radius
    j_max, _ = max_information_per_sample(snr, photons, background)
    k = 3.0 * stats.chi2.ppf(probability, 3) / (radius**2 * j_max)
    return float(max(3.0, k))
