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
applied. Optionally a reference emitter is re-focused every ``reference_interval_s``.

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
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..core import Calibration
from ..core.methods import DEFAULT_METHOD
from ..core.parameters import RunParameters
from ..core.survey.pair_fit import WidthPopulation
from ..instruments.interfaces import Counter, Stage
from . import columns as C
from .emitters import EmitterTarget
from .options import SurveyOptions
from .outcome import (
    Status,
    count_measurements,
    describe_t_focus,
    format_figure,
    format_rate,
    format_seconds,
)
from .recovery import InstrumentFault
from .safety import SafeCounter, SafeStage, ServoOff, halt_quietly
from .survey_emitter import MIN_TRACE_SIGNIFICANCE, EmitterResult, EmitterSettings, survey_emitter
from .survey_place import ListedPositions, PeakRegistry, judge_place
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

#: Exceptions that stop a survey (hardware state), as opposed to an emitter's failure.
HARDWARE_FAULTS = (InstrumentFault, ServoOff)


log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ReferenceCheck:
    """One re-focus of the reference emitter: when (s from the survey start; the time its final
    position refers to), where it was focused (µm), its outcome and what the drift tracker made
    of it."""

    time_s: float
    name: str
    final_um: np.ndarray
    outcome: str
    update: str


@dataclass
class SurveyOutcome:
    """Summary of a :func:`survey` run."""

    rows: list[dict] = field(default_factory=list)
    skipped: int = 0
    stopped: bool = False
    error: str = ""  # the hardware fault that ended the survey ("" if none)
    reference_checks: list[ReferenceCheck] = field(default_factory=list)
    drift: DriftFollower | None = field(default=None, repr=False)

    @property
    def counts(self) -> dict[str, int]:
        """Get the number of emitters per outcome."""
        out: dict[str, int] = {}
        for row in self.rows:
            out[row[C.OUTCOME]] = out.get(row[C.OUTCOME], 0) + 1
        return out

    def summary(self) -> str:
        """Return a one-line human summary."""
        parts = ", ".join(f"{n} {k}" for k, n in sorted(self.counts.items()))
        extra = f", {self.skipped} already done" if self.skipped else ""
        searched = sum(1 for r in self.rows if r.get(C.SEARCH_MEASUREMENTS, 0) > 0)
        if searched:
            extra += f", {searched} needed a search"
        stop = " (stopped)" if self.stopped else ""
        if self.error:
            stop = f" (stopped by a hardware fault: {self.error})"
        focused = [r for r in self.rows if r[C.OUTCOME] == Status.FOCUSED
                   and r.get(C.T_FOCUS_MEASUREMENTS, -1) >= 0]
        if focused:
            extra += "; median t_focus " + describe_t_focus(
                np.median([r[C.T_FOCUS_MEASUREMENTS] for r in focused]),
                np.median([r.get(C.T_FOCUS_S, math.nan) for r in focused]))
        return f"survey of {len(self.rows)} emitters{stop}: {parts or 'none'}{extra}"


def describe_signal(row: Mapping) -> str:
    """Return a survey row's signal for people, each figure rounded to its precision and the
    intensity normalised to the emitter's own I_max (the trace's), not the nominal one:
    "; I_max 242 kcps, SNR 27.9, intensity at focus 0.98 of its own I_max" ("" without an
    I_max)."""
    i_max = row.get(C.I_MAX, math.nan)
    if format_figure(i_max) == "-":
        return ""
    text = f"; I_max {format_rate(i_max)}, SNR {format_figure(row.get(C.SNR))}"
    own = format_figure(row.get(C.INTENSITY_OWN), 2)
    return text + (f", intensity at focus {own} of its own I_max" if own != "-" else "")


def clean_text(text: str, limit: int = 200) -> str:
    """Return ``text`` safe for a PyMeasure CSV cell (no commas or newlines, bounded length)."""
    return " ".join(str(text).replace(",", ";").split())[:limit]


def _row(target: EmitterTarget, res: EmitterResult, *, time_s: float, duration_s: float,
         focused_at_s: float, drift_um, drift_sd_um, method: str, neighbour: str = "",
         pair: str = "", offset_um=(0.0, 0.0, 0.0)) -> dict:
    start, final = target.position, np.asarray(res.final_um, dtype=float)
    drift = np.asarray(drift_um, dtype=float)
    drift_sd = np.asarray(drift_sd_um, dtype=float)
    focused = res.status == Status.FOCUSED
    shape = res.shape
    paired = shape is not None and shape.kind in ("pair", "blend")
    return {C.NAME: target.name,
            C.START_X: float(start[0]), C.START_Y: float(start[1]), C.START_Z: float(start[2]),
            C.FINAL_X: float(final[0]), C.FINAL_Y: float(final[1]), C.FINAL_Z: float(final[2]),
            C.T_FOCUS_MEASUREMENTS: int(res.t_focus_measurements) if focused else -1,
            C.T_FOCUS_S: float(res.t_focus_s) if focused else math.nan,
            C.OUTCOME: str(res.status), C.I_MAX: float(res.i_max),
            C.SNR: float(res.snr), C.INTENSITY_OWN: float(res.intensity_own),
            C.REASON: clean_text(res.reason) or "-",
            C.TIME: float(time_s), C.DURATION: float(duration_s),
            C.FOCUS_DURATION: float(res.focus_s), C.FOCUSED_AT: float(focused_at_s),
            C.DRIFT_X: float(drift[0]), C.DRIFT_Y: float(drift[1]), C.DRIFT_Z: float(drift[2]),
            C.DRIFT_SD_X: float(drift_sd[0]), C.DRIFT_SD_Y: float(drift_sd[1]),
            C.DRIFT_SD_Z: float(drift_sd[2]),
            **{c: float(v) for c, v in zip(C.LIST_OFFSET_COLUMNS, offset_um, strict=True)},
            C.PAIR_EVIDENCE: float(shape.fit.ratio) if shape is not None and shape.fit
            is not None else math.nan,
            C.PAIR: clean_text(pair) or "-",
            C.PAIR_SEPARATION: float(shape.fit.separation) if paired and shape.fit is not None
            else math.nan,
            C.NEIGHBOUR: clean_text(neighbour) or "-",
            C.SEARCH_MEASUREMENTS: int(res.search_measurements),
            C.SEARCH: clean_text(res.search) or "-", C.MEASUREMENTS: int(res.measurements),
            C.METHOD: clean_text(method) or "-", C.FALLBACK: clean_text(res.fallback) or "-"}


def survey(
    stage: Stage,
    counter: Counter,
    calibration: Calibration,
    targets: Iterable[EmitterTarget],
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
    """
    o = SurveyOptions() if options is None else options
    if not isinstance(o, SurveyOptions):
        raise TypeError(f"options must be SurveyOptions, got {type(o).__name__}")
    parameters = o.resolve(calibration, method, **SURVEY_KNOWLEDGE)
    trace_dwell = calibration.dwell_s if o.trace_dwell_s is None else o.trace_dwell_s
    times, should_stop, on_emitter = o.listed_times_s, o.should_stop, o.on_row
    reference_interval_s, search_radius = o.reference_interval_s, o.search_radius
    wants_centre = parameters.info.wants_centre
    now = o.now()
    settings = EmitterSettings(
        parameters=parameters, wants_centre=wants_centre, max_iterations=o.max_iterations,
        bounding_box_um=o.bounding_box_um, max_rate_cps=o.max_rate_cps,
        trace_periods=o.trace_periods, trace_dwell_s=trace_dwell, n_average=o.n_average,
        stop_when_focused=(not wants_centre) if o.stop_when_focused is None
        else o.stop_when_focused,
        search=o.search, search_radius=search_radius, search_budget=o.search_budget,
        settle_timeout_s=o.settle_timeout_s, now=now)
    t0 = now()
    t_ref = max(times.values()) if times else t0
    follower = DriftFollower(o.drift_tracker, enabled=o.follow_drift, reference_time_s=t_ref)
    done = set(o.done_names)
    if not isinstance(targets, Sequence):
        targets = list(targets)
    listed = ListedPositions((t.name, t.position) for t in targets)
    names = {t.name for t in targets}
    population = WidthPopulation() if o.shape_test else None
    peaks = PeakRegistry()
    transit = SafeStage(stage, max_step_um=o.transit_step_um)
    safe_counter = SafeCounter(counter, o.max_rate_cps)
    result = SurveyOutcome(drift=follower)
    for target in targets:
        if target.name in done:
            result.skipped += 1
            continue
        if should_stop():
            result.stopped = True
            break
        t_start = now()
        listed_time = times.get(target.name)
        correction = drift = np.zeros(3)
        drift_sd = np.full(3, np.nan)
        start_sd = follower.start_sigma_um(t_start)
        try:
            if follower.reference_due(t_start, reference_interval_s):
                if not _check_reference(transit, safe_counter, calibration, settings,
                                        follower, result, should_stop, t0):
                    result.stopped = True
                    break
            t_corr = now()
            correction = follower.correction_um(t_corr, listed_time)
            drift = follower.drift_since_listing_um(t_corr, listed_time)
            drift_sd = follower.drift_sd_um(t_corr)
            start_sd = follower.start_sigma_um(t_corr)
            res = survey_emitter(transit, safe_counter, calibration,
                                 target.position + correction, settings, should_stop,
                                 population, close_pair=target.close_pair)
        except HARDWARE_FAULTS as exc:
            log.error("survey stopped at emitter %s by a hardware fault: %s", target.name, exc)
            halt_quietly(transit)
            result.stopped, result.error = True, str(exc)
            log.info("%s", result.summary())
            raise
        except Exception as exc:  # noqa: BLE001 - one emitter's failure never stops the survey
            log.exception("survey: emitter %s failed", target.name)
            halt_quietly(transit)
            res = EmitterResult(Status.ERROR, transit.target_um(),
                                reason=f"{type(exc).__name__}: {exc}")
        if res is None:  # stopped mid-emitter: not recorded, a resume redoes it
            result.stopped = True
            break
        t_end = now()
        focus_time = res.focus_time_s
        place, same_as = None, ""
        if res.status in (Status.FOCUSED, Status.PAIR_UNRESOLVED):
            place = judge_place(target.name, res.final_um, target.position + correction,
                                correction, start_sd, listed, sigma_um=calibration.sigma_um,
                                searched_radius=search_radius if res.search_measurements > 0
                                else None)
            if place.kind == "neighbour":
                res.status, res.reason = Status.NEIGHBOUR, place.reason
            elif place.kind == "moved off":
                res.status, res.reason = Status.MOVED_OFF, place.reason
            elif place.kind == "ambiguous":
                res.status, res.reason = Status.PAIR_UNRESOLVED, place.reason
                same_as = place.neighbour
            else:
                earlier = peaks.same_peak(res.final_um, correction, calibration.sigma_um)
                if earlier:
                    res.status = Status.PAIR_UNRESOLVED
                    res.reason = (f"same peak as {earlier}'s row: two listed emitters under one "
                                  "peak")
                    same_as = earlier
        if res.focused or (place is not None and place.kind == "moved off"):
            # a moved-off offset is offered too: the tracker's gate rejects it, or takes it
            # with others that agree as a jump of the sample
            update = follower.observe(focus_time, target.position, res.final_um, listed_time)
            if update is not None and not update.accepted:
                log.info("survey: %s offset %s µm not taken as drift (%s)", target.name,
                         np.round(res.final_um - target.position, 3).tolist(), update.status)
            if reference_interval_s is not None and follower.reference is None:
                follower.set_reference(target.name, focus_time, res.final_um)
        partner = _partner_name(target.name, names) if _resolved_pair(res) else same_as
        row = _row(target, res, time_s=t_end - t0, duration_s=t_end - t_start,
                   focused_at_s=focus_time - t0, drift_um=drift, drift_sd_um=drift_sd,
                   method=parameters.method,
                   neighbour=place.neighbour if place and place.kind == "neighbour" else "",
                   pair=partner, offset_um=correction - drift)
        rows = [row] + ([_partner_row(row, res, target.name, partner)]
                        if _resolved_pair(res) else [])
        result.rows.extend(rows)
        if res.status in (Status.FOCUSED, Status.PAIR_UNRESOLVED, Status.NEIGHBOUR):
            for r in rows:
                peaks.add(r[C.NAME], [r[C.FINAL_X], r[C.FINAL_Y], r[C.FINAL_Z]], correction)
        done.add(target.name)
        log.info("survey: emitter %s: %s, t_focus %s%s; the emitter took %s (probe, search, "
                 "focus) and %s%s", target.name, row[C.OUTCOME],
                 describe_t_focus(row[C.T_FOCUS_MEASUREMENTS], row[C.T_FOCUS_S]),
                 describe_signal(row), count_measurements(row[C.MEASUREMENTS]
                                                          + row[C.SEARCH_MEASUREMENTS]),
                 format_seconds(row[C.DURATION]),
                 "" if row[C.REASON] == "-" else f"; {row[C.REASON]}")
        if on_emitter is not None:
            for r in rows:
                on_emitter(r)
    log.info("%s", result.summary())
    return result


def _resolved_pair(res: EmitterResult) -> bool:
    return res.focused and res.shape is not None and res.shape.kind == "pair"


def _partner_name(name: str, names: set[str]) -> str:
    """The row name of ``name``'s pair partner: ``name.b`` (``.c``, ... if listed already)."""
    for suffix in "bcdefghijklmnopqrstuvwxyz":
        if f"{name}.{suffix}" not in names:
            return f"{name}.{suffix}"
    return f"{name}.pair"


def _partner_row(row: dict, res: EmitterResult, name: str, partner: str) -> dict:
    """The resolved pair partner's row: its fitted position and amplitude (no trace of its own),
    the same times, drift and costs as the own member's row."""
    shape = res.shape
    assert shape is not None and shape.members_um is not None
    other = 1 - res.own_member
    pos = shape.members_um[other]
    out = dict(row)
    out.update({C.NAME: partner, C.FINAL_X: float(pos[0]), C.FINAL_Y: float(pos[1]),
                C.FINAL_Z: float(pos[2]), C.I_MAX: float(shape.amplitudes_cps[other]),
                C.SNR: math.nan, C.INTENSITY_OWN: math.nan, C.PAIR: name,
                C.REASON: clean_text(f"pair partner of {name} (P in zone "
                                     f"{shape.p_in_zone[other]:.3f}); I_max is its fitted "
                                     "amplitude"), C.NEIGHBOUR: "-"})
    return out


def _check_reference(transit: SafeStage, counter: SafeCounter, calibration: Calibration,
                     settings: EmitterSettings, follower: DriftFollower,
                     result: SurveyOutcome, should_stop, t0: float) -> bool:
    """Re-focus the reference emitter and feed its position to the drift tracker; False when
    stopped. A reference that is no longer focused is dropped (the next focused emitter
    becomes the reference)."""
    ref = follower.reference
    assert ref is not None
    quick = EmitterSettings(**{**settings.__dict__, "trace_periods": 20, "search": False})
    try:
        res = survey_emitter(transit, counter, calibration,
                             follower.reference_start_um(settings.now()), quick, should_stop)
    except HARDWARE_FAULTS:
        raise
    except Exception:  # noqa: BLE001 - a failed reference check is no emitter's failure
        log.exception("survey: re-focusing the reference %s failed; dropped", ref.name)
        halt_quietly(transit)
        follower.reference = None
        return True
    if res is None:
        return False
    if res.focused:
        update = follower.observe_reference(res.focus_time_s, res.final_um)
        verdict = update.status if update is not None else "-"
    else:
        follower.reference, verdict = None, "reference dropped"
    t_check = res.focus_time_s if np.isfinite(res.focus_time_s) else settings.now()
    check = ReferenceCheck(t_check - t0, ref.name, res.final_um, str(res.status), verdict)
    result.reference_checks.append(check)
    log.info("survey: reference %s re-focused (%s, %s)", ref.name, check.outcome, verdict)
    return True


# -- resume ---------------------------------------------------------------------------------
def read_survey_rows(path: str | Path) -> list[dict]:
    """Return the complete data rows of a survey CSV (PyMeasure Results format) as dicts.

    '#' header lines are skipped; a final line cut short by a crash (wrong number of fields)
    is ignored. Values stay strings except the numeric survey columns (floats/ints). A file
    written before a column existed has no key for it (written again, it is NaN); in an older
    file (no ``Focused at (s)`` column), "Focus time (s)" was the moment focused: it is read as
    ``Focused at (s)`` (and the duration, not recorded then, is absent).
    """
    lines = Path(path).read_text(encoding="utf-8", errors="replace").splitlines(keepends=True)
    data = [ln for ln in lines if not ln.startswith("#")]
    if not data:
        return []
    header = data[0].rstrip("\r\n").split(",")
    if C.NAME not in header:
        raise ValueError(f"{path}: not a survey CSV (no {C.NAME!r} column in {header!r})")
    legacy = C.legacy_focus_time(header)
    rows = []
    for ln in data[1:]:
        if not ln.endswith("\n"):
            continue  # partial last line
        cells = ln.rstrip("\r\n").split(",")
        if len(cells) != len(header):
            continue
        row: dict = dict(zip(header, cells, strict=True))
        if legacy:
            row[C.FOCUSED_AT] = row.pop(C.LEGACY_FOCUS_TIME)
        for key in C.SURVEY_COLUMNS:
            if key in C.SURVEY_TEXT_COLUMNS or key not in row:
                continue
            try:
                value = float(row[key])
                row[key] = int(value) if key in C.SURVEY_INT_COLUMNS and math.isfinite(
                    value) else value
            except ValueError:
                row[key] = math.nan
        rows.append(row)
    return rows


def done_names_from_csv(path: str | Path) -> set[str]:
    """Return the emitter names already recorded in the survey CSV at ``path``."""
    return {row[C.NAME] for row in read_survey_rows(path)}
