"""Model-based FiND steps: maximum-likelihood fits of the PSF to every sample so far.

Normalised units throughout: positions per axis in PSF sigmas, intensities (rate - background) /
I_max. Both rules follow :class:`~find_plugin.core.rules.UpdateRule`.

- :class:`MaximumLikelihoodStep`: fit a Gaussian of known width (and, optionally, free
  amplitude) to *all* samples so far by maximum likelihood under the noise model and move to the
  fitted emitter position.
- :class:`PlacedMaximumLikelihoodStep` + :class:`RulePlacedStencil`: the ML step that samples
  around its estimate and keeps the focus once it is confidently in the zone.
"""

from __future__ import annotations

import numpy as np

from . import _validate
from .fitting import batched_levenberg_marquardt
from .stencils import CyclingStencil, Stencil
from .zone import TargetZone

#: The range the measured noise dispersion phi is kept in.
DISPERSION_BOUNDS = (0.2, 25.0)
#: :attr:`MaximumLikelihoodStep.flicker` is measured where the fit is >= this of its peak.
FLICKER_MIN_MODEL = 0.25
#: :meth:`MaximumLikelihoodStep.fit_conflict`: samples before the fit is judged (three of the
#: paper's iterations) and the amplitude z-score that counts as a conflict.
CONFLICT_MIN_SAMPLES = 21
CONFLICT_AMPLITUDE_Z = 3.0
#: :class:`PlacedMaximumLikelihoodStep` ``careful``: the samples before a decision (a full
#: cycle +-x, +-y, +-z and one more) and the consecutive fits (one per axis) sure of it.
CAREFUL_DECISION_SAMPLES = 7
CAREFUL_CONFIRM_FITS = 3


def measurement_variance(model: np.ndarray, snr=None, photons=None, background=0.0
                         ) -> np.ndarray:
    """Return the variance of a normalised measurement whose noiseless value is ``model``:
    1 / SNR^2 (additive noise) or (max(N model, 1) + B) / N^2 (Poisson counts of N photons at
    the peak on B background photons); the noise parameters broadcast against ``model``."""
    if photons is None:
        return np.broadcast_to(1.0 / np.asarray(snr) ** 2, np.shape(model))
    return (np.maximum(photons * model, 1.0) + background) / photons**2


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

    ``snr``, ``photons`` and ``background`` may be per run ((N,) arrays: a batch of runs each
    with its own calibration). ``noise_prior_dof``: when given, the noise level is measured
    from the data rather than assumed: a dispersion phi (the Pearson chi-square of the
    residuals per degree of freedom, with a prior worth ``noise_prior_dof`` samples at phi = 1,
    clipped to [0.2, 25]) scales the model's variance, so a given SNR only seeds the estimate
    and extra (technical) noise on top of shot noise is found; ``phi`` holds it per run.
    """

    #: widen the posterior by the last fit's residuals (PlacedMaximumLikelihoodStep's option)
    careful = False

    def __init__(self, snr: float | None = None, photons: float | None = None,
                 background: float = 0.0, fit_amplitude: bool = True, prior_sigma: float = 2.0,
                 amplitude_prior_sd: float = 1.0, max_step: float = 1.0, iterations: int = 4,
                 refine_iterations: int = 2, warmup_steps: int = 30,
                 window: int | None = None, start_distance: float | None = None,
                 start_distance_sd: float = 0.15, noise_prior_dof: float | None = None
                 ) -> None:
        self.snr, self.photons, self.background = _validate.noise_model(snr, photons,
                                                                         background)
        self.noise_prior_dof = (None if noise_prior_dof is None else
                                float(_validate.positive("noise_prior_dof", noise_prior_dof)))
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
        self.start_distance = (None if start_distance is None else
                               float(_validate.positive("start_distance", start_distance)))
        self.start_distance_sd = float(_validate.positive("start_distance_sd",
                                                          start_distance_sd))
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
        self.phi = np.ones(self.n_runs)
        self.phi_raw = np.ones(self.n_runs)  # chi^2 / dof of the last fit, without the prior
        # the last fit's samples near the peak, their residuals' excess and the model's squares
        self._flicker_n, self._flicker_excess = np.zeros(self.n_runs), np.zeros(self.n_runs)
        self._flicker_norm = np.ones(self.n_runs)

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

    @staticmethod
    def _per_run(value: np.ndarray) -> np.ndarray:
        """A scalar or (N,) noise parameter as a column against (N, M) samples."""
        return value[:, None] if value.ndim == 1 else value

    def _model_var(self, model: np.ndarray) -> np.ndarray:
        """Return the variance of each sample under the assumed noise model (no dispersion)."""
        if self.photons is None:
            return measurement_variance(model, snr=self._per_run(self.snr))
        return measurement_variance(model, photons=self._per_run(self.photons),
                                    background=self._per_run(self.background))

    def _noise_var(self, model: np.ndarray) -> np.ndarray:
        phi = self.phi if self.phi.shape[0] == model.shape[0] else 1.0
        return self._model_var(model) * (phi[:, None] if np.ndim(phi) else phi)

    def _update_dispersion(self, theta: np.ndarray, x: np.ndarray, s: np.ndarray) -> None:
        """Measure the noise level from the residuals of the fit ``theta`` (see the class)."""
        if self.noise_prior_dof is None:
            return
        u = x - theta[:, None, :3]
        a = theta[:, 3:4] if self.fit_amplitude else self.amplitude[:, None]
        model = a * np.exp(-0.5 * np.einsum("nmi,nmi->nm", u, u))
        chi2 = np.einsum("nm,nm->n", (model - s) ** 2, 1.0 / self._model_var(model))
        dof = np.maximum(x.shape[1] - theta.shape[1], 0.0)
        phi = (self.noise_prior_dof + chi2) / (self.noise_prior_dof + dof)
        self.phi = np.clip(phi, *DISPERSION_BOUNDS)
        self.phi_raw = np.clip(chi2 / np.maximum(dof, 1.0), *DISPERSION_BOUNDS)
        near = model >= FLICKER_MIN_MODEL * np.maximum(a, 1e-9)  # the peak's region
        self._flicker_n = near.sum(axis=1).astype(float)
        excess = (model - s) ** 2 - self._model_var(model)
        self._flicker_excess = np.einsum("nm,nm->n", near, excess)
        self._flicker_norm = np.einsum("nm,nm->n", near, model**2)

    def _fit(self, theta: np.ndarray, x: np.ndarray, s: np.ndarray, iterations: int
             ) -> np.ndarray:
        start = self._start
        p = theta.shape[1]
        fit_a = self.fit_amplitude
        # weights from the model at the current estimate (reweighted once per step)
        u0 = x - theta[:, None, :3]
        a0 = theta[:, 3:4] if fit_a else self.amplitude[:, None]
        w = 1.0 / np.sqrt(self._noise_var(a0 * np.exp(-0.5 * np.einsum("nmi,nmi->nm", u0, u0))))
        n_prior = p + (1 if self.start_distance is not None else 0)
        shell = self.start_distance is not None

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
            row = x.shape[1] + 3
            if fit_a:
                parts.append((th[:, 3:4] - 1.0) / self.amplitude_prior_sd)
                jac[:, row, 3] = 1.0 / self.amplitude_prior_sd
                row += 1
            if shell:
                d = th[:, :3] - start
                rad = np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
                parts.append((rad - self.start_distance) / self.start_distance_sd)
                jac[:, row, :3] = d / rad / self.start_distance_sd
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
        self._update_dispersion(theta, x, s)
        self.estimate = theta[:, :3].copy()
        if self.fit_amplitude:
            self.amplitude = theta[:, 3].copy()
        move = self.estimate - position
        length = np.linalg.norm(move, axis=1, keepdims=True)
        return move * np.minimum(1.0, self.max_step / np.maximum(length, 1e-300))

    @property
    def flicker(self) -> np.ndarray | None:
        """Get, per run (N,), the relative brightness noise per sample beyond the noise model
        (flicker, technical noise: variance ``flicker**2 model**2`` on top of the model's), by
        moments from the last fit's :attr:`flicker_samples` residuals where the model is
        >= :data:`FLICKER_MIN_MODEL` of its peak; None without ``noise_prior_dof``."""
        if self.noise_prior_dof is None:
            return None
        f2 = self._flicker_excess / np.maximum(self._flicker_norm, 1e-300)
        return np.sqrt(np.clip(f2, 0.0, 1.0))

    @property
    def flicker_samples(self) -> np.ndarray:
        """Get, per run (N,), how many samples :attr:`flicker` rests on."""
        return self._flicker_n.copy()

    def fisher(self) -> np.ndarray:
        """Return the (N, 3, 3) position information of all samples so far at the estimate
        (when ``careful``, at the larger of the measured dispersion and the last fit's
        chi^2 / dof)."""
        x = self._x[:, : self._m]
        u = x - self.estimate[:, None, :]
        g = np.exp(-0.5 * np.einsum("nmi,nmi->nm", u, u))
        a = self.amplitude[:, None]
        w2 = 1.0 / self._noise_var(a * g)
        if self.careful and self.noise_prior_dof is not None:
            w2 = w2 * np.minimum(1.0, self.phi / np.maximum(self.phi_raw, self.phi))[:, None]
        h = (np.sqrt(w2) * a * g)[..., None] * u  # d model / d mu, weighted
        f = np.einsum("nmi,nmj->nij", h, h) + np.eye(3) / self.prior_sigma**2
        if self.start_distance is not None:  # the start shell informs the radial direction
            d = self.estimate - self._start
            d = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
            f = f + d[:, :, None] * d[:, None, :] / self.start_distance_sd**2
        if self.fit_amplitude:
            ha = np.sqrt(w2) * g  # d model / d A, weighted
            faa = np.einsum("nm,nm->n", ha, ha) + 1.0 / self.amplitude_prior_sd**2
            fpa = np.einsum("nmi,nm->ni", h, ha)
            f = f - fpa[:, :, None] * fpa[:, None, :] / faa[:, None, None]
        return f

    def covariance(self) -> np.ndarray:
        """Return the (N, 3, 3) posterior covariance of the estimate (Laplace: F^-1)."""
        return np.linalg.inv(self.fisher())

    def fit_conflict(self, min_samples: int = CONFLICT_MIN_SAMPLES) -> list[str]:
        """Return, per run, why the fit no longer describes the counts ("" while it does).

        After ``min_samples`` samples: an estimate or amplitude that is not finite, or a
        fitted amplitude more than :data:`CONFLICT_AMPLITUDE_Z` prior standard deviations from
        1: the samples contradict the calibrated I_max or sigma (a sigma 2.5x too large puts
        the samples where there is almost no signal: A ~ 0.02-0.1), or the emitter is not
        where the samples are (then the memoryless FiND-6 climbs whatever gradient there is,
        and the loss rule judges). The noise dispersion is no such sign: an emitter's
        intensity flicker raises it as much as a wrong PSF width does. Empty strings before
        the first fit.
        """
        out = [""] * self.n_runs
        if self.estimate is None or self._m < int(min_samples):
            return out
        finite = np.all(np.isfinite(self.estimate), axis=1) & np.isfinite(self.amplitude)
        z = np.abs(self.amplitude - 1.0) / self.amplitude_prior_sd
        for n in range(self.n_runs):
            if not finite[n]:
                out[n] = "the fit diverged"
            elif self.fit_amplitude and z[n] > CONFLICT_AMPLITUDE_Z:
                out[n] = (f"fitted amplitude {self.amplitude[n]:.2f} x I_max is far from the "
                          f"calibrated 1 +- {self.amplitude_prior_sd:g} (sigma or I_max off; or "
                          f"no emitter where the samples are)")
        return out

    def __repr__(self) -> str:
        noise = f"snr={self.snr.tolist()!r}" if self.photons is None else (
            f"photons={self.photons.tolist()!r}, background={self.background.tolist()!r}")
        return f"MaximumLikelihoodStep({noise}, fit_amplitude={self.fit_amplitude})"


# -- information-optimal placement -----------------------------------------------------------
def _candidate_offsets(radii) -> np.ndarray:
    """Return the (C, 3) candidate sample offsets: 26 lattice directions times ``radii``."""
    grid = np.array([[i, j, k] for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)
                     if (i, j, k) != (0, 0, 0)], dtype=float)
    unit = grid / np.linalg.norm(grid, axis=1, keepdims=True)
    return np.concatenate([unit * float(r) for r in np.atleast_1d(radii)])


class PlacedMaximumLikelihoodStep(MaximumLikelihoodStep):
    """The maximum-likelihood step that separates where it samples from where the focus is.

    - **Sampling** happens around the current *estimate*: the next ``points`` samples go to
      estimate + delta * v for the next directions v of a :class:`~find_plugin.core.
      stencils.CyclingStencil` cycle (``placement="cycle"``), or, with
      ``placement="a-optimal"``, to the candidate offsets (26 lattice directions x ``radii``)
      that most reduce trace(F^-1), F the Fisher information of all samples so far at the
      estimate (greedy, Sherman-Morrison rank-one updates).
    - **The focus** (the Focuser position) moves to the estimate unless the current focus is
      already in the target zone with posterior probability >= ``keep_probability`` (the
      estimate's error taken as N(0, F^-1), isotropic with variance trace(F^-1) / 3: the
      probability is a non-central chi-square cdf). None: always move. A focus that stays once
      it is confidently in the zone does not follow the estimate's late random walk, which
      otherwise costs ~15 % more measurements before 95 % of runs *stay* inside.

    The Focuser asks :meth:`sample_positions` for the planned samples (absolute positions, so
    a capped step does not shift them); use it with :class:`RulePlacedStencil`,
    which supplies the number of points and the first iteration's samples.

    ``sigma_spread`` s: the PSF width behind the normalisation is known to +-s (a calibration),
    so the in-zone probabilities average over a true width f times it, f in [1 - s, 1 + s]
    (:meth:`~find_plugin.core.zone.TargetZone.probability_inside`). After every step ``p_focus``
    is the posterior probability that the focus (kept, or at the estimate) is in the zone, and
    ``focused_at`` the number of samples at which it first reached ``decide_probability``
    (-1: not yet; None: no decision).

    ``careful``: no decision before :data:`CAREFUL_DECISION_SAMPLES` samples and
    :data:`CAREFUL_CONFIRM_FITS` consecutive fits at ``decide_probability``, and the posterior
    uses the larger of the measured dispersion and the last fit's chi^2 / dof, so that noise
    beyond the model (an emitter's intensity flicker) widens it at once instead of over the
    prior's pseudo-samples (with the amplitude practically unknown, the first fits are
    overconfident until every axis has been sampled around the latest estimate).
    """

    def __init__(self, *args, points: int = 1, placement: str = "cycle", cycle: str = "axes",
                 radii=(0.75, 1.0, 1.25), keep_probability: float | None = None,
                 eps: float = 0.1, scales=(1.0,), sigma_spread: float = 0.0,
                 decide_probability: float | None = None, careful: bool = False,
                 **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.careful = bool(careful)
        if int(points) != points or points < 1:
            raise ValueError(f"points must be an integer >= 1, got {points!r}")
        if placement not in ("cycle", "a-optimal"):
            raise ValueError(f"placement must be 'cycle' or 'a-optimal', got {placement!r}")
        if keep_probability is not None and not 0.0 < keep_probability < 1.0:
            raise ValueError(f"keep_probability must be in (0, 1) or None, got "
                             f"{keep_probability!r}")
        self.points = int(points)
        self.placement = placement
        self.cycle = CyclingStencil(self.points, cycle)
        self.radii = tuple(float(r) for r in np.atleast_1d(radii))
        _validate.positive("radii", self.radii)
        self._cands = _candidate_offsets(self.radii)
        self.scales = np.asarray(scales, dtype=float).ravel()
        _validate.positive("scales", self.scales)
        self.keep_probability = keep_probability
        if not 0.0 <= sigma_spread < 1.0:
            raise ValueError(f"sigma_spread must be in [0, 1), got {sigma_spread!r}")
        self.sigma_spread = float(sigma_spread)
        if decide_probability is not None and not 0.0 < decide_probability < 1.0:
            raise ValueError(f"decide_probability must be in (0, 1) or None, got "
                             f"{decide_probability!r}")
        self.decide_probability = decide_probability
        self.zone = TargetZone(eps)
        self.next_samples: np.ndarray | None = None
        self.p_in_zone: np.ndarray | None = None
        self.p_focus: np.ndarray | None = None

    def reset(self, n_runs: int) -> None:
        """Forget all samples, estimates and planned samples (batch of ``n_runs``)."""
        super().reset(n_runs)
        self.next_samples = None
        self.p_in_zone = None
        self.p_focus = None
        self.focused_at = np.full(self.n_runs, -1)
        self._streak = np.zeros(self.n_runs, dtype=int)  # consecutive fits at >= decide
        if hasattr(self, "cycle"):
            self.cycle.reset()
            self.cycle.offsets(np.ones((1, 3)))  # the first iteration used the first directions

    def _plan_a_optimal(self, cov: np.ndarray, delta: np.ndarray) -> np.ndarray:
        c = self._cands[None, :, :] * delta[:, None, :]  # (N, C, 3)
        chosen = np.empty((self.n_runs, self.points, 3))
        rows = np.arange(self.n_runs)
        for k in range(self.points):
            g = np.exp(-0.5 * np.einsum("nci,nci->nc", c, c))
            model = self.amplitude[:, None] * g
            hs = (model / np.sqrt(self._noise_var(model)))[..., None] * c  # (N, C, 3)
            ch = np.einsum("nij,ncj->nci", cov, hs)
            gain = np.einsum("nci,nci->nc", ch, ch) / (1.0 + np.einsum("nci,nci->nc", hs, ch))
            best = np.argmax(gain, axis=1)
            chosen[:, k] = c[rows, best]
            v = ch[rows, best]
            denom = 1.0 + np.einsum("ni,ni->n", hs[rows, best], v)
            cov = cov - v[:, :, None] * v[:, None, :] / denom[:, None, None]
        return chosen

    def step(self, position, samples, values, stencil, delta) -> np.ndarray:
        """Fit, move the focus to the estimate (unless kept) and plan the next samples."""
        move = super().step(position, samples, values, stencil, delta)
        need_cov = (self.keep_probability is not None or self.decide_probability is not None
                    or self.placement == "a-optimal")
        cov = self.covariance() if need_cov else None
        if need_cov:
            self.p_in_zone = self.zone.probability_inside(self.estimate - position, cov,
                                                          self.sigma_spread)
        if self.keep_probability is not None:
            keep = self.p_in_zone >= self.keep_probability
            move = np.where(keep[:, None], 0.0, move)
        if self.decide_probability is not None:
            # where the focus is after this step: kept, or at the estimate unless the move
            # was capped (then it is still on its way)
            self.p_focus = self.zone.probability_inside(self.estimate - position - move, cov,
                                                        self.sigma_spread)
            sure = self.p_focus >= self.decide_probability
            self._streak = np.where(sure, self._streak + 1, 0)
            newly = (self.focused_at < 0) & sure & self.can_decide
            self.focused_at = np.where(newly, self._m, self.focused_at)
        if self.placement == "cycle":
            scale = self.scales[min(self._steps, self.scales.size - 1)]
            plan = self.cycle.offsets(delta * scale)
        else:
            plan = self._plan_a_optimal(cov, delta)
        self.next_samples = self.estimate[:, None, :] + plan
        return move

    @property
    def can_decide(self) -> np.ndarray:
        """Get, per run, whether an in-zone decision may be taken now (always, unless
        ``careful``: see the class)."""
        if not self.careful or self.decide_probability is None:
            return np.full(self.n_runs, True)
        return (self._m >= CAREFUL_DECISION_SAMPLES) & (self._streak >= CAREFUL_CONFIRM_FITS)

    def sample_positions(self, position: np.ndarray, delta: np.ndarray) -> np.ndarray | None:
        """Return the (N, K, 3) samples planned around the estimate (None before the first)."""
        return self.next_samples

    def __repr__(self) -> str:
        base = super().__repr__().replace("MaximumLikelihoodStep(",
                                          "PlacedMaximumLikelihoodStep(", 1)[:-1]
        return (f"{base}, points={self.points}, placement={self.placement!r}, "
                f"keep_probability={self.keep_probability!r})")


class RulePlacedStencil:
    """Stencil of a :class:`PlacedMaximumLikelihoodStep`: the rule's number of points, and the
    first iteration's samples (nothing planned yet) from ``first`` (default: the first
    ``points`` directions of the cube cycle, |offset| = delta). Later samples come from the
    rule's :meth:`~PlacedMaximumLikelihoodStep.sample_positions`.
    """

    def __init__(self, rule: PlacedMaximumLikelihoodStep, first: Stencil | None = None) -> None:
        self.rule = rule
        self.n_points = rule.points
        self.first = first if first is not None else CyclingStencil(rule.points, rule.cycle.cycle)
        if self.first.n_points != self.n_points:
            raise ValueError("first must have as many points as the rule plans")

    def offsets(self, delta: np.ndarray) -> np.ndarray:
        """Return the first iteration's offsets (later samples come from the rule's plan)."""
        return self.first.offsets(delta)

    def gradient(self, values: np.ndarray, delta: np.ndarray) -> np.ndarray:
        """Return zeros: the planned samples are for the model fit, not for finite differences."""
        return np.zeros((values.shape[0], 3))

    def __repr__(self) -> str:
        return f"RulePlacedStencil(points={self.n_points})"
