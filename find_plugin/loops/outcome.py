"""How runs end: one vocabulary of statuses, the typed reason a run stopped, and the outcomes.

:class:`Status` values are the strings written to the CSV "Status"/"Outcome" columns (a
``str`` enum: ``Status.FOCUSED == "focused"``). :class:`Ending` says *why* a run stopped, so
that control flow never depends on the wording of a message. Positions in µm, rates in
counts/s, times in s.
"""

from __future__ import annotations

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
    # rows while a run goes on
    START = "start"
    SEARCHING = "searching"
    IN_ZONE = "in zone"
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

    @property
    def hardware_state(self) -> bool:
        """Get whether the hardware, not the emitter, ended the run (a survey must stop)."""
        return self in (Ending.SERVO_OFF, Ending.HARDWARE_FAULT)


@dataclass
class FocusOutcome:
    """Result of one :func:`~.focus.focus` run (positions µm, rates counts/s, times s).

    ``status``: focused / not focused / bleached / lost / not found / error; ``ending``: why
    it stopped; ``reason`` says it for people (max iterations, stopped, detector overload,
    motion refused, hardware fault, ...). ``fault``: the hardware-state exception that ended
    the run (an :class:`~.recovery.InstrumentFault` after a failed recovery, or servo off),
    else None: a caller running many emitters should stop, not go on to the next one.
    ``t_focus``: first iteration flagged in zone (-1: never). ``trajectory_um`` (T+1, 3) and
    ``centre_rates_cps`` (T+1,) are the centre position and rate at iterations 0..T.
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

    @property
    def focused(self) -> bool:
        """Get whether the run ended focused."""
        return self.status == Status.FOCUSED

    def summary(self) -> str:
        """Return a one-line human summary."""
        x, y, z = self.final_um
        why = "" if self.focused else f" ({self.reason})"
        t_focus = self.t_focus if self.t_focus >= 0 else "-"
        return (f"{self.status}{why} after {self.iterations} iterations, t_focus {t_focus}, "
                f"final position ({x:.4f}, {y:.4f}, {z:.4f}) µm, intensity "
                f"{self.final_intensity:.3f}" + (f"; fell back to FiND-6: {self.fallback}"
                                                  if self.fallback else ""))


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
