"""The analytic force model of FiND (paper Eq. 1, Supplementary Notes 1-2).

The mean change of r^2 in one iteration, at normalised distance r from the emitter, for step size
delta, learning rate lambda and noise nbar = 1/SNR (additive Gaussian noise per sample):

    F_res = -2 r (lambda/delta) exp(-r^2/2 - delta^2/2) sinh(r delta)
            + (lambda/delta)^2 exp(-r^2 - delta^2) sinh^2(r delta)
            + 3 lambda^2 nbar^2 / (2 delta^2)

Focusing needs F_res < 0 (an attractive net force). The parameters are chosen to maximise the
attraction -F_res at the target-zone boundary r_eps = sqrt(2 eps). With shot noise (Poisson counts)
the noise depends on the intensity at each sample: :func:`shot_noise_level` and
:func:`shot_noise_parameters`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import _validate
from .zone import TargetZone


def noise_level(snr) -> np.ndarray:
    """Return nbar = 1/SNR (0 for an infinite SNR); SNR must be > 0."""
    snr = _validate.positive("snr", snr, allow_inf=True)
    return 1.0 / snr


def _coefficients(r, delta, nbar):
    """Return (a, b) with F_res = -a lambda + b lambda^2."""
    r = np.asarray(r, dtype=float)
    delta = np.asarray(delta, dtype=float)
    sh = np.sinh(r * delta)
    a = 2.0 * r / delta * np.exp(-0.5 * r**2 - 0.5 * delta**2) * sh
    b = (np.exp(-(r**2) - delta**2) * sh**2 + 1.5 * np.asarray(nbar) ** 2) / delta**2
    return a, b


def resultant_force(r, learning_rate, delta, snr) -> np.ndarray:
    """Return F_res (Eq. 1), the mean change of r^2 per iteration; negative means attraction.

    All arguments broadcast: normalised distance ``r`` >= 0, ``learning_rate`` > 0,
    ``delta`` > 0, ``snr`` > 0 (inf for no noise).
    """
    _validate.non_negative("r", r)
    _validate.positive("learning_rate", learning_rate)
    _validate.positive("delta", delta)
    a, b = _coefficients(r, delta, noise_level(snr))
    lam = np.asarray(learning_rate, dtype=float)
    return -a * lam + b * lam**2


def best_learning_rate(delta, snr, r) -> np.ndarray:
    """Return the exact lambda maximising -F_res(r) at fixed ``delta`` (F is quadratic in it)."""
    _validate.positive("delta", delta)
    _validate.non_negative("r", r)
    a, b = _coefficients(r, delta, noise_level(snr))
    return a / (2.0 * b)


@dataclass(frozen=True)
class OptimalParameters:
    """Step size and learning rate that maximise the attraction -F_res at radius ``r``."""

    delta: float
    learning_rate: float
    attraction: float  # -F_res at (r, delta, learning_rate)
    snr: float
    r: float


def optimal_parameters(snr, eps: float = 0.1, r: float | None = None) -> OptimalParameters:
    """Return the exact numerical optimum of -F_res(r) over (lambda, delta).

    ``r`` defaults to the target-zone boundary r_eps = sqrt(2 eps). For fixed delta the optimum
    in lambda is analytic (lambda = a / 2b, attraction a^2 / 4b); delta is then found by a bounded
    scalar search.
    """
    snr_value = float(np.asarray(_validate.positive("snr", snr, allow_inf=True)))
    radius = TargetZone(eps).radius if r is None else float(_validate.positive("r", r))
    nbar = 1.0 / snr_value

    def neg_attraction(d: float) -> float:
        a, b = _coefficients(radius, d, nbar)
        return -(a * a) / (4.0 * b)

    from scipy import optimize  # here: importing scipy costs a command's start-up ~1 s

    res = optimize.minimize_scalar(neg_attraction, bounds=(0.05, 5.0), method="bounded",
                                   options={"xatol": 1e-7})
    d = float(res.x)
    lam = float(best_learning_rate(d, snr_value, radius))
    return OptimalParameters(delta=d, learning_rate=lam, attraction=float(-res.fun),
                             snr=snr_value, r=radius)


def closed_form_learning_rate(snr) -> np.ndarray:
    """Return the paper's closed form lambda ~ 0.64 / (0.4 + 8 nbar^2) (eps = 0.1, delta ~ 1)."""
    nbar = noise_level(snr)
    return 0.64 / (0.4 + 8.0 * nbar**2)


def eq_s6_learning_rate(snr, r: float | None = None) -> np.ndarray:
    """Return Supplementary Eq. S6, lambda ~ sqrt(e) 2 r^2 / (2 r^2 + 3 nbar^2 e) (delta = 1)."""
    nbar = noise_level(snr)
    radius = TargetZone(0.1).radius if r is None else r
    e = np.e
    return np.sqrt(e) * 2.0 * radius**2 / (2.0 * radius**2 + 3.0 * nbar**2 * e)


def predicted_t_focus(r0: float, learning_rate: float, delta: float, snr, eps: float = 0.1
                      ) -> float:
    """Return the predicted iterations to reach r_eps from ``r0``: integral of 2r dr / |F_res|.

    Returns 0 if ``r0`` is already inside and inf if the force is not attractive everywhere on
    [r_eps, r0].
    """
    radius = TargetZone(eps).radius
    r0 = float(_validate.non_negative("r0", r0))
    if r0 <= radius:
        return 0.0
    grid = np.linspace(radius, r0, 512)
    if np.any(resultant_force(grid, learning_rate, delta, snr) >= 0):
        return float("inf")

    def integrand(r: float) -> float:
        return float(2.0 * r / -resultant_force(r, learning_rate, delta, snr))

    from scipy import integrate

    value, _ = integrate.quad(integrand, radius, r0, limit=200)
    return float(value)


def force_map(learning_rates, deltas, snr, r: float | None = None, eps: float = 0.1
              ) -> np.ndarray:
    """Return -F_res on the grid (len(deltas), len(learning_rates)) at ``r`` (default r_eps).

    Positive values are attractive (focusing works); the paper's Fig. 2b,d and Fig. 3c.
    """
    radius = TargetZone(eps).radius if r is None else r
    lam = np.asarray(learning_rates, dtype=float)[None, :]
    d = np.asarray(deltas, dtype=float)[:, None]
    return -resultant_force(radius, lam, d, snr)


# -- shot noise -----------------------------------------------------------------------------
def shot_noise_level(delta: float, photons: float, background: float = 0.0,
                     r: float | None = None) -> float:
    """Return the effective nbar of the six-point stencil at distance ``r`` under shot noise.

    With k ~ Poisson(N g + B) and s = (k - B) / N a sample at intensity g has variance
    (N g + B) / N^2. Eq. 1's noise term 3 lambda^2 nbar^2 / (2 delta^2) is lambda^2 / (4 delta^2)
    times the summed variance of the six samples, so nbar^2 is their mean variance; with the
    focus at distance r along an axis the six samples see g = exp(-(r^2 + delta^2)/2) *
    (cosh(r delta), cosh(r delta), 1, 1, 1, 1) on average.
    """
    _validate.positive("delta", delta)
    n = float(_validate.positive("photons", photons))
    b = float(_validate.non_negative("background", background))
    radius = TargetZone().radius if r is None else float(_validate.non_negative("r", r))
    g_mean = np.exp(-0.5 * (radius**2 + delta**2)) * (np.cosh(radius * delta) + 2.0) / 3.0
    return float(np.sqrt((n * g_mean + b) / n**2))


def shot_noise_parameters(photons: float, background: float = 0.0, eps: float = 0.1
                          ) -> OptimalParameters:
    """Return (delta, lambda) maximising -F_res(r_eps) with intensity-dependent (Poisson) noise.

    Unlike the paper's constant noise, the noise at a sample falls with its intensity, so larger
    steps (sampling the dimmer flanks) cost less noise; the optimum uses Eq. 1 with
    nbar = :func:`shot_noise_level` (delta) and the exact lambda(delta) of the core theory.
    ``snr`` of the result is the equivalent constant-noise SNR 1 / nbar at the optimum.
    """
    radius = TargetZone(eps).radius

    def neg_attraction(d: float) -> float:
        snr = 1.0 / shot_noise_level(d, photons, background, radius)
        lam = best_learning_rate(d, snr, radius)
        return float(resultant_force(radius, lam, d, snr))

    from scipy import optimize

    res = optimize.minimize_scalar(neg_attraction, bounds=(0.2, 3.0), method="bounded",
                                   options={"xatol": 1e-6})
    d = float(res.x)
    snr = 1.0 / shot_noise_level(d, photons, background, radius)
    lam = float(best_learning_rate(d, snr, radius))
    return OptimalParameters(delta=d, learning_rate=lam, attraction=float(-res.fun), snr=snr,
                             r=radius)
