"""FiND-6 with a lock-in phase: a constant learning rate while approaching, then harmonic
annealing near focus (:func:`~find_plugin.core.rules.lock_in_step`)."""

from __future__ import annotations

import math

from ..rules import lock_in_step
from ..stencils import SixPointStencil
from .knowledge import Knowledge, gradient_parameters
from .registry import Method, register_method


@register_method("lock-in", "FiND-6 with a lock-in phase (harmonic learning-rate annealing)",
                 label="FiND-6 lock-in", needs_snr=True)
def lock_in(knowledge: Knowledge, delta=None, learning_rate=None) -> Method:
    """FiND-6 with a lock-in phase: constant lambda, then harmonic annealing near focus."""
    d, lam = gradient_parameters(knowledge, delta, learning_rate)
    snr = knowledge.equivalent_snr
    tau = math.exp(d**2 / 2) / lam
    t_lock = 4 if snr >= 5 else int(math.ceil(12 / snr))
    return Method("FiND-6 lock-in", SixPointStencil(), lock_in_step(lam, t_lock, tau), d, lam)
