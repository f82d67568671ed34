"""FocusProcedure: one focusing run as a PyMeasure Procedure (one CSV row per iteration)."""

from __future__ import annotations

import logging

import numpy as np
from pymeasure.experiment import BooleanParameter, FloatParameter, IntegerParameter, Parameter

from ..loops import columns as C
from ..loops.focus import focus
from ..loops.options import FocusOptions
from ..loops.safety import SafeStage
from .base import FindProcedure, fmt_um
from .validation import ParameterError, check_text

log = logging.getLogger(__name__)


class FocusProcedure(FindProcedure):
    """Focus on the emitter near the current stage position with FiND (one row per iteration).

    With "Go to start" the stage first travels to (Start x, Start y, Start z) µm in checked
    steps of at most "Transit step" µm inside the travel (as a survey does between emitters);
    the run then focuses from there (its bounding box is around that start), and an unfinished
    run returns there. "Emitter name" labels the run (e.g. one emitter of a list, see
    ``FocusWindow.queue_emitters``).

    The last row is a summary: Status is the outcome (focused / not focused / bleached / lost /
    not found), t_focus (in measurements and in s) and Reason are filled, X/Y/Z is where the
    stage was left.
    """

    max_iterations = IntegerParameter("Max iterations", default=60, minimum=1, maximum=100000)
    zone_window = IntegerParameter("In-zone window", default=3, minimum=1, maximum=100)
    stop_when_focused = BooleanParameter("Stop when focused", default=True)
    auto_calibrate_first = BooleanParameter(
        "Auto-calibrate", default=False,
        description="measure sigma, I_max, background and SNR before focusing")
    emitter_name = Parameter("Emitter name", default="",
                             description="optional label of the emitter (no commas)")
    go_to_start = BooleanParameter("Go to start", default=False)
    start_x = FloatParameter("Start x", units="um", default=50.0, minimum=-1e5, maximum=1e5)
    start_y = FloatParameter("Start y", units="um", default=50.0, minimum=-1e5, maximum=1e5)
    start_z = FloatParameter("Start z", units="um", default=50.0, minimum=-1e5, maximum=1e5)
    transit_step = FloatParameter("Transit step", units="um", default=10.0, minimum=0.01,
                                  maximum=100.0)

    DATA_COLUMNS = [*C.FOCUS_COLUMNS, C.T_FOCUS_MEASUREMENTS, C.T_FOCUS_S, C.REASON]

    def _validate_more(self) -> None:
        """The emitter name is a CSV-safe label (as in an emitter list)."""
        self.emitter_name = check_text("emitter_name", "Emitter name", self.emitter_name,
                                       max_length=100, forbidden=',"')

    def start_goal_um(self) -> np.ndarray:
        """Get the (x, y, z) start position in µm from the Start x/y/z parameters."""
        return np.array([float(self.start_x), float(self.start_y), float(self.start_z)])

    def startup(self) -> None:
        """Open the hardware (FindProcedure.startup); with "Go to start", travel there."""
        super().startup()
        if bool(self.go_to_start):
            self._travel_to_start()
        if bool(self.auto_calibrate_first) and not self.should_stop():
            self.auto_calibrate()

    def _prepare_more(self) -> None:
        """With "Go to start": the start must be inside the opened stage's travel."""
        if bool(self.go_to_start) and self.travel_um is not None:
            check_start_in_travel(self.start_goal_um(), self.travel_um)

    def _travel_to_start(self) -> None:
        """Travel to the start position in checked transit steps (a start outside the stage
        travel was refused by prepare(), before any motion)."""
        assert self.hardware is not None
        goal = self.start_goal_um()
        check_start_in_travel(goal, self.hardware.stage.limits_um())
        transit = SafeStage(self.hardware.stage, max_step_um=float(self.transit_step))
        label = f" {self.emitter_name}" if self.emitter_name else ""
        if not transit.travel_to_um(goal, self.should_stop, settle_timeout_s=1.0):
            if self.should_stop():
                return
            raise RuntimeError(f"stage did not reach the start{label} at "
                               f"{goal.tolist()} µm")
        self._start_um = goal.copy()
        self._safe_um = goal.copy()
        self.start_position = fmt_um(goal)
        log.info("at the start%s, %s µm", label, self.start_position)

    def execute(self) -> None:
        """Run focusing.focus() and emit its rows, progress and the summary row."""
        assert self.hardware is not None
        total = int(self.max_iterations)

        def on_iteration(row: dict) -> None:
            self.emit("results", row)
            self.emit("progress", float(min(100.0, 100.0 * row[C.ITERATION] / total)))

        outcome = focus(self.hardware.stage, self.hardware.counter, self.calibration(),
                        self.run_parameters(), FocusOptions(
            max_iterations=total, bounding_box_um=float(self.box_half_size),
            max_rate_cps=float(self.max_rate), zone_window=int(self.zone_window),
            stop_when_focused=bool(self.stop_when_focused), should_stop=self.should_stop,
            on_row=on_iteration, clock=self.clock()))
        self.outcome = outcome
        self._safe_um = np.asarray(outcome.final_um, dtype=float)
        self.emit("results", summary_row(outcome))
        self._completed = True
        log.info("FocusProcedure: %s", outcome.summary())


def check_start_in_travel(goal_um, travel_um) -> None:
    """Raise ParameterError (naming Start x/y/z and the travel, µm) when ``goal_um`` lies
    outside ``travel_um`` = (lower, upper)."""
    lower, upper = (np.asarray(v, dtype=float) for v in travel_um)
    for k, axis in enumerate("xyz"):
        if not lower[k] <= goal_um[k] <= upper[k]:
            raise ParameterError(f"start_{axis}", f"Start {axis}", float(goal_um[k]),
                                 f"a position inside the stage travel "
                                 f"[{lower[k]:g}, {upper[k]:g}] um")


def summary_row(outcome) -> dict:
    """Return the final FOCUS row of a FocusOutcome (where the stage was left)."""
    x, y, z = (float(v) for v in outcome.final_um)
    rate = outcome.centre_rates_cps[-1] if len(outcome.centre_rates_cps) else float("nan")
    row = {C.ITERATION: int(outcome.iterations), C.ELAPSED: float(outcome.elapsed_s),
           C.X: x, C.Y: y, C.Z: z, C.RATE: float(rate),
           C.INTENSITY: float(outcome.final_intensity), C.STEP: 0.0,
           C.IN_ZONE: float(outcome.focused), C.STATUS: str(outcome.status),
           C.T_FOCUS_MEASUREMENTS: int(outcome.t_focus_measurements),
           C.T_FOCUS_S: float(outcome.t_focus_s),
           C.REASON: " ".join(str(outcome.reason).replace(",", ";").split()) or "-",
           C.MEASUREMENTS: int(outcome.measurements),
           C.FALLBACK: " ".join(str(outcome.fallback).replace(",", ";").split()) or "-"}
    for name in C.SAMPLE_RATES:
        row[name] = float("nan")
    estimate = (outcome.estimate_um, outcome.estimate_sd_um)
    for names, values in zip((C.ESTIMATE_COLUMNS[:3], C.ESTIMATE_COLUMNS[3:6]), estimate,
                             strict=True):
        for name, value in zip(names, np.asarray(values, dtype=float), strict=True):
            row[name] = float(value)
    row[C.P_ZONE] = float(outcome.p_in_zone)
    return row
