"""FiND-6 with (delta, lambda) optimal for Poisson counts
(:func:`~find_plugin.core.theory.shot_noise_parameters`); needs the noise as photon numbers."""

from __future__ import annotations

from ..rules import GradientStep
from ..stencils import SixPointStencil
from ..theory import shot_noise_parameters
from .knowledge import Knowledge
from .registry import Method, register_method


@register_method("shot-noise", "FiND-6 with (delta, lambda) optimal for Poisson counts",
                 label="FiND-6 shot-noise params", needs_photons=True)
def shot_noise(knowledge: Knowledge, delta=None, learning_rate=None) -> Method:
    """FiND-6 with (delta, lambda) optimal for Poisson noise (needs a photon number)."""
    if knowledge.photons is None:
        raise ValueError("method 'shot-noise' needs the noise as photons (Poisson counts)")
    if delta is None or learning_rate is None:
        opt = shot_noise_parameters(knowledge.photons, knowledge.background, knowledge.eps)
        delta = opt.delta if delta is None else delta
        learning_rate = opt.learning_rate if learning_rate is None else learning_rate
    return Method("FiND-6 shot-noise params", SixPointStencil(), GradientStep(learning_rate),
                  float(delta), float(learning_rate))
