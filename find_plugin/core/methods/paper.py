"""FiND-6 as in the paper: six points r +- delta e_j, D = lambda/(2 delta) sum (s+ - s-) e_j,
with (delta, lambda) the theory's optimum for the SNR (Eq. 1)."""

from __future__ import annotations

from ..rules import GradientStep
from ..stencils import SixPointStencil
from .knowledge import Knowledge, gradient_parameters
from .registry import Method, register_method


@register_method("paper", "FiND-6 as in the paper: six points r +- delta e_j, "
                 "D = lambda/(2 delta) sum (s+ - s-) e_j, (delta, lambda) from Eq. 1",
                 label="FiND-6 (paper)", needs_snr=True)
def paper(knowledge: Knowledge, delta=None, learning_rate=None) -> Method:
    """FiND-6 as in the paper: six-point stencil, optimal (delta, lambda) from Eq. 1."""
    d, lam = gradient_parameters(knowledge, delta, learning_rate)
    return Method("FiND-6 (paper)", SixPointStencil(), GradientStep(lam), d, lam)
