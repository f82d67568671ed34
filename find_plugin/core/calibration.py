"""The one place that converts between physical and normalised units.

Physical units (every public boundary): positions in µm, rates in counts/s, times in s.
Normalised units (the core): positions divided by the per-axis PSF sigma, intensities as
(rate - background) / I_max, so the PSF is exp(-|u|^2/2) with peak 1.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import _validate

#: The paper's measured PSF (Fig. 3a): sigma_x, sigma_y, sigma_z in µm.
PAPER_SIGMA_UM = (0.12, 0.10, 0.37)


@dataclass(frozen=True)
class Calibration:
    """PSF width per axis (µm), peak rate and background (counts/s) and dwell per sample (s).

    ``peak_rate_cps`` is the emitter's signal at focus above background (I_max).
    """

    sigma_um: tuple[float, float, float] = PAPER_SIGMA_UM
    peak_rate_cps: float = 200e3
    background_cps: float = 0.0
    dwell_s: float = 1e-3
    _sigma: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        sigma = _validate.positive("sigma_um", self.sigma_um)
        if sigma.shape != (3,):
            raise ValueError(f"sigma_um must have 3 values (x, y, z), got {self.sigma_um!r}")
        _validate.positive("peak_rate_cps", self.peak_rate_cps)
        _validate.non_negative("background_cps", self.background_cps)
        _validate.positive("dwell_s", self.dwell_s)
        object.__setattr__(self, "sigma_um", tuple(float(s) for s in sigma))
        object.__setattr__(self, "_sigma", sigma)

    # -- positions -----------------------------------------------------------------------
    @property
    def sigma(self) -> np.ndarray:
        """Get the (3,) PSF sigma in µm."""
        return self._sigma.copy()

    def to_normalised(self, position_um) -> np.ndarray:
        """Convert positions or displacements (..., 3) in µm to normalised units."""
        return np.asarray(position_um, dtype=float) / self._sigma

    def to_um(self, normalised) -> np.ndarray:
        """Convert normalised positions or displacements (..., 3) to µm."""
        return np.asarray(normalised, dtype=float) * self._sigma

    # -- intensities ---------------------------------------------------------------------
    def normalise_rate(self, rate_cps) -> np.ndarray:
        """Convert count rates (counts/s) to normalised intensities (rate - background) / I_max."""
        return (np.asarray(rate_cps, dtype=float) - self.background_cps) / self.peak_rate_cps

    def rate_cps(self, intensity) -> np.ndarray:
        """Convert normalised intensities to count rates in counts/s."""
        return np.asarray(intensity, dtype=float) * self.peak_rate_cps + self.background_cps

    @property
    def photons_at_peak(self) -> float:
        """Get the signal counts at focus in one dwell, I_max * dwell."""
        return self.peak_rate_cps * self.dwell_s

    @property
    def shot_noise_snr(self) -> float:
        """Get the shot-noise-limited SNR at focus, N / sqrt(N + B) for one dwell."""
        n = self.photons_at_peak
        return float(n / np.sqrt(n + self.background_cps * self.dwell_s))

    # -- FiND parameters -----------------------------------------------------------------
    def experimental_learning_rate(self, learning_rate: float, axis: int = 1) -> float:
        """Return the paper's lambda_exp = lambda * sigma^2 / I_max (µm^2 s / counts).

        ``axis`` picks the sigma used for normalisation (the paper used sigma_y, axis 1).
        """
        _validate.positive("learning_rate", learning_rate)
        return float(learning_rate * self._sigma[axis] ** 2 / self.peak_rate_cps)

    def learning_rate_from_experimental(self, learning_rate_exp: float, axis: int = 1) -> float:
        """Invert :meth:`experimental_learning_rate`."""
        _validate.positive("learning_rate_exp", learning_rate_exp)
        return float(learning_rate_exp * self.peak_rate_cps / self._sigma[axis] ** 2)

    def isotropic_parameters(self, delta: float, learning_rate: float, reference_axis: int = 1
                             ) -> tuple[np.ndarray, np.ndarray]:
        """Per-axis normalised (delta, learning_rate) for ONE physical step on all axes.

        The paper used a single physical step size delta * sigma_ref and one experimental
        learning rate for x, y and z (sigma_ref = sigma_y). In per-axis normalised units that is
        delta_j = delta sigma_ref / sigma_j and lambda_j = lambda (sigma_ref / sigma_j)^2.
        """
        _validate.positive("delta", delta)
        _validate.positive("learning_rate", learning_rate)
        ratio = self._sigma[reference_axis] / self._sigma
        return delta * ratio, learning_rate * ratio**2

    def delta_um(self, delta) -> np.ndarray:
        """Convert normalised step sizes (scalar or (3,)) to µm per axis."""
        return np.broadcast_to(np.asarray(delta, dtype=float), (3,)) * self._sigma
