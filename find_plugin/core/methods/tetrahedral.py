"""FiND-4: the gradient step on four tetrahedral points (its gradient noise is 1.5x the
six-point one's, so (delta, lambda) are the theory's for the SNR / sqrt(1.5))."""

from __future__ import annotations

import math

from ..rules import GradientStep
from ..stencils import TetrahedralStencil
from .knowledge import Knowledge, gradient_parameters
from .registry import Method, register_method


@register_method("tetrahedral", "FiND-4: the gradient step on four tetrahedral points",
                 label="FiND-4 tetrahedral", needs_snr=True)
def tetrahedral(knowledge: Knowledge, delta=None, learning_rate=None) -> Method:
    """FiND-4: the tetrahedral stencil (its gradient noise is 1.5x the six-point one's)."""
    d, lam = gradient_parameters(knowledge, delta, learning_rate, scale=1 / math.sqrt(1.5))
    return Method("FiND-4 tetrahedral", TetrahedralStencil(), GradientStep(lam), d, lam)
