"""Update rules beyond the paper's constant gradient step (all plug into ``Focuser``).

Normalised units throughout: positions per axis in PSF sigmas, intensities (rate - background) /
I_max. Every rule here follows :class:`~find_plugin.core.rules.UpdateRule` (``reset(n_runs)``,
``step(position, samples, values, stencil, delta) -> (N, 3) displacement``) and reuses the
core's :class:`~find_plugin.core.rules.GradientStep` for the FiND step itself.

- :class:`ScheduledGradientStep`: the FiND step with a learning-rate schedule per run
  (:func:`harmonic_schedule`: constant while approaching, then annealed ~ 1/t near focus — the
  lock-in phase: a Robbins-Monro step of size lambda / (1 + n / tau) moves the focus to the
  running average of the n most recent gradient targets, so the position noise keeps falling
  instead of settling at the constant-lambda floor).
- :func:`shot_noise_parameters`: (delta, lambda) maximising the attraction -F_res(r_eps) when the
  noise is Poisson, i.e. depends on the intensity at each sample point.
- :class:`MaximumLikelihoodStep`: the model-based step: fit a Gaussian of known width (and,
  optionally, free amplitude) to *all* samples so far by maximum likelihood under the noise
  model and move to the fitted emitter position.
- :func:`default_method`: the method the benchmark (``find-plugin bench compare``) selects.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy import optimize

from . import _validate
from .autocal_math import batched_levenberg_marquardt
from .rules import GradientStep, UpdateRule
from .stencil import SixPointStencil, Stencil
from .stencils_extra import TetrahedralStencil
from .theory import OptimalParameters, best_learning_rate, optimal_parameters, resultant_force
from .zone import TargetZone

Schedule = Callable[[np.ndarray], np.ndarray]


# -- schedules and lock-in ------------------------------------------------------------------
def harmonic_schedule(lock_in_after: int, tau: float) -> Schedule:
    """Return the multiplier t -> 1 for t < lock_in_after, else 1 / (1 + (t - lock_in_after) / tau).

    ``t`` is the iteration index (0 for the first step). tau is the averaging length in
    iterations: after n lock-in iterations the step averages about tau + n gradient samples.
    """
    if int(lock_in_after) != lock_in_after or lock_in_after < 0:
        raise ValueError(f"lock_in_after must be an integer >= 0, got {lock_in_after!r}")
    _validate.positive("tau", tau)

    def schedule(t: np.ndarray) -> np.ndarray:
        return 1.0 / (1.0 + np.maximum(0.0, np.asarray(t, dtype=float) - lock_in_after) / tau)

    schedule.lock_in_after = int(lock_in_after)  # type: ignore[attr-defined]
    schedule.tau = float(tau)  # type: ignore[attr-defined]
    return schedule


class ScheduledGradientStep:
    """The FiND gradient step with learning rate lambda * schedule(t), t = iterations so far.

    The step itself is the core :class:`GradientStep`; only its size changes with t.
    """

    def __init__(self, learning_rate, schedule: Schedule) -> None:
        self.base = GradientStep(learning_rate)
        self.schedule = schedule
        self._t = np.zeros(1, dtype=int)

    @property
    def learning_rate(self):
        """Get the initial learning rate lambda (normalised)."""
        return self.base.learning_rate

    def reset(self, n_runs: int) -> None:
        """Clear the iteration counters of a batch of ``n_runs`` runs."""
        self.base.reset(n_runs)
        self._t = np.zeros(n_runs, dtype=int)

    def step(self, position, samples, values, stencil, delta) -> np.ndarray:
        """Return schedule(t) times the FiND gradient step."""
        factor = self.schedule(self._t)
        self._t = self._t + 1
        return np.asarray(factor, dtype=float).reshape(-1, 1) * self.base.step(
            position, samples, values, stencil, delta)

    def __repr__(self) -> str:
        return f"ScheduledGradientStep(learning_rate={self.learning_rate!r})"


def lock_in_step(learning_rate, lock_in_after: int, tau: float) -> ScheduledGradientStep:
    """Return the FiND step with a lock-in phase: constant lambda, then harmonic annealing."""
    return ScheduledGradientStep(learning_rate, harmonic_schedule(lock_in_after, tau))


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

    res = optimize.minimize_scalar(neg_attraction, bounds=(0.2, 3.0), method="bounded",
                                   options={"xatol": 1e-6})
    d = float(res.x)
    snr = 1.0 / shot_noise_level(d, photons, background, radius)
    lam = float(best_learning_rate(d, snr, radius))
    return OptimalParameters(delta=d, learning_rate=lam, attraction=float(-res.fun), snr=snr,
                             r=radius)


# -- model-based maximum-likelihood step ----------------------------------------------------
class MaximumLikelihoodStep:
    """Move to the maximum-likelihood emitter position given every sample measured so far.

    Model: s_i = A exp(-|x_i - mu|^2 / 2) + noise, unknown emitter position mu (3,) and, when
    ``fit_amplitude``, unknown amplitude A (the emitter's peak relative to the calibrated I_max).
    Noise: additive Gaussian of standard deviation 1/``snr`` (the paper's model), or, when
    ``photons`` is given, Poisson counts with ``photons`` at the peak and ``background`` per
    sample (variance (A N g + B) / N^2, fitted by iteratively reweighted least squares, which
    is Poisson maximum likelihood to second order).

    A weak Gaussian prior keeps the first, under-determined fits sane: mu ~ N(start,
    ``prior_sigma``^2) per axis (start = the focus position at the first step; the benchmarks
    start at 1.01 and the survey at <= 2) and A ~ N(1, ``amplitude_prior_sd``^2). Each step
    runs ``iterations`` Levenberg-Marquardt iterations from the previous estimate, then moves to
    the estimate, by at most ``max_step`` (normalised length) per iteration; after
    ``warmup_steps`` steps the estimate moves little between steps and ``refine_iterations``
    suffice (cost per step ~ N x samples so far x (iterations + 1)).

    ``window`` keeps only the most recent samples (None: all), for tracking a drifting emitter.
    After every step ``estimate`` (N, 3) and ``amplitude`` (N,) hold the current fit.
    """

    def __init__(self, snr: float | None = None, photons: float | None = None,
                 background: float = 0.0, fit_amplitude: bool = True, prior_sigma: float = 2.0,
                 amplitude_prior_sd: float = 1.0, max_step: float = 1.0, iterations: int = 4,
                 refine_iterations: int = 2, warmup_steps: int = 30,
                 window: int | None = None) -> None:
        if (snr is None) == (photons is None):
            raise ValueError("give exactly one of snr (Gaussian noise) or photons (Poisson)")
        self.snr = None if snr is None else float(_validate.positive("snr", snr, allow_inf=True))
        self.photons = None if photons is None else float(_validate.positive("photons", photons))
        self.background = float(_validate.non_negative("background", background))
        self.fit_amplitude = bool(fit_amplitude)
        self.prior_sigma = float(_validate.positive("prior_sigma", prior_sigma))
        self.amplitude_prior_sd = float(_validate.positive("amplitude_prior_sd",
                                                           amplitude_prior_sd))
        self.max_step = float(_validate.positive("max_step", max_step))
        if int(iterations) != iterations or iterations < 1:
            raise ValueError(f"iterations must be an integer >= 1, got {iterations!r}")
        self.iterations = int(iterations)
        if int(refine_iterations) != refine_iterations or refine_iterations < 1:
            raise ValueError(
                f"refine_iterations must be an integer >= 1, got {refine_iterations!r}")
        self.refine_iterations = int(refine_iterations)
        self.warmup_steps = int(warmup_steps)
        if window is not None and (int(window) != window or window < 4):
            raise ValueError(f"window must be an integer >= 4 or None, got {window!r}")
        self.window = None if window is None else int(window)
        self.reset(1)

    def reset(self, n_runs: int) -> None:
        """Forget all samples and estimates (batch of ``n_runs``)."""
        self.n_runs = int(n_runs)
        self._x = np.empty((self.n_runs, 0, 3))
        self._s = np.empty((self.n_runs, 0))
        self._m = 0
        self._start: np.ndarray | None = None
        self._steps = 0
        self.estimate: np.ndarray | None = None
        self.amplitude = np.ones(self.n_runs)

    # buffers grow by doubling so that appending stays O(total samples)
    def _append(self, samples: np.ndarray, values: np.ndarray) -> None:
        k = values.shape[1]
        if self._m + k > self._s.shape[1]:
            cap = max(2 * self._s.shape[1], self._m + k, 64)
            x = np.empty((self.n_runs, cap, 3))
            s = np.empty((self.n_runs, cap))
            x[:, : self._m] = self._x[:, : self._m]
            s[:, : self._m] = self._s[:, : self._m]
            self._x, self._s = x, s
        self._x[:, self._m: self._m + k] = samples
        self._s[:, self._m: self._m + k] = values
        self._m += k

    def _noise_var(self, model: np.ndarray) -> np.ndarray:
        if self.photons is None:
            return np.full_like(model, 1.0 / self.snr**2)
        n = self.photons
        return (np.maximum(n * model, 1.0) + self.background) / n**2

    def _fit(self, theta: np.ndarray, x: np.ndarray, s: np.ndarray, iterations: int
             ) -> np.ndarray:
        start = self._start
        p = theta.shape[1]
        fit_a = self.fit_amplitude
        # weights from the model at the current estimate (reweighted once per step)
        u0 = x - theta[:, None, :3]
        a0 = theta[:, 3:4] if fit_a else self.amplitude[:, None]
        w = 1.0 / np.sqrt(self._noise_var(a0 * np.exp(-0.5 * np.einsum("nmi,nmi->nm", u0, u0))))
        n_prior = p

        def residuals(th: np.ndarray):
            u = x - th[:, None, :3]
            g = np.exp(-0.5 * np.einsum("nmi,nmi->nm", u, u))
            a = th[:, 3:4] if fit_a else self.amplitude[:, None]
            r_data = w * (a * g - s)
            jac = np.empty((x.shape[0], x.shape[1] + n_prior, p))
            jac[:, : x.shape[1], :3] = (w * a * g)[..., None] * u
            if fit_a:
                jac[:, : x.shape[1], 3] = w * g
            r_prior = (th[:, :3] - start) / self.prior_sigma
            jac[:, x.shape[1]:, :] = 0.0
            idx = np.arange(3)
            jac[:, x.shape[1] + idx, idx] = 1.0 / self.prior_sigma
            parts = [r_data, r_prior]
            if fit_a:
                parts.append((th[:, 3:4] - 1.0) / self.amplitude_prior_sd)
                jac[:, -1, 3] = 1.0 / self.amplitude_prior_sd
            return np.concatenate(parts, axis=1), jac

        lower = np.array([-np.inf, -np.inf, -np.inf, 0.02])[:p]
        upper = np.array([np.inf, np.inf, np.inf, 10.0])[:p]
        out, _ = batched_levenberg_marquardt(residuals, theta, iterations, damping=1e-2,
                                             lower=lower, upper=upper)
        return out

    def step(self, position, samples, values, stencil, delta) -> np.ndarray:
        """Add this iteration's samples, refit, and return the move towards the estimate."""
        if self._start is None:
            self._start = np.array(position, dtype=float)
        self._append(samples, values)
        lo = 0 if self.window is None else max(0, self._m - self.window)
        x, s = self._x[:, lo: self._m], self._s[:, lo: self._m]
        if self.estimate is None:
            theta = np.array(position, dtype=float)
            if self.fit_amplitude:
                theta = np.concatenate([theta, np.ones((self.n_runs, 1))], axis=1)
        else:
            theta = self.estimate
            if self.fit_amplitude:
                theta = np.concatenate([theta, self.amplitude[:, None]], axis=1)
        iterations = self.iterations if self._steps < self.warmup_steps else self.refine_iterations
        self._steps += 1
        theta = self._fit(theta, x, s, iterations)
        self.estimate = theta[:, :3].copy()
        if self.fit_amplitude:
            self.amplitude = theta[:, 3].copy()
        move = self.estimate - position
        length = np.linalg.norm(move, axis=1, keepdims=True)
        return move * np.minimum(1.0, self.max_step / np.maximum(length, 1e-300))

    def __repr__(self) -> str:
        noise = f"snr={self.snr!r}" if self.photons is None else (
            f"photons={self.photons!r}, background={self.background!r}")
        return f"MaximumLikelihoodStep({noise}, fit_amplitude={self.fit_amplitude})"


# -- the default --------------------------------------------------------------------------
@dataclass(frozen=True)
class Method:
    """A FiND variant ready for ``Focuser(start, delta=m.delta, stencil=m.stencil, rule=m.rule)``.

    Build a fresh one per Focuser (rules keep per-run memory).
    """

    name: str
    stencil: Stencil
    rule: UpdateRule
    delta: float


def paper_method(snr: float, eps: float = 0.1) -> Method:
    """Return the paper's FiND-6: six-point stencil, exact optimal (delta, lambda) at ``snr``."""
    opt = optimal_parameters(snr, eps)
    return Method("FiND-6 (paper)", SixPointStencil(), GradientStep(opt.learning_rate), opt.delta)


#: Equivalent SNR below which the six-point stencil is the default (benchmark: ML-6 has the
#: smaller fix95 at SNR 1, 2, 5; ML-4 at SNR 10, 20).
DEFAULT_STENCIL_SWITCH_SNR = 7.0


def default_method(snr: float | None = None, photons: float | None = None,
                   background: float = 0.0, fit_amplitude: bool = True,
                   start_distance: float = 1.0) -> Method:
    """Return the default focusing method: the maximum-likelihood Gaussian step.

    Give the noise as ``snr`` (additive Gaussian) or as ``photons`` at the peak per sample plus
    ``background`` photons per sample (Poisson; the equivalent SNR is N / sqrt(N + B)).

    Why (``find-plugin bench compare``, benchmarks/compare.md): the ML step has the smallest
    fix95 of all FiND variants and baselines at every tested SNR and photon number, about 1.4x
    the Cramér-Rao bound at SNR 1-5 and one or two iterations at SNR >= 10; averaging near focus
    (the lock-in) is implicit in the fit, so no schedule needs tuning. Below an equivalent SNR
    of :data:`DEFAULT_STENCIL_SWITCH_SNR` the six-point stencil wins (its first iteration
    carries more information from a start one sigma away), above it the tetrahedral stencil
    (4 measurements per step, the same information per measurement, finer granularity) does.
    delta = 1 puts the samples where a Gaussian of known width carries the most position
    information (|u| = 1) once the focus is on the emitter. ``fit_amplitude`` (default True)
    fits the emitter's brightness, so an emitter dimmer or brighter than calibrated (the
    survey) is handled. ``start_distance`` (normalised; 1.0 ~ 60 % of the peak, e.g. from the
    intensity at the start, r0 = sqrt(-2 ln I0)) sets the prior width start_distance / sqrt(3)
    per axis.
    """
    _validate.positive("start_distance", start_distance)
    if (snr is None) == (photons is None):
        raise ValueError("give exactly one of snr (Gaussian noise) or photons (Poisson)")
    eq_snr = float(snr) if snr is not None else float(photons) / np.sqrt(photons + background)
    rule = MaximumLikelihoodStep(snr=snr, photons=photons, background=background,
                                 fit_amplitude=fit_amplitude,
                                 prior_sigma=max(float(start_distance), 0.5) / np.sqrt(3.0))
    if eq_snr < DEFAULT_STENCIL_SWITCH_SNR:
        return Method("FiND-ML-6 (default)", SixPointStencil(), rule, 1.0)
    return Method("FiND-ML-4 (default)", TetrahedralStencil(), rule, 1.0)
