"""The final check of a focus on hardware: :func:`confirm_focus` drives a core
:class:`~find_plugin.core.verification.FocusCheck` (N = 1) through a run's
:class:`~.rig.FindLoop`: it measures the centre and six probes at +-1 sigma per round and says
"confirmed" only when those measurements show the stage at the emitter's peak.

Positions in µm, rates in counts/s. The probes are measured where the safety layer allows: a
probe outside the bounding box is measured at its edge, and such a round is not used (its
balance would be judged at the wrong distance), so a focus at the box's edge is not confirmed.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..core.methods import UNKNOWN_AMPLITUDE_SD
from ..core.verification import CONFIRMED, PENDING, FocusCheck

#: Probability that the confirmed position is in the target zone, required to confirm
#: (``bench hardware`` / ``bench psf``: false "focused" <= 1 %).
CONFIRM_PROBABILITY = 0.98
#: Standard deviation (normalised, x, y, z) added to a model's posterior before it is combined
#: with the probes: the Gaussian model's own bias on a real PSF, which is rotationally
#: symmetric about the optical axis but not symmetric along it (index mismatch, spherical
#: aberration), so that its bias is mostly axial.
MISSPECIFICATION_SD = (0.1, 0.1, 0.25)
#: The probes' distance from the centre (normalised: calibrated sigmas): FiND's own delta*
#: (the balance's information per probe, ~ h exp(-h^2 / 2), is largest there on a
#: background; 0.75 brings the balance point of an asymmetric PSF nearer its maximum but,
#: with a smaller linear range, costs FiND-6 twice the rounds at SNR 5 in ``bench psf``).
PROBE_RADIUS = 1.0
#: A polish shorter than this (normalised) is not measured again (intensity change < 1 %).
SMALL_POLISH = 0.15
#: Rounds (of 7 measurements) the check may take at most (a focus gives it what is left of
#: its budget, up to this).
MAX_ROUNDS = 30


@dataclass
class Confirmation:
    """What the final check found: ``confirmed``, where (``position_um``, the probes'
    balance point), the intensity there (normalised: the check's centre measurements and, when
    confirmed, one more at the polished position, averaged), P(in zone), the rounds and
    measurements it took, and, when not confirmed, why (``reason``; ``contradiction``: the
    counts contradict the calibration)."""

    confirmed: bool
    position_um: np.ndarray
    intensity: float
    p_in_zone: float
    rounds: int
    measurements: int
    reason: str = ""
    contradiction: bool = False
    dark: bool = False  # the emitter was dark through the check's last rounds


def confirm_focus(loop, candidate_um, *, prior_covariance=None, amplitude: float = 1.0,
                  flicker: float = 0.0, flicker_samples: float = 0.0,
                  max_rounds: int = MAX_ROUNDS, probability: float | None = None,
                  on_round: Callable[[FocusCheck, np.ndarray, np.ndarray], object] | None
                  = None) -> Confirmation:
    """Check the candidate focus ``candidate_um`` with ``loop``'s stage and counter.

    ``prior_covariance``: (3, 3) the method's posterior covariance of the candidate
    (normalised), widened here by :data:`MISSPECIFICATION_SD`; None for a model-free method.
    ``probability``: to confirm (default :data:`CONFIRM_PROBABILITY`).
    ``amplitude``: the emitter's expected peak (normalised). ``flicker``: the emitter's
    relative brightness noise per measurement beyond the noise model, as a model-based method
    measured it in ``flicker_samples`` samples (none for one that assumes its noise model).
    ``on_round(check, positions_um, rates_cps)`` is called after every round. Raises what
    ``loop.measure_at`` raises (stop, motion refused, ...).
    """
    rig = loop.rig
    cal = rig.calibration
    probability = CONFIRM_PROBABILITY if probability is None else float(probability)
    allowance = MISSPECIFICATION_SD
    knowledge = loop.params.knowledge
    start = rig.start_um
    prior = None
    if prior_covariance is not None:
        prior = (np.asarray(prior_covariance, float)
                 + np.diag(np.asarray(allowance, float) ** 2))[None]
    check = FocusCheck(cal.to_normalised(np.asarray(candidate_um, float) - start)[None],
                       PROBE_RADIUS, **knowledge.noise_kw(), eps=knowledge.eps,
                       sigma_spread=knowledge.sigma_spread, probability=probability,
                       prior_covariance=prior, amplitude=float(amplitude),
                       flicker=max(0.0, float(flicker)),
                       flicker_samples=max(0.0, float(flicker_samples)),
                       max_rounds=int(max_rounds),
                       peak_sd=(None if knowledge.amplitude_sd >= UNKNOWN_AMPLITUDE_SD
                                else knowledge.amplitude_sd))
    lower, upper = rig.safe.limits_um()
    first = loop.measurements
    while check.verdict[0] == PENDING:
        wanted = start + cal.to_um(check.ask()[0])
        where = np.clip(wanted, lower, upper)
        rates = np.array([loop.measure_at(p) for p in where])
        values = cal.normalise_rate(rates)
        if np.any(where != wanted):  # a probe at the box edge: the round is not used
            values = np.where(np.all(where == wanted, axis=1), values, np.nan)
        check.tell(values[None])
        if on_round is not None:
            on_round(check, where, rates)
    position = start + cal.to_um(check.position[0])
    intensity = float(check.centre[0])
    confirmed = check.verdict[0] == CONFIRMED
    position = np.clip(position, lower, upper)
    if confirmed and np.linalg.norm(check.offset[0]) > SMALL_POLISH:
        # measured once more where a longer polish put it: the intensity is that and the
        # pooled centre's (a short polish changes the intensity by < 1 %: not measured again)
        last = float(cal.normalise_rate(loop.measure_at(position)))
        k = float(check.pooled_rounds[0])
        intensity = (k * intensity + last) / (k + 1.0)
    return Confirmation(confirmed=bool(confirmed), position_um=position,
                        intensity=intensity, p_in_zone=float(check.p_in_zone[0]),
                        rounds=int(check.rounds[0]), measurements=loop.measurements - first,
                        reason=check.reason[0],
                        contradiction=bool(check.contradicted[0]),
                        dark=bool(check.verdict[0] != CONFIRMED and check.pooled_rounds[0] == 0))
