"""The final check of a focus: is the stage really at the emitter's peak, whatever the PSF?

A model-based method decides "in zone" from a Gaussian model it trusts; a gradient method from
centre intensities normalised to a calibrated I_max. Both can be wrong when the model or the
calibration is (an aberrated, asymmetric confocal PSF; a background far above the calibrated
one; a blinking emitter). :class:`FocusCheck` verifies a candidate focus with measurements
that need no PSF model beyond "a smooth peak":

- a round measures the centre p and the six probes p +- h e_j (h ~ 1 sigma: FiND's own
  stencil, whose force vanishes at the maximum of any smooth peak);
- per axis, the balance r_j = (s+ - s-) / (s+ + s-) gives the remaining offset
  d_j = artanh(r_j) / h (exact for a Gaussian of any amplitude, and zero exactly where the two
  probes balance for any peak), with its noise from the counting statistics and the emitter's
  brightness flicker (a model-based method's estimate pooled with the rounds' own scatter, at
  its upper bound; nothing is confirmed before :data:`FLICKER_MIN_DOF` samples tell it);
- the prior: the method's own posterior N(0, C) of the offset (a model-based method; its
  estimate is p) is combined with the balance only while the two agree (a Mahalanobis test at
  :data:`CONSISTENCY_P`); when they disagree the model is taken to be wrong, p moves by the
  balance's offset (a polish step) and only model-free rounds decide from there;
- "confirmed" when the probability that the peak is within the target zone of the polished
  focus p + d (d the estimated offset, within half a probe distance) is >= ``probability``
  and the centre is a peak (the probes' mean is below the centre); the confirmed focus is
  p + d;
- a round in which the emitter is dark (centre and probes at background) is no evidence and
  is dropped; a peak much flatter or sharper than the calibration predicts is measured again
  and, when the rounds (their scatter included in the noise) still show it, is a
  contradiction of the calibration, reported as such and never confirmed.

Normalised units: positions per-axis calibrated PSF sigma, intensities (rate - background) /
I_max. Batched over N independent runs (ask/tell).
"""

from __future__ import annotations

import math

import numpy as np

from . import _validate
from ._special import chi2_3_ppf, variance_upper_factor
from .likelihood import measurement_variance
from .zone import TargetZone

#: Verdicts, per run.
PENDING, CONFIRMED, REJECTED = 0, 1, -1
#: A round whose centre and probes are all below this fraction of the expected amplitude is
#: taken as the emitter being dark (no evidence about position).
DARK_LEVEL = 0.3
#: The prior (the method's posterior) is kept while the balance's offset agrees with it at
#: this level (chi-square, 3 degrees of freedom).
CONSISTENCY_P = 0.99
#: An axis whose offset is this many standard deviations from 0 is moved on (a polish step).
SIGNIFICANT_Z = 3.0
#: Offsets (in units of the probe distance h) beyond which the balance's linear estimate is
#: not trusted for a polish: the focus moves there and is measured afresh.
LINEAR_RANGE = 0.5
#: The peak's measured contrast (centre over probes, relative to the Gaussian's at the
#: calibrated sigma) below which, with significance, the peak contradicts the calibration
#: (background far above the calibrated one, or a PSF much wider than its sigma).
MIN_CONTRAST = 0.4
#: ... and above which it does (a PSF narrower than 0.6x the calibrated sigma).
MAX_CONTRAST = 1.8
#: A flat "peak" whose centre is below this fraction of the expected amplitude is no peak at
#: all (the proposed focus is off the emitter), not a contradiction of the calibration.
NO_PEAK_LEVEL = 0.5
#: A peak more than this many of the calibration's relative I_max errors from it contradicts
#: the calibrated I_max.
PEAK_Z = 3.0
#: Significance (standard deviations of the counting noise) of such a contradiction, and the
#: rounds pooled before one is judged.
CONTRADICTION_Z = 3.0
CONTRADICTION_ROUNDS = 3
#: Samples that must tell the emitter's flicker (the method's near the peak and the rounds'
#: scatter, :meth:`FocusCheck.flicker_variance`) before a focus is confirmed: one round's 7
#: values beyond the first; a method that measured it in as many needs no second round.
FLICKER_MIN_DOF = 7


class FocusCheck:
    """Verify candidate foci with symmetric probes (see the module docstring).

    Args:
        position: (N, 3) the candidate foci (normalised).
        radius: the probe distance h (normalised, per axis).
        snr / photons, background: the noise model (as for the likelihood steps), scalars or
            per run (N,).
        eps: the target zone's intensity tolerance.
        sigma_spread: the calibrated sigma is known to +-sigma_spread (relative).
        probability: posterior probability of the zone needed to confirm.
        prior_covariance: (N, 3, 3) the method's posterior covariance of its estimate (the
            candidate), or None (a model-free method).
        amplitude: (N,) the emitter's expected peak (normalised; 1 = the calibrated I_max, or
            a model's fitted amplitude), for the dark and contradiction tests.
        max_rounds: rounds (of 7 measurements) after which an unconfirmed focus is rejected.
        max_move: cap on a polish step per axis (normalised).
        peak_sd: the calibrated I_max is known to +-peak_sd (relative); a peak farther than
            :data:`PEAK_Z` of them from it contradicts the calibration (None: the emitter's
            brightness is not known, as in a survey).
        flicker, flicker_samples: (N,) or scalars, the emitter's relative brightness noise per
            measurement beyond the noise model (intensity flicker, technical noise) as a
            model-based method measured it in its counts, and from how many samples (default
            none). See :meth:`flicker_variance`: the rounds measure it too, and no focus is
            confirmed before :data:`FLICKER_MIN_DOF` samples tell it.
    """

    MEASUREMENTS_PER_ROUND = 7

    def __init__(self, position, radius: float = 1.0, *, snr=None, photons=None,
                 background=0.0, eps: float = 0.1, sigma_spread: float = 0.1,
                 probability: float = 0.99, prior_covariance=None, amplitude=None,
                 max_rounds: int = 4, max_move: float = 0.5,
                 peak_sd: float | None = None, flicker=None,
                 flicker_samples=None) -> None:
        self.position = np.array(position, dtype=float, ndmin=2)
        if self.position.ndim != 2 or self.position.shape[1] != 3:
            raise ValueError(f"position must be (N, 3), got shape {self.position.shape}")
        n = self.position.shape[0]
        self.radius = float(_validate.positive("radius", radius))
        self.snr, self.photons, self.background = _validate.noise_model(snr, photons,
                                                                        background)
        if not 0.0 < probability < 1.0:
            raise ValueError(f"probability must be in (0, 1), got {probability!r}")
        if int(max_rounds) != max_rounds or max_rounds < 1:
            raise ValueError(f"max_rounds must be an integer >= 1, got {max_rounds!r}")
        self.probability, self.max_rounds = float(probability), int(max_rounds)
        self.max_move = float(_validate.positive("max_move", max_move))
        self.peak_sd = None if peak_sd is None else float(_validate.positive("peak_sd", peak_sd))
        self.zone = TargetZone(eps)
        self._consistent = chi2_3_ppf(CONSISTENCY_P)
        self.sigma_spread = float(sigma_spread)
        self.prior = None if prior_covariance is None else np.array(prior_covariance, float)
        if self.prior is not None and self.prior.shape != (n, 3, 3):
            raise ValueError(f"prior_covariance must be ({n}, 3, 3), got {self.prior.shape}")
        self.amplitude = (np.ones(n) if amplitude is None
                          else np.broadcast_to(np.asarray(amplitude, float), (n,)).copy())
        self.flicker = (np.zeros(n) if flicker is None else np.broadcast_to(
            _validate.non_negative("flicker", flicker).astype(float), (n,)).copy())
        self.flicker_samples = (np.zeros(n) if flicker_samples is None else np.broadcast_to(
            _validate.non_negative("flicker_samples", flicker_samples).astype(float),
            (n,)).copy())
        self.verdict = np.full(n, PENDING)
        self.reason = [""] * n
        self.contradicted = np.zeros(n, dtype=bool)  # the counts contradict the calibration
        self.rounds = np.zeros(n, dtype=int)  # rounds measured (dark ones included)
        self.dark_rounds = np.zeros(n, dtype=int)
        self.moves = np.zeros(n, dtype=int)  # polish steps taken
        self.offset = np.zeros((n, 3))  # the latest estimate of the peak relative to position
        self.offset_sd = np.full((n, 3), np.inf)
        self.p_in_zone = np.zeros(n)
        self.centre = np.full(n, np.nan)  # pooled centre intensity at the current position
        self.contrast = np.full(n, np.nan)
        self._reset_pool(np.ones(n, dtype=bool))

    def _reset_pool(self, which: np.ndarray) -> None:
        if not hasattr(self, "_sum"):
            n = which.size
            self._sum, self._sq, self._k = np.zeros((n, 7)), np.zeros((n, 7)), np.zeros(n)
        self._sum[which], self._sq[which], self._k[which] = 0.0, 0.0, 0.0

    @property
    def pooled_rounds(self) -> np.ndarray:
        """Get, per run, the rounds with signal pooled at the current position."""
        return self._k.copy()

    @property
    def offsets(self) -> np.ndarray:
        """Get the (7, 3) offsets of one round: the centre, then +x, -x, +y, -y, +z, -z."""
        out = np.zeros((7, 3))
        for j in range(3):
            out[1 + 2 * j, j], out[2 + 2 * j, j] = self.radius, -self.radius
        return out

    def ask(self) -> np.ndarray:
        """Return the (N, 7, 3) positions of the next round (normalised)."""
        return self.position[:, None, :] + self.offsets[None]

    def _variance(self, values: np.ndarray) -> np.ndarray:
        """The noise model's variance of normalised ``values`` (N, 7) or (1, 7)."""
        model = np.maximum(values, 0.0)
        if self.photons is None:
            return measurement_variance(model, snr=_column(self.snr))
        return measurement_variance(model, photons=_column(self.photons),
                                    background=_column(self.background))

    def flicker_variance(self, n: int, mean: np.ndarray, model_var: np.ndarray
                         ) -> tuple[float, float]:
        """Return run ``n``'s relative brightness variance beyond the noise model and the
        samples it rests on: the method's ``flicker`` (``flicker_samples`` of them) pooled with
        the rounds' own (7 (k - 1) from k rounds: each value's scatter beyond ``model_var``
        over its squared ``mean``), taken at its one-sigma upper bound for that many samples
        (chi-square, Wilson-Hilferty), so that a few samples' lucky calm does not confirm a
        flickering emitter's focus too confidently."""
        k = self._k[n]
        f2 = self.flicker[n] ** 2 * self.flicker_samples[n]
        dof = self.flicker_samples[n]
        if k >= 2:
            scatter = np.maximum(self._sq[n] / k - mean**2, 0.0) * k / (k - 1)
            f2 += float(np.sum((scatter - model_var) / np.maximum(mean**2, 1e-6))) * (k - 1)
            dof += 7.0 * (k - 1)
        if dof <= 0:
            return 0.0, 0.0
        f2 = max(f2 / dof, 0.0) * float(variance_upper_factor(dof))
        return min(f2, 1.0), float(dof)

    def tell(self, values) -> np.ndarray:
        """Add one round's (N, 7) normalised intensities (in :attr:`ask` order) and return the
        (N,) verdicts (PENDING, CONFIRMED, REJECTED; runs already decided are unchanged)."""
        v = np.asarray(values, dtype=float)
        if v.shape != self._sum.shape:
            raise ValueError(f"values must be {self._sum.shape}, got {v.shape}")
        open_ = self.verdict == PENDING
        self.rounds += open_
        dark = open_ & np.all(v < DARK_LEVEL * self.amplitude[:, None], axis=1)
        self.dark_rounds += dark
        use = open_ & ~dark & np.all(np.isfinite(v), axis=1)
        self._sum[use] += v[use]
        self._sq[use] += v[use] ** 2
        self._k[use] += 1
        for n in np.flatnonzero(open_ & (self._k > 0)):
            self._judge(n)
        out_of_rounds = (self.verdict == PENDING) & (self.rounds >= self.max_rounds)
        for n in np.flatnonzero(out_of_rounds):
            self.verdict[n] = REJECTED
            self.reason[n] = self._why_not(n)
        return self.verdict.copy()

    def _pooled(self, n: int) -> tuple[np.ndarray, np.ndarray, float]:
        """Return (mean, variance of the mean) of the 7 intensities pooled at the position,
        and the samples the flicker in that variance rests on."""
        k = self._k[n]
        mean = self._sum[n] / k
        var = np.atleast_2d(self._variance(mean[None, :]))
        var = np.broadcast_to(var[n] if var.shape[0] > 1 else var[0], (7,)).astype(float)
        f2, dof = self.flicker_variance(n, mean, var)
        return mean, (var + f2 * mean**2) / k, dof

    def _judge(self, n: int) -> None:
        mean, var, flicker_dof = self._pooled(n)
        h = self.radius
        c, plus, minus = mean[0], mean[1::2], mean[2::2]
        d, var_d = _balance(plus, minus, var[1::2], var[2::2], h)
        # the peak's contrast relative to a Gaussian's at the calibrated sigma
        expected = 1.0 - math.exp(-0.5 * h * h)
        height = c - 0.5 * (plus + minus)
        var_height = var[0] + 0.25 * (var[1::2] + var[2::2])
        self.centre[n] = c
        self.contrast[n] = float(np.mean(height) / max(c * expected, 1e-9))
        est, cov = self._with_prior(n, d, var_d)
        self.offset[n], self.offset_sd[n] = est, np.sqrt(np.diag(cov))
        # the focus confirmed is the polished one, p + est: its error is N(0, cov)
        p = float(self.zone.probability_inside(np.zeros((1, 3)), cov[None],
                                               self.sigma_spread)[0])
        self.p_in_zone[n] = p
        if self._contradicts(n, c, height, var_height, float(var[0]), expected):
            return
        peak = bool(np.all(height > -SIGNIFICANT_Z * np.sqrt(var_height))) and height.sum() > 0
        z = np.abs(d) / np.sqrt(var_d)
        far = (z > SIGNIFICANT_Z) & (np.abs(d) > LINEAR_RANGE * h)
        told = flicker_dof >= FLICKER_MIN_DOF  # the noise is known well enough
        if p >= self.probability and peak and not np.any(far) and told:
            self.verdict[n] = CONFIRMED
            self.position[n] += est  # the short polish onto the peak the probes show
        elif np.any(far) or (told and np.any(z > SIGNIFICANT_Z)):
            # a step onto the balance point, measured afresh there (a short one only once the
            # noise is known: until then a round's offset may be the emitter's flicker)
            self._step(n, np.where(z > SIGNIFICANT_Z, d, 0.0))

    def _with_prior(self, n: int, d: np.ndarray, var_d: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
        """The probes' offset ``d`` combined with the method's posterior while the two agree
        (before the first polish step): (estimate, covariance)."""
        cov = np.diag(var_d)
        if self.prior is None or self.moves[n] != 0:
            return d, cov
        both = self.prior[n] + cov
        if float(d @ np.linalg.solve(both, d)) <= self._consistent:  # precision-weighted
            cov = np.linalg.inv(np.linalg.inv(self.prior[n]) + np.diag(1.0 / var_d))
            return cov @ (d / var_d), cov
        self._forget_prior(n)  # the model is wrong here: from now on, the probes alone decide
        return d, cov

    def _forget_prior(self, n: int) -> None:
        self.prior = self.prior.copy()
        self.prior[n] = np.diag(np.full(3, np.inf))

    def _contradicts(self, n: int, c: float, height: np.ndarray, var_height: np.ndarray,
                     var_c: float, expected: float) -> bool:
        """Whether the counts contradict the calibration: the peak far flatter or far sharper
        than the calibrated sigma and background predict (significantly, per the counting
        noise), or its level far from the calibrated I_max (when the brightness is known).
        Judged from CONTRADICTION_ROUNDS rounds on, when the variance includes the rounds' own
        scatter (a blinking emitter, dark at the centre or at a probe, is no sign); until then
        no confirmation either: the next round decides."""
        sd_height = math.sqrt(max(float(np.sum(var_height)), 1e-18))
        scale = 3 * c * expected
        flat = (np.sum(height) - MIN_CONTRAST * scale) / sd_height < -CONTRADICTION_Z
        sharp = c > 0 and (np.sum(height) - MAX_CONTRAST * scale) / sd_height > CONTRADICTION_Z
        wrong_peak = self.peak_sd is not None and abs(c - 1.0) > PEAK_Z * self.peak_sd + (
            CONTRADICTION_Z * math.sqrt(var_c))
        if not (flat or sharp or wrong_peak):
            return False
        if self._k[n] < CONTRADICTION_ROUNDS:
            return True
        self.verdict[n] = REJECTED
        if flat and c < NO_PEAK_LEVEL * self.amplitude[n]:
            self.reason[n] = (f"no peak at the proposed focus (the centre measures "
                              f"{c:.2f} of the expected peak and the probes no less)")
            return True  # not the calibration: there is no peak here
        self.contradicted[n] = True
        if flat or sharp:
            self.reason[n] = (
                f"the counts contradict the calibration: the peak's contrast is "
                f"{float(np.clip(self.contrast[n], -99, 99)):.2f} of what the calibrated "
                f"sigma and background predict ("
                + ("background far above the calibrated one, or the PSF much wider than "
                   "its sigma)" if flat else "the PSF much narrower than the calibrated "
                   "sigma)"))
        else:
            self.reason[n] = (f"the counts contradict the calibration: the peak is {c:.2f} x "
                              f"the calibrated I_max (expected 1 +- {self.peak_sd:g})")
        return True

    def _step(self, n: int, d: np.ndarray) -> None:
        """Step onto the balance point (capped) and measure afresh there, without the prior."""
        self.position[n] += np.clip(d, -self.max_move, self.max_move)
        self.moves[n] += 1
        if self.prior is not None:
            self._forget_prior(n)
        self._reset_pool(np.arange(self.position.shape[0]) == n)

    def _why_not(self, n: int) -> str:
        dark = (f"; the emitter was dark in {self.dark_rounds[n]} of them"
                if self.dark_rounds[n] else "")
        if self._k[n] == 0 and self.moves[n] == 0:
            return (f"the final check measured no signal at the focus in its last rounds (the "
                    f"emitter dark or gone{dark}): the focus is not confirmed")
        return (f"the final check did not confirm the focus in {self.rounds[n]} rounds "
                f"(P in zone {self.p_in_zone[n]:.2f} < {self.probability:g}, remaining offset "
                f"{np.round(self.offset[n], 2).tolist()} sigma{dark})")


def _column(value: np.ndarray) -> np.ndarray:
    """A scalar or (N,) noise parameter as a column against (N, 7) values."""
    return value[:, None] if np.ndim(value) == 1 else value


def _balance(plus: np.ndarray, minus: np.ndarray, vp: np.ndarray, vm: np.ndarray, h: float
             ) -> tuple[np.ndarray, np.ndarray]:
    """The peak's offset per axis from the probes' balance at +-h (model-free: zero at the
    maximum of any smooth peak; exact for a Gaussian) and its variance."""
    total = np.maximum(plus + minus, 1e-9)
    r = np.clip((plus - minus) / total, -0.95, 0.95)
    var_r = 4.0 * (minus**2 * vp + plus**2 * vm) / total**4
    return np.arctanh(r) / h, var_r / (h * (1.0 - r**2)) ** 2
