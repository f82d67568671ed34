"""One emitter of a survey: travel, probe, search a lost start, focus, record a trace, judge.

Steps (positions in µm, rates in counts/s, times in s):

1. travel to the start (the listed position plus the drift correction) in checked steps;
2. probe: one dwell at the start; no light above background (exact Poisson test at
   :data:`~.lost_start.PROBE_FALSE_ALARM`) starts a lost-start search before FiND runs;
3. focus with the survey's fixed parameters (:func:`~.focus.focus`);
4. the emitter position: for a method that measures at its centre (the paper's FiND-6), the
   mean of the last ``n_average`` centre positions (the paper's Methods); for a model-based
   method, its final estimate. Move there (the focus time) and record an intensity trace: I_max
   = mean rate - background, SNR = mean / std of the raw trace (:mod:`.survey_trace`);
5. judge (:mod:`.survey_judge`): no signal in the trace -> bleached or not found; a centre
   method's t_focus is the paper's retrospective one (with the measured I_max), a model-based
   method's is the run's own (its posterior reached the zone); either iteration is given as the
   focus run's measurements up to and including it and the seconds from the run's start (what
   a user compares across methods: an iteration is seven measurements of FiND-6 and one of
   ``ml-placed``);
6. when the emitter was not focused and no search ran yet (FiND could not climb from the start),
   search around the start once and, on a hit, focus again from there.

A hardware-state fault (servo off, a failed link recovery) propagates; a stop returns None.
"""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..core import Calibration
from ..core.parameters import RunParameters
from ..core.survey.axial_profile import AxialProfile
from ..core.survey.widths import WidthPopulation
from . import columns as C
from .focus import focus
from .lost_start import SearchResult, search_lost_start, start_has_signal
from .options import FocusOptions, SurveyOptions
from .outcome import Ending, FocusOutcome, Status
from .safety import (
    DetectorOverload,
    MotionRefused,
    SafeCounter,
    SafeStage,
    ServoOff,
    travel_quietly,
)
from .shape_verdict import ShapeVerdict
from .survey_axial import centre_depth, measure_axial
from .survey_judge import Judging, focus_point, judge, unconfirmed_in_box, worth_tracing
from .survey_naming import own_member
from .survey_pair import measure_shape
from .survey_trace import MIN_TRACE_SIGNIFICANCE, own_intensity, trace_stats

__all__ = ["MIN_TRACE_SIGNIFICANCE", "EmitterResult", "EmitterSettings", "emitter_settings",
           "survey_emitter"]

_SURVEY_FOCUS = threading.local()  # .active: this thread runs a survey emitter's focus

class _SurveyFocusSummary(logging.Filter):
    """A survey emitter's focus run logs its summary at DEBUG, not INFO: that summary's
    intensity is normalised to the calibration's nominal I_max, and the survey's own line for
    the emitter gives it normalised to the emitter's own I_max (the trace's) instead."""

    def filter(self, record: logging.LogRecord) -> bool:
        if (getattr(_SURVEY_FOCUS, "active", False) and record.levelno == logging.INFO
                and record.msg == "focus: %s" and isinstance(record.args, tuple)
                and " of the calibration's I_max" in str(record.args[:1])):
            record.levelno, record.levelname = logging.DEBUG, logging.getLevelName(logging.DEBUG)
        return True


logging.getLogger(focus.__module__).addFilter(_SurveyFocusSummary())


@dataclass(frozen=True)
class EmitterSettings:
    """How each emitter of a survey is done (see :func:`~.survey.survey` for the meaning)."""

    parameters: RunParameters
    wants_centre: bool
    max_iterations: int
    bounding_box_um: float
    max_rate_cps: float
    trace_periods: int
    trace_dwell_s: float
    n_average: int
    stop_when_focused: bool
    search: bool
    search_radius: float
    search_budget: int | None
    settle_timeout_s: float
    now: Callable[[], float]


@dataclass
class EmitterResult:
    """What one emitter gave: the row's values (the survey adds name, start, times, drift)."""

    status: Status
    final_um: np.ndarray
    t_focus: int = -1  # the iteration of the (last) focus run first in zone (-1: never)
    #: t_focus as the focus run's measurements up to and including that iteration (-1: never)
    t_focus_measurements: int = -1
    #: t_focus as the seconds from the focus run's start to the end of that iteration
    t_focus_s: float = math.nan
    i_max: float = math.nan
    snr: float = math.nan
    reason: str = ""
    measurements: int = 0  # probe and focus dwells
    search_measurements: int = 0
    search: str = "-"
    #: clock time (s) the final position refers to: the mean time of the averaged centre
    #: positions, or a model-based method's last measurement
    focus_time_s: float = math.nan
    fallback: str = ""
    #: seconds the focus runs took (NaN: none ran)
    focus_s: float = math.nan
    #: the intensity at focus as a fraction of the emitter's own I_max (the trace's): the focus
    #: run's final rate above background over ``i_max`` (NaN when either is unknown)
    intensity_own: float = math.nan
    #: an emitter-level failure that a search around the start may cure (not an overload, a
    #: refused move or a stage that did not settle)
    searchable: bool = False
    #: the shape test's verdict (None: not tested); for a resolved pair the row is for
    #: ``own_member`` (0 or 1) of ``shape.members_um``
    shape: ShapeVerdict | None = None
    own_member: int = 0
    #: the axial test's profile of a peak the shape test found one emitter's (None: not tested)
    axial: AxialProfile | None = None
    #: located in the shoulder of a neighbour (:mod:`.survey_shoulder`): that neighbour's peak
    #: (µm), the second emitter of the fit that located this one (None: not so located)
    beside_peak_um: np.ndarray | None = None

    @property
    def focused(self) -> bool:
        """Get whether the emitter was focused."""
        return self.status == Status.FOCUSED


class _Stopped(Exception):
    """should_stop() became true mid-emitter."""


def survey_emitter(transit: SafeStage, counter: SafeCounter, calibration: Calibration,
                   start_um, settings: EmitterSettings, should_stop: Callable[[], bool],
                   population: WidthPopulation | None = None, *, close_pair: bool = False,
                   neighbours_um: np.ndarray | None = None) -> EmitterResult | None:
    """Do one emitter from ``start_um`` (µm, the corrected start); None when stopped before
    its result was complete (a resume redoes it).

    ``population``: the survey's lateral PSF widths learnt so far; with it, a focused peak's
    shape is tested (one emitter, a resolved pair or a blend, :mod:`.survey_pair`) and a single
    emitter's widths are added to it. ``close_pair``: the coarse map flagged the candidate;
    ``neighbours_um`` (k, 3): the other listed emitters near the start (µm, corrected as the
    start is), whose light the shape test's designed probes keep clear of.
    """
    emitter = _Emitter(transit, counter, calibration, np.asarray(start_um, dtype=float),
                       settings, should_stop)
    emitter.population, emitter.close_pair = population, bool(close_pair)
    emitter.neighbours_um = neighbours_um
    try:
        return emitter.run()
    except _Stopped:
        return None
    except DetectorOverload as exc:  # in the probe or the search: stop counting, back off
        travel_quietly(transit, emitter.start, settings.settle_timeout_s)
        return emitter._result(Status.NOT_FOCUSED, transit.target_um(), str(exc))


class _Emitter:
    def __init__(self, transit: SafeStage, counter: SafeCounter, calibration: Calibration,
                 start: np.ndarray, settings: EmitterSettings, should_stop) -> None:
        self.transit, self.counter, self.cal = transit, counter, calibration
        self.start, self.s, self.should_stop = start, settings, should_stop
        self.measurements = 0
        self.searched: SearchResult | None = None
        self.search_text = "-"
        self.run_measurements: dict[int, int] = {}  # iteration -> the focus run's dwells
        self.focus_s = math.nan  # seconds the focus runs took
        self.population: WidthPopulation | None = None
        self.close_pair = False
        self.neighbours_um: np.ndarray | None = None  # other listed emitters near (µm)

    def _result(self, status: Status, final_um, reason: str = "", **kw) -> EmitterResult:
        sm = self.searched.measurements if self.searched is not None else 0
        return EmitterResult(status, np.asarray(final_um, dtype=float).copy(), reason=reason,
                             measurements=self.measurements, search_measurements=sm,
                             search=self.search_text, focus_s=self.focus_s, **kw)

    def _travel(self, goal) -> bool:
        if self.transit.travel_to_um(goal, self.should_stop, self.s.settle_timeout_s):
            return True
        if self.should_stop():
            raise _Stopped
        return False

    def run(self) -> EmitterResult:
        try:
            self.transit.check_target_only(self.start)
        except MotionRefused as exc:
            return self._result(Status.ERROR, self.transit.target_um(),
                                f"start outside the travel: {exc}")
        if not self._travel(self.start):
            return self._result(Status.ERROR, self.transit.target_um(),
                                "stage did not reach the emitter's start")
        focus_from = self.start
        if self.s.search:
            if not self._probe():
                found = self._search("no signal at the start")
                if found is None:
                    return self._result(Status.NOT_FOUND, self.transit.target_um(),
                                        "no signal at the start nor in the search around it")
                focus_from = found
        result = self._attempt(focus_from)
        if result.searchable and self.s.search and self.searched is None:
            travel_quietly(self.transit, self.start, self.s.settle_timeout_s)
            found = self._search(f"{result.status} from the start")
            if found is not None:
                result = self._attempt(found)
        return result

    def _probe(self) -> bool:
        if self.should_stop():
            raise _Stopped
        dwell = self.cal.dwell_s
        n = self.counter.counts(dwell)
        self.measurements += 1
        return start_has_signal(n, self.counter.achieved_dwell_s(dwell), self.cal.background_cps)

    def _search(self, why: str) -> np.ndarray | None:
        """Search around the start; return where to focus from (µm) or None."""
        res = search_lost_start(
            self.transit, self.counter, self.cal, self.start, max_radius=self.s.search_radius,
            budget=self.s.search_budget, bounding_box_um=self.s.bounding_box_um,
            max_step_um=self.s.parameters.move_cap_um, should_stop=self.should_stop,
            settle_timeout_s=self.s.settle_timeout_s)
        if res is None:
            raise _Stopped
        self.searched = res
        self.search_text = f"{why}: {res.describe()}"
        if not res.found or res.position_um is None:
            return None
        if not self._travel(res.position_um):
            return None
        return res.position_um

    def _focus(self) -> FocusOutcome:
        s = self.s
        self.run_measurements = {}
        _SURVEY_FOCUS.active = True
        try:
            outcome = focus(self.transit, self.counter, self.cal, s.parameters, FocusOptions(
                max_iterations=s.max_iterations, bounding_box_um=s.bounding_box_um,
                max_rate_cps=s.max_rate_cps, stop_when_focused=s.stop_when_focused,
                lost_threshold=None, should_stop=self.should_stop,
                settle_timeout_s=s.settle_timeout_s, clock=_Clock(s.now), on_row=self._count))
        finally:
            _SURVEY_FOCUS.active = False
        if outcome.fault is not None:
            raise outcome.fault
        if outcome.ending is Ending.STOPPED:
            raise _Stopped
        self.measurements += int(outcome.measurements)
        self.focus_s = float(outcome.elapsed_s) + (
            self.focus_s if math.isfinite(self.focus_s) else 0.0)
        return outcome

    def _count(self, row: dict) -> None:
        """Record the focus run's measurements after iteration ``row[Iteration]``."""
        self.run_measurements[int(row[C.ITERATION])] = int(row[C.MEASUREMENTS])

    def _attempt(self, focus_from: np.ndarray) -> EmitterResult:
        """Focus from ``focus_from`` (the stage is there), move to the position, trace, judge."""
        t_run = self.s.now()
        outcome = self._focus()
        unconfirmed = unconfirmed_in_box(outcome, self._in_box)
        if not worth_tracing(outcome, unconfirmed):
            return self._result(Status.NOT_FOCUSED, outcome.final_um, outcome.reason,
                                fallback=outcome.fallback)
        final, focus_time = focus_point(outcome, t_run, self.s.wants_centre, self.s.n_average)
        visit = _Visit()
        try:
            trace = self._visit(outcome, final, visit)
        except ServoOff:
            raise
        except (MotionRefused, DetectorOverload) as exc:
            return self._refused(exc, outcome, visit)
        if self.should_stop():
            raise _Stopped
        return self._judged(outcome, trace, visit, focus_time=focus_time, unconfirmed=unconfirmed)

    def _visit(self, outcome: FocusOutcome, final: np.ndarray, visit: _Visit) -> np.ndarray:
        """Go to ``final`` (µm), test a focused peak's shape, go to a resolved pair's own member
        and return the trace (counts/s per period); ``visit`` records the shape test as it goes
        (what a refused move or an overload reports)."""
        self._go(final)
        visit.shape = self._shape(outcome, final) if outcome.status == Status.FOCUSED else None
        if visit.shape is not None and visit.shape.kind == "pair":
            visit.own_member = self._own_member(visit.shape)
            self._go(visit.shape.members_um[visit.own_member])
        elif visit.shape is not None and visit.shape.kind == "beside":  # the neighbour's tail
            self._go(visit.shape.members_um[visit.shape.near_member])  # fitted: its position
            self._centre_depth()
        trace = self._trace(outcome)
        if visit.shape is not None and visit.shape.kind in ("single", "beside"):
            visit.axial = self._axial(trace)
        return trace

    def _centre_depth(self) -> None:
        """Move the stage to the depth the two axial probes centre around where it stands
        (:func:`~.survey_axial.centre_depth`): a "beside" verdict's depth is the ring fit's,
        from a Gaussian axial model, which an aberrated PSF breaks (under air-0.95-cover+40um
        it put seed 34's E024 0.54 axial sigmas deep, outside the zone), and the focus's own
        depth is pulled by a neighbour at another depth (discovery seed 3141's E120, 0.46
        deep). Stopped raises."""
        centred = centre_depth(self.transit, self.counter, self.cal, self.transit.target_um(),
                               inside=self._in_box, settle_timeout_s=self.s.settle_timeout_s,
                               should_stop=self.should_stop)
        if centred is None:
            raise _Stopped
        _, _, spent = centred
        self.measurements += spent

    def _axial(self, trace: np.ndarray) -> AxialProfile | None:
        """Test the one emitter's peak along z where the trace was recorded (None: a probe
        outside the box); stopped raises."""
        measured = measure_axial(self.transit, self.counter, self.cal, self.transit.target_um(),
                                 trace if self.s.trace_periods > 0 else np.zeros(0),
                                 self.s.trace_dwell_s, inside=self._in_box,
                                 settle_timeout_s=self.s.settle_timeout_s,
                                 should_stop=self.should_stop)
        if measured is None:
            raise _Stopped
        profile, spent = measured
        self.measurements += spent
        return profile

    def _go(self, goal_um) -> None:
        """Travel to ``goal_um`` (µm); a stop raises."""
        self.transit.travel_to_um(goal_um, self.should_stop, self.s.settle_timeout_s)
        if self.should_stop():
            raise _Stopped

    def _own_member(self, shape: ShapeVerdict) -> int:
        """Return which member of a resolved pair is this emitter: the one its start is matched
        to when each member is matched to a listed position, its start or another listed
        emitter (:func:`own_member`)."""
        return own_member(shape.members_um, self.start, self.neighbours_um, self.cal.sigma_um)

    def _trace(self, outcome: FocusOutcome) -> np.ndarray:
        """Return the intensity trace (counts/s per period): ``trace_periods`` periods counted
        here, or without them the run's last ``n_average`` finite centre rates."""
        s = self.s
        if s.trace_periods > 0:
            return self.counter.trace_cps(s.trace_periods, s.trace_dwell_s)
        rates = outcome.centre_rates_cps
        return rates[np.isfinite(rates)][-s.n_average:]

    def _refused(self, exc: MotionRefused | DetectorOverload, outcome: FocusOutcome,
                 visit: _Visit) -> EmitterResult:
        """Return the result of a move refused or an overload on the way to the trace; after an
        overload, back off to the start (stop counting there)."""
        if isinstance(exc, DetectorOverload):
            travel_quietly(self.transit, self.start, self.s.settle_timeout_s)
        return self._result(Status.NOT_FOCUSED, self.transit.target_um(), str(exc),
                            fallback=outcome.fallback, **visit.fields())

    def _judged(self, outcome: FocusOutcome, trace: np.ndarray, visit: _Visit, *,
                focus_time: float, unconfirmed: bool) -> EmitterResult:
        """Return the result the trace (counts/s) and the focus run give, here."""
        here = self.transit.target_um()
        stats = trace_stats(trace, self.cal.background_cps)
        verdict = judge(outcome, stats, self._judging(), self.run_measurements,
                        unconfirmed=unconfirmed, shape=visit.shape, own_member=visit.own_member,
                        axial=visit.axial)
        cost = verdict.cost.fields() if verdict.cost is not None else {}
        return self._result(
            verdict.status, here, verdict.reason, i_max=verdict.i_max_cps, snr=stats.snr,
            searchable=verdict.searchable, fallback=outcome.fallback, focus_time_s=focus_time,
            intensity_own=own_intensity(outcome.final_intensity, self.cal.peak_rate_cps,
                                        stats.i_max_cps),
            **visit.fields(), **cost)

    def _judging(self) -> Judging:
        """Return what judging this emitter needs of the survey's settings."""
        s = self.s
        return Judging(self.cal, s.wants_centre, s.parameters.eps, s.n_average, s.trace_dwell_s)

    def _in_box(self, point_um) -> bool:
        """Whether ``point_um`` lies in the emitter's bounding box (around its start)."""
        p = np.asarray(point_um, dtype=float)
        return bool(np.all(np.isfinite(p))
                    and np.all(np.abs(p - self.start) <= self.s.bounding_box_um))

    def _shape(self, outcome: FocusOutcome, final: np.ndarray) -> ShapeVerdict | None:
        """Test the focused peak's shape (None without a width population); stopped raises."""
        if self.population is None:
            return None
        sd = np.asarray(outcome.estimate_sd_um, dtype=float)
        z_sd = float(sd[2] / self.cal.sigma_um[2]) if np.isfinite(sd[2]) else 0.25
        verdict = measure_shape(self.transit, self.counter, self.cal, final, self.population,
                                flagged=self.close_pair, eps=self.s.parameters.eps, z_sd=z_sd,
                                settle_timeout_s=self.s.settle_timeout_s,
                                should_stop=self.should_stop, inside=self._in_box,
                                neighbours_um=self.neighbours_um)
        if verdict is None:
            raise _Stopped
        self.measurements += verdict.measurements
        return verdict


@dataclass
class _Visit:
    """What the shape test found on the way to the trace (filled in as it goes)."""

    shape: ShapeVerdict | None = None
    own_member: int = 0  # of a resolved pair's ``shape.members_um``
    axial: AxialProfile | None = None

    def fields(self) -> dict:
        """Return the visit as an emitter result's shape fields."""
        return {"shape": self.shape, "own_member": self.own_member, "axial": self.axial}


class _Clock:
    """A ``now()`` object over a time function (what :func:`~.focus.focus` takes)."""

    def __init__(self, now: Callable[[], float]) -> None:
        self.now = now


def emitter_settings(o: SurveyOptions, calibration: Calibration, parameters: RunParameters,
                      now) -> EmitterSettings:
    """The settings of every emitter's focus (a trace dwell of None: the calibration's)."""
    wants_centre = parameters.info.wants_centre
    return EmitterSettings(
        parameters=parameters, wants_centre=wants_centre, max_iterations=o.max_iterations,
        bounding_box_um=o.bounding_box_um, max_rate_cps=o.max_rate_cps,
        trace_periods=o.trace_periods,
        trace_dwell_s=calibration.dwell_s if o.trace_dwell_s is None else o.trace_dwell_s,
        n_average=o.n_average,
        stop_when_focused=(not wants_centre) if o.stop_when_focused is None
        else o.stop_when_focused,
        search=o.search, search_radius=o.search_radius, search_budget=o.search_budget,
        settle_timeout_s=o.settle_timeout_s, now=now)
