"""Measurement noise models for Monte-Carlo runs, in normalised intensity units.

- :class:`GaussianNoise`: the paper's model, s = g + n with n ~ N(0, nbar^2), nbar = 1/SNR,
  drawn fresh for every sample.
- :class:`PoissonNoise`: photon counting, k ~ Poisson(N g + B) with N photons at the peak per
  sample and B background photons per sample; s = (k - B) / N.
"""

from __future__ import annotations

import numpy as np

from ..core import _validate


class GaussianNoise:
    """Additive Gaussian noise of standard deviation 1/SNR; ``snr`` scalar or per run (N,)."""

    def __init__(self, snr) -> None:
        self.snr = _validate.positive("snr", snr, allow_inf=True)
        self._nbar = 1.0 / self.snr

    def measure(self, g: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Return noisy samples of the noiseless intensities ``g`` (N, K)."""
        nbar = self._nbar if self._nbar.ndim == 0 else self._nbar[:, None]
        return g + nbar * rng.standard_normal(g.shape)

    def __repr__(self) -> str:
        return f"GaussianNoise(snr={self.snr!r})"


class PoissonNoise:
    """Shot noise: ``photons`` at the peak per sample, ``background`` photons per sample."""

    def __init__(self, photons, background=0.0) -> None:
        self.photons = _validate.positive("photons", photons)
        self.background = _validate.non_negative("background", background)

    @property
    def snr(self) -> np.ndarray:
        """Get the SNR at focus, N / sqrt(N + B)."""
        return self.photons / np.sqrt(self.photons + self.background)

    def measure(self, g: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Return background-subtracted, peak-normalised Poisson samples of ``g`` (N, K)."""
        n = self.photons if self.photons.ndim == 0 else self.photons[:, None]
        b = self.background if self.background.ndim == 0 else self.background[:, None]
        return (rng.poisson(n * g + b) - b) / n

    def __repr__(self) -> str:
        return f"PoissonNoise(photons={self.photons!r}, background={self.background!r})"
