"""One emitter or two? The lateral ring test a survey runs after a confirmed focus.

A confocal focus climbs the combined peak of everything under the PSF. Two emitters closer than
about two lateral sigmas make one peak (the sum of two Gaussians is unimodal up to a separation
of 2 sigma), so the final check, which tests only that the stage is at *a* maximum, confirms the
blend. What gives a blend away is its shape: it is elongated along the pair's axis. A round
emitter's ring response (the rate at ``RING_POINTS`` points on a circle of normalised radius
``RING_RADIUS`` around the focus, with the centre) is the same in every direction once the
lateral widths are right; a blend's is not.

The test fits two models to the ring's counts by Poisson maximum likelihood (all in normalised
units of the calibration: offsets over the calibrated sigmas, counts per dwell):

- one emitter: amplitude, lateral centre, lateral widths ``w`` (x, y; 1 = the calibration);
- two emitters of the same widths: two amplitudes and two lateral centres.

The widths have a prior: the survey learns them from the emitters it has judged single
(:class:`WidthPopulation`; the calibration's own widths, known to +-10 %, before that), so a
calibration error, which elongates every emitter alike along x or y, is not taken for a pair,
while a pair, which elongates one emitter along its own axis, is. The likelihood ratio
drop in chi-square from one emitter to two (with variances that allow for the emitter's
flicker, which grows with its brightness) decides (:data:`PAIR_THRESHOLD`). When it calls a
pair, the two fitted centres and their Fisher covariance say whether each member can be located
inside its target zone (a *resolved* pair) or not.

Pure numpy/scipy; no hardware.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

#: Points on the ring (evenly spaced directions).
RING_POINTS = 8
#: The ring's normalised radius (in calibrated sigmas): where a lateral elongation changes the
#: rate most for its photons.
RING_RADIUS = 1.25
#: The evidence above which the ring calls a pair (a likelihood-ratio-like chi-square drop;
#: on simulated single emitters with the widths' prior its 99.5 % quantile is 8-10 for 2-4
#: rounds at 300-1000 counts, see tests/test_pair_test.py).
PAIR_THRESHOLD = 12.0
#: Below this likelihood ratio after the minimum rounds, the peak is called single at once.
SINGLE_THRESHOLD = 4.0

#: The fitted centres stay within this normalised distance of the focus (the ring's reach): a
#: "member" fitted beyond it is the tail of something else, not half of a blend.
CENTRE_BOUND = 1.4

_MIN_LOG_AMPLITUDE = -30.0


def ring_offsets(radius: float = RING_RADIUS, points: int = RING_POINTS) -> np.ndarray:
    """Return the (points + 1, 2) normalised lateral offsets of one round: the centre, then the
    ring counter-clockwise from +x."""
    if not (math.isfinite(radius) and radius > 0):
        raise ValueError(f"radius must be > 0 (normalised), got {radius!r}")
    if int(points) != points or points < 5:
        raise ValueError(f"points must be an integer >= 5, got {points!r}")
    theta = 2.0 * math.pi * np.arange(int(points)) / int(points)
    ring = float(radius) * np.column_stack([np.cos(theta), np.sin(theta)])
    return np.vstack([np.zeros((1, 2)), ring])


@dataclass(frozen=True)
class WidthPrior:
    """The prior on an emitter's lateral widths: ``log_width`` (2,) the log of the widths in
    calibrated sigmas (0: the calibration), ``log_sd`` (2,) its standard deviation."""

    log_width: np.ndarray
    log_sd: np.ndarray


class WidthPopulation:
    """The lateral PSF widths a survey learns from the emitters it judged single.

    Each single emitter's fitted log-width (x, y) and its standard error are added; the prior
    for the next emitter is centred on their median, with a standard deviation that combines
    the emitters' true spread (the robust spread of the fits minus their own noise), the
    median's uncertainty and ``floor_sd`` (the PSF changes a little across a field). Before
    ``min_emitters`` fits the prior is the calibration's (widths 1, ``calibration_sd``).
    """

    def __init__(self, *, calibration_sd: float = 0.1, floor_sd: float = 0.03,
                 min_emitters: int = 3) -> None:
        if not (calibration_sd > 0 and floor_sd > 0):
            raise ValueError("calibration_sd and floor_sd must be > 0")
        self.calibration_sd = float(calibration_sd)
        self.floor_sd = float(floor_sd)
        self.min_emitters = int(min_emitters)
        self._fits: list[np.ndarray] = []
        self._sds: list[np.ndarray] = []

    def __len__(self) -> int:
        return len(self._fits)

    def add(self, log_width, log_sd) -> None:
        """Add one single emitter's fitted log-widths (2,) and their standard errors (2,)."""
        w = np.asarray(log_width, dtype=float).reshape(2)
        s = np.asarray(log_sd, dtype=float).reshape(2)
        if np.all(np.isfinite(w)) and np.all(np.isfinite(s)) and np.all(s > 0):
            self._fits.append(w)
            self._sds.append(s)

    def prior(self) -> WidthPrior:
        """Return the width prior for the next emitter."""
        n = len(self._fits)
        if n < self.min_emitters:
            return WidthPrior(np.zeros(2), np.full(2, self.calibration_sd))
        fits, sds = np.array(self._fits), np.array(self._sds)
        median = np.median(fits, axis=0)
        spread = 1.4826 * np.median(np.abs(fits - median), axis=0)
        true_var = np.maximum(spread**2 - np.median(sds, axis=0) ** 2, 0.0)
        se_median = 1.25 * np.maximum(spread, np.median(sds, axis=0)) / math.sqrt(n)
        sd = np.sqrt(true_var + se_median**2 + self.floor_sd**2)
        return WidthPrior(median, np.minimum(sd, self.calibration_sd))


@dataclass(frozen=True)
class ShapeFit:
    """The ring test's two fits (normalised lateral units, counts per dwell).

    ``ratio``: the evidence for two emitters, the drop in chi-square from one to two emitters
    with flicker-aware variances, over the two-emitter fit's chi-square per degree of freedom;
    ``single_centre`` (2,), ``single_amplitude``, ``log_width`` (2,) and ``log_width_sd`` (2,):
    the one-emitter fit;
    ``pair_centres`` (2, 2), ``pair_amplitudes`` (2,) (the brighter first) and
    ``pair_covariance`` (2, 2, 2) of each centre: the two-emitter fit.
    """

    ratio: float
    single_centre: np.ndarray
    single_amplitude: float
    log_width: np.ndarray
    log_width_sd: np.ndarray
    pair_centres: np.ndarray
    pair_amplitudes: np.ndarray
    pair_covariance: np.ndarray
    pair_log_width: np.ndarray = field(default_factory=lambda: np.zeros(2))
    #: the counts' spread over Poisson's (Pearson chi-square per degree of freedom of the
    #: two-emitter fit, at least 1): the ratio is divided by it, the covariances multiplied
    dispersion: float = 1.0

    @property
    def separation(self) -> float:
        """Get the pair's lateral separation in PSF sigmas (the fitted widths)."""
        d = (self.pair_centres[0] - self.pair_centres[1]) / np.exp(self.pair_log_width)
        return float(np.hypot(*d))


def _model(theta: np.ndarray, xy: np.ndarray, background: float, n_emitters: int):
    """Expected counts (m,) and their Jacobian (m, p) for parameters ``theta``.

    Single: (log A, ux, uy, log wx, log wy); pair: (log A1, log A2, u1x, u1y, u2x, u2y, log wx,
    log wy).
    """
    logw = theta[-2:]
    w = np.exp(logw)
    lam = np.full(xy.shape[0], float(background))
    jac = np.zeros((xy.shape[0], theta.size))
    for k in range(n_emitters):
        log_a = theta[k] if n_emitters == 2 else theta[0]
        ia = k if n_emitters == 2 else 0
        iu = (2 + 2 * k) if n_emitters == 2 else 1
        u = theta[iu:iu + 2]
        z = (xy - u) / w
        g = np.exp(np.clip(log_a, _MIN_LOG_AMPLITUDE, 30.0) - 0.5 * np.sum(z**2, axis=1))
        lam += g
        jac[:, ia] += g
        jac[:, iu:iu + 2] += g[:, None] * z / w
        jac[:, -2:] += g[:, None] * z**2
    return lam, jac


def _evaluate(theta, xy, counts, background, n_emitters, prior: WidthPrior):
    """The negative log posterior, its gradient and the Fisher information (one model pass)."""
    lam, jac = _model(theta, xy, background, n_emitters)
    lam = np.maximum(lam, 1e-12)
    nll = float(np.sum(lam - counts * np.log(lam)))
    grad = jac.T @ (1.0 - counts / lam)
    info = jac.T @ (jac / lam[:, None])
    dw = (theta[-2:] - prior.log_width) / prior.log_sd
    nll += 0.5 * float(dw @ dw)
    grad[-2:] += dw / prior.log_sd
    info[-2:, -2:] += np.diag(1.0 / prior.log_sd**2)
    return nll, grad, info


def _clip(theta: np.ndarray, n_emitters: int) -> np.ndarray:
    """Keep the centres inside :data:`CENTRE_BOUND` and the log-widths within +-0.7."""
    out = theta.copy()
    lo = 2 if n_emitters == 2 else 1
    out[lo:lo + 2 * n_emitters] = np.clip(out[lo:lo + 2 * n_emitters], -CENTRE_BOUND,
                                          CENTRE_BOUND)
    out[:lo] = np.clip(out[:lo], _MIN_LOG_AMPLITUDE, 30.0)
    out[-2:] = np.clip(out[-2:], -0.7, 0.7)
    return out


def _minimise(theta0, xy, counts, background, n_emitters, prior, iterations: int = 40):
    """Levenberg-Marquardt on the Poisson likelihood with Fisher scoring; returns the
    parameters, the negative log posterior and the Fisher information there."""
    theta = _clip(np.asarray(theta0, dtype=float), n_emitters)
    nll, grad, info = _evaluate(theta, xy, counts, background, n_emitters, prior)
    mu = 1e-2
    for _ in range(iterations):
        damped = info + mu * np.diag(np.diag(info) + 1e-9)
        try:
            step = np.linalg.solve(damped, -grad)
        except np.linalg.LinAlgError:
            break
        trial = _clip(theta + step, n_emitters)
        f, g, i = _evaluate(trial, xy, counts, background, n_emitters, prior)
        if f < nll:
            converged = nll - f < 1e-3
            theta, nll, grad, info, mu = trial, f, g, i, max(mu / 5.0, 1e-7)
            if converged:
                break
        else:
            mu *= 5.0
            if mu > 1e6:
                break
    return theta, float(nll), info


def fit_shape(offsets, counts, background: float, prior: WidthPrior | None = None) -> ShapeFit:
    """Fit one and two emitters to ring counts.

    ``offsets`` (m, 2): the probes' normalised lateral offsets from the focus; ``counts`` (m,):
    the counts of one dwell at each; ``background``: the expected background counts per dwell.
    """
    xy = np.asarray(offsets, dtype=float).reshape(-1, 2)
    n = np.asarray(counts, dtype=float).reshape(-1)
    if n.size != xy.shape[0] or n.size < 9:
        raise ValueError(f"need >= 9 counts matching the offsets, got {n.size} for "
                         f"{xy.shape[0]} offsets")
    if not (math.isfinite(background) and background >= 0):
        raise ValueError(f"background must be >= 0 counts, got {background!r}")
    prior = prior if prior is not None else WidthPrior(np.zeros(2), np.full(2, 0.1))
    centre = np.all(np.abs(xy) < 1e-9, axis=1)
    peak = max(float(np.mean(n[centre])) if centre.any() else float(n.max()),
               background + 1.0) - background
    theta1 = np.concatenate([[math.log(max(peak, 1e-3))], [0.0, 0.0], prior.log_width])
    theta1, nll1, info1 = _minimise(theta1, xy, n, background, 1, prior)
    cov1 = np.linalg.pinv(info1)
    a1 = math.exp(theta1[0])
    # start the pair along the residuals' elongation (their second harmonic on the ring) and
    # +-45 degrees from it
    lam1, _ = _model(theta1, xy, background, 1)
    rel = xy - theta1[1:3]
    angle = np.arctan2(rel[:, 1], rel[:, 0])
    resid = (n - lam1) * (np.hypot(rel[:, 0], rel[:, 1]) > 0.5)
    axis = 0.5 * math.atan2(float(resid @ np.sin(2 * angle)), float(resid @ np.cos(2 * angle)))
    best = None
    for phi in axis + np.deg2rad([0.0, 45.0, -45.0]):
        frac = 0.6
        d = 1.0 * np.array([math.cos(phi), math.sin(phi)])
        th = np.concatenate([[math.log(a1 * frac + 1e-3), math.log(a1 * (1 - frac) + 1e-3)],
                             theta1[1:3] + d * (1 - frac), theta1[1:3] - d * frac,
                             theta1[3:5]])
        x, f, info = _minimise(th, xy, n, background, 2, prior)
        if best is None or f < best[1]:
            best = (x, f, info)
    theta2, nll2, info2 = best
    cov2 = np.linalg.pinv(info2)
    pair_cov = np.array([cov2[2:4, 2:4], cov2[4:6, 4:6]])
    if theta2[1] > theta2[0]:  # the brighter first
        theta2 = np.concatenate([theta2[[1, 0]], theta2[4:6], theta2[2:4], theta2[6:]])
        pair_cov = pair_cov[::-1].copy()
    # an emitter's flicker spreads its counts beyond Poisson in proportion to its brightness
    # (var = lambda + f^2 (lambda - background)^2): the evidence is the drop in chi-square
    # with those variances (f^2 by moments from the one-emitter fit), and the two-emitter
    # fit's chi-square per degree of freedom (>= 1) scales what is left, so flicker is not
    # taken for a pair
    lam2, _ = _model(theta2, xy, background, 2)
    bright = np.maximum(lam1 - background, 0.0)
    excess = float(np.sum((n - lam1) ** 2 - lam1))
    f2 = max(excess / max(float(np.sum(bright**2)), 1e-12), 0.0)
    var = np.maximum(lam1 + f2 * bright**2, 1e-12)
    chi1 = float(np.sum((n - lam1) ** 2 / var))
    chi2 = float(np.sum((n - lam2) ** 2 / var))
    dof = max(n.size - theta2.size, 1)
    dispersion = max(chi2 / dof, 1.0)
    poisson = max(float(np.sum((n - lam2) ** 2 / np.maximum(lam2, 1e-12))) / dof, 1.0)
    return ShapeFit(
        ratio=max(chi1 - chi2, 0.0) / dispersion, dispersion=poisson,
        single_centre=theta1[1:3].copy(), single_amplitude=a1, log_width=theta1[3:5].copy(),
        log_width_sd=np.sqrt(np.maximum(np.diag(cov1)[3:5] * poisson, 1e-12)),
        pair_centres=np.array([theta2[2:4], theta2[4:6]]),
        pair_amplitudes=np.exp(np.clip(theta2[:2], _MIN_LOG_AMPLITUDE, 30.0)),
        pair_covariance=pair_cov * poisson, pair_log_width=theta2[6:8].copy())
