"""Line-scan profiles of the PSF: peak, width, asymmetry, and whether a Gaussian describes them
within the photon noise.

Pure numpy/scipy, no I/O. Positions and rates are in the caller's units (µm and counts/s for
the auto-calibration); ``dwell_s`` is the dwell of one sample in s, so that the Poisson variance
of a rate r is r / dwell_s. ``noise_factor`` (>= 1) scales that variance for noise beyond the
photon counts (laser noise, flicker; the auto-calibration measures it from its in-focus trace).

- :func:`fit_poisson_gaussian`: the Gaussian of fixed offset fitted with Poisson weights, its
  chi-square and that of "no emitter" (the offset alone).
- :func:`fit_split_gaussian`: a Gaussian with its own width on either side of its peak
  (batched over rows), whose half-maximum distances give the asymmetry.
- :func:`analyse_profile`: both for one measured line, with the thresholds below.

Thresholds (chosen so that a Gaussian PSF at the same counts does not trigger them):

- asymmetry A = (d_right - d_left) / (d_right + d_left), d the distances of the half-maximum
  points from the peak of the split Gaussian (d_left + d_right is its FWHM). Its noise sd is
  measured where it is used: ``replicas`` simulated scans of the fitted Gaussian at the same
  positions, counts and noise are fitted the same way (a parametric bootstrap, fixed seed).
  The profile is asymmetric when |A| > max(:data:`ASYMMETRY_FLOOR`, :data:`ASYMMETRY_Z` sd):
  4 sd is a two-sided false-alarm probability of 6e-5 for a normal statistic (well below 1e-3
  even for the heavier tails of a ratio); the floor 0.05 is where the asymmetry starts to
  matter: it moves the half-maximum midpoint 0.06 sigma from the peak, an eighth of the target
  zone's radius at eps = 0.1 (0.46 sigma).
- misfit: the reduced chi-square of the Gaussian with the Poisson variance (times the noise
  factor). Under a Gaussian PSF it follows chi2(M - 3) / (M - 3) (M samples, 3 fitted
  parameters: amplitude, centre, sigma); the limit is its 1 - :data:`MISFIT_FALSE_ALARM`
  quantile (2.8 for M = 19).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import _validate
from .fitting import batched_levenberg_marquardt, fit_gaussian_line, gaussian_line

#: Smallest |asymmetry| reported as "the Gaussian does not fit" whatever the counts.
ASYMMETRY_FLOOR = 0.05
#: The asymmetry must also exceed this many of its noise standard deviations.
ASYMMETRY_Z = 4.0
#: Probability that a Gaussian profile's chi-square exceeds the misfit limit (per profile).
MISFIT_FALSE_ALARM = 1e-4
#: Replicas of the parametric bootstrap of the asymmetry's noise.
REPLICAS = 200
#: Half width at half maximum of a Gaussian in units of its sigma, sqrt(2 ln 2).
HWHM_SIGMAS = math.sqrt(2.0 * math.log(2.0))


def _variance(model, dwell_s: float, noise_factor: float) -> np.ndarray:
    """Poisson variance of rates (times the noise factor), at least one count per dwell."""
    return noise_factor * np.maximum(np.asarray(model, dtype=float), 1.0 / dwell_s) / dwell_s


@dataclass(frozen=True)
class PoissonFit:
    """A Gaussian line fitted with Poisson weights (caller's units, fixed offset)."""

    amplitude: float
    centre: float
    sigma: float
    offset: float
    chi2: float  # of the Gaussian, Poisson variance times the noise factor
    chi2_flat: float  # of the offset alone ("no emitter"), same variance
    dof: int

    @property
    def detection(self) -> float:
        """Get the chi-square the emitter's Gaussian explains (chi2_flat - chi2)."""
        return self.chi2_flat - self.chi2

    def model(self, x) -> np.ndarray:
        """Return the fitted Gaussian at ``x``."""
        return gaussian_line(x, self.amplitude, self.centre, self.sigma, self.offset)


def fit_poisson_gaussian(x, y, offset: float, dwell_s: float, noise_factor: float = 1.0,
                         reweight: int = 2) -> PoissonFit:
    """Fit offset + A exp(-(x - c)^2 / 2 s^2) to the rates ``y`` at ``x`` with the offset fixed,
    weighted by the Poisson variance of the model (``reweight`` passes after an unweighted
    start)."""
    x = np.asarray(x, dtype=float).ravel()
    y = np.asarray(y, dtype=float).ravel()
    _validate.positive("dwell_s", dwell_s)
    _validate.positive("noise_factor", noise_factor)
    fit = fit_gaussian_line(x, y, offset=offset)
    for _ in range(int(reweight)):
        model = gaussian_line(x, fit.amplitude[0], fit.centre[0], fit.sigma[0], offset)
        fit = fit_gaussian_line(x, y, weights=1.0 / _variance(model, dwell_s, noise_factor),
                                offset=offset)
    a, c, s = float(fit.amplitude[0]), float(fit.centre[0]), float(fit.sigma[0])
    model = gaussian_line(x, a, c, s, offset)
    var = _variance(model, dwell_s, noise_factor)
    chi2 = float(np.sum((y - model) ** 2 / var))
    flat_var = _variance(np.full_like(y, offset), dwell_s, noise_factor)
    chi2_flat = float(np.sum((y - offset) ** 2 / flat_var))
    return PoissonFit(a, c, s, float(offset), chi2, chi2_flat, max(x.size - 3, 1))


def fit_split_gaussian(x, y, offset, weights, start, iterations: int = 40) -> np.ndarray:
    """Fit offset + A exp(-(x - c)^2 / 2 s^2), s = s_left below c and s_right above, to each row
    of ``y`` (N, M) at ``x`` (M,); return (N, 4) rows (A, c, s_left, s_right).

    ``weights`` (M,) or (N, M) inverse variances; ``start`` (4,) or (N, 4) starting values (a
    Gaussian fit's A, c, s, s).
    """
    y = np.atleast_2d(np.asarray(y, dtype=float))
    x = np.asarray(x, dtype=float).ravel()
    sw = np.sqrt(np.broadcast_to(np.asarray(weights, dtype=float), y.shape))
    theta0 = np.broadcast_to(np.asarray(start, dtype=float), (y.shape[0], 4)).copy()
    span = float(x.max() - x.min())

    def residuals(theta):
        a, c, sl, sr = (theta[:, k, None] for k in range(4))
        left = x[None, :] < c
        s = np.where(left, sl, sr)
        z = (x[None, :] - c) / s
        e = np.exp(-0.5 * z * z)
        r = sw * (offset + a * e - y)
        ds = a * e * z * z / s
        jac = np.stack([e, a * e * z / s, np.where(left, ds, 0.0), np.where(left, 0.0, ds)],
                       axis=2)
        return r, sw[..., None] * jac

    lower = np.array([0.0, x.min() - span, span / 50, span / 50])
    upper = np.array([np.inf, x.max() + span, 2 * span, 2 * span])
    theta, _ = batched_levenberg_marquardt(residuals, theta0, iterations, lower=lower,
                                           upper=upper)
    return theta


def _asymmetry(theta: np.ndarray) -> np.ndarray:
    sl, sr = theta[:, 2], theta[:, 3]
    return (sr - sl) / (sr + sl)


@dataclass(frozen=True)
class ProfileAnalysis:
    """What one line scan says about the PSF along its axis (caller's units).

    ``positions``/``rates``: the samples, sorted by position; ``fit``: the Poisson-weighted
    Gaussian (its centre and sigma are the calibration's); ``peak``: the split Gaussian's peak,
    ``half_max_left``/``half_max_right``: the distances of its half-maximum points from the
    peak; ``asymmetry`` (see the module docstring) with its noise sd and limit; ``chi2_red``
    (reduced chi-square of the Gaussian) and its limit; ``relative_residual``: rms of the
    residuals of the Gaussian over its amplitude.
    """

    positions: np.ndarray
    rates: np.ndarray
    dwell_s: float
    noise_factor: float
    fit: PoissonFit
    peak: float
    half_max_left: float
    half_max_right: float
    asymmetry: float
    asymmetry_sd: float
    asymmetry_limit: float
    chi2_red: float
    chi2_limit: float
    relative_residual: float

    @property
    def centre(self) -> float:
        """Get the Gaussian fit's centre."""
        return self.fit.centre

    @property
    def sigma(self) -> float:
        """Get the Gaussian fit's sigma."""
        return self.fit.sigma

    @property
    def asymmetric(self) -> bool:
        """Get whether the asymmetry exceeds what the noise and the floor allow."""
        return bool(abs(self.asymmetry) > self.asymmetry_limit)

    @property
    def misfit(self) -> bool:
        """Get whether the Gaussian's reduced chi-square exceeds the noise's limit."""
        return bool(self.chi2_red > self.chi2_limit)

    @property
    def gaussian_fits(self) -> bool:
        """Get whether the Gaussian describes this profile within the noise."""
        return not (self.asymmetric or self.misfit)

    def describe(self, axis: str, unit: str = "µm") -> str:
        """Return one line: peak, sigma, asymmetry and misfit with their limits."""
        return (f"{axis}: peak {self.peak:.4f} {unit} (Gaussian centre {self.centre:.4f}), "
                f"sigma {self.sigma:.4g} {unit}, asymmetry {self.asymmetry:+.3f} "
                f"(limit {self.asymmetry_limit:.3f}), reduced chi-square {self.chi2_red:.3g} "
                f"(limit {self.chi2_limit:.3g}), residual {self.relative_residual:.3f}")

    def verdict(self, axis: str, kind: str = "") -> str:
        """Return "" when the Gaussian fits, else why not, in one phrase."""
        if self.gaussian_fits:
            return ""
        what = f"{kind} ({axis})" if kind else axis
        why = []
        if self.asymmetric:
            why.append(f"asymmetry {self.asymmetry:+.2f}, limit {self.asymmetry_limit:.2f}")
        if self.misfit:
            why.append(f"reduced chi-square {self.chi2_red:.3g}, limit {self.chi2_limit:.3g}")
        return f"the Gaussian model does not fit this PSF's {what} profile ({'; '.join(why)})"


def misfit_limit(samples: int, false_alarm: float = MISFIT_FALSE_ALARM) -> float:
    """Return the reduced chi-square a Gaussian profile of ``samples`` points exceeds with
    probability ``false_alarm`` (3 fitted parameters)."""
    from scipy import stats
    dof = max(int(samples) - 3, 1)
    return float(stats.chi2.isf(false_alarm, dof) / dof)


def analyse_profile(x, y, offset: float, dwell_s: float, noise_factor: float = 1.0,
                    replicas: int = REPLICAS, seed: int = 0) -> ProfileAnalysis:
    """Return the :class:`ProfileAnalysis` of the rates ``y`` measured at positions ``x`` on a
    background ``offset`` (same units as ``y``), each for ``dwell_s``."""
    x = _validate.finite_array("x", x, (None,))
    y = _validate.finite_array("y", y, (x.size,))
    if x.size < 6:
        raise ValueError(f"a profile needs at least 6 samples, got {x.size}")
    order = np.argsort(x, kind="stable")
    x, y = x[order], y[order]
    fit = fit_poisson_gaussian(x, y, offset, dwell_s, noise_factor)
    model = fit.model(x)
    var = _variance(model, dwell_s, noise_factor)
    weights = 1.0 / var
    start = np.array([fit.amplitude, fit.centre, fit.sigma, fit.sigma])
    theta = fit_split_gaussian(x, y, offset, weights, start)
    rng = np.random.default_rng(seed)
    fake = model[None, :] + np.sqrt(var)[None, :] * rng.standard_normal((int(replicas), x.size))
    spread = _asymmetry(fit_split_gaussian(x, fake, offset, weights, start))
    sd = float(np.std(spread, ddof=1)) if replicas > 1 else 0.0
    residual = float(np.sqrt(np.mean((y - model) ** 2)) / fit.amplitude) if fit.amplitude > 0 \
        else float("inf")
    return ProfileAnalysis(
        positions=x, rates=y, dwell_s=float(dwell_s), noise_factor=float(noise_factor),
        fit=fit, peak=float(theta[0, 1]), half_max_left=float(HWHM_SIGMAS * theta[0, 2]),
        half_max_right=float(HWHM_SIGMAS * theta[0, 3]),
        asymmetry=float(_asymmetry(theta)[0]), asymmetry_sd=sd,
        asymmetry_limit=max(ASYMMETRY_FLOOR, ASYMMETRY_Z * sd),
        chi2_red=fit.chi2 / fit.dof, chi2_limit=misfit_limit(x.size),
        relative_residual=residual)
