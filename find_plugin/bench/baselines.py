"""Baselines: the algorithms users would pick instead of FiND, in the same Monte-Carlo accounting.

Every function focuses N independent runs at once (normalised coordinates, emitter at the origin,
``starts`` (N, 3)), draws every sample through the same noise models as FiND
(:mod:`find_plugin.bench.noise`: ``noise.measure(g, rng)``), counts one measurement per sample of
one dwell (a sample ``repeats`` dwells long counts ``repeats``), and returns a
:class:`MethodTrace`: the focus estimate after each checkpoint (iteration or scan stage) with the
cumulative measurement and stage-move counts, so that the benchmark can compute zone entry,
fix95 and seconds identically for every method.

- :func:`raster_fit`: Qudi-style optimiser: XY raster around the start, least-squares 2D
  Gaussian fit (amplitude, x0, y0, sigma_x, sigma_y, offset), move there, Z line scan, 1D Gaussian
  fit (amplitude, z0, sigma_z, offset), move there.
- :func:`raster_argmax`: the same scans, moving to the brightest pixel (pi3diamond/b26 style).
- :func:`spsa`: simultaneous-perturbation stochastic approximation (2 samples per iteration).
- :func:`nes`: natural evolution strategy with a fixed isotropic search distribution.
- :func:`pso`: particle swarm optimisation; the focus is the swarm's best-seen position.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core import gaussian_psf
from ..core.fitting import batched_levenberg_marquardt, fit_gaussian_line


@dataclass
class MethodTrace:
    """Focus estimates of N runs at C + 1 checkpoints (checkpoint 0 is the start)."""

    name: str
    offsets: np.ndarray  # (C+1, N, 3) focus estimate minus emitter, normalised
    measurements: np.ndarray  # (C+1,) cumulative measurements (dwells) at each checkpoint
    moves: np.ndarray  # (C+1,) cumulative stage moves that need a settle


def measure(noise, g: np.ndarray, rng: np.random.Generator, repeats: int = 1) -> np.ndarray:
    """Return noisy samples of ``g`` (N, K), each the mean of ``repeats`` one-dwell samples."""
    if repeats == 1:
        return noise.measure(g, rng)
    n, k = g.shape
    many = noise.measure(np.repeat(g, repeats, axis=1), rng)
    return many.reshape(n, k, repeats).mean(axis=2)


def _cap(step: np.ndarray, max_step: float) -> np.ndarray:
    length = np.linalg.norm(step, axis=1, keepdims=True)
    return step * np.minimum(1.0, max_step / np.maximum(length, 1e-300))


# -- raster scans --------------------------------------------------------------------------
def _grid(n: int, span: float) -> np.ndarray:
    return np.linspace(-span, span, int(n))


def fit_gaussian_2d(px: np.ndarray, py: np.ndarray, values: np.ndarray, iterations: int = 25
                    ) -> np.ndarray:
    """Least-squares fit of offset + A exp(-(x-x0)^2/2sx^2 - (y-y0)^2/2sy^2) per run.

    ``px``, ``py`` (P,) pixel coordinates, ``values`` (N, P). Returns (N, 6) parameters
    (A, x0, y0, sx, sy, offset), started from the brightest pixel.
    """
    n = values.shape[0]
    best = np.argmax(values, axis=1)
    span = max(px.max() - px.min(), py.max() - py.min())
    lo, hi = values.min(axis=1), values.max(axis=1)
    theta0 = np.stack([np.maximum(hi - lo, 1e-3), px[best], py[best], np.ones(n), np.ones(n),
                       np.median(values, axis=1) * 0.0 + lo], axis=1)

    def residuals(th):
        a, x0, y0, sx, sy, c = (th[:, i, None] for i in range(6))
        zx, zy = (px - x0) / sx, (py - y0) / sy
        e = np.exp(-0.5 * (zx**2 + zy**2))
        r = c + a * e - values
        jac = np.stack([e, a * e * zx / sx, a * e * zy / sy, a * e * zx**2 / sx,
                        a * e * zy**2 / sy, np.ones_like(e)], axis=2)
        return r, jac

    lower = np.array([0.0, px.min() - span, py.min() - span, 0.2, 0.2, -np.inf])
    upper = np.array([np.inf, px.max() + span, py.max() + span, 5.0, 5.0, np.inf])
    theta, _ = batched_levenberg_marquardt(residuals, theta0, iterations, lower=lower,
                                           upper=upper)
    return theta


def _raster(starts, noise, rng, n_xy, n_z, span_xy, span_z, repeats, locate_xy, locate_z, name):
    n = starts.shape[0]
    gx = _grid(n_xy, span_xy)
    px, py = (a.ravel() for a in np.meshgrid(gx, gx, indexing="ij"))
    pix = np.stack([px, py, np.zeros_like(px)], axis=1)
    v_xy = measure(noise, gaussian_psf(starts[:, None, :] + pix[None]), rng, repeats)
    xy = locate_xy(px, py, v_xy)  # (N, 2) relative to start
    after_xy = starts + np.concatenate([xy, np.zeros((n, 1))], axis=1)
    gz = _grid(n_z, span_z)
    line = after_xy[:, None, :] + np.stack([0 * gz, 0 * gz, gz], axis=1)[None]
    v_z = measure(noise, gaussian_psf(line), rng, repeats)
    dz = locate_z(gz, v_z)
    final = after_xy + np.stack([np.zeros(n), np.zeros(n), dz], axis=1)
    m_xy = n_xy * n_xy * repeats
    offsets = np.stack([starts, after_xy, final])
    measurements = np.array([0, m_xy, m_xy + n_z * repeats])
    # a raster line is one continuous scan: one settle per line, plus the moves to the Z line
    # and to the final position
    moves = np.array([0, n_xy + 1, n_xy + 3])
    return MethodTrace(name, offsets, measurements, moves)


def raster_fit(starts, noise, rng, n_xy: int = 9, n_z: int = 9, span_xy: float = 2.0,
               span_z: float = 2.0, repeats: int = 1) -> MethodTrace:
    """Qudi-style refocus: XY raster + 2D Gaussian fit, then Z line + 1D Gaussian fit.

    Spans are half-widths in sigmas around the start; ``repeats`` dwells per pixel. A fit whose
    centre leaves the scanned range falls back to the brightest pixel (as Qudi reports a failed
    fit and keeps the old position, which is worse).
    """
    def locate_xy(px, py, v):
        th = fit_gaussian_2d(px, py, v)
        best = np.argmax(v, axis=1)
        ok = np.isfinite(th).all(axis=1) & (np.abs(th[:, 1]) <= span_xy) & (
            np.abs(th[:, 2]) <= span_xy)
        return np.where(ok[:, None], th[:, 1:3], np.stack([px[best], py[best]], axis=1))

    def locate_z(gz, v):
        fit = fit_gaussian_line(gz, v)
        best = gz[np.argmax(v, axis=1)]
        ok = np.isfinite(fit.centre) & (np.abs(fit.centre) <= span_z)
        return np.where(ok, fit.centre, best)

    return _raster(np.asarray(starts, float), noise, rng, n_xy, n_z, span_xy, span_z,
                   int(repeats), locate_xy, locate_z, "raster + fit (Qudi)")


def raster_argmax(starts, noise, rng, n_xy: int = 11, n_z: int = 11, span_xy: float = 2.0,
                  span_z: float = 2.0, repeats: int = 1) -> MethodTrace:
    """XY raster, move to the brightest pixel, Z line, move to the brightest point."""
    def locate_xy(px, py, v):
        best = np.argmax(v, axis=1)
        return np.stack([px[best], py[best]], axis=1)

    def locate_z(gz, v):
        return gz[np.argmax(v, axis=1)]

    return _raster(np.asarray(starts, float), noise, rng, n_xy, n_z, span_xy, span_z,
                   int(repeats), locate_xy, locate_z, "raster argmax")


# -- stochastic optimisers -------------------------------------------------------------------
def spsa(starts, noise, rng, budget: int, a: float = 1.0, c: float = 1.0, alpha: float = 0.602,
         gamma: float = 0.101, max_step: float = 1.0) -> MethodTrace:
    """SPSA ascent with Spall's gains a_k = a / (k + 1 + A)^alpha, c_k = c / (k + 1)^gamma.

    Two measurements per iteration at theta ± c_k Delta (Delta Rademacher); A = 10 % of the
    iterations; each step is capped at ``max_step`` sigmas.
    """
    theta = np.array(starts, dtype=float)
    n = theta.shape[0]
    iterations = int(budget) // 2
    stability = 0.1 * iterations
    out = [theta.copy()]
    for k in range(iterations):
        ak = a / (k + 1 + stability) ** alpha
        ck = c / (k + 1) ** gamma
        pert = rng.choice(np.array([-1.0, 1.0]), size=(n, 3))
        pts = np.stack([theta + ck * pert, theta - ck * pert], axis=1)
        y = noise.measure(gaussian_psf(pts), rng)
        grad = ((y[:, 0] - y[:, 1]) / (2.0 * ck))[:, None] * pert
        theta = theta + _cap(ak * grad, max_step)
        out.append(theta.copy())
    m = np.arange(iterations + 1) * 2
    return MethodTrace("SPSA", np.stack(out), m, m)


def nes(starts, noise, rng, budget: int, population: int = 6, sigma: float = 1.0,
        learning_rate: float = 1.0, max_step: float = 1.0) -> MethodTrace:
    """Natural evolution strategy with a fixed isotropic Gaussian search distribution.

    Each iteration samples ``population`` points mu + sigma eps_i, and moves the mean by
    learning_rate * sigma * (1/P) sum_i (f_i - mean f) eps_i (the natural gradient of the
    expected fitness for a fixed-width Gaussian is sigma^2 times the plain one, divided by sigma
    from the score function), capped at ``max_step``.
    """
    mu = np.array(starts, dtype=float)
    n = mu.shape[0]
    p = int(population)
    iterations = int(budget) // p
    out = [mu.copy()]
    for _ in range(iterations):
        eps = rng.standard_normal((n, p, 3))
        f = noise.measure(gaussian_psf(mu[:, None, :] + sigma * eps), rng)
        f = f - f.mean(axis=1, keepdims=True)
        grad = np.einsum("np,npi->ni", f, eps) / p
        mu = mu + _cap(learning_rate * sigma * grad, max_step)
        out.append(mu.copy())
    m = np.arange(iterations + 1) * p
    return MethodTrace("NES", np.stack(out), m, m)


def pso(starts, noise, rng, budget: int, particles: int = 8, inertia: float = 0.6,
        cognitive: float = 1.5, social: float = 1.5, spread: float = 0.7, max_speed: float = 1.0
        ) -> MethodTrace:
    """Particle swarm: ``particles`` positions evaluated once per iteration (one sample each).

    Particles start at the start position plus N(0, spread^2); personal and global bests use
    the (noisy) measured values, and the reported focus is the global best position.
    """
    start = np.array(starts, dtype=float)
    n = start.shape[0]
    p = int(particles)
    x = start[:, None, :] + spread * rng.standard_normal((n, p, 3))
    x[:, 0] = start
    v = np.zeros_like(x)
    best_x = x.copy()
    best_f = np.full((n, p), -np.inf)
    gbest = start.copy()
    iterations = int(budget) // p
    out = [gbest.copy()]
    rows = np.arange(n)
    for _ in range(iterations):
        f = noise.measure(gaussian_psf(x), rng)
        better = f > best_f
        best_f = np.where(better, f, best_f)
        best_x = np.where(better[..., None], x, best_x)
        g_idx = np.argmax(best_f, axis=1)
        gbest = best_x[rows, g_idx]
        r1, r2 = rng.random((n, p, 1)), rng.random((n, p, 1))
        v = inertia * v + cognitive * r1 * (best_x - x) + social * r2 * (gbest[:, None] - x)
        speed = np.linalg.norm(v, axis=2, keepdims=True)
        v = v * np.minimum(1.0, max_speed / np.maximum(speed, 1e-300))
        x = x + v
        out.append(gbest.copy())
    m = np.arange(iterations + 1) * p
    return MethodTrace("PSO", np.stack(out), m, m)
