"""Locate a dim emitter in a brighter neighbour's shoulder, where it makes no peak of its own.

A dim emitter two to three lateral sigmas from one several times brighter has no maximum: the
sum of the two Gaussians rises all the way to the bright one (6.75 : 1 at 2.2 sigma, or
5.4 : 1 at 2.5: the neighbour's slope at the dim emitter's centre exceeds the steepest slope
the dim one makes anywhere). Every climb from the dim emitter's listed position, FiND's or a
model-based method's, ends on the neighbour, and the survey honestly records "neighbour". The
list says an emitter is there, and the neighbour's peak, just focused, says where the light that
swamps it comes from.

:func:`fit_shoulder` fits the two to rounds of designed probes in one plane
(:func:`shoulder_design`: a ring around the own start and five points on the neighbour's
peak), the neighbour's amplitude, position (about where its focus ended) and widths free, the
own emitter's widths under the survey's learnt prior. Its :attr:`ShoulderFit.evidence` is the
likelihood ratio over the neighbour alone; :meth:`ShoulderFit.neighbour_counts` predicts the
neighbour's light anywhere (its depth profile from where its focus ended), what the depth
centring and the check at the located emitter take off before they judge the dim one's.

Normalised units: lateral offsets from the own start over the calibrated lateral sigmas, depth
over the calibrated axial sigma; counts per dwell. Pure numpy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .emitter_model import levenberg_marquardt
from .widths import WidthPrior

#: The ring around the own start: its radius (lateral sigmas) and points (with the start).
OWN_RING, OWN_POINTS = 1.0, 6
#: The points on the neighbour's peak: its focus and this far either side on both axes.
NEIGHBOUR_STEP = 0.8
#: The prior sd of the neighbour's lateral centre about where its focus ended (lateral sigmas;
#: a focus ends within ~0.1 of its peak) and of its log-widths about the calibration's (wide:
#: its peak may lie out of the probes' plane, where a realistic PSF is wider).
NEIGHBOUR_POSITION_SD, NEIGHBOUR_WIDTH_SD = 0.15, 0.3
#: The own emitter is fitted within this lateral distance of its start (per axis).
OWN_BOUND = 2.0
#: The least log amplitude (an emitter of no light: the neighbour-alone model).
_NO_LIGHT = -30.0

_N_PARAMETERS = 10  # log A_own, log A_nb, own (x, y), nb (x, y), own log w (x, y), nb log w


def shoulder_design(neighbour_xy) -> np.ndarray:
    """The designed probes' lateral offsets (12, 2) from the own start: the start, a ring of
    :data:`OWN_POINTS` at :data:`OWN_RING` around it (from the side away from the neighbour),
    the neighbour's focus and :data:`NEIGHBOUR_STEP` either side of it on both axes."""
    nb = np.asarray(neighbour_xy, dtype=float).reshape(2)
    away = math.atan2(-nb[1], -nb[0])
    angles = away + 2.0 * math.pi * np.arange(OWN_POINTS) / OWN_POINTS
    ring = OWN_RING * np.column_stack([np.cos(angles), np.sin(angles)])
    step = NEIGHBOUR_STEP * np.array([[0, 0], [1, 0], [-1, 0], [0, 1], [0, -1]], dtype=float)
    return np.vstack([np.zeros((1, 2)), ring, nb + step])


@dataclass(frozen=True)
class ShoulderFit:
    """The fit of the own emitter and its neighbour to the probes' counts.

    ``own_xy`` (2,): the own emitter's lateral offset from the start; ``own_cov`` (2, 2) its
    covariance (the quasi-likelihood's: the counts' flicker included); ``own_counts``,
    ``neighbour_counts_plane``: the two amplitudes in the probes' plane (counts per dwell);
    ``neighbour_xy`` (2,), ``neighbour_log_width`` (2,): the neighbour's fitted centre and
    log-widths; ``neighbour_depth``: its focus's depth from the plane (axial sigmas);
    ``evidence``: twice the log likelihood ratio of the two over the neighbour alone (on the
    quasi-likelihood's scale); ``flicker_sq``: the counts' relative spread beyond Poisson;
    ``parameters``: all of them (log amplitudes, centres, log-widths)."""

    own_xy: np.ndarray
    own_cov: np.ndarray
    own_counts: float
    neighbour_counts_plane: float
    neighbour_xy: np.ndarray
    neighbour_log_width: np.ndarray
    neighbour_depth: float
    evidence: float
    flicker_sq: float
    background: float
    parameters: np.ndarray

    @property
    def own_sd(self) -> np.ndarray:
        """The own emitter's lateral standard errors (2,)."""
        return np.sqrt(np.maximum(np.diag(self.own_cov), 0.0))

    def neighbour_counts(self, xyz) -> np.ndarray:
        """The neighbour's counts per dwell at offsets ``xyz`` (m, 3) from the start (depth from
        the probes' plane): its in-plane fit, times its Gaussian axial profile about its
        focus's depth relative to the plane's."""
        p = np.asarray(xyz, dtype=float).reshape(-1, 3)
        w = np.exp(self.neighbour_log_width)
        lateral = np.sum(((p[:, :2] - self.neighbour_xy) / w) ** 2, axis=1)
        axial = (p[:, 2] - self.neighbour_depth) ** 2 - self.neighbour_depth ** 2
        return self.neighbour_counts_plane * np.exp(-0.5 * (lateral + axial))

    def own_profile(self, xy) -> np.ndarray:
        """The own emitter's in-plane shape at lateral offsets ``xy`` (m, 2): 1 at its centre."""
        p = np.asarray(xy, dtype=float).reshape(-1, 2)
        w = np.exp(self.parameters[6:8])
        return np.exp(-0.5 * np.sum(((p - self.own_xy) / w) ** 2, axis=1))


def _model(theta: np.ndarray, xy: np.ndarray, background: float):
    """Expected counts (m,) and Jacobian (m, 10) of the two emitters at ``xy`` (m, 2)."""
    lam = np.full(xy.shape[0], float(background))
    jac = np.zeros((xy.shape[0], _N_PARAMETERS))
    for k, (centre, width) in enumerate(((slice(2, 4), slice(6, 8)),
                                         (slice(4, 6), slice(8, 10)))):
        w = np.exp(theta[width])
        u = (xy - theta[centre]) / w
        g = np.exp(np.clip(theta[k], _NO_LIGHT, 30.0) - 0.5 * np.sum(u**2, axis=1))
        lam += g
        jac[:, k] = g
        jac[:, centre] = g[:, None] * u / w
        jac[:, width] = g[:, None] * u**2
    return lam, jac


def _prior(theta: np.ndarray, prior_mean: np.ndarray, prior_sd: np.ndarray):
    z = np.where(np.isfinite(prior_sd), (theta - prior_mean) / prior_sd, 0.0)
    precision = np.where(np.isfinite(prior_sd), 1.0 / prior_sd**2, 0.0)
    return 0.5 * float(z @ z), z * np.sqrt(precision), np.diag(precision)


def _clip(theta: np.ndarray, neighbour_xy: np.ndarray) -> np.ndarray:
    out = theta.copy()
    out[:2] = np.clip(out[:2], _NO_LIGHT, 30.0)
    out[2:4] = np.clip(out[2:4], -OWN_BOUND, OWN_BOUND)
    out[4:6] = np.clip(out[4:6], neighbour_xy - 1.0, neighbour_xy + 1.0)
    out[6:10] = np.clip(out[6:10], -0.7, 0.7)
    return out


def _minimise(theta0, xy, n, weights, background, prior, neighbour_xy, free,
              iterations: int = 60):
    """:func:`~.emitter_model.levenberg_marquardt` on the weighted Poisson likelihood of the
    two emitters; returns (parameters, negative log posterior, information)."""
    mean, sd = prior

    def evaluate(th):
        lam, jac = _model(th, xy, background)
        lam = np.maximum(lam, 1e-12)
        nll = float(np.sum(weights * (lam - n * np.log(lam))))
        grad = jac.T @ (weights * (1.0 - n / lam))
        info = jac.T @ (jac * (weights / lam)[:, None])
        p_nll, p_grad, p_info = _prior(th, mean, sd)
        return nll + p_nll, grad + p_grad, info + p_info

    return levenberg_marquardt(evaluate, lambda th: _clip(th, neighbour_xy), theta0, free,
                               iterations, tolerance=1e-4)


def fit_shoulder(offsets_xy, rounds, background: float, neighbour_xy, neighbour_depth: float,
                 prior: WidthPrior) -> ShoulderFit:
    """Fit the own emitter and its neighbour to ``rounds`` (k, m) counts per dwell at the
    probes ``offsets_xy`` (m, 2) (normalised lateral offsets from the own start, one plane);
    ``neighbour_xy`` (2,): where the neighbour's focus ended, ``neighbour_depth`` its depth from
    the plane (axial sigmas); ``prior``: the own emitter's lateral widths (the survey's)."""
    xy = np.asarray(offsets_xy, dtype=float).reshape(-1, 2)
    counts = np.asarray(rounds, dtype=float).reshape(-1, xy.shape[0])
    counts = counts[np.all(np.isfinite(counts), axis=1)]
    k = counts.shape[0]
    if k == 0:
        raise ValueError("fit_shoulder needs at least one finite round")
    nb = np.asarray(neighbour_xy, dtype=float).reshape(2)
    n = counts.sum(axis=0)
    b = float(background) * k
    mean = np.zeros(_N_PARAMETERS)
    sd = np.full(_N_PARAMETERS, np.inf)
    mean[4:6], sd[4:6] = nb, NEIGHBOUR_POSITION_SD
    mean[6:8], sd[6:8] = prior.log_width, prior.log_sd
    sd[8:10] = NEIGHBOUR_WIDTH_SD
    peak = max(float(n[-5] - b), 1.0)
    weights = np.ones(xy.shape[0])
    free = np.ones(_N_PARAMETERS, dtype=bool)
    null_free = free.copy()
    null_free[[0, 2, 3, 6, 7]] = False
    best = None
    for _ in range(2):  # Poisson, then the quasi-likelihood with the counts' flicker
        null0 = np.concatenate([[_NO_LIGHT, math.log(peak)], np.zeros(2), nb, mean[6:8],
                                np.zeros(2)])
        null, f_null, _ = _minimise(null0, xy, n, weights, b, (mean, sd), nb, null_free)
        best = None
        for start in (np.zeros(2), 0.5 * nb / max(np.hypot(*nb), 1e-9) * -1.0):
            own0 = max(float(n[0] - b) - float(_model(null, xy[:1], 0.0)[0][0]), 1.0)
            theta0 = null.copy()
            theta0[0], theta0[2:4] = math.log(own0), start
            fit = _minimise(theta0, xy, n, weights, b, (mean, sd), nb, free)
            if best is None or fit[1] < best[1]:
                best = fit
        assert best is not None
        lam = np.maximum(_model(best[0], xy, b)[0], 1e-12)
        f2 = _flicker(counts, lam / k, float(background))
        weights = 1.0 / (1.0 + f2 * np.maximum(lam - b, 0.0) ** 2 / lam / k)
    assert best is not None
    theta, f_full, info = best
    try:
        cov = np.linalg.inv(info)
    except np.linalg.LinAlgError:
        cov = np.full((_N_PARAMETERS, _N_PARAMETERS), np.inf)
    return ShoulderFit(
        own_xy=theta[2:4].copy(), own_cov=cov[2:4, 2:4].copy(),
        own_counts=float(math.exp(theta[0])) / k,
        neighbour_counts_plane=float(math.exp(theta[1])) / k, neighbour_xy=theta[4:6].copy(),
        neighbour_log_width=theta[8:10].copy(), neighbour_depth=float(neighbour_depth),
        evidence=float(2.0 * (f_null - f_full)), flicker_sq=f2,
        background=float(background), parameters=theta)


def _flicker(counts: np.ndarray, lam: np.ndarray, background: float) -> float:
    """The counts' relative spread beyond Poisson (f^2) from their scatter over the rounds
    about the fit's prediction ``lam`` per round (0 with fewer than three rounds)."""
    k = counts.shape[0]
    if k < 3:
        return 0.0
    scatter = counts.var(axis=0, ddof=1)
    bright = np.maximum(lam - background, 0.0)
    return max(float(np.sum(scatter - lam)) / max(float(np.sum(bright**2)), 1e-12), 0.0)
