"""Surveys: focus on every emitter of a list, one summary row each; resumable.

For each :class:`~.emitters.EmitterTarget` (:mod:`.survey_emitter` does one emitter): travel to
its listed position plus the drift correction, probe it, search around it when it shows no
light or FiND cannot climb from it (:mod:`.lost_start`), focus with fixed FiND parameters (the
paper's survey: one conservative delta/lambda for every emitter, the calibration's I_max being
nominal), take the emitter position (a centre-measuring method: the mean of the last
``n_average`` centre positions; a model-based method: its estimate), move there and record an
intensity trace (paper Methods): I_max = mean rate - background, SNR = mean / std of the raw
trace. Outcomes: focused / not focused / not found (no signal in the trace, nor in the search) /
bleached (signal seen while focusing, none in the trace) / error (with the reason).

Drift following (:mod:`.survey_state`): the offset between each focused and listed position
measures the sample drift; a robust tracker (outliers such as a wrong emitter are gated out)
predicts the correction added to the next emitter's start, and each row records the correction
applied. Optionally a reference emitter is re-focused every ``reference_interval_s``. An
unlisted neighbour a focus's shape test locates is queued after the list (:mod:`.survey_beside`).

A failure of one emitter never stops the survey; a detector overload (a too bright emitter)
ends that emitter ("not focused", reason "detector overload ...") after going back to its start.
A hardware fault is not an emitter's failure: when the stage or counter link fails after its one
recovery attempt (:class:`~.recovery.InstrumentFault`) or the servo is off, the survey halts the
stage and re-raises at once, WITHOUT a row for the emitter in progress, so that a resume after
the fix redoes it (and the emitters after it are not recorded as failures).

Positions in µm, rates in counts/s, times in s.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from ..core import Calibration
from ..core.methods import DEFAULT_METHOD
from ..core.parameters import RunParameters
from ..core.survey.identity import SearchLedger
from ..core.survey.widths import WidthPopulation
from ..instruments.interfaces import Counter, Stage
from . import columns as C
from .emitters import EmitterTarget
from .options import SurveyOptions
from .outcome import Status
from .safety import SafeCounter, SafeStage, halt_quietly
from .survey_beside import beside_target, queued_from
from .survey_csv import done_names_from_csv, read_survey_rows
from .survey_emitter import (
    MIN_TRACE_SIGNIFICANCE,
    EmitterResult,
    EmitterSettings,
    emitter_settings,
    survey_emitter,
)
from .survey_listing import PEAK_STATUSES, SurveyListing
from .survey_naming import StartErrors, member_place, pair_names_both
from .survey_outcome import ReferenceCheck, SurveyOutcome
from .survey_place import Place, claimed_elsewhere, judge_place, record_search
from .survey_reference import HARDWARE_FAULTS, check_reference, feed_follower
from .survey_retry import RETRY_STEP_SIGMAS, new_evidence, retry_start_um, worth_retrying
from .survey_rows import (
    clean_text,
    log_row,
    make_row,
    partner_name,
    partner_row,
    resolved_pair,
)
from .survey_shoulder import (
    LocatedTwo,
    locate_in_shoulder,
    shoulder_result,
    shoulder_stage,
    worth_locating,
)
from .survey_state import DriftFollower

__all__ = ["HARDWARE_FAULTS", "MIN_TRACE_SIGNIFICANCE", "ReferenceCheck",
           "SurveyOutcome", "clean_text", "done_names_from_csv", "read_survey_rows", "survey"]

#: The posterior in-zone probability at which a model-based method's focus of a survey emitter
#: ends: a survey moves on and does not come back, so it asks for more than a single focus.
SURVEY_ZONE_PROBABILITY = 0.995
#: What a survey's method is told beyond the calibration (``resolve_parameters`` knowledge):
#: its emitters are of unknown brightness (the amplitude prior N(1, 1), fitted per emitter)
#: and it must not move on too early.
SURVEY_KNOWLEDGE = {"amplitude_sd": 1.0, "zone_probability": SURVEY_ZONE_PROBABILITY}

log = logging.getLogger(__name__)


@dataclass
class _Start:
    """Where one emitter's focus starts from: the clock time it began (s), the time its
    position was listed (s, None: the survey's reference time), the drift correction added to
    the listed position, the drift since listing and its sd, and the start's expected error
    per axis (µm)."""

    time_s: float
    listed_time_s: float | None
    correction_um: np.ndarray
    drift_um: np.ndarray
    drift_sd_um: np.ndarray
    start_sd_um: np.ndarray


@dataclass
class _Place:
    """The verdict on where a focus ended (None: not judged) and the earlier row's name when
    it is the same peak or an ambiguous neighbour ("" if none)."""

    place: Place | None = None
    same_as: str = ""

    def kind(self) -> str:
        """Return the verdict's kind ("" when not judged)."""
        return self.place.kind if self.place is not None else ""

    def neighbour(self) -> str:
        """Return the neighbour's name when the focus ended at a neighbour ("" otherwise)."""
        return self.place.neighbour if self.kind() == "neighbour" else ""


#: The listed neighbours a shape test keeps its designed probes clear of lie within this many
#: lateral sigmas of the target (its probes reach ~3.3 sigma from the focus; a neighbour's
#: light beyond 3.5 sigma more is below 0.2 %).
NEIGHBOUR_REACH = 7.0

#: the statuses a place verdict turns a focused (or unresolved pair) row into
_PLACE_STATUS = {"neighbour": Status.NEIGHBOUR, "moved off": Status.MOVED_OFF,
                 "ambiguous": Status.PAIR_UNRESOLVED}
#: the outcomes whose final positions are peaks a later row may end on again
class _SurveyRun:
    """One :func:`survey`: its settings, drift follower, listing and outcome, and the steps
    of each emitter (start, focus, place, drift, rows, log). The listing (the targets, their
    names and positions, the names surveyed and the peaks rows ended on) is on disk
    (:class:`~.survey_listing.SurveyListing`): :meth:`close` removes it."""

    def __init__(self, stage: Stage, counter: Counter, calibration: Calibration,
                 targets: Iterable[EmitterTarget] | SurveyListing,
                 method: str | RunParameters, o: SurveyOptions) -> None:
        self.o, self.calibration = o, calibration
        self.parameters = o.resolve(calibration, method, **SURVEY_KNOWLEDGE)
        self.now = o.now()
        self.settings = emitter_settings(o, calibration, self.parameters, self.now)
        self.t0 = self.now()
        # a listing given is the caller's (kept open; its surveyed names count as done)
        self._owns_listing = not isinstance(targets, SurveyListing)
        self.listing = SurveyListing(targets) if self._owns_listing else targets
        self.searches = SearchLedger.for_list(  # the list's density, read once from the listing
            calibration.to_normalised(t.position) for t in self.listing.targets())
        latest = [t for t in (self.listing.latest_listed_time_s(),
                              max(o.listed_times_s.values(), default=None)) if t is not None]
        t_ref = max(latest) if latest else self.t0
        self.follower = DriftFollower(o.drift_tracker, enabled=o.follow_drift,
                                      reference_time_s=t_ref)
        self.population = WidthPopulation() if o.shape_test else None
        self.start_errors = StartErrors()  # the list's precision, as its rows measure it
        self.transit = SafeStage(stage, max_step_um=o.transit_step_um)
        self.counter = SafeCounter(counter, o.max_rate_cps)
        self.result = SurveyOutcome(drift=self.follower, keep_rows=o.keep_rows)

    def close(self) -> None:
        """Remove the listing's database (unless it is the caller's)."""
        if self._owns_listing:
            self.listing.close()

    def _done(self, name: str) -> bool:
        """Return whether ``name`` was recorded before (a resume) or by this survey."""
        return name in self.o.done_names or self.listing.surveyed(name)

    def run(self) -> SurveyOutcome:
        """Survey every target not done yet, until the list ends or the survey is stopped."""
        for target in self.listing.targets():
            if self._done(target.name):
                self.result.skipped += 1
                continue
            if self.o.should_stop() or not self._emitter(target):
                self.result.stopped = True
                break
        log.info("%s", self.result.summary())
        return self.result

    def _emitter(self, target: EmitterTarget) -> bool:
        """Survey one target and record its rows; False when stopped before its row."""
        start = self._start(target)
        res = self._focus(target, start)
        if res is None:  # stopped mid-emitter: not recorded, a resume redoes it
            return False
        place = self._judge(target, res, start)
        if place.kind() == "neighbour" and worth_retrying(place.place, start.start_sd_um,
                                                          self.calibration):
            res, place = self._retry_beside(target, res, place, start)
            if res is None:
                return False
        if place.kind() in ("neighbour", "ambiguous") and self.population is not None:
            res, place = self._in_shoulder(target, res, place, start)
            if res is None:
                return False
        t_end = self.now()
        if res.focused and place.kind() == "own":
            self.start_errors.record((res.final_um - target.position - start.correction_um)
                                     / np.asarray(self.calibration.sigma_um))
        record_search(self.searches, res.search, res.search_measurements, res.final_um,
                      target.position + start.correction_um, self.calibration.sigma_um,
                      self.o.search_radius)
        feed_follower(self.follower, target, res, place.kind(), start.listed_time_s,
                      self.o.reference_interval_s)
        rows = self._rows(target, res, start, place, t_end)
        self._record(target, res, rows, start.correction_um)
        if self.o.queue_beside and res.focused and place.kind() == "own":  # a scan's list
            queued = beside_target(target.name, res.shape, start.listed_time_s,
                                   start.correction_um, self.listing, self.calibration.sigma_um,
                                   self.transit)
            self.listing.extend(queued)
            for t in queued if self.o.on_queued is not None else ():
                self.o.on_queued(t)  # written down before the row that found it
        log_row(target.name, rows[0])
        if self.o.on_row is not None:
            for r in rows:
                self.o.on_row(r)
        return True

    def _start(self, target: EmitterTarget) -> _Start:
        """The start of ``target`` before its drift correction is known (no correction)."""
        t_start = self.now()
        listed = (target.listed_time_s if target.listed_time_s is not None
                  else self.o.listed_times_s.get(target.name))
        return _Start(t_start, listed, np.zeros(3),
                      np.zeros(3), np.full(3, np.nan), self.follower.start_sigma_um(t_start))

    def _correct(self, start: _Start) -> None:
        """Set the drift correction, drift and errors of ``start`` as the follower predicts
        them now."""
        t_corr, t_l, f = self.now(), start.listed_time_s, self.follower
        start.correction_um = f.correction_um(t_corr, t_l)
        start.drift_um = f.drift_since_listing_um(t_corr, t_l)
        start.drift_sd_um = f.drift_since_listing_sd_um(t_corr, t_l)
        start.start_sd_um = f.start_sigma_um(t_corr)

    def _focus(self, target: EmitterTarget, start: _Start) -> EmitterResult | None:
        """Check the reference when due, correct the start and survey the emitter there; None
        when stopped. A hardware fault halts the stage and is raised; any other failure is
        the emitter's (an ERROR result)."""
        try:
            if self.follower.reference_due(start.time_s, self.o.reference_interval_s):
                if not check_reference(self.transit, self.counter, self.calibration,
                                        self.settings, self.follower, self.result,
                                        self.o.should_stop, self.t0):
                    return None
            self._correct(start)
            return survey_emitter(self.transit, self.counter, self.calibration,
                                  target.position + start.correction_um, self.settings,
                                  self.o.should_stop, self.population,
                                  close_pair=target.close_pair,
                                  neighbours_um=self._neighbours_um(target, start))
        except HARDWARE_FAULTS as exc:
            log.error("survey stopped at emitter %s by a hardware fault: %s", target.name, exc)
            halt_quietly(self.transit)
            self.result.stopped, self.result.error = True, str(exc)
            log.info("%s", self.result.summary())
            raise
        except Exception as exc:  # noqa: BLE001 - one emitter's failure never stops the survey
            log.exception("survey: emitter %s failed", target.name)
            halt_quietly(self.transit)
            return EmitterResult(Status.ERROR, self.transit.target_um(),
                                 reason=f"{type(exc).__name__}: {exc}")

    def _neighbours_um(self, target: EmitterTarget, start: _Start) -> np.ndarray:
        """The other listed emitters within :data:`NEIGHBOUR_REACH` lateral sigmas of the
        target (µm, corrected as its start is): the light its shape test keeps clear of."""
        reach = NEIGHBOUR_REACH * float(np.max(self.calibration.sigma_um[:2]))
        near = [q for name, q in self.listing.near(target.position, reach)
                if name != target.name]
        return np.array(near, dtype=float).reshape(-1, 3) + start.correction_um

    def _judge(self, target: EmitterTarget, res: EmitterResult, start: _Start) -> _Place:
        """Judge where a focus (or an unresolved pair) ended: its own emitter, a listed
        neighbour, moved off, or an earlier row's peak; the verdict changes ``res``'s status
        and reason."""
        if res.status not in (Status.FOCUSED, Status.PAIR_UNRESOLVED):
            return _Place()
        searched = self.o.search_radius if res.search_measurements > 0 else None
        place = judge_place(target.name, res.final_um, target.position + start.correction_um,
                            start.correction_um, start.start_sd_um, self.listing,
                            sigma_um=self.calibration.sigma_um, searched_radius=searched,
                            searches=self.searches,
                            explained=self._explained(target, res, start))
        if place.kind == "ambiguous" and self._pair_explains(target, res, place.neighbour,
                                                               start):
            place = Place("own")  # the two listed names are the pair's two members
        elif place.kind == "own":  # unless the rival's listing is the other member's
            member = self._member_place(target, res, start)
            if member is not None and not self._pair_explains(target, res, member.neighbour,
                                                              start):
                place = member
        if place.kind in _PLACE_STATUS:
            res.status, res.reason = _PLACE_STATUS[place.kind], place.reason
            return _Place(place, place.neighbour if place.kind == "ambiguous" else "")
        earlier = self.listing.peaks.same_peak(res.final_um, start.correction_um,
                                       self.calibration.sigma_um)
        if earlier:
            res.status = Status.PAIR_UNRESOLVED
            res.reason = f"same peak as {earlier}'s row: two listed emitters under one peak"
        return _Place(place, earlier)

    def _explained(self, target: EmitterTarget, res: EmitterResult, start: _Start) -> set[str]:
        """The listed names no rival of ``res``'s focus: rows claimed focused on another peak
        (:func:`~.survey_place.claimed_elsewhere`), and a queued target's candidate."""
        names = claimed_elsewhere(self.listing.claims, res.final_um, start.correction_um,
                                  self.calibration.sigma_um)
        return names | ({queued_from(target.name)} if self.o.queue_beside else set())

    def _member_place(self, target: EmitterTarget, res: EmitterResult, start: _Start
                      ) -> Place | None:
        """:func:`~.survey_naming.member_place` for this survey's listing and errors."""
        if not resolved_pair(res):
            return None
        return member_place(target.name, target.position + start.correction_um, res.shape,
                            res.own_member, start.correction_um, start.start_sd_um,
                            self.listing, self.calibration.sigma_um, self.start_errors)

    def _pair_explains(self, target: EmitterTarget, res: EmitterResult, neighbour: str,
                       start: _Start) -> bool:
        """:func:`~.survey_naming.pair_names_both` for this survey's listing and errors, for a
        resolved pair's members or an emitter located in a neighbour's shoulder and that
        neighbour's peak (:mod:`.survey_shoulder`)."""
        if resolved_pair(res):
            members, own = res.shape, res.own_member
        elif res.focused and res.beside_peak_um is not None:
            members, own = LocatedTwo(np.array([res.final_um, res.beside_peak_um])), 0
        else:
            return False
        return pair_names_both(
            target.position + start.correction_um, members, own, neighbour,
            start.correction_um, start.start_sd_um, self.listing, self.calibration.sigma_um,
            self.start_errors)

    def _retry_beside(self, target: EmitterTarget, first: EmitterResult, place: _Place,
                      start: _Start) -> tuple[EmitterResult | None, _Place]:
        """Focus once more when the first focus climbed to a listed neighbour
        (:mod:`.survey_retry`: from the own start moved away from that peak), without a
        lost-start search. The retry is taken when it is focused, judged the own emitter's and
        new evidence (:func:`~.survey_retry.new_evidence`). Its measurements include the first
        focus's; otherwise the first is kept; (None, place) when stopped."""
        begin = target.position + start.correction_um
        retry_from = retry_start_um(begin, first.final_um, self.calibration)
        if retry_from is None:
            return first, place
        quick = EmitterSettings(**{**self.settings.__dict__, "search": False})
        try:
            res = survey_emitter(self.transit, self.counter, self.calibration, retry_from, quick,
                                 self.o.should_stop, self.population,
                                 close_pair=target.close_pair,
                                 neighbours_um=self._neighbours_um(target, start))
        except HARDWARE_FAULTS:
            raise
        except Exception:  # noqa: BLE001 - a failed retry leaves the first verdict
            log.exception("survey: emitter %s: the retry beside the neighbour failed",
                          target.name)
            halt_quietly(self.transit)
            return first, place
        if res is None:
            return None, place
        again = self._judge(target, res, start)
        new = new_evidence(first.final_um, first.shape, res.final_um, res.shape,
                           place.place.decisive_neighbour, self.calibration)
        if res.status is not Status.FOCUSED or again.kind() in _PLACE_STATUS or not new:
            first.measurements += res.measurements
            return first, place
        res.measurements += first.measurements
        res.search_measurements += first.search_measurements
        res.reason = clean_text(f"retried {RETRY_STEP_SIGMAS:g} sigma away from the neighbour "
                                f"{place.neighbour()} the first focus climbed to")
        log.info("survey: %s: the first focus ended at the neighbour %s; the retry beside it "
                 "is the own emitter", target.name, place.neighbour())
        return res, again

    def _in_shoulder(self, target: EmitterTarget, first: EmitterResult, place: _Place,
                     start: _Start) -> tuple[EmitterResult | None, _Place]:
        """Locate the target in the shoulder of the neighbour (or the rival of an ambiguous
        verdict) whose peak its focus ended on (:mod:`.survey_shoulder`); taken when located
        and judged the own emitter's, otherwise the first result is kept (its measurements
        added); (None, place) when stopped."""
        rival = place.place.neighbour if place.place is not None else ""
        begin = target.position + start.correction_um
        if not worth_locating(begin, first.final_um, self.calibration):
            return first, place
        rig = shoulder_stage(self.transit, self.counter, self.calibration, self.settings,
                             begin, self.o.should_stop, self.parameters.eps)
        assert self.population is not None
        found = locate_in_shoulder(rig, begin, first.final_um, self.population, target.name)
        if found is None:
            return None, place
        first.measurements += found.measurements
        if not found.located:
            log.info("survey: %s: not located beside the neighbour %s: %s", target.name,
                     rival, found.reason)
            return first, place
        res = shoulder_result(found, first, rival)
        again = self._judge(target, res, start)
        return (res, again) if res.status is Status.FOCUSED else (first, place)

    def _rows(self, target: EmitterTarget, res: EmitterResult, start: _Start, place: _Place,
              t_end: float) -> list[dict]:
        """The emitter's row, and its resolved pair partner's when it has one (not when the
        partner lies on the peak of an earlier row, which names it already: the Pair column
        then names that row)."""
        pair = resolved_pair(res)
        named = self._partner_peak(res, start.correction_um) if pair else ""
        pair = pair and not named
        partner = named or (partner_name(target.name, self.listing) if pair else place.same_as)
        row = make_row(target, res, time_s=t_end - self.t0, duration_s=t_end - start.time_s,
                   focused_at_s=res.focus_time_s - self.t0, drift_um=start.drift_um,
                   drift_sd_um=start.drift_sd_um, method=self.parameters.method,
                   neighbour=place.neighbour(), pair=partner,
                   offset_um=start.correction_um - start.drift_um)
        return [row] + ([partner_row(row, res, target.name, partner)] if pair else [])

    def _partner_peak(self, res: EmitterResult, correction_um: np.ndarray) -> str:
        """The earlier row whose peak a resolved pair's partner member lies on ("" if none):
        that row is the partner, a second row would claim the same emitter twice."""
        assert res.shape is not None and res.shape.members_um is not None
        other = res.shape.members_um[1 - res.own_member]
        return self.listing.peaks.same_peak(other, correction_um, self.calibration.sigma_um)

    def _record(self, target: EmitterTarget, res: EmitterResult, rows: list[dict],
                correction_um: np.ndarray) -> None:
        """Tally the rows, keep the peaks they ended on and the target as surveyed."""
        for r in rows:
            self.result.add(r)
        for r in rows if res.status in PEAK_STATUSES else ():
            final = [r[C.FINAL_X], r[C.FINAL_Y], r[C.FINAL_Z]]
            self.listing.peaks.add(r[C.NAME], final, correction_um)
            if res.status is Status.FOCUSED:
                self.listing.claims.add(r[C.NAME], final, correction_um)
        self.listing.mark_surveyed(target.name)


def survey(
    stage: Stage,
    counter: Counter,
    calibration: Calibration,
    targets: Iterable[EmitterTarget] | SurveyListing,
    method: str | RunParameters = DEFAULT_METHOD,
    options: SurveyOptions | None = None,
) -> SurveyOutcome:
    """Focus on each target not in ``options.done_names``; call ``options.on_row(row)``
    (SURVEY_COLUMNS) for each.

    Focusing: ``method`` is a registered focusing method (default: the default method) or one
    already resolved (:class:`~find_plugin.core.parameters.RunParameters`); a name is resolved
    once for every emitter with the options' SNR (None: from the counts the calibration
    implies; the paper chose FiND-6's for the low end of the expected range, 10), delta, lambda,
    eps and step cap, the emitters' brightness unknown (the amplitude prior N(1, 1)). The
    options (:class:`~.options.SurveyOptions`, checked when made) hold the budget, the trace,
    the drift following (``listed_times_s``: default all at the survey's start; a reference
    re-focus counts in the Duration of the emitter it precedes), the lost-start search inside
    the bounding box, the stop predicate and the clock (rows' times are s from the survey's
    start).

    Claims checked (``shape_test``, :mod:`.survey_pair`, :mod:`.survey_place`): a focused peak's
    shape is tested for two emitters (a resolved pair gives a second row, ``<name>.b``; a blend
    is "pair (unresolved)"), and a focus that ended nearer another listed position than its own
    start is "neighbour" (the Neighbour column names it), one farther than the drift and the
    listing error explain is "moved off"; neither is ever "focused".

    Memory: ``targets`` (any iterable, e.g. a generator reading a file) is read once, streamed
    into a temporary on-disk database (:class:`~.survey_listing.SurveyListing`, removed when the
    survey returns or raises) that holds the listed names, positions and listing times
    (:attr:`~.emitters.EmitterTarget.listed_time_s`, before ``options.listed_times_s``), the
    names surveyed and the peaks rows ended on; the survey itself keeps nothing per listed
    target in memory. ``targets`` may be such a listing already (e.g.
    :func:`~.emitter_listing.emitter_listing`'s): it is the caller's, left open, and the names
    it marks surveyed (a resume's) are skipped. Per row made the survey keeps the row only with
    ``options.keep_rows`` (the rows go to ``on_row`` either way) and 16 bytes per focused row
    (its t_focus, for the summary's median); the drift follower keeps a bounded window of its
    updates and the shape test a rolling window of single emitters' widths.
    """
    o = SurveyOptions() if options is None else options
    if not isinstance(o, SurveyOptions):
        raise TypeError(f"options must be SurveyOptions, got {type(o).__name__}")
    run = _SurveyRun(stage, counter, calibration, targets, method, o)
    try:
        return run.run()
    finally:
        run.close()
