"""One probe of a survey's shape tests (the lateral ring, the axial test): travel to a point and
count one dwell, scaled to the dwell asked for.

Positions in µm, times in s; counts per dwell asked for.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from .safety import SafeCounter, SafeStage


def count_at(transit: SafeStage, counter: SafeCounter, goal_um: np.ndarray, dwell_s: float, *,
             should_stop: Callable[[], bool], settle_timeout_s: float) -> float | None:
    """Travel to ``goal_um`` (µm) and count one dwell of ``dwell_s`` (s): the counts scaled to
    that dwell by the dwell the counter achieved (NaN when it achieved none), or None when the
    move was stopped."""
    if not transit.travel_to_um(goal_um, should_stop, settle_timeout_s):
        return None
    n = counter.counts(dwell_s)
    achieved = counter.achieved_dwell_s(dwell_s)
    return float(n) * dwell_s / achieved if achieved > 0 else math.nan
