"""Is the emitter on? A two-state (on/off) hidden Markov model over single measurements.

Normalised units (intensity / I_max). Per run the filter keeps the probability ``p_on`` that the
emitter was on at the end of the last dwell. Between two dwells it switches on -> off with
probability ``off_prob`` and off -> on with ``on_prob``; inside a dwell it switches with
probability ``switch_prob`` (a dwell then holds a fraction of the signal, uniform in (0, 1)).
So one measurement has four hypotheses: on the whole dwell, off the whole dwell, switched off,
switched on. Their likelihoods, for a measured value v:

- on: the tracker's prediction, Normal(v; m, S) (S: the measurement noise and the position
  uncertainty seen through the PSF slope);
- off: the background alone, Poisson counts of B photons (``photons`` given) or Normal(v; 0,
  1 / SNR^2);
- switched: v = f m + noise with f uniform in (0, 1), i.e. (Phi((m - v)/s) - Phi(-v/s)) / m.

:meth:`BlinkModel.update` returns, per run, the posterior probability of "on the whole dwell"
(the weight a position update gives the measurement) and the likelihood of the other
hypotheses (model-independent; the tracker's interacting-multiple-model weights need it).
A photostable emitter keeps ``p_on`` near 1 and every measurement weight near 1; the
dark samples of a blinking one get weight ~0 (they neither move the estimate nor shrink its
uncertainty), and a bright sample after a dark period is believed at once.
"""

from __future__ import annotations

import numpy as np

from . import _validate
from .likelihood import measurement_variance

_LOG_2PI = float(np.log(2.0 * np.pi))


def log_normal(x: np.ndarray, mean: np.ndarray, var: np.ndarray) -> np.ndarray:
    """Return log N(x; mean, var), elementwise."""
    return -0.5 * ((x - mean) ** 2 / var + np.log(var) + _LOG_2PI)


class BlinkModel:
    """The on/off filter of a batch of runs (see the module docstring).

    Args:
        snr, photons, background: the noise model (as for the likelihood steps).
        off_prob, on_prob: switching probabilities between two measurements (on -> off,
            off -> on); the stationary dark fraction is off_prob / (off_prob + on_prob).
        switch_prob: the probability of a switch inside one dwell.
    """

    def __init__(self, snr=None, photons=None, background=0.0, off_prob: float = 0.1,
                 on_prob: float = 0.3, switch_prob: float = 0.05) -> None:
        self.snr, self.photons, self.background = _validate.noise_model(snr, photons,
                                                                         background)
        for name, value in (("off_prob", off_prob), ("on_prob", on_prob),
                            ("switch_prob", switch_prob)):
            if not 0.0 < float(value) < 1.0:
                raise ValueError(f"{name} must be in (0, 1), got {value!r}")
        self.off_prob, self.on_prob = float(off_prob), float(on_prob)
        self.switch_prob = float(switch_prob)
        self.p_on: np.ndarray | None = None

    def reset(self, n_runs: int) -> None:
        """Start from "on" (tracking starts at a focus on the emitter)."""
        self.p_on = np.ones(int(n_runs))

    def _log_off(self, values: np.ndarray) -> np.ndarray:
        from scipy.special import gammaln
        if self.photons is None:
            return log_normal(values, 0.0, measurement_variance(np.zeros_like(values),
                                                                self.snr))
        n = np.asarray(self.photons, dtype=float)
        b = np.maximum(np.asarray(self.background, dtype=float), 1e-3)
        c = np.maximum(n * values + b, 0.0)  # the counts
        return c * np.log(b) - b - gammaln(c + 1.0) + np.log(n)  # a density in v

    def _log_switched(self, values: np.ndarray, model: np.ndarray) -> np.ndarray:
        from scipy.special import ndtr
        m = np.maximum(model, 1e-6)
        s = np.sqrt(measurement_variance(0.5 * m, self.snr, self.photons, self.background))
        mass = ndtr((m - values) / s) - ndtr(-values / s)
        return np.log(np.maximum(mass, 1e-300)) - np.log(m)

    def prior_on(self) -> np.ndarray:
        """Return the (N,) probability that the emitter is on at the start of the next dwell."""
        p = self.p_on
        return p * (1.0 - self.off_prob) + (1.0 - p) * self.on_prob

    def update(self, values: np.ndarray, model: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Take one measurement per run: ``values`` (N,) and the tracker's predicted on-state
        value ``model`` (N,). Return the logs of (the prior of "on the whole dwell", the joint
        probability of the other hypotheses and that of "switched on"), each (N,); the
        tracker multiplies the first by its on-likelihood and calls :meth:`posterior`."""
        from scipy.special import logsumexp
        start_on = self.prior_on()
        e = self.switch_prob
        log_whole_on = np.log(np.maximum(start_on * (1.0 - e), 1e-300))
        log_off = np.log(np.maximum((1.0 - start_on) * (1.0 - e), 1e-300)) + self._log_off(
            values)
        log_sw = self._log_switched(values, model)
        log_went_off = np.log(np.maximum(start_on * e, 1e-300)) + log_sw
        log_came_on = np.log(np.maximum((1.0 - start_on) * e, 1e-300)) + log_sw
        log_rest = logsumexp(np.stack([log_off, log_went_off, log_came_on]), axis=0)
        return log_whole_on, log_rest, log_came_on

    def posterior(self, log_whole_on: np.ndarray, log_rest: np.ndarray,
                  log_came_on: np.ndarray, log_on_mixed: np.ndarray) -> np.ndarray:
        """Set ``p_on`` from the hypotheses (``log_on_mixed``: the on-likelihood mixed over the
        tracker's dynamic models) and return the posterior probability of "on the whole
        dwell" (N,)."""
        a = log_whole_on + log_on_mixed
        total = np.logaddexp(a, log_rest)
        whole = np.exp(a - total)
        self.p_on = np.clip(whole + np.exp(log_came_on - total), 0.0, 1.0)
        return whole

    def __repr__(self) -> str:
        return (f"BlinkModel(off_prob={self.off_prob:g}, on_prob={self.on_prob:g}, "
                f"switch_prob={self.switch_prob:g})")
