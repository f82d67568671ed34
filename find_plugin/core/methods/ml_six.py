"""The maximum-likelihood step on the six-point stencil around the focus: the Gaussian PSF
fitted to every sample so far (:class:`~find_plugin.core.likelihood.MaximumLikelihoodStep`)."""

from __future__ import annotations

import math

from ..likelihood import MaximumLikelihoodStep
from ..stencils import SixPointStencil, Stencil
from .knowledge import Knowledge
from .registry import Method, register_method


def stencil_ml_method(label: str, stencil: Stencil, knowledge: Knowledge, delta) -> Method:
    """Return the ML step sampling ``stencil`` around the focus (radius ``delta``, default 1)."""
    rule = MaximumLikelihoodStep(**knowledge.noise_kw(), prior_sigma=1 / math.sqrt(3))
    return Method(label, stencil, rule, 1.0 if delta is None else float(delta))


@register_method("ml-6", "maximum-likelihood PSF fit of all samples, six-point stencil",
                 label="FiND-ML-6", model_based=True)
def ml_six(knowledge: Knowledge, delta=None, learning_rate=None) -> Method:
    """The ML step on the six-point stencil around the focus."""
    return stencil_ml_method("FiND-ML-6", SixPointStencil(), knowledge, delta)
