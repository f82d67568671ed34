"""Monte-Carlo runs in which every method knows only what a user knows.

The truth is normalised by the TRUE sigma and I_max (emitter at the origin, PSF
exp(-|u|^2/2)); every run's method works in its OWN normalised units, built from the
calibration it is given (:class:`UserKnowledge`, drawn per run):

- positions: the method's v = u / f_sigma (f_sigma per run and axis: assumed / true sigma);
- intensities: the method's s = (rate - B_est) / I_a with I_a = f_I I_max; with the paper's
  additive noise s = (g + n / SNR) / f_I, the method told an SNR of f_SNR SNR; with Poisson
  counts k ~ Poisson(N g + B), s = (k - B_est) / (f_I N), B_est the background measured in
  ``background_dwells`` dwells (Poisson error), the method told the photon normaliser f_I N and
  B_est (what the instrument computes from its calibration; the SNR follows from the counts);
- no start distance, no shell.

Factors: f_I and each f_sigma uniform in [0.9, 1.1], f_SNR uniform in [0.7, 1.3] (the issue's
"I_max and sigma known to +-10 %, the SNR to +-30 %"). Metrics are judged in TRUE units.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core import gaussian_psf
from ..core.methods import Knowledge, Method, make_method
from .baselines import MethodTrace

BACKGROUND_DWELLS = 100


@dataclass(frozen=True)
class UserKnowledge:
    """Per-run factors of what the method is told (arrays (N,), f_sigma (N, 3))."""

    f_i: np.ndarray
    f_sigma: np.ndarray
    f_snr: np.ndarray
    background_est: np.ndarray


def draw_knowledge(c: dict, n: int, rng: np.random.Generator, spread: float = 0.1,
                   snr_spread: float = 0.3) -> UserKnowledge:
    """Return ``n`` runs' knowledge of condition ``c`` (a ``bench compare`` condition)."""
    f_i = rng.uniform(1 - spread, 1 + spread, n)
    f_sigma = rng.uniform(1 - spread, 1 + spread, (n, 3))
    f_snr = rng.uniform(1 - snr_spread, 1 + snr_spread, n)
    if c["kind"] == "gauss":
        b_est = np.zeros(n)
    else:
        b_est = rng.poisson(c["background"] * BACKGROUND_DWELLS, n) / BACKGROUND_DWELLS
    return UserKnowledge(f_i, f_sigma, f_snr, b_est)


def method_knowledge(c: dict, user: UserKnowledge) -> Knowledge:
    """Return the core Knowledge (per run) a method is built from."""
    if c["kind"] == "gauss":
        return Knowledge(snr=c["snr"] * user.f_snr)
    return Knowledge(photons=c["photons"] * user.f_i, background=user.background_est)


def measure(c: dict, user: UserKnowledge, g: np.ndarray, rng: np.random.Generator
            ) -> np.ndarray:
    """Return the (N, K) intensities the methods see for TRUE noiseless intensities ``g``."""
    if c["kind"] == "gauss":
        return (g + rng.standard_normal(g.shape) / c["snr"]) / user.f_i[:, None]
    counts = rng.poisson(c["photons"] * g + c["background"])
    return (counts - user.background_est[:, None]) / (c["photons"] * user.f_i[:, None])


def realistic_trace(name: str, c: dict, starts: np.ndarray, budget: int,
                    rng: np.random.Generator, label: str | None = None) -> MethodTrace:
    """Run the registered method ``name`` with a user's knowledge on every run of ``starts``
    (TRUE normalised units) for ``budget`` measurements; return its trace in TRUE units."""
    user = draw_knowledge(c, starts.shape[0], rng)
    method: Method = make_method(name, method_knowledge(c, user))
    scale = user.f_sigma
    focuser = method.focuser(starts / scale, keep_trajectory=False)
    k = focuser.measurements_per_iteration
    iterations = budget // k
    offsets = np.empty((iterations + 1, starts.shape[0], 3))
    offsets[0] = starts
    for i in range(iterations):
        samples = focuser.ask()
        focuser.tell(measure(c, user, gaussian_psf(samples * scale[:, None, :]), rng))
        offsets[i + 1] = focuser.position * scale
    m = np.arange(iterations + 1) * k
    return MethodTrace(label or f"{method.label} (realistic)", offsets, m, m + (m > 0))
