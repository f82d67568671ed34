"""Surveys: focus on every emitter of a list, one summary row each; resumable.

For each :class:`~.emitters.EmitterTarget`: travel there in checked steps, run
:func:`~.focus.focus` for ``max_iterations`` with fixed FiND parameters (the paper's survey:
one conservative delta/lambda for every emitter, the calibration's I_max being nominal), then
take the emitter position as the mean of the last ``n_average`` centre positions, move there,
and record an intensity trace (paper Methods): I_max = mean rate - background, SNR = mean / std
of the raw trace. t_focus follows the paper's Methods too (:func:`~.focus.retrospective_t_focus`
with the measured I_max). Outcomes: focused / not focused / not found (no signal in the trace) /
bleached (signal seen while focusing, none in the trace) / error (with the reason). A failure
of one emitter never stops the survey; a detector overload (a too bright emitter) ends that
emitter ("not focused", reason "detector overload ...") after going back to its coarse position.

A hardware fault is not an emitter's failure: when the stage or counter link fails after its one
recovery attempt (:class:`~.recovery.InstrumentFault`) or the servo is off, the survey halts the
stage and re-raises at once, WITHOUT a row for the emitter in progress, so that a resume after
the fix redoes it (and the emitters after it are not recorded as failures).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..core import Calibration
from ..core.parameters import RunParameters, resolve_parameters
from ..instruments.interfaces import Counter, Stage
from . import columns as C
from .emitters import EmitterTarget
from .focus import focus, retrospective_t_focus
from .outcome import Ending, Status
from .recovery import InstrumentFault
from .safety import (
    DetectorOverload,
    MotionRefused,
    SafeCounter,
    SafeStage,
    ServoOff,
    halt_quietly,
    travel_quietly,
)

#: Exceptions that stop a survey (hardware state), as opposed to an emitter's failure.
HARDWARE_FAULTS = (InstrumentFault, ServoOff)

log = logging.getLogger(__name__)

#: Minimum significance of the trace's signal, (mean - background) / (standard error of the
#: mean), to count as an emitter. The standard error, not the per-period std, is the right
#: yardstick: a blinking emitter has a large per-period std but a clearly non-zero mean.
MIN_TRACE_SIGNIFICANCE = 3.0


@dataclass
class SurveyOutcome:
    """Summary of a :func:`survey` run."""

    rows: list[dict] = field(default_factory=list)
    skipped: int = 0
    stopped: bool = False
    error: str = ""  # the hardware fault that ended the survey ("" if none)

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
        stop = " (stopped)" if self.stopped else ""
        if self.error:
            stop = f" (stopped by a hardware fault: {self.error})"
        return f"survey of {len(self.rows)} emitters{stop}: {parts or 'none'}{extra}"


def clean_text(text: str, limit: int = 200) -> str:
    """Return ``text`` safe for a PyMeasure CSV cell (no commas or newlines, bounded length)."""
    return " ".join(str(text).replace(",", ";").split())[:limit]


def _row(target: EmitterTarget, final_um, t_focus: int, outcome: Status, i_max: float,
         snr: float, reason: str) -> dict:
    start = target.position_um
    final = np.asarray(final_um, dtype=float)
    return {C.NAME: target.name,
            C.START_X: float(start[0]), C.START_Y: float(start[1]), C.START_Z: float(start[2]),
            C.FINAL_X: float(final[0]), C.FINAL_Y: float(final[1]), C.FINAL_Z: float(final[2]),
            C.T_FOCUS: int(t_focus), C.OUTCOME: str(outcome), C.I_MAX: float(i_max),
            C.SNR: float(snr), C.REASON: clean_text(reason) or "-"}


def survey(
    stage: Stage,
    counter: Counter,
    calibration: Calibration,
    targets: Iterable[EmitterTarget],
    *,
    method: str = "paper",
    delta=None,
    learning_rate=None,
    snr=10.0,
    parameters: RunParameters | None = None,
    eps: float = 0.1,
    max_iterations: int = 30,
    bounding_box_um: float = 2.0,
    max_step_um: float = 0.5,
    transit_step_um: float = 10.0,
    max_rate_cps: float = 5e6,
    trace_periods: int = 100,
    trace_dwell_s: float | None = None,
    n_average: int = 10,
    done_names: Iterable[str] = (),
    should_stop: Callable[[], bool] = lambda: False,
    on_emitter: Callable[[dict], object] | None = None,
    settle_timeout_s: float = 0.5,
    clock=None,
) -> SurveyOutcome:
    """Focus on each target not in ``done_names``; call ``on_emitter(row)`` (SURVEY_COLUMNS).

    ``method`` is a registered focusing method; ``snr`` is the SNR its "auto" parameters are
    chosen for (the paper: the low end of the expected range, 10), resolved once for every
    emitter (or given as ``parameters``). ``trace_periods`` of ``trace_dwell_s`` (default: the
    calibration's dwell) are recorded at focus (0: estimate I_max and SNR from the last centre
    rates).
    Transit moves between emitters go in checked steps of at most ``transit_step_um``.
    """
    if int(trace_periods) < 0:
        raise ValueError(f"trace_periods must be >= 0, got {trace_periods!r}")
    if int(n_average) < 1:
        raise ValueError(f"n_average must be >= 1, got {n_average!r}")
    trace_dwell = calibration.dwell_s if trace_dwell_s is None else float(trace_dwell_s)
    if not trace_dwell > 0:
        raise ValueError(f"trace_dwell_s must be > 0 s, got {trace_dwell_s!r}")
    if parameters is None:
        parameters = resolve_parameters(calibration, method, snr=snr, delta=delta,
                                        learning_rate=learning_rate, eps=eps,
                                        max_step_um=max_step_um)
    done = set(done_names)
    transit = SafeStage(stage, max_step_um=transit_step_um)
    safe_counter = SafeCounter(counter, max_rate_cps)
    result = SurveyOutcome()
    for target in targets:
        if target.name in done:
            result.skipped += 1
            continue
        if should_stop():
            result.stopped = True
            break
        try:
            row = _survey_one(transit, safe_counter, calibration, target,
                              parameters=parameters, max_iterations=max_iterations,
                              bounding_box_um=bounding_box_um, max_rate_cps=max_rate_cps,
                              trace_periods=int(trace_periods), trace_dwell_s=trace_dwell,
                              n_average=int(n_average), should_stop=should_stop,
                              settle_timeout_s=settle_timeout_s, clock=clock)
        except HARDWARE_FAULTS as exc:
            log.error("survey stopped at emitter %s by a hardware fault: %s", target.name, exc)
            halt_quietly(transit)
            result.stopped, result.error = True, str(exc)
            log.info("%s", result.summary())
            raise
        except Exception as exc:  # noqa: BLE001 - one emitter's failure never stops the survey
            log.exception("survey: emitter %s failed", target.name)
            halt_quietly(transit)
            final = transit.target_um()
            row = _row(target, final, -1, Status.ERROR, math.nan, math.nan,
                       f"{type(exc).__name__}: {exc}")
        if row is None:  # stopped mid-emitter: not recorded, a resume redoes it
            result.stopped = True
            break
        result.rows.append(row)
        done.add(target.name)
        log.info("survey: emitter %s: %s, t_focus %s (the survey's verdict: %d fixed focus "
                 "iterations, then the trace at the averaged position)%s", target.name,
                 row[C.OUTCOME], row[C.T_FOCUS] if row[C.T_FOCUS] >= 0 else "-",
                 max_iterations, "" if row[C.REASON] == "-" else f"; {row[C.REASON]}")
        if on_emitter is not None:
            on_emitter(row)
    log.info("%s", result.summary())
    return result


def _survey_one(transit: SafeStage, counter: SafeCounter, calibration: Calibration,
                target: EmitterTarget, *, trace_periods: int, trace_dwell_s: float,
                parameters, n_average: int, should_stop, settle_timeout_s: float, **focus_kw
                ) -> dict | None:
    """Survey one emitter; None when stopped before its row was complete."""
    goal = target.position
    if not transit.travel_to_um(goal, should_stop, settle_timeout_s):
        if should_stop():
            return None
        return _row(target, transit.target_um(), -1, Status.ERROR, math.nan, math.nan,
                    "stage did not reach the emitter's coarse position")
    outcome = focus(transit, counter, calibration, parameters=parameters,
                    stop_when_focused=False, lost_threshold=None, should_stop=should_stop,
                    settle_timeout_s=settle_timeout_s, **focus_kw)
    if outcome.fault is not None:
        raise outcome.fault
    if outcome.ending is Ending.STOPPED:
        return None
    if outcome.status != Status.FOCUSED and outcome.ending is not Ending.MAX_ITERATIONS:
        return _row(target, outcome.final_um, -1, Status.NOT_FOCUSED, math.nan, math.nan,
                    outcome.reason)
    traj, rates = outcome.trajectory_um, outcome.centre_rates_cps
    final = traj[-n_average:].mean(axis=0)
    bg = calibration.background_cps
    try:
        transit.travel_to_um(final, should_stop, settle_timeout_s)
        if trace_periods > 0:
            trace = counter.trace_cps(trace_periods, trace_dwell_s)
        else:
            trace = rates[-n_average:]
    except ServoOff:
        raise
    except (MotionRefused, DetectorOverload) as exc:
        if isinstance(exc, DetectorOverload):  # stop counting, back to the coarse position
            travel_quietly(transit, goal, settle_timeout_s)
        return _row(target, transit.target_um(), -1, Status.NOT_FOCUSED, math.nan, math.nan,
                    str(exc))
    if should_stop():
        return None
    mean = float(np.mean(trace))
    std = float(np.std(trace, ddof=1)) if len(trace) > 1 else math.nan
    i_max = mean - bg
    snr = mean / std if std > 0 else math.inf
    sem = std / math.sqrt(len(trace)) if len(trace) > 1 else math.nan
    significance = i_max / sem if sem > 0 else (math.inf if i_max > 0 else 0.0)
    if not significance >= MIN_TRACE_SIGNIFICANCE:
        peak_seen = float(np.max(rates)) - bg
        noise = std if std > 0 else math.sqrt(max(mean, 1.0) / trace_dwell_s)
        seen = peak_seen > 5 * noise + MIN_TRACE_SIGNIFICANCE * noise
        status = Status.BLEACHED if seen else Status.NOT_FOUND
        return _row(target, transit.target_um(), -1, status, i_max, snr,
                    f"no signal at focus (trace {mean:.4g} counts/s; background {bg:.4g})")
    t_focus, _ = retrospective_t_focus(traj, rates, calibration, i_max, parameters.eps,
                                       n_average)
    if t_focus < 0:
        return _row(target, transit.target_um(), -1, Status.NOT_FOCUSED, i_max, snr,
                    f"intensity never reached 1 - eps in {outcome.iterations} iterations")
    return _row(target, transit.target_um(), t_focus, Status.FOCUSED, i_max, snr, "")


# -- resume ---------------------------------------------------------------------------------
def read_survey_rows(path: str | Path) -> list[dict]:
    """Return the complete data rows of a survey CSV (PyMeasure Results format) as dicts.

    '#' header lines are skipped; a final line cut short by a crash (wrong number of fields)
    is ignored. Values stay strings except the numeric survey columns (floats/ints).
    """
    lines = Path(path).read_text(encoding="utf-8", errors="replace").splitlines(keepends=True)
    data = [ln for ln in lines if not ln.startswith("#")]
    if not data:
        return []
    header = data[0].rstrip("\r\n").split(",")
    if C.NAME not in header:
        raise ValueError(f"{path}: not a survey CSV (no {C.NAME!r} column in {header!r})")
    rows = []
    for ln in data[1:]:
        if not ln.endswith("\n"):
            continue  # partial last line
        cells = ln.rstrip("\r\n").split(",")
        if len(cells) != len(header):
            continue
        row: dict = dict(zip(header, cells, strict=True))
        for key in C.SURVEY_COLUMNS:
            if key in (C.NAME, C.OUTCOME, C.REASON) or key not in row:
                continue
            try:
                row[key] = int(row[key]) if key == C.T_FOCUS else float(row[key])
            except ValueError:
                row[key] = math.nan
        rows.append(row)
    return rows


def done_names_from_csv(path: str | Path) -> set[str]:
    """Return the emitter names already recorded in the survey CSV at ``path``."""
    return {row[C.NAME] for row in read_survey_rows(path)}
