"""The counts' model the ring test fits: Gaussian emitters over a background, their priors and
bounds, and the fit that minimises its negative log posterior.

Parameters, for ``k`` emitters (normalised units of the calibration: offsets over the calibrated
sigmas, counts per dwell): the ``k`` log amplitudes, each emitter's centre (x, y, z), then the
lateral log widths (x, y) and the axial log width, which all emitters share. :mod:`.pair_fit`
(one emitter or two) and :mod:`.triple_fit` (a third under the two) fit this model.

Pure numpy; no hardware.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .widths import WidthPrior

#: The fitted centres stay within this normalised distance of the focus (per lateral axis): a
#: pair up to 2 sigma apart makes one peak, which a focus climbs to near its brighter member,
#: so the dimmer one lies up to about 2 sigma from the focus (the designed rounds probe out to
#: 2.25, the members' check 1 sigma beyond each member); a "member" fitted farther is the tail
#: of something else, not half of a blend.
CENTRE_BOUND = 2.4
#: The prior sd of the axial PSF width's log (the calibration's axial sigma is known to about
#: +-10 %): the designed rounds probe one axial sigma above and below the focal plane, where a
#: 6 % error in that sigma changes the rate by 6 %, which a fit that took the width as known
#: put into its members' positions (in simulated pairs 1-2 sigma apart with the axial sigma
#: 6 % off, 9 of 61 located pairs had a member outside its zone, 2 of 78 with it right).
AXIAL_WIDTH_SD = 0.1
#: The fitted depths stay within this normalised distance of the focal plane, within a close
#: pair's reach of the focus (``FAR_REACH[0]`` lateral sigmas; a non-Gaussian axial profile,
#: fitted as a member off the plane there, made phantom members); beyond ``FAR_REACH[1]``
#: within ``FAR_DEPTH_BOUND`` (a chance neighbour's depth is any; held at 1, a neighbour
#: 1.2-2 axial sigmas deeper got a wrong model and refused the emitter as a blend), linear
#: between.
DEPTH_BOUND, FAR_DEPTH_BOUND, FAR_REACH = 1.0, 2.0, (1.5, 2.0)
#: A member fitted within this normalised distance of a bound is held by it, not located.
BOUND_MARGIN = 0.1

#: The least log amplitude an emitter is fitted with (an emitter of no light).
MIN_LOG_AMPLITUDE = -30.0


def depth_bound(lateral: float) -> float:
    """The fitted depth's bound (normalised) for a member ``lateral`` sigmas from the focus."""
    far = min(max((lateral - FAR_REACH[0]) / (FAR_REACH[1] - FAR_REACH[0]), 0.0), 1.0)
    return DEPTH_BOUND + far * (FAR_DEPTH_BOUND - DEPTH_BOUND)


def expected_counts(theta: np.ndarray, xyz: np.ndarray, background: float,
                    n_emitters: int):
    """Expected counts (m,) and their Jacobian (m, p) for parameters ``theta`` at normalised
    probe offsets ``xyz`` (m, 3) from the focus (z over the calibrated axial sigma, whose width
    is taken as known).

    Single: (log A, ux, uy, uz, log wx, log wy, log wz); pair: (log A1, log A2, u1x, u1y, u1z,
    u2x, u2y, u2z, log wx, log wy, log wz).
    """
    w, wz = np.exp(theta[-3:-1]), math.exp(theta[-1])
    lam = np.full(xyz.shape[0], float(background))
    jac = np.zeros((xyz.shape[0], theta.size))
    for k in range(n_emitters):
        iu = n_emitters + 3 * k
        lateral = (xyz[:, :2] - theta[iu:iu + 2]) / w
        depth = (xyz[:, 2] - theta[iu + 2]) / wz
        g = np.exp(np.clip(theta[k], MIN_LOG_AMPLITUDE, 30.0)
                   - 0.5 * (np.sum(lateral**2, axis=1) + depth**2))
        lam += g
        jac[:, k] += g
        jac[:, iu:iu + 2] += g[:, None] * lateral / w
        jac[:, iu + 2] += g * depth / wz
        jac[:, -3:-1] += g[:, None] * lateral**2
        jac[:, -1] += g * depth**2
    return lam, jac


@dataclass(frozen=True)
class Priors:
    """The fit's Gaussian priors: the lateral widths', the axial width's
    (:data:`AXIAL_WIDTH_SD` about the calibration's) and each emitter's depth offset from the
    focal plane (normalised sd ``depth_sd``)."""

    widths: WidthPrior
    depth_sd: float

    def penalty(self, theta: np.ndarray, n_emitters: int):
        """The priors' negative log density, gradient and information for ``theta``."""
        mean = np.zeros(theta.size)
        sd = np.full(theta.size, np.inf)
        mean[-3:-1], sd[-3:-1] = self.widths.log_width, self.widths.log_sd
        sd[-1] = AXIAL_WIDTH_SD
        sd[[n_emitters + 3 * k + 2 for k in range(n_emitters)]] = self.depth_sd
        scaled = np.where(np.isfinite(sd), (theta - mean) / sd, 0.0)
        precision = np.where(np.isfinite(sd), 1.0 / sd**2, 0.0)
        return 0.5 * float(scaled @ scaled), scaled * np.sqrt(precision), np.diag(precision)


def evaluate(theta, xyz, counts, background, n_emitters, priors: Priors, weights=None):
    """The negative log posterior, its gradient and the Fisher information (one model pass).

    ``weights`` (m,): each count's weight in the Poisson likelihood (1: plain Poisson; lambda
    over the count's variance: the quasi-likelihood of counts spread beyond Poisson)."""
    lam, jac = expected_counts(theta, xyz, background, n_emitters)
    lam = np.maximum(lam, 1e-12)
    wt = np.ones_like(lam) if weights is None else weights
    nll = float(np.sum(wt * (lam - counts * np.log(lam))))
    grad = jac.T @ (wt * (1.0 - counts / lam))
    info = jac.T @ (jac * (wt / lam)[:, None])
    p_nll, p_grad, p_info = priors.penalty(theta, n_emitters)
    return nll + p_nll, grad + p_grad, info + p_info


def clip_parameters(theta: np.ndarray, n_emitters: int) -> np.ndarray:
    """Keep the centres laterally inside :data:`CENTRE_BOUND`, in depth inside
    :func:`depth_bound`, the lateral log-widths within +-0.7 and the axial one within +-0.5."""
    out = theta.copy()
    for k in range(n_emitters):
        iu = n_emitters + 3 * k
        out[iu:iu + 2] = np.clip(out[iu:iu + 2], -CENTRE_BOUND, CENTRE_BOUND)
        bound = depth_bound(float(np.hypot(out[iu], out[iu + 1])))
        out[iu + 2] = np.clip(out[iu + 2], -bound, bound)
    out[:n_emitters] = np.clip(out[:n_emitters], MIN_LOG_AMPLITUDE, 30.0)
    out[-3:-1] = np.clip(out[-3:-1], -0.7, 0.7)
    out[-1] = float(np.clip(out[-1], -0.5, 0.5))
    return out


def minimise(theta0, xyz, counts, background, n_emitters, priors, weights=None,
              iterations: int = 40, free: np.ndarray | None = None):
    """Levenberg-Marquardt on the (weighted) Poisson likelihood with Fisher scoring; returns
    the parameters, the negative log posterior and the Fisher information there. ``free``: a
    mask of the parameters fitted (the others stay at ``theta0``; default all)."""
    return levenberg_marquardt(
        lambda th: evaluate(th, xyz, counts, background, n_emitters, priors, weights),
        lambda th: clip_parameters(th, n_emitters), theta0,
        None if free is None else np.asarray(free, dtype=bool), iterations, tolerance=1e-3)


def levenberg_marquardt(evaluate, clip, theta0, free, iterations: int, *, tolerance: float):
    """Levenberg-Marquardt with Fisher scoring: ``evaluate(theta)`` gives (negative log
    posterior, gradient, information), ``clip(theta)`` the bounds; ``free`` a mask of the
    parameters fitted (None: all); stops when a step gains less than ``tolerance``. Returns
    (parameters, negative log posterior, information)."""
    theta = clip(np.asarray(theta0, dtype=float))
    nll, grad, info = evaluate(theta)
    fit = np.ones(theta.size, dtype=bool) if free is None else np.asarray(free, dtype=bool)
    mu = 1e-2
    for _ in range(iterations):
        damped = info[np.ix_(fit, fit)] + mu * np.diag(np.diag(info)[fit] + 1e-9)
        step = np.zeros(theta.size)
        try:
            step[fit] = np.linalg.solve(damped, -grad[fit])
        except np.linalg.LinAlgError:
            break
        trial = clip(theta + step)
        f, g, i = evaluate(trial)
        if f < nll:
            converged = nll - f < tolerance
            theta, nll, grad, info, mu = trial, f, g, i, max(mu / 5.0, 1e-7)
            if converged:
                break
        else:
            mu *= 5.0
            if mu > 1e6:
                break
    return theta, float(nll), info
