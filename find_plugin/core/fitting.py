"""Pure batched least-squares fitting: auto-calibration, the model-based steps, the baselines.

- :func:`batched_levenberg_marquardt`: damped Gauss-Newton least squares over a batch of N
  independent problems at once (numpy, no Python loop over runs).
- :func:`fit_gaussian_line`: fit amplitude, centre, sigma and offset of a 1D Gaussian line scan.
- :func:`trace_statistics`: I_max and SNR from an in-focus intensity trace.

Units are whatever the caller uses (µm and counts/s for auto-calibration, normalised units for
the Monte-Carlo); nothing here converts units.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from . import _validate

ResidualFn = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]


def batched_levenberg_marquardt(
    residual_fn: ResidualFn,
    theta0,
    iterations: int = 20,
    damping: float = 1e-3,
    lower=None,
    upper=None,
) -> tuple[np.ndarray, np.ndarray]:
    """Minimise sum(r^2) for N independent problems; return (theta (N, P), cost (N,)).

    ``residual_fn(theta)`` returns residuals r (N, M) and their Jacobian dr/dtheta (N, M, P).
    Each run keeps its own damping (multiplied by 10 on a rejected step, divided by 3 on an
    accepted one); ``lower``/``upper`` ((P,) or per-run (N, P)) clip the parameters after
    every step.
    """
    theta = np.array(theta0, dtype=float, copy=True)
    if theta.ndim != 2:
        raise ValueError(f"theta0 must have shape (N, P), got {theta.shape}")
    lo = None if lower is None else np.asarray(lower, dtype=float)
    hi = None if upper is None else np.asarray(upper, dtype=float)
    n, p = theta.shape
    lam = np.full(n, float(damping))
    r, jac = residual_fn(theta)
    cost = np.einsum("nm,nm->n", r, r)
    eye = np.eye(p)
    for _ in range(int(iterations)):
        jtj = np.einsum("nmp,nmq->npq", jac, jac)
        jtr = np.einsum("nmp,nm->np", jac, r)
        diag = np.einsum("npp->np", jtj)
        a = jtj + lam[:, None, None] * (diag[:, :, None] * eye + 1e-12 * eye)
        try:
            step = -np.linalg.solve(a, jtr[..., None])[..., 0]
        except np.linalg.LinAlgError:
            step = -np.linalg.lstsq(a.reshape(-1, p), jtr.reshape(-1), rcond=None)[0].reshape(n, p)
        trial = theta + step
        if lo is not None or hi is not None:
            trial = np.clip(trial, lo, hi)
        r_new, jac_new = residual_fn(trial)
        cost_new = np.einsum("nm,nm->n", r_new, r_new)
        better = np.isfinite(cost_new) & (cost_new < cost)
        theta = np.where(better[:, None], trial, theta)
        r = np.where(better[:, None], r_new, r)
        jac = np.where(better[:, None, None], jac_new, jac)
        cost = np.where(better, cost_new, cost)
        lam = np.where(better, lam / 3.0, np.minimum(lam * 10.0, 1e8))
    return theta, cost


def gaussian_line(x, amplitude, centre, sigma, offset) -> np.ndarray:
    """Return offset + amplitude exp(-(x - centre)^2 / (2 sigma^2)) (all broadcast)."""
    x = np.asarray(x, dtype=float)
    return offset + amplitude * np.exp(-0.5 * ((x - centre) / sigma) ** 2)


@dataclass(frozen=True)
class LineFit:
    """Result of :func:`fit_gaussian_line` (arrays of shape (N,), caller's units)."""

    amplitude: np.ndarray
    centre: np.ndarray
    sigma: np.ndarray
    offset: np.ndarray
    rms_residual: np.ndarray


def fit_gaussian_line(x, y, weights=None, offset=None, iterations: int = 30) -> LineFit:
    """Fit y = offset + amplitude exp(-(x - centre)^2 / 2 sigma^2) to each row of ``y``.

    ``x`` is (M,) or (N, M) sample positions, ``y`` (M,) or (N, M) values, ``weights`` optional
    inverse variances of the same shape. ``offset`` (scalar or (N,)) fixes the offset (e.g. a
    background measured separately), which makes sigma markedly more precise; None fits it.
    Starting values come from the sample moments.
    """
    y = np.atleast_2d(np.asarray(y, dtype=float))
    x = np.broadcast_to(np.asarray(x, dtype=float), y.shape)
    if x.shape[1] < 4:
        raise ValueError(f"x needs at least 4 samples for a 4-parameter fit, got {x.shape[1]}")
    _validate.finite_array("y", y, (None, None))
    _validate.finite_array("x", x, (None, None))
    w = np.ones_like(y) if weights is None else np.broadcast_to(
        _validate.positive("weights", weights), y.shape)
    sw = np.sqrt(w)
    span = x.max(axis=1) - x.min(axis=1)
    if np.any(span <= 0):
        raise ValueError("x must span a non-zero range in every row")
    fixed = offset is not None
    if fixed:
        offset0 = np.broadcast_to(np.asarray(offset, dtype=float), y.shape[:1]).copy()
    else:
        offset0 = np.minimum(y[:, 0], y[:, -1])
    height = np.clip(y - offset0[:, None], 0.0, None)
    mass = height.sum(axis=1)
    safe = np.where(mass > 0, mass, 1.0)
    centre0 = np.where(mass > 0, (height * x).sum(axis=1) / safe, x.mean(axis=1))
    var0 = np.where(mass > 0, (height * (x - centre0[:, None]) ** 2).sum(axis=1) / safe,
                    (span / 6) ** 2)
    sigma0 = np.clip(np.sqrt(var0), span / 20, span / 2)
    amp0 = np.maximum(y.max(axis=1) - offset0, 1e-12 * np.abs(y).max(axis=1) + 1e-300)
    theta0 = np.stack([amp0, centre0, sigma0, offset0], axis=1)

    def residuals(theta):
        a, c, s, o = (theta[:, i, None] for i in range(4))
        z = (x - c) / s
        e = np.exp(-0.5 * z * z)
        r = sw * (o + a * e - y)
        jac = np.stack([e, a * e * z / s, a * e * z * z / s,
                        np.zeros_like(e) if fixed else np.ones_like(e)], axis=2)
        return r, sw[..., None] * jac

    lower = np.stack([np.zeros_like(amp0), x.min(axis=1) - span, span / 50,
                      np.full_like(amp0, -np.inf)], axis=1)
    upper = np.stack([np.full_like(amp0, np.inf), x.max(axis=1) + span, span * 2,
                      np.full_like(amp0, np.inf)], axis=1)
    theta, cost = batched_levenberg_marquardt(residuals, theta0, iterations, lower=lower,
                                              upper=upper)
    rms = np.sqrt(cost / np.maximum(x.shape[1] - (3 if fixed else 4), 1))
    return LineFit(amplitude=theta[:, 0], centre=theta[:, 1], sigma=np.abs(theta[:, 2]),
                   offset=theta[:, 3], rms_residual=rms)


@dataclass(frozen=True)
class TraceStatistics:
    """Peak rate above background, noise and SNR from an in-focus trace (counts/s)."""

    peak_rate_cps: float
    noise_cps: float  # standard deviation of one full-dwell sample
    snr: float


def trace_statistics(trace_cps, background_cps: float, periods_per_dwell: int = 1
                     ) -> TraceStatistics:
    """Return I_max = mean - background and SNR = I_max / std from an in-focus trace.

    The trace may be taken with periods ``periods_per_dwell`` times shorter than the dwell the
    SNR refers to; the per-period standard deviation is then scaled by 1/sqrt(periods_per_dwell)
    (white noise, e.g. shot noise: averaging k periods divides the std by sqrt(k)).
    """
    trace = np.asarray(trace_cps, dtype=float).ravel()
    if trace.size < 3:
        raise ValueError(f"trace_cps needs at least 3 samples, got {trace.size}")
    _validate.finite_array("trace_cps", trace, (None,))
    _validate.non_negative("background_cps", background_cps)
    k = int(periods_per_dwell)
    if k < 1:
        raise ValueError(f"periods_per_dwell must be >= 1, got {periods_per_dwell!r}")
    peak = float(trace.mean() - background_cps)
    if peak <= 0:
        raise ValueError(f"trace mean {trace.mean():.4g} cps is not above the background "
                         f"{background_cps:.4g} cps: no emitter in focus")
    noise = float(trace.std(ddof=1) / np.sqrt(k))
    snr = peak / noise if noise > 0 else float("inf")
    return TraceStatistics(peak_rate_cps=peak, noise_cps=noise, snr=float(snr))
