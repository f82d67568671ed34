"""Recover a lost start on hardware: the core's
:class:`~find_plugin.core.survey.lost_start.ShellSearch` driven through the safety layer.

An emitter whose listed (drift-corrected) start shows no light, or from which FiND could not
climb, may still be a few PSF sigmas away. :func:`search_lost_start` measures the shell search's
lattice points around the start (normalised per axis, so the shells are about 3.7 times longer
along z in µm: the search is z-aware), one dwell each, until a confirmed hit, and hands the best
point over to FiND. Every move goes through a :class:`~.safety.SafeStage` whose bounding box is
the focus run's box around the start (and the stage's travel): a lattice point outside it is not
measured (the search is told it was dark, at no cost), so the search never leaves the box. The
number of dwells is bounded by the search's budget.

Positions in µm, rates in counts/s, times in s.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..core import Calibration
from ..core.survey.lost_start import ShellSearch, count_threshold
from ..instruments.interfaces import Stage
from .options import DEFAULT_SEARCH_RADIUS
from .rig import FocusError
from .safety import SafeCounter, SafeStage

log = logging.getLogger(__name__)

#: Default false-alarm probability of the start probe (one dwell at the start).
PROBE_FALSE_ALARM = 1e-3


@dataclass(frozen=True)
class SearchResult:
    """How a lost-start search ended.

    ``found``: a hit was confirmed; ``position_um``: where FiND should start (µm; None unless
    found); ``offset``: that point's normalised offset from the start; ``measurements``: the
    dwells counted; ``skipped``: lattice points outside the box or travel, not measured;
    ``searched_radius``: the normalised radius the measured shells fully cover.
    """

    found: bool
    position_um: np.ndarray | None
    offset: np.ndarray | None
    measurements: int
    skipped: int
    searched_radius: float

    def describe(self) -> str:
        """Return a short text for the CSV's Search column (no commas)."""
        if self.found and self.offset is not None:
            return (f"found {float(np.linalg.norm(self.offset)):.1f} sigma from the start after "
                    f"{self.measurements} measurements")
        return (f"nothing within {self.searched_radius:.1f} sigma in {self.measurements} "
                f"measurements")


def start_has_signal(counts: int, dwell_s: float, background_cps: float,
                     false_alarm: float = PROBE_FALSE_ALARM) -> bool:
    """Return whether ``counts`` in ``dwell_s`` (s) exceed background (``background_cps``) at
    the exact Poisson false-alarm probability ``false_alarm``."""
    return int(counts) >= count_threshold(float(background_cps) * float(dwell_s),
                                          float(false_alarm))


def search_lost_start(
    stage: Stage,
    counter: SafeCounter,
    calibration: Calibration,
    start_um,
    *,
    max_radius: float = DEFAULT_SEARCH_RADIUS,
    budget: int | None = None,
    false_alarm: float = 1e-3,
    bounding_box_um=2.0,
    max_step_um: float = 0.5,
    dwell_s: float | None = None,
    should_stop: Callable[[], bool] = lambda: False,
    settle_timeout_s: float = 0.5,
) -> SearchResult | None:
    """Search around ``start_um`` (µm) for an emitter's light; None when stopped.

    ``max_radius`` (normalised), ``budget`` (most dwells; None: the search's default) and
    ``false_alarm`` (chance that background alone ends it as found) configure the
    :class:`ShellSearch`. Moves stay inside ``start_um`` +- ``bounding_box_um`` (µm, scalar or
    (3,)) and the travel, in checked steps of at most ``max_step_um`` (µm). Each point is one
    dwell of ``dwell_s`` (default: the calibration's), judged against the calibration's
    background. Hardware-state faults (servo off, a failed link recovery) and a detector
    overload propagate; the stage is then halted by the caller.
    """
    start = np.asarray(start_um, dtype=float).reshape(3)
    dwell = calibration.dwell_s if dwell_s is None else float(dwell_s)
    if not dwell > 0:
        raise ValueError(f"dwell_s must be > 0 s, got {dwell_s!r}")
    safe = SafeStage.around(stage, start, bounding_box_um, max_step_um)
    lower, upper = safe.limits_um()
    if isinstance(stage, SafeStage):  # the travel or box of the stage it wraps, too
        lower = np.maximum(lower, stage.limits_um()[0])
        upper = np.minimum(upper, stage.limits_um()[1])
    search = ShellSearch(max_radius, budget=budget, false_alarm=false_alarm)
    bg = calibration.background_cps
    achieved = counter.achieved_dwell_s(dwell)
    measured = skipped = 0
    while True:
        u = search.ask()
        if u is None:
            break
        if should_stop():
            return None
        point = start + calibration.to_um(u)
        if not (np.all(point >= lower - 1e-9) and np.all(point <= upper + 1e-9)):
            skipped += 1  # outside the box or the travel: never measured, told dark
            search.tell(0, achieved, bg)
            continue
        if not safe.travel_to_um(point, should_stop, settle_timeout_s):
            if should_stop():
                return None
            raise FocusError(f"stage not on target within {settle_timeout_s} s at "
                             f"{np.round(point, 4).tolist()} µm during the search")
        n = counter.counts(dwell)
        measured += 1
        search.tell(n, achieved, bg)
    offset = search.best_offset
    position = None if offset is None else start + calibration.to_um(offset)
    result = SearchResult(bool(search.found), position, offset, measured, skipped,
                          float(search.searched_radius))
    log.info("lost-start search at %s µm: %s", np.round(start, 3).tolist(), result.describe())
    return result
