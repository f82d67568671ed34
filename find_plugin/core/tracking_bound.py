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
so the steady-state bound is that of the random walk alone (:func:`steady_state_bound`).

A run of finite length starts from a prior instead and learns the velocity as it goes:
:func:`finite_horizon_bound` iterates the same recursion with the state (position, velocity)
from the prior information diag(1 / p0^2, 1 / v0^2) (the tracker's own prior) and averages
the bound over the measurements the metric averages (after the first ``skip`` of the run). For
bench tracking's 30 s runs this is ~1.1x (lateral) and ~1.4x (axial) the long-run bound: the
axial position is averaged over ~5 s, and the velocity is not yet known well over that span.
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


def finite_horizon_bound(information: np.ndarray, q: float, measurements: int, p0: float,
                         v0: float, skip: float = 0.1) -> float:
    """Return the mean bound (sigma^2) of the one-measurement-ahead prediction over
    measurements ``skip * measurements`` .. ``measurements`` of a run that starts from the
    prior information diag(1 / p0^2, 1 / v0^2) on (position, velocity): a constant velocity
    (unknown) plus a random walk of variance ``q`` per measurement, ``information`` per
    measurement as for :func:`steady_state_bound` (cycled). Tichavsky's recursion on the 2x2
    information matrix, J_{k+1} = (Q + F (J_k + H^T J H)^{-1} F^T)^{-1}."""
    info = np.asarray(information, dtype=float)
    q = max(float(q), 0.0)
    # the information matrix [[a, b], [b, c]] of (position, velocity) before measurement k
    a, b, c = 1.0 / float(p0) ** 2, 0.0, 1.0 / float(v0) ** 2
    first = int(float(skip) * int(measurements))
    total, count = 0.0, 0
    for k in range(int(measurements)):
        a += info[k % info.size]
        det = a * c - b * b
        # covariance after the measurement, then predicted: P' = F P F^T + Q
        pp, pv, vv = c / det, -b / det, a / det
        pp, pv = pp + 2.0 * pv + vv + q, pv + vv
        if k >= first:
            total += pp
            count += 1
        det = pp * vv - pv * pv
        a, b, c = vv / det, -pv / det, pp / det
    return total / max(count, 1)


def tracking_bound_nm(sigma_um, walk_nm_per_sqrt_s: float, dt_s: float, delta: float,
                      photons=None, background: float = 0.0, snr=None,
                      cycle=("x", "y", "z", "x", "y", "z"), on_fraction: float = 1.0,
                      duration_s: float | None = None, p0: float = 1.0, v0: float = 0.05,
                      skip: float = 0.1) -> np.ndarray:
    """Return the per-axis bound (nm RMS) on the tracking error of one sample per measurement
    ``dt_s`` apart in the direction ``cycle`` (axis names), for a random walk of
    ``walk_nm_per_sqrt_s`` (on every axis), per-axis PSF sigma ``sigma_um`` and an emitter on
    ``on_fraction`` of the time: the long-run (steady-state) bound, or with ``duration_s``
    that of runs of that length from the prior ``p0`` (sigma), ``v0`` (sigma per
    measurement), averaged after their first ``skip`` (:func:`finite_horizon_bound`)."""
    sigma_nm = np.asarray(sigma_um, dtype=float) * 1e3
    j = sample_information(delta, photons, background, snr) * float(on_fraction)
    out = []
    for k, name in enumerate("xyz"):
        q = (walk_nm_per_sqrt_s / sigma_nm[k]) ** 2 * dt_s
        info = [j if c == name else 0.0 for c in cycle]
        if duration_s is None:
            bound = steady_state_bound(info, q)
        else:
            bound = finite_horizon_bound(info, q, round(float(duration_s) / dt_s), p0, v0,
                                         skip)
        out.append(math.sqrt(bound) * sigma_nm[k])
    return np.array(out)
