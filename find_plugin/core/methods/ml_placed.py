"""The placed maximum-likelihood step, the default method: the PSF fitted to every sample so
far, each next sample placed where it carries the most information
(:class:`~find_plugin.core.likelihood.PlacedMaximumLikelihoodStep`)."""

from __future__ import annotations

import math

from ..likelihood import PlacedMaximumLikelihoodStep, RulePlacedStencil
from .knowledge import UNKNOWN_AMPLITUDE_SD, Knowledge, sample_radius
from .registry import Method, register_method

#: Equivalent SNR below which the placed ML step plans six samples per iteration (an opposite
#: pair per axis around one estimate) instead of one: the granularity no longer matters there,
#: and six per fit keep the O(samples^2) fitting cost of budgets of hundreds of measurements down.
SINGLE_POINT_SNR = 2.5
#: Posterior probability of the focus being in the zone above which the placed ML step keeps it
#: (and, in the hardware loops, declares "in zone").
KEEP_PROBABILITY = 0.97
#: The generic position prior when the start distance is not known: the emitter is within
#: 2 sigma of the start with 95 % probability (mu ~ N(start, (2 / chi_3(0.95))^2) per axis).
GENERIC_PRIOR_SIGMA = 2.0 / 2.7954840
#: Weight (pseudo-samples) of the prior of the measured noise dispersion (phi = 1).
NOISE_PRIOR_DOF = 16.0


@register_method("ml-placed", "maximum-likelihood PSF fit, each sample placed at the "
                 "estimate +- 1 sigma where it carries the most information",
                 label="FiND-ML placed", model_based=True)
def ml_placed(knowledge: Knowledge, delta=None, learning_rate=None, points: int | None = None
              ) -> Method:
    """The placed maximum-likelihood step (the default, chosen by ``bench compare`` and
    ``bench hardware`` under a user's knowledge).

    After every iteration it fits the Gaussian PSF (known width) and the emitter's amplitude
    to all samples so far by maximum likelihood under the noise model (Poisson counts on the
    measured background, or additive noise; the noise level itself measured from the
    residuals), samples next at estimate +- delta e_j (delta: where a sample carries the most
    position information, :func:`~.knowledge.information_radius`), and moves the focus to the
    estimate unless the focus is already in the zone with posterior probability >= 97 % (which
    also declares it focused). ``points`` samples per iteration (default: 1 at equivalent SNR
    >= :data:`SINGLE_POINT_SNR`, else 6).
    """
    if points is None:
        points = 1 if knowledge.equivalent_snr >= SINGLE_POINT_SNR else 6
    # brightness unknown (a survey), or asked to be careful: no early, overconfident decision
    unknown = knowledge.careful or knowledge.amplitude_sd >= UNKNOWN_AMPLITUDE_SD
    shell = ({} if knowledge.start_distance_sd is None else
             dict(start_distance=knowledge.start_distance,
                  start_distance_sd=knowledge.start_distance_sd))
    prior = (GENERIC_PRIOR_SIGMA if knowledge.start_distance is None else
             max(knowledge.start_distance, 0.5) / math.sqrt(3.0))
    rule = PlacedMaximumLikelihoodStep(
        **knowledge.noise_kw(), fit_amplitude=not knowledge.amplitude_known,
        amplitude_prior_sd=knowledge.amplitude_sd, prior_sigma=prior, points=points,
        cycle="axes" if points % 2 else "pairs", keep_probability=KEEP_PROBABILITY,
        decide_probability=knowledge.zone_probability, sigma_spread=knowledge.sigma_spread,
        noise_prior_dof=NOISE_PRIOR_DOF, eps=knowledge.eps,
        careful=unknown, **shell)
    return Method(f"FiND-ML placed, {points} pt/it", RulePlacedStencil(rule), rule,
                  sample_radius(knowledge, delta))
