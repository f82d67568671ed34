"""The FiND algorithm: pure numpy/scipy, no I/O, no hardware.

- :class:`Focuser`: batched ask/tell focusing loop (normalised units).
- :class:`SixPointStencil` and :class:`GradientStep`: the paper's sampling and update rule.
- :class:`Calibration`: the single conversion between µm / counts/s and normalised units.
- :class:`TargetZone`: r_eps = sqrt(2 eps), t_focus and the success criterion.
- :mod:`find_plugin.core.theory`: the force model (Eq. 1) and optimal parameters.
"""

from .calibration import PAPER_SIGMA_UM, Calibration
from .focuser import Focuser
from .psf import gaussian_psf, radius_for_intensity
from .rules import GradientStep, UpdateRule
from .stencil import SixPointStencil, Stencil
from .theory import (
    OptimalParameters,
    closed_form_learning_rate,
    eq_s6_learning_rate,
    force_map,
    optimal_parameters,
    predicted_t_focus,
    resultant_force,
)
from .zone import TargetZone

__all__ = [
    "PAPER_SIGMA_UM",
    "Calibration",
    "Focuser",
    "GradientStep",
    "OptimalParameters",
    "SixPointStencil",
    "Stencil",
    "TargetZone",
    "UpdateRule",
    "closed_form_learning_rate",
    "eq_s6_learning_rate",
    "force_map",
    "gaussian_psf",
    "optimal_parameters",
    "predicted_t_focus",
    "radius_for_intensity",
    "resultant_force",
]
