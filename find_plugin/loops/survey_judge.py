"""Judging one survey emitter from its focus run and its trace: pure functions, no hardware.

Positions in µm, rates in counts/s, times in s. The steps, in the order a survey emitter takes
them:

- :func:`unconfirmed_in_box` and :func:`worth_tracing`: whether a focus run's end is traced;
- :func:`focus_point`: the emitter's position and the clock time it refers to;
- :func:`focus_cost`: t_focus, the paper's retrospective one for a centre method (with the
  trace's I_max), a model-based method's own otherwise;
- :func:`judge`: the row's status, reason and I_max from the trace and the cost.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np

from ..core import Calibration
from ..core.survey.axial_profile import AxialProfile
from .focus import retrospective_t_focus
from .outcome import Ending, FocusOutcome, Status
from .shape_verdict import ShapeVerdict
from .survey_trace import TraceStats, no_signal_reason, no_signal_status


@dataclass(frozen=True)
class Judging:
    """What judging an emitter needs to know of the survey.

    ``wants_centre``: the method measures at its centre (the paper's FiND-6: retrospective
    t_focus); ``eps``: the target-zone tolerance; ``n_average``: centre positions averaged;
    ``trace_dwell_s``: one trace period (s).
    """

    calibration: Calibration
    wants_centre: bool
    eps: float
    n_average: int
    trace_dwell_s: float


@dataclass(frozen=True)
class FocusCost:
    """t_focus of a focus run: the iteration first in zone (-1: never), the run's measurements
    up to and including it (-1: not known) and the seconds from the run's start (NaN: not
    known)."""

    t_focus: int
    measurements: int = -1
    seconds: float = math.nan

    def fields(self) -> dict:
        """Return the cost as an emitter result's t_focus fields."""
        return {"t_focus": self.t_focus, "t_focus_measurements": self.measurements,
                "t_focus_s": self.seconds}


@dataclass(frozen=True)
class Judgement:
    """The row an emitter's trace and focus run give: its status, reason, whether a search
    around the start may cure it, its I_max (counts/s) and, when focused, its cost."""

    status: Status
    reason: str
    i_max_cps: float
    searchable: bool = False
    cost: FocusCost | None = None


def unconfirmed_in_box(outcome: FocusOutcome, inside: Callable[[np.ndarray], bool]) -> bool:
    """Whether the final check did not confirm a focus that ended ``inside`` the box (its
    estimate, or without a finite one its last centre): such a focus is traced too, since no
    signal there means the emitter bleached (or was never there)."""
    if outcome.ending is not Ending.NOT_CONFIRMED:
        return False
    estimate = outcome.estimate_um
    return inside(estimate if np.all(np.isfinite(estimate)) else outcome.trajectory_um[-1])


def worth_tracing(outcome: FocusOutcome, unconfirmed: bool) -> bool:
    """Whether the run's end is traced: focused, out of iterations, or ``unconfirmed``."""
    return (outcome.status == Status.FOCUSED or outcome.ending is Ending.MAX_ITERATIONS
            or unconfirmed)


def focus_point(outcome: FocusOutcome, t_run_s: float, wants_centre: bool,
                n_average: int) -> tuple[np.ndarray, float]:
    """Return the emitter's position (µm) and the clock time (s) it refers to.

    A centre method (or a run without a finite estimate): the mean of the last ``n_average``
    centres and of their times; otherwise the final estimate at the last time. ``t_run_s``: the
    clock at the run's start (the run's times count from it).
    """
    estimate = np.asarray(outcome.estimate_um, dtype=float)
    if wants_centre or not np.all(np.isfinite(estimate)):
        final = outcome.trajectory_um[-n_average:].mean(axis=0)
        return final, t_run_s + float(np.mean(outcome.times_s[-n_average:]))
    return estimate, t_run_s + float(outcome.times_s[-1])


def retrospective_cost(outcome: FocusOutcome, t_focus: int,
                       run_measurements: Mapping[int, int]) -> FocusCost:
    """Return iteration ``t_focus`` of ``outcome`` as a cost: the run's measurements up to and
    including it (``run_measurements``: iteration -> dwells, from the run's rows) and the
    seconds from the run's start (its ``times_s``); only t_focus when the rows lack it."""
    if t_focus not in run_measurements:
        return FocusCost(int(t_focus))
    times = np.asarray(outcome.times_s, dtype=float)
    seconds = float(times[t_focus]) if t_focus < times.size else math.nan
    return FocusCost(int(t_focus), int(run_measurements[t_focus]), seconds)


def focus_cost(outcome: FocusOutcome, i_max_cps: float, judging: Judging,
               run_measurements: Mapping[int, int]) -> FocusCost:
    """Return the run's t_focus: a centre method's retrospective one with the emitter's own
    ``i_max_cps`` (the paper's Methods), a model-based method's own (its posterior reached the
    zone) otherwise."""
    if judging.wants_centre:
        t_focus, _ = retrospective_t_focus(outcome.trajectory_um, outcome.centre_rates_cps,
                                           judging.calibration, i_max_cps, judging.eps,
                                           judging.n_average)
        return retrospective_cost(outcome, int(t_focus), run_measurements)
    return FocusCost(int(outcome.t_focus), outcome.t_focus_measurements, outcome.t_focus_s)


def never_in_zone_reason(outcome: FocusOutcome, wants_centre: bool) -> str:
    """Return the reason for a run that never reached the target zone."""
    spent = f"{outcome.iterations} iterations ({outcome.measurements} measurements)"
    if wants_centre:
        return f"intensity never reached 1 - eps in {spent}"
    return f"the estimate never reached the target zone with probability >= 0.95 in {spent}"


def judge(outcome: FocusOutcome, stats: TraceStats, judging: Judging,
          run_measurements: Mapping[int, int], *, unconfirmed: bool,
          shape: ShapeVerdict | None, own_member: int,
          axial: AxialProfile | None = None) -> Judgement:
    """Return the row's judgement of a traced focus run.

    In order: no signal in the trace -> bleached or not found; an unconfirmed focus, or one
    never in the zone -> not focused; a blend (in the ring, or along z: ``axial``) -> pair
    (unresolved); else focused, with the own
    member's fitted amplitude as I_max for a resolved pair (and the shape test's words as the
    reason for an emitter located beside a neighbour). All but the last two may be cured
    by a search around the start.
    """
    cal = judging.calibration
    i_max = stats.i_max_cps
    if not stats.has_signal:
        status = no_signal_status(stats, outcome.centre_rates_cps, cal.background_cps,
                                  judging.trace_dwell_s)
        return Judgement(status, no_signal_reason(stats, cal.background_cps), i_max, True)
    if unconfirmed:
        return Judgement(Status.NOT_FOCUSED, outcome.reason, i_max, True)
    cost = focus_cost(outcome, i_max, judging, run_measurements)
    if cost.t_focus < 0:
        return Judgement(Status.NOT_FOCUSED, never_in_zone_reason(outcome, judging.wants_centre),
                         i_max, True)
    if shape is not None and shape.kind == "blend":
        return Judgement(Status.PAIR_UNRESOLVED, shape.describe(), i_max)
    if axial is not None and axial.blend:
        return Judgement(Status.PAIR_UNRESOLVED, axial.describe(), i_max)
    if shape is not None and shape.kind == "pair":
        i_max = float(shape.amplitudes_cps[own_member])
    if shape is not None and shape.kind == "beside":
        return Judgement(Status.FOCUSED, shape.describe(), i_max, cost=cost)
    return Judgement(Status.FOCUSED, "", i_max, cost=cost)
