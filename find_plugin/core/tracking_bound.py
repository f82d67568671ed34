"""The tracking bound: the posterior Cramér–Rao bound of following a drifting emitter.

Per axis (normalised units, the axis's PSF sigma), the emitter drifts at a constant velocity
plus a random walk of variance ``q`` (sigma^2 per measurement); it is observed by one sample
per measurement at the estimate +- delta along an axis, the axes taken in a fixed cycle (the
tracker's design). A sample on the axis carries the Fisher information

    J = (N g delta)^2 / (N g + B),   g = exp(-delta^2 / 2)

(Poisson counts, N photons at the peak on B background; additive noise: J = SNR^2 g^2
delta^2), a sample on another axis none about it, and a blinking emitter's sample J times the
fraction of time it is on (the on/off state known: a bound). The Bayesian information of the
state (position, velocity) then follows Tichavsky's recursion
J_{k+1} = (Q + F J_k^{-1} F^T)^{-1} + H^T J H, F = [[1, 1], [0, 1]], Q = diag(q, 0): iterated
over the cycle to its periodic steady state, the bound on the one-measurement-ahead
prediction (what a tracker's focus is) is the mean over the cycle of (Q + F J^{-1} F^T)_00.
A constant velocity is learnt exactly in the long run (its information grows without bound),
so the steady-state bound is that of the random walk alone, which is what is computed.
"""

from __future__ import annotations

import math

import numpy as np


def sample_information(delta: float, photons=None, background: float = 0.0,
                       snr=None) -> float:
    """Return the Fisher information (1 / sigma^2) on the position of one sample at
    +- ``delta`` along the axis (amplitude 1)."""
    g = math.exp(-0.5 * float(delta) ** 2)
    if photons is None:
        return float(snr) ** 2 * g**2 * float(delta) ** 2
    n, b = float(photons), float(background)
    return (n * g * delta) ** 2 / (n * g + b)


def steady_state_bound(information: np.ndarray, q: float, cycles: int = 100000,
                       tol: float = 1e-12) -> float:
    """Return the periodic steady-state bound (sigma^2) of the prediction, per measurement
    ``information`` (one entry per measurement of the cycle: J on this axis, 0 otherwise) and
    the random-walk variance ``q`` per measurement (the velocity known: the scalar form of the
    recursion, 1/P_filtered = 1/P_predicted + J_k, P_predicted = P_filtered + q)."""
    info = np.asarray(information, dtype=float)
    q = max(float(q), 1e-300)
    p = math.sqrt(q / max(float(info.mean()), 1e-300))  # the continuous-limit guess
    last = math.inf
    for _ in range(int(cycles)):
        pred = []
        for jk in info:
            pred.append(p)
            p = 1.0 / (1.0 / p + jk) + q
        mean = float(np.mean(pred))
        if abs(mean - last) <= tol * mean:
            break
        last = mean
    return mean


def tracking_bound_nm(sigma_um, walk_nm_per_sqrt_s: float, dt_s: float, delta: float,
                      photons=None, background: float = 0.0, snr=None,
                      cycle=("x", "y", "z", "x", "y", "z"), on_fraction: float = 1.0
                      ) -> np.ndarray:
    """Return the per-axis bound (nm RMS) on the tracking error of one sample per measurement
    ``dt_s`` apart in the direction ``cycle`` (axis names), for a random walk of
    ``walk_nm_per_sqrt_s`` (on every axis), per-axis PSF sigma ``sigma_um`` and an emitter on
    ``on_fraction`` of the time."""
    sigma_nm = np.asarray(sigma_um, dtype=float) * 1e3
    j = sample_information(delta, photons, background, snr) * float(on_fraction)
    out = []
    for k, name in enumerate("xyz"):
        q = (walk_nm_per_sqrt_s / sigma_nm[k]) ** 2 * dt_s
        info = [j if c == name else 0.0 for c in cycle]
        out.append(math.sqrt(steady_state_bound(info, q)) * sigma_nm[k])
    return np.array(out)
