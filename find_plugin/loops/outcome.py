"""How runs end: one vocabulary of statuses, the typed reason a run stopped, and the outcomes.

:class:`Status` values are the strings written to the CSV "Status"/"Outcome" columns (a
``str`` enum: ``Status.FOCUSED == "focused"``). :class:`Ending` says *why* a run stopped, so
that control flow never depends on the wording of a message. Positions in µm, rates in
counts/s, times in s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import Enum

import numpy as np


class Status(str, Enum):
    """Every status a loop records (rows while running, outcomes at the end)."""

    # outcomes of a focus (and of an emitter in a survey)
    FOCUSED = "focused"
    NOT_FOCUSED = "not focused"
    BLEACHED = "bleached"
    LOST = "lost"
    NOT_FOUND = "not found"
    ERROR = "error"
    # outcomes of a survey emitter that is not what its name says
    PAIR_UNRESOLVED = "pair (unresolved)"  # two emitters under one peak, not separable
    NEIGHBOUR = "neighbour"  # the focus ended at another listed emitter
    MOVED_OFF = "moved off"  # farther from its start than drift and listing error explain
    # rows while a run goes on
    START = "start"
    SEARCHING = "searching"
    IN_ZONE = "in zone"
    CONFIRMING = "confirming"  # the final check's rounds (centre and probes at +-1 sigma)
    TRACKING = "tracking"
    REFOCUSING = "refocusing"
    # outcomes of a tracking run
    FINISHED = "finished"
    STOPPED = "stopped"
    DETECTOR_OVERLOAD = "detector overload"
    MOTION_REFUSED = "motion refused"

    def __str__(self) -> str:
        return self.value


#: The statuses that say the emitter itself is gone or was never there.
EMITTER_GONE = (Status.BLEACHED, Status.LOST, Status.NOT_FOUND)


class Ending(Enum):
    """Why a run stopped (independent of how the reason is worded)."""

    FOCUSED = "focused"
    FINISHED = "finished"  # a tracking run reached its duration
    MAX_ITERATIONS = "max iterations"
    STOPPED = "stopped"  # should_stop() became true
    EMITTER = "emitter"  # bleached, lost or not found (see the status)
    DETECTOR_OVERLOAD = "detector overload"
    MOTION_REFUSED = "motion refused"
    SERVO_OFF = "servo off"
    NOT_SETTLED = "not settled"  # the stage did not reach a target in time
    HARDWARE_FAULT = "hardware fault"  # a link the recovery could not mend
    NOT_CONFIRMED = "not confirmed"  # the final check did not confirm the focus
    CALIBRATION = "calibration contradicted"  # the counts contradict the calibration


def format_seconds(seconds) -> str:
    """Return a duration for people: "0.52 s", "12.3 s", "1234 s" ("? s" when unknown)."""
    try:
        value = float(seconds)
    except (TypeError, ValueError):
        return "? s"
    if not math.isfinite(value):
        return "? s"
    return f"{value:.3g} s" if abs(value) < 1000 else f"{value:.0f} s"


def _finite(value) -> float | None:
    try:
        number = float(value)
    except (TypeError, ValueError):
        return None
    return number if math.isfinite(number) else None


def format_figure(value, digits: int = 3) -> str:
    """Return a measured figure rounded to ``digits`` significant digits for people ("27.9",
    "0.983", "242000": never an exponent); "-" when unknown (None, NaN, inf, not a number)."""
    number = _finite(value)
    if number is None:
        return "-"
    if number == 0:
        return "0"
    decimals = digits - 1 - math.floor(math.log10(abs(number)))
    rounded = round(number, decimals)
    if rounded and abs(rounded) >= 10.0 ** (digits - decimals):  # 0.996 -> 1.0, not 1.00
        decimals -= 1
        rounded = round(number, decimals)
    return f"{rounded:.{max(decimals, 0)}f}"


def format_rate(cps, digits: int = 3) -> str:
    """Return a count rate for people, rounded to ``digits`` significant digits: "950 cps",
    "242 kcps", "1.20 Mcps" ("? cps" when unknown)."""
    number = _finite(cps)
    if number is None:
        return "? cps"
    if number:
        number = round(number, digits - 1 - math.floor(math.log10(abs(number))))
    for scale, unit in ((1e6, "Mcps"), (1e3, "kcps")):
        if abs(number) >= scale:
            return f"{format_figure(number / scale, digits)} {unit}"
    return f"{format_figure(number, digits)} cps"


def count_measurements(n) -> str:
    """Return "1 measurement" / "17 measurements"."""
    n = int(n)
    return f"{n} measurement" + ("" if n == 1 else "s")


def describe_t_focus(measurements, seconds) -> str:
    """Return t_focus for people: "17 measurements (0.52 s)", or "-" when never in zone.

    ``measurements``: dwells up to the iteration first in zone (-1, NaN, None or "" when never);
    ``seconds``: the time it took (NaN when unknown). Every summary line, window and report
    says t_focus this way, whatever the method (an iteration of FiND-6 is seven measurements,
    one of ``ml-placed`` one)."""
    try:
        m = float(measurements)
    except (TypeError, ValueError):
        return "-"
    if not (math.isfinite(m) and m >= 0):
        return "-"
    try:
        s = float(seconds)
    except (TypeError, ValueError):
        s = math.nan
    text = count_measurements(round(m))
    return f"{text} ({format_seconds(s)})" if math.isfinite(s) else text


@dataclass
class FocusOutcome:
    """Result of one :func:`~.focus.focus` run (positions µm, rates counts/s, times s).

    ``status``: focused / not focused / bleached / lost / not found / error; ``ending``: why
    it stopped; ``reason`` says it for people (max iterations, stopped, detector overload,
    motion refused, hardware fault, ...). ``fault``: the hardware-state exception that ended
    the run (an :class:`~.recovery.InstrumentFault` after a failed recovery, or servo off),
    else None: a caller running many emitters should stop, not go on to the next one.
    ``t_focus``: first iteration flagged in zone (-1: never): an iteration is one measurement for
    ``ml-placed`` and seven for FiND-6, so what a user reads is ``t_focus_measurements`` and
    ``t_focus_s``. ``trajectory_um`` (T+1, 3) and ``centre_rates_cps`` (T+1,) are the centre
    position and rate at iterations 0..T.
    """

    status: Status
    ending: Ending
    reason: str
    t_focus: int
    iterations: int
    start_um: np.ndarray
    final_um: np.ndarray
    best_um: np.ndarray
    best_intensity: float
    final_intensity: float
    delta: float
    learning_rate: float | None
    elapsed_s: float
    trajectory_um: np.ndarray = field(repr=False)
    centre_rates_cps: np.ndarray = field(repr=False)
    times_s: np.ndarray = field(repr=False)
    fault: BaseException | None = field(default=None, repr=False)
    method: str = ""  # the registered method that ran
    measurements: int = 0  # dwells used (samples and centre measurements)
    # a model-based method's final emitter estimate (µm), its 1-sigma per axis (µm) and the
    # posterior probability that it is in the target zone (NaN without an estimate)
    estimate_um: np.ndarray = field(default_factory=lambda: np.full(3, np.nan), repr=False)
    estimate_sd_um: np.ndarray = field(default_factory=lambda: np.full(3, np.nan), repr=False)
    p_in_zone: float = float("nan")
    #: why the run fell back from its model-based method to the paper's six-point step ("" if
    #: it did not)
    fallback: str = ""
    #: t_focus in measurements: the dwells (samples and centre measurements) counted up to and
    #: including the iteration first flagged in zone (-1: never); the same unit for every method
    t_focus_measurements: int = -1
    #: t_focus in seconds: from the run's start to that moment (NaN: never)
    t_focus_s: float = float("nan")

    @property
    def focused(self) -> bool:
        """Get whether the run ended focused."""
        return self.status == Status.FOCUSED

    def summary(self) -> str:
        """Return a one-line human summary."""
        x, y, z = self.final_um
        why = "" if self.focused else f" ({self.reason})"
        t_focus = describe_t_focus(self.t_focus_measurements, self.t_focus_s)
        return (f"{self.status}{why} after {count_measurements(self.measurements)} in "
                f"{format_seconds(self.elapsed_s)} ({self.iterations} iterations), t_focus "
                f"{t_focus}, final position ({x:.4f}, {y:.4f}, {z:.4f}) µm, intensity "
                f"{format_figure(self.final_intensity)} of the calibration's I_max"
                + (f"; fell back to FiND-6: {self.fallback}" if self.fallback else ""))


@dataclass
class TrackOutcome:
    """Summary of a :func:`~.track.track` run (µm, counts/s, s)."""

    status: Status  # finished / stopped / lost / bleached / not found / detector overload /
    #                 motion refused / error
    ending: Ending
    reason: str
    iterations: int
    refocus_count: int
    duration_s: float
    mean_intensity: float  # mean centre intensity over all tracking iterations
    final_um: np.ndarray
    drift_um_per_s: np.ndarray

    def summary(self) -> str:
        """Return a one-line human summary."""
        x, y, z = self.final_um
        why = f" ({self.reason})" if self.reason else ""
        v = self.drift_um_per_s * 1e3
        return (f"{self.status}{why}: {self.iterations} iterations in {self.duration_s:.1f} s, "
                f"mean intensity {self.mean_intensity:.3f}, {self.refocus_count} re-focus, final "
                f"({x:.4f}, {y:.4f}, {z:.4f}) µm, drift ({v[0]:.2f}, {v[1]:.2f}, {v[2]:.2f}) nm/s")
