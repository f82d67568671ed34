"""The target zone and the paper's success criterion.

The target zone is the sphere of normalised radius r_eps = sqrt(2 eps) around the emitter: inside
it the collected intensity exceeds 1 - eps (to first order). t_focus is the first iteration whose
position lies in the zone; a run succeeds when, after first entering, the intensity it collects
stays above 1 - eps on average.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import _validate
from ._special import ncx2_3_cdf
from .psf import gaussian_psf

_GL_NODES, _GL_WEIGHTS = np.polynomial.legendre.leggauss(5)
#: Fixed standard normal draws (n, 3) for :meth:`TargetZone.probability_inside_exact`: the
#: result is deterministic, to about +-0.002 near P = 0.98.
_ZONE_DRAWS = np.random.default_rng(20261220).standard_normal((8192, 3))


@dataclass(frozen=True)
class TargetZone:
    """Target zone for an intensity tolerance ``eps`` (0 < eps < 1; the paper uses 0.1)."""

    eps: float = 0.1

    def __post_init__(self) -> None:
        _validate.epsilon(self.eps)

    @property
    def radius(self) -> float:
        """Get the zone radius r_eps = sqrt(2 eps) in normalised units."""
        return float(np.sqrt(2.0 * self.eps))

    def contains(self, u: np.ndarray) -> np.ndarray:
        """Return True where the normalised offset ``u`` (..., 3) from the emitter is inside."""
        u = np.asarray(u, dtype=float)
        return np.einsum("...i,...i->...", u, u) <= self.radius**2

    def t_focus(self, offsets: np.ndarray) -> np.ndarray:
        """Return, per run, the first iteration inside the zone (-1 if never).

        ``offsets`` has shape (T+1, N, 3): the normalised position minus the emitter position at
        iterations 0..T (iteration 0 is the start).
        """
        inside = self.contains(offsets)
        first = np.argmax(inside, axis=0)
        return np.where(inside.any(axis=0), first, -1)

    def success(self, offsets: np.ndarray, intensity: np.ndarray | None = None) -> np.ndarray:
        """Return, per run, whether it entered the zone and then collected on average > 1 - eps.

        ``intensity`` (T+1, N) is the intensity collected at each iteration's position; by
        default the noiseless g at ``offsets``.
        """
        if intensity is None:
            intensity = gaussian_psf(offsets)
        t0 = self.t_focus(offsets)
        steps = np.arange(intensity.shape[0])[:, None]
        after = steps >= np.where(t0 < 0, intensity.shape[0], t0)[None, :]
        count = after.sum(axis=0)
        total = np.where(after, intensity, 0.0).sum(axis=0)
        mean = np.divide(total, count, out=np.zeros_like(total), where=count > 0)
        return (t0 >= 0) & (mean >= 1.0 - self.eps)

    def probability_inside(self, offset: np.ndarray, covariance: np.ndarray,
                           sigma_spread: float = 0.0) -> np.ndarray:
        """Return, per run, the posterior probability that a point lies in the zone.

        ``offset`` (N, 3): estimated emitter position minus the point (normalised);
        ``covariance`` (N, 3, 3): the estimate's posterior covariance. The error is taken as
        isotropic with variance trace / 3, so |point - emitter|^2 / var is non-central
        chi-square with 3 degrees of freedom and non-centrality |offset|^2 / var.
        ``sigma_spread`` s: the PSF width the normalisation used is itself uncertain, the true
        one being f times it with f uniform in [1 - s, 1 + s] (a calibration known to +-s);
        the zone radius in the calibrated units is then r_eps f and the probability is
        averaged over f (5-point Gauss-Legendre).
        """
        var = np.maximum(np.einsum("nii->n", covariance) / 3.0, 1e-300)  # (isotropic)
        nc = np.einsum("ni,ni->n", offset, offset) / var
        if sigma_spread <= 0:
            return ncx2_3_cdf(self.radius**2 / var, nc)
        f = 1.0 + float(sigma_spread) * _GL_NODES
        p = ncx2_3_cdf((self.radius * f[:, None]) ** 2 / var[None, :], nc[None, :])
        return 0.5 * np.einsum("k,kn->n", _GL_WEIGHTS, p)

    def probability_inside_exact(self, covariance: np.ndarray) -> np.ndarray:
        """Return, per estimate, P(the point estimated lies in the zone around it) for the
        error's full covariance ``covariance`` (N, 3, 3) (normalised), not its isotropic
        approximation: an error long on one axis leaves the zone more often than trace / 3 on
        every axis says (sds 0.2, 0.13, 0.05: 0.95, where the approximation gives 0.986). By
        fixed normal draws; a non-finite covariance gives 0."""
        cov = np.asarray(covariance, dtype=float).reshape(-1, 3, 3)
        out = np.zeros(cov.shape[0])
        for k, c in enumerate(cov):
            if not np.all(np.isfinite(c)):
                continue
            vals, vecs = np.linalg.eigh(0.5 * (c + c.T))
            x = (_ZONE_DRAWS * np.sqrt(np.maximum(vals, 0.0))) @ vecs.T
            out[k] = float(np.mean(np.einsum("ni,ni->n", x, x) <= self.radius**2))
        return out
