"""Tracking: the blink-aware Kalman filter of :mod:`~find_plugin.core.kalman`, one sample per
measurement around its prediction."""

from __future__ import annotations

from ..kalman import KalmanTracker
from ..likelihood import RulePlacedStencil
from .knowledge import Knowledge, sample_radius
from .registry import Method, register_method


@register_method("kalman", "tracking: a blink-aware Kalman filter of position and drift "
                 "velocity (on/off model of the counts), one sample per measurement around the "
                 "prediction", label="Kalman tracker", model_based=True, tracks=True)
def kalman(knowledge: Knowledge, delta=None, learning_rate=None) -> Method:
    """Tracking: a blink-aware Kalman filter of position, drift velocity and per-axis amplitude
    (an on/off hidden Markov model over the counts weighs every sample; two dynamic models for
    a steady drift and a creep jump), one sample per measurement at the prediction +- delta
    e_j, the focus re-centred on the prediction every measurement
    (:mod:`~find_plugin.core.kalman`)."""
    rule = KalmanTracker(**knowledge.noise_kw())
    return Method("Kalman tracker", RulePlacedStencil(rule), rule,
                  sample_radius(knowledge, delta))
