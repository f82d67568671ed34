"""The options of the hardware loops: one frozen, validated object per run.

Every loop takes ``(stage, counter, calibration, method, options)`` (a survey its targets
before the method, a discovery its region in its options, an auto-calibration neither
calibration nor method). The options are checked once, when they are made
(``__post_init__``): a bad value raises ValueError naming the field, before any motion.

- :class:`LoopOptions`: what every loop on hardware shares: the stop predicate, the settle
  timeout, the detector's maximum rate and the clock;
- :class:`RunOptions`: a focusing run's: the method's tuning (delta, learning rate, SNR, eps),
  the bounding box, the step cap, the budget and the row callback;
- :class:`FocusOptions`, :class:`TrackOptions`, :class:`SurveyOptions`: each job's own beside
  the shared ones; :class:`DiscoverOptions` (a coarse scan) and
  :class:`AutoCalibrationOptions`.

``dataclasses.replace(options, field=value)`` makes a changed copy (checked again).
Positions in µm, rates in counts/s, times in s.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from ..core import PAPER_SIGMA_UM, Calibration
from ..core.parameters import RunParameters, resolve_parameters

#: The default normalised radius (per-axis sigma) a search for a lost start covers: starts up
#: to 5 sigma off, with margin.
DEFAULT_SEARCH_RADIUS = 6.0
#: A coarse scan's default pixel pitch (x, y) µm and dwell per pixel (s).
DEFAULT_PIXEL_UM = (0.30, 0.25)
DEFAULT_DWELL_S = 1.5e-3


def never_stop() -> bool:
    """The default stop predicate: never."""
    return False


def _set(options, name: str, value) -> None:
    object.__setattr__(options, name, value)  # frozen: the normalised value, once


def _number(name: str, value, unit: str = "") -> float:
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number{unit and ' in ' + unit}, "
                         f"got {value!r}") from None
    return number


def _positive(options, name: str, unit: str = "", none_ok: bool = False) -> None:
    value = getattr(options, name)
    if value is None and none_ok:
        return
    number = _number(name, value, unit)
    if not (math.isfinite(number) and number > 0):
        tail = " or None" if none_ok else ""
        raise ValueError(f"{name} must be > 0{' ' + unit if unit else ''}{tail}, got {value!r}")
    _set(options, name, number)


def _optional_bool(options, name: str) -> None:
    value = getattr(options, name)
    if value is not None:
        _set(options, name, bool(value))


def _integer(options, name: str, least: int, none_ok: bool = False) -> None:
    value = getattr(options, name)
    if value is None and none_ok:
        return
    tail = " or None" if none_ok else ""
    try:
        number = int(value)
    except (TypeError, ValueError, OverflowError):
        raise ValueError(f"{name} must be an integer >= {least}{tail}, got {value!r}") from None
    if number != value or number < least:
        raise ValueError(f"{name} must be an integer >= {least}{tail}, got {value!r}")
    _set(options, name, number)


def _fraction(options, name: str, none_ok: bool = False) -> None:
    value = getattr(options, name)
    if value is None and none_ok:
        return
    number = _number(name, value)
    if not 0 < number < 1:
        raise ValueError(f"{name} must be in (0, 1){' or None' if none_ok else ''}, "
                         f"got {value!r}")
    _set(options, name, number)


def _callable(options, name: str, none_ok: bool = False) -> None:
    value = getattr(options, name)
    if not (callable(value) or (value is None and none_ok)):
        raise ValueError(f"{name} must be callable{' or None' if none_ok else ''}, "
                         f"got {value!r}")


@dataclass(frozen=True, kw_only=True)
class LoopOptions:
    """What every hardware loop shares.

    ``should_stop`` is polled before every move and count (True ends the run, "stopped");
    ``settle_timeout_s`` bounds the wait for on-target per move; ``max_rate_cps`` protects the
    detector (above it the run stops: detector overload); ``clock`` has ``now()`` in s (None:
    time.monotonic; the simulator's ``hw.clock`` runs it on simulated time).
    """

    should_stop: Callable[[], bool] = never_stop
    settle_timeout_s: float = 0.5
    max_rate_cps: float = 5e6
    clock: Any = None

    def __post_init__(self) -> None:
        _callable(self, "should_stop")
        _positive(self, "settle_timeout_s", "s")
        _positive(self, "max_rate_cps", "counts/s")
        if self.clock is not None and not callable(getattr(self.clock, "now", None)):
            raise ValueError(f"clock must have now() (s) or be None, got {self.clock!r}")

    def now(self) -> Callable[[], float]:
        """Return the clock's ``now`` (time.monotonic without a clock)."""
        import time

        return self.clock.now if self.clock is not None else time.monotonic


@dataclass(frozen=True, kw_only=True)
class RunOptions(LoopOptions):
    """A focusing run's options beside :class:`LoopOptions`.

    ``delta``, ``learning_rate``: normalised parameters (None/"auto": from the theory); ``snr``
    the SNR "auto" is chosen for (None: the calibration's shot-noise SNR); ``eps`` the
    intensity tolerance of the target zone (0 < eps < 1); these and ``max_step_um`` (the cap on
    the centre's displacement per iteration, µm) are not used when the method is given
    already resolved (:class:`~find_plugin.core.parameters.RunParameters`).
    ``bounding_box_um``: half-size (µm) of the box around the start no move may leave;
    ``max_iterations``: the budget of each focus, in iterations of the paper's six-point step
    (7 measurements each; a method that takes fewer measurements per iteration gets as many
    measurements); ``on_row``: called with each row the loop makes (a dict).
    """

    delta: Any = None
    learning_rate: Any = None
    snr: Any = None
    eps: float = 0.1
    max_step_um: float = 0.5
    bounding_box_um: float = 2.0
    max_iterations: int = 60
    on_row: Callable[[dict], object] | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        _fraction(self, "eps")
        _positive(self, "max_step_um", "µm")
        _positive(self, "bounding_box_um", "µm")
        _integer(self, "max_iterations", 1)
        _callable(self, "on_row", none_ok=True)

    def resolve(self, calibration: Calibration, method: str | RunParameters,
                **knowledge) -> RunParameters:
        """Return ``method`` resolved for ``calibration`` with these options' delta, learning
        rate, SNR, eps and step cap (``knowledge``: further Knowledge fields), or ``method``
        itself when it is resolved already."""
        if isinstance(method, RunParameters):
            return method
        return resolve_parameters(calibration, method, snr=self.snr, delta=self.delta,
                                  learning_rate=self.learning_rate, eps=self.eps,
                                  max_step_um=self.max_step_um, **knowledge)

    def focus_options(self, **changes) -> FocusOptions:
        """Return the :class:`FocusOptions` of a focus inside this run (a track's re-focus, a
        survey's emitter): these options' shared fields, no row callback, ``changes``."""
        shared = {f.name: getattr(self, f.name) for f in fields(RunOptions)}
        return FocusOptions(**{**shared, "on_row": None, **changes})


@dataclass(frozen=True, kw_only=True)
class FocusOptions(RunOptions):
    """:func:`~.focus.focus`'s options beside :class:`RunOptions`.

    ``max_measurements``: the budget in measurements instead of ``max_iterations`` (the
    benchmarks); ``zone_window``: iterations averaged by a centre method's in-zone estimator;
    ``stop_when_focused``: stop at the first iteration in zone, after the final check (False:
    run the whole budget, no check; a survey judges its own runs); ``lost_threshold``: the
    normalised intensity under which the emitter counts as lost when the evidence of
    ``lost_iterations`` x 7 measurements in a row stays under it (None: never lost).
    ``on_row`` gets one FOCUS_COLUMNS row per iteration.
    """

    max_measurements: int | None = None
    zone_window: int = 3
    stop_when_focused: bool = True
    lost_threshold: float | None = 0.3
    lost_iterations: int = 5

    def __post_init__(self) -> None:
        super().__post_init__()
        _integer(self, "max_measurements", 1, none_ok=True)
        _integer(self, "zone_window", 1)
        _set(self, "stop_when_focused", bool(self.stop_when_focused))
        _fraction(self, "lost_threshold", none_ok=True)
        _integer(self, "lost_iterations", 1)


@dataclass(frozen=True, kw_only=True)
class TrackOptions(RunOptions):
    """:func:`~.track.track`'s options beside :class:`RunOptions`.

    ``duration_s``: how long to track (s of the clock); ``bounding_box_um`` (default 10 µm)
    the box tracking never leaves, drift included; ``max_iterations`` the budget of each
    (re-)focus; ``lost_threshold`` / ``lost_iterations``: the lost-emitter rule (as
    :class:`FocusOptions`); ``max_refocus``: re-focus attempts before the run gives up;
    ``intensity_window``: iterations averaged for the in-zone flag; ``velocity_window_s``: the
    drift velocity's fit window (s). ``on_row`` gets one TRACK_COLUMNS row per iteration.
    """

    duration_s: float
    bounding_box_um: float = 10.0
    lost_threshold: float = 0.3
    lost_iterations: int = 5
    max_refocus: int = 3
    intensity_window: int = 3
    velocity_window_s: float = 30.0

    def __post_init__(self) -> None:
        super().__post_init__()
        _positive(self, "duration_s", "s")
        _fraction(self, "lost_threshold")
        _integer(self, "lost_iterations", 1)
        _integer(self, "max_refocus", 0)
        _integer(self, "intensity_window", 1)
        _positive(self, "velocity_window_s", "s")


class RegionError(ValueError):
    """A region that is not X0,Y0,X1,Y1 with X0 < X1 and Y0 < Y1; ``expected`` says what it
    must be."""

    def __init__(self, region, expected: str) -> None:
        super().__init__(f"region_um must be {expected}, got {region!r}")
        self.expected = expected


@dataclass(frozen=True, kw_only=True)
class SurveyOptions(RunOptions):
    """:func:`~.survey.survey`'s options beside :class:`RunOptions` (``max_iterations``
    default 30: the paper's survey budget per emitter).

    Focusing: ``stop_when_focused`` ends a focus run once in zone (None: no for
    centre-measuring methods, whose t_focus is the paper's retrospective one over
    ``max_iterations``; yes for model-based ones). ``trace_periods`` of ``trace_dwell_s``
    (None: the calibration's dwell) are recorded at focus (0: I_max and SNR from the last
    ``n_average`` centre rates). ``transit_step_um``: the largest checked step between
    emitters.

    Drift following (``follow_drift``): ``drift_tracker`` (None: a new
    :class:`~find_plugin.core.survey.drift.DriftTracker`), ``listed_times_s`` (name -> the
    clock time, s, its position was listed, e.g. by a coarse scan; None: all at the survey's
    start),
    ``reference_interval_s`` (re-focus the first focused emitter every so many s; None: never).

    Lost starts (``search``): a shell search of normalised radius ``search_radius`` with at
    most ``search_budget`` dwells (None: the search's default). ``done_names``: emitters
    already recorded (skipped: a resume). ``shape_test``: test each focused peak for two
    emitters (:mod:`.survey_pair`); ``queue_beside``: a neighbour it locates beside a focused
    emitter, where no target is listed, is queued as a target of its own (a scan's list:
    :mod:`.survey_beside`), and ``on_queued`` (None: nothing) gets each queued
    :class:`~.emitters.EmitterTarget` before the row that found it is given to ``on_row`` (a
    resumable survey writes its queue down). ``on_row`` gets each SURVEY_COLUMNS row; ``keep_rows``:
    the outcome keeps them too (``SurveyOutcome.rows``; False: its memory does not grow with
    the rows, the summary's figures are tallied).
    """

    max_iterations: int = 30
    transit_step_um: float = 10.0
    trace_periods: int = 100
    trace_dwell_s: float | None = None
    n_average: int = 10
    stop_when_focused: bool | None = None
    follow_drift: bool = True
    drift_tracker: Any = None
    listed_times_s: Mapping[str, float] | None = None
    reference_interval_s: float | None = None
    search: bool = True
    search_radius: float = DEFAULT_SEARCH_RADIUS
    search_budget: int | None = None
    done_names: Any = ()
    shape_test: bool = True
    queue_beside: bool = False
    on_queued: Callable[[Any], object] | None = None
    keep_rows: bool = True

    def __post_init__(self) -> None:
        super().__post_init__()
        _positive(self, "transit_step_um", "µm")
        _integer(self, "trace_periods", 0)
        _positive(self, "trace_dwell_s", "s", none_ok=True)
        _integer(self, "n_average", 1)
        _optional_bool(self, "stop_when_focused")
        _positive(self, "reference_interval_s", "s", none_ok=True)
        _positive(self, "search_radius", "(normalised)")
        _integer(self, "search_budget", 1, none_ok=True)
        _set(self, "listed_times_s", check_listed_times(self.listed_times_s))
        if isinstance(self.done_names, str):
            raise ValueError(f"done_names must be a collection of names, got "
                             f"{self.done_names!r}")
        _set(self, "done_names", frozenset(self.done_names))
        _callable(self, "on_queued", none_ok=True)
        for name in ("follow_drift", "search", "shape_test", "queue_beside", "keep_rows"):
            _set(self, name, bool(getattr(self, name)))


def check_region(region_um: Sequence[float]) -> tuple[float, float, float, float]:
    """Return ``region_um`` as (X0, Y0, X1, Y1) µm; RegionError unless it is four finite
    numbers with X0 < X1 and Y0 < Y1."""
    try:
        values = [float(v) for v in region_um]
    except (TypeError, ValueError):
        raise RegionError(region_um, "four numbers X0,Y0,X1,Y1 in µm") from None
    if len(values) != 4 or not all(math.isfinite(v) for v in values):
        raise RegionError(region_um, "four finite numbers X0,Y0,X1,Y1 in µm")
    x0, y0, x1, y1 = values
    if not (x1 > x0 and y1 > y0):
        raise RegionError(region_um, "X0 < X1 and Y0 < Y1 (µm)")
    return x0, y0, x1, y1


@dataclass(frozen=True, kw_only=True)
class DiscoverOptions(LoopOptions):
    """:func:`~.discover.discover`'s (and :func:`~.discover.coarse_scan`'s) options.

    ``region_um``: (X0, Y0, X1, Y1) µm; ``z_um`` the scan plane (None: the stage's z target);
    ``pixel_um`` the pixel pitch (µm, scalar or (px, py)); ``dwell_s`` per pixel;
    ``transit_step_um`` the largest checked step of the way to the region; detection:
    ``background_cps`` (None: measured in the map), ``false_alarms_per_map``,
    ``min_separation_sigmas``; survey order: bands of ``band_um``, names
    ``<name_prefix><number>``; ``map_path`` / ``candidates_path``: where to write the map and
    the candidate list (None: not written); ``on_line(j, y_um, rates_cps)`` after each row.
    """

    region_um: Sequence[float]
    z_um: float | None = None
    pixel_um: Any = DEFAULT_PIXEL_UM
    dwell_s: float = DEFAULT_DWELL_S
    transit_step_um: float = 10.0
    background_cps: float | None = None
    false_alarms_per_map: float = 0.01
    min_separation_sigmas: float = 2.0
    band_um: float = 2.0
    name_prefix: str = "C"
    map_path: Any = None
    candidates_path: Any = None
    on_line: Callable[[int, float, np.ndarray], object] | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        _set(self, "region_um", check_region(self.region_um))
        if self.z_um is not None:
            z = _number("z_um", self.z_um, "µm")
            if not math.isfinite(z):
                raise ValueError(f"z_um must be finite, got {self.z_um!r}")
            _set(self, "z_um", z)
        _positive(self, "dwell_s", "s")
        _positive(self, "transit_step_um", "µm")
        _positive(self, "false_alarms_per_map")
        _positive(self, "min_separation_sigmas")
        _positive(self, "band_um", "µm")
        _callable(self, "on_line", none_ok=True)


@dataclass(frozen=True, kw_only=True)
class AutoCalibrationOptions:
    """:func:`~.autocalibrate.autocalibrate`'s options (see that module for the sequence).

    ``dwell_s``: one measurement (s); ``sigma_guess_um``: the prior sigma per axis (µm) the
    first scans are sized by; ``points_per_line`` (x, y) and ``axial_points`` (z) per line
    scan over +- ``span_sigmas``; ``trace_periods`` / ``background_periods`` of dwell /
    ``periods_per_dwell``; the background ``background_offset_sigmas`` sigma_x beside the
    start; a rescan while the fitted sigma differs by more than ``rescan_tolerance`` or the
    scans reach fewer than ``tail_sigmas`` (``min_tail_sigmas`` where a limit cuts them), at
    most ``max_scans`` per axis; ``settle_timeout_s`` per move; ``should_stop`` polled before
    every point.
    """

    dwell_s: float = 1e-3
    sigma_guess_um: Any = PAPER_SIGMA_UM
    points_per_line: int = 19
    span_sigmas: float = 2.5
    trace_periods: int = 800
    background_periods: int = 100
    periods_per_dwell: int = 8
    background_offset_sigmas: float = 5.0
    settle_timeout_s: float = 1.0
    rescan_tolerance: float = 0.25
    should_stop: Callable[[], bool] = never_stop
    axial_points: int = 31
    tail_sigmas: float = 1.5
    min_tail_sigmas: float = 1.0
    max_scans: int = 4

    def __post_init__(self) -> None:
        _positive(self, "dwell_s", "s")
        guess = np.asarray(self.sigma_guess_um, dtype=float)
        if guess.shape != (3,) or np.any(~np.isfinite(guess)) or np.any(guess <= 0):
            raise ValueError(f"sigma_guess_um must be 3 values > 0 µm, got "
                             f"{np.asarray(self.sigma_guess_um).tolist()!r}")
        _set(self, "sigma_guess_um", tuple(float(v) for v in guess))
        for name in ("points_per_line", "axial_points"):
            _integer(self, name, 7)
        _positive(self, "span_sigmas")
        for name in ("trace_periods", "background_periods"):
            _integer(self, name, 3)
        for name in ("periods_per_dwell", "max_scans"):
            _integer(self, name, 1)
        _positive(self, "background_offset_sigmas")
        _positive(self, "settle_timeout_s", "s")
        _positive(self, "rescan_tolerance")
        _callable(self, "should_stop")
        if not 0 < self.min_tail_sigmas <= self.tail_sigmas:
            raise ValueError(f"need 0 < min_tail_sigmas <= tail_sigmas, got "
                             f"{self.min_tail_sigmas!r}, {self.tail_sigmas!r}")


def check_listed_times(times: Mapping[str, float] | None) -> dict[str, float]:
    """Return ``times`` (name -> clock time s) as a dict; ValueError naming the first
    emitter whose time is not finite."""
    out = dict(times or {})
    for name, t in out.items():
        if not math.isfinite(_number(f"listed_times_s[{name!r}]", t, "s")):
            raise ValueError(f"listed_times_s must be finite s, got {t!r} for {name!r}")
    return out
