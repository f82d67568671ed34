"""The FiND algorithm: pure numpy/scipy, no I/O, no hardware.

- :class:`Focuser`: batched ask/tell focusing loop (normalised units).
- :mod:`.stencils` and :mod:`.rules`: the paper's sampling and update rule and their variants;
  :mod:`.likelihood`: the model-based (maximum-likelihood) steps.
- :mod:`.methods`: the registry of focusing methods by name (:func:`make_method`).
- :mod:`.parameters`: the one resolver of delta, lambda and the step cap from a Calibration.
- :class:`Calibration`: the single conversion between µm / counts/s and normalised units.
- :class:`TargetZone`: r_eps = sqrt(2 eps), t_focus and the success criterion.
- :mod:`.theory`: the force model (Eq. 1) and optimal parameters; :mod:`.cramer_rao`: the
  information bound; :mod:`.fitting`: the batched least-squares fitter.
"""

from .calibration import PAPER_SIGMA_UM, Calibration
from .focuser import Focuser
from .methods import DEFAULT_METHOD, Knowledge, Method, make_method, method_names
from .parameters import RunParameters, resolve_parameters
from .psf import gaussian_psf
from .rules import GradientStep, UpdateRule
from .stencils import SixPointStencil, Stencil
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
    "DEFAULT_METHOD",
    "PAPER_SIGMA_UM",
    "Calibration",
    "Focuser",
    "GradientStep",
    "Knowledge",
    "Method",
    "OptimalParameters",
    "RunParameters",
    "SixPointStencil",
    "Stencil",
    "TargetZone",
    "UpdateRule",
    "closed_form_learning_rate",
    "eq_s6_learning_rate",
    "force_map",
    "gaussian_psf",
    "make_method",
    "method_names",
    "optimal_parameters",
    "predicted_t_focus",
    "resolve_parameters",
    "resultant_force",
]
