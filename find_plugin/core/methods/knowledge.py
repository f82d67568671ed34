"""What a focusing method is told when it is built, and the parameters methods derive from it.

:class:`Knowledge` is the noise model (an SNR, or photon counts on a background) and what is
known about the emitter; :func:`gradient_parameters` (the theory's delta and lambda for the
gradient methods) and :func:`information_radius` (where one sample carries the most position
information, for the model-based ones) are shared by several methods, so they live here and not
in any one method's module. Normalised units (per-axis PSF sigma, intensity / I_max).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import _validate
from ..theory import optimal_parameters

#: An amplitude prior this wide means the emitter's brightness (and its intensity noise) is
#: practically unknown (a survey): the placed ML step then decides "in zone" only after a
#: full cycle of samples and one more, and three fits in a row sure of it, with a posterior
#: widened by the last fit's residuals
#: (``bench hardware``'s survey of flickering emitters: 5 of 60, then 4 of 200 declared
#: focused wrongly after 5-8 samples without them).
UNKNOWN_AMPLITUDE_SD = 0.5


@dataclass(frozen=True)
class Knowledge:
    """What a method is told about the emitter and the noise when it is built.

    Give the noise as ``snr`` (the paper's additive Gaussian model: noise std 1/SNR in units of
    I_max) or as ``photons`` at the peak per measurement plus ``background`` photons per
    measurement (Poisson counts; the equivalent SNR is N / sqrt(N + B)).

    - ``amplitude_known``: the emitter's peak is exactly the calibrated I_max (an informed
      benchmark condition); False: it is fitted with a prior N(1, ``amplitude_sd``^2) (0.2: an
      I_max calibrated to about +-10 %; a survey of emitters of unknown brightness uses 1).
    - ``sigma_spread``: the PSF sigma is known to +-sigma_spread (relative; 0.1 from an
      auto-calibration or a datasheet); the in-zone decisions account for it.
    - ``start_distance``: the normalised distance the start is known to be from the emitter
      (sets the width of the position prior); None: not known, the generic prior "the emitter
      is within 2 sigma of the start" applies. ``start_distance_sd``: when given, the emitter
      is also known to lie on the shell |mu - start| = start_distance +- start_distance_sd (a
      start intensity measured beforehand). Only a caller that has such a prior gives one.
    - ``zone_probability``: the posterior probability of being in the target zone at which a
      model-based method declares "in zone" (0.97: right ~95-97 % of the time under a +-10 %
      calibration; a survey that must not move on too early asks for more).
    - ``eps``: intensity tolerance of the target zone.
    - ``careful``: a model-based method decides "in zone" only after a full cycle of samples,
      with several fits in a row sure of it and its posterior widened by the residuals (a
      refocus that must be right >= 99 % of the time; implied by an amplitude prior as wide as
      a survey's, :data:`UNKNOWN_AMPLITUDE_SD`).

    ``snr``, ``photons`` and ``background`` may be per-run (N,) arrays (a Monte-Carlo batch in
    which every run has its own calibration).
    """

    snr: float | np.ndarray | None = None
    photons: float | np.ndarray | None = None
    background: float | np.ndarray = 0.0
    amplitude_known: bool = False
    amplitude_sd: float = 0.2
    sigma_spread: float = 0.1
    start_distance: float | None = None
    start_distance_sd: float | None = None
    zone_probability: float = 0.97
    eps: float = 0.1
    careful: bool = False

    def __post_init__(self) -> None:
        if (self.snr is None) == (self.photons is None):
            raise ValueError("give exactly one of snr (Gaussian noise) or photons (Poisson)")
        if self.snr is not None:
            _validate.positive("snr", self.snr, allow_inf=True)
        else:
            _validate.positive("photons", self.photons)
        _validate.non_negative("background", self.background)
        _validate.positive("amplitude_sd", self.amplitude_sd)
        if not 0.0 <= self.sigma_spread < 1.0:
            raise ValueError(f"sigma_spread must be in [0, 1), got {self.sigma_spread!r}")
        if self.start_distance is not None:
            _validate.positive("start_distance", self.start_distance)
        if self.start_distance_sd is not None:
            if self.start_distance is None:
                raise ValueError("start_distance_sd needs a start_distance")
            _validate.positive("start_distance_sd", self.start_distance_sd)
        _validate.epsilon(self.eps)
        if not 0.5 <= self.zone_probability < 1.0:
            raise ValueError(f"zone_probability must be in [0.5, 1), got "
                             f"{self.zone_probability!r}")

    @property
    def snr_per_run(self) -> np.ndarray:
        """Get the SNR at the peak per measurement (N / sqrt(N + B) for Poisson counts), per
        run when the knowledge is per run."""
        if self.snr is not None:
            return np.asarray(self.snr, dtype=float)
        n, b = np.asarray(self.photons, dtype=float), np.asarray(self.background, dtype=float)
        return n / np.sqrt(n + b)

    @property
    def equivalent_snr(self) -> float:
        """Get the SNR at the peak per measurement (the lowest one of a per-run batch)."""
        return float(np.min(self.snr_per_run))

    def noise_kw(self) -> dict:
        """Return the noise model as keyword arguments of the likelihood steps."""
        if self.snr is not None:
            return {"snr": self.snr}
        return {"photons": self.photons, "background": self.background}


def gradient_parameters(knowledge: Knowledge, delta=None, learning_rate=None,
                        scale: float = 1.0):
    """Return (delta, lambda) of a gradient method: the theory's optimum (Eq. 1) for the
    knowledge's SNR (times ``scale``, e.g. 1/sqrt(1.5) for a stencil with 1.5x the gradient
    noise) unless given; per run (N,) arrays when the knowledge is per run."""
    if delta is None or learning_rate is None:
        snr = knowledge.snr_per_run * scale
        values, index = np.unique(np.atleast_1d(snr), return_inverse=True)
        opts = [optimal_parameters(float(v), knowledge.eps) for v in values]
        d_opt = np.array([o.delta for o in opts])[index].reshape(snr.shape)
        l_opt = np.array([o.learning_rate for o in opts])[index].reshape(snr.shape)
        delta = d_opt if delta is None else delta
        learning_rate = l_opt if learning_rate is None else learning_rate
    d = _validate.positive("delta", delta)
    lam = _validate.positive("learning_rate", learning_rate)
    return (float(d) if d.ndim == 0 else d), (float(lam) if lam.ndim == 0 else lam)


def information_radius(knowledge: Knowledge) -> np.ndarray:
    """Return the sample radius |u| where one sample carries the most position information:
    1 for additive noise; for Poisson counts with N photons at the peak on B background
    argmax rho^2 g^2 / (g + B / N), g = exp(-rho^2 / 2) (1.41 for B = 0, 1.30 for B = 0.1 N),
    per run when the knowledge is."""
    if knowledge.photons is None:
        return np.asarray(1.0)
    ratio = np.atleast_1d(np.asarray(knowledge.background, float)
                          / np.asarray(knowledge.photons, float))
    rho = np.linspace(0.5, 2.5, 2001)
    g = np.exp(-0.5 * rho**2)
    best = rho[np.argmax(rho**2 * g**2 / (g + ratio[:, None]), axis=1)]
    return best.reshape(np.shape(np.asarray(knowledge.photons)))


def sample_radius(knowledge: Knowledge, delta=None):
    """Return a model-based method's sample radius: ``delta`` when given, else
    :func:`information_radius` (a float, or per-run (N,) array)."""
    radius = information_radius(knowledge) if delta is None else np.asarray(delta, float)
    return float(radius) if radius.ndim == 0 else radius
