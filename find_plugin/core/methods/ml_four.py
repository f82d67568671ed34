"""The maximum-likelihood step on the tetrahedral stencil around the focus."""

from __future__ import annotations

from ..stencils import TetrahedralStencil
from .knowledge import Knowledge
from .ml_six import stencil_ml_method
from .registry import Method, register_method


@register_method("ml-4", "maximum-likelihood PSF fit of all samples, tetrahedral stencil",
                 label="FiND-ML-4", model_based=True)
def ml_four(knowledge: Knowledge, delta=None, learning_rate=None) -> Method:
    """The ML step on the tetrahedral stencil around the focus."""
    return stencil_ml_method("FiND-ML-4", TetrahedralStencil(), knowledge, delta)
