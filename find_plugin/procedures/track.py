"""TrackProcedure: continuous FiND tracking as a PyMeasure Procedure (one row per iteration).

Runs :func:`~.tracking.track` for a duration (or until aborted). For hours-long runs the CSV can
be decimated (``Row decimation``: write every n-th iteration; rows whose status changes are
always written), which keeps PyMeasure's whole-file re-reads cheap.
"""

from __future__ import annotations

import logging

import numpy as np
from pymeasure.experiment import (
    BooleanParameter,
    FloatParameter,
    IntegerParameter,
    ListParameter,
    Metadata,
)

from ..core.methods import DEFAULT_TRACKING_METHOD, method_names
from ..loops import columns as C
from ..loops.options import TrackOptions
from ..loops.outcome import Status
from ..loops.track import track
from .base import SCENARIOS, FindProcedure

log = logging.getLogger(__name__)


class TrackProcedure(FindProcedure):
    """Keep the focus on a (drifting) emitter with continuous FiND iterations.

    The last row is a summary: Status is the outcome (finished / stopped / lost / detector
    overload / motion refused / error), Intensity the run's mean centre intensity.
    """

    scenario = ListParameter("Scenario", choices=SCENARIOS, default="drift")
    method = ListParameter("Method", choices=method_names(), default=DEFAULT_TRACKING_METHOD,
                           description="tracking method (find-plugin's registry)")
    box_half_size = FloatParameter("Bounding box half-size", units="um", default=10.0,
                                   minimum=0.01, maximum=100.0)
    duration = FloatParameter("Duration", units="s", default=60.0, minimum=1e-3, maximum=1e7)
    lost_threshold = FloatParameter("Lost threshold", default=0.3, minimum=0.01, maximum=0.99)
    lost_iterations = IntegerParameter("Lost iterations", default=5, minimum=1, maximum=10000)
    max_refocus = IntegerParameter("Max re-focus", default=3, minimum=0, maximum=1000)
    velocity_window = FloatParameter("Drift window", units="s", default=30.0, minimum=0.01,
                                     maximum=1e5)
    decimate = IntegerParameter("Row decimation", default=1, minimum=1, maximum=100000)

    planned_duration = Metadata("Planned duration (s)", default=0.0, fmt="%.6g")

    DATA_COLUMNS = [*C.TRACK_COLUMNS, C.REASON]  # Reason: on the summary row

    auto_calibrate_first = BooleanParameter(
        "Auto-calibrate", default=False,
        description="measure sigma, I_max, background and SNR before tracking")

    def startup(self) -> None:
        """Open the hardware (see FindProcedure.startup), optionally auto-calibrate, and record
        the planned duration."""
        super().startup()
        if bool(self.auto_calibrate_first) and not self.should_stop():
            self.auto_calibrate()
        self.planned_duration = float(self.duration)

    def execute(self) -> None:
        """Run tracking.track() and emit (decimated) rows, progress and the summary row."""
        assert self.hardware is not None
        duration = float(self.duration)
        every = int(self.decimate)
        last = {"status": str(Status.TRACKING), "row": None}

        def on_iteration(row: dict) -> None:
            changed = row[C.STATUS] != last["status"]
            last["status"], last["row"] = row[C.STATUS], row
            if changed or row[C.ITERATION] % every == 0:
                self.emit("results", row)
                self.emit("progress", float(min(100.0, 100.0 * row[C.ELAPSED] / duration)))

        outcome = track(self.hardware.stage, self.hardware.counter, self.calibration(),
                        self.run_parameters(), TrackOptions(
            duration_s=duration, bounding_box_um=float(self.box_half_size),
            max_rate_cps=float(self.max_rate), lost_threshold=float(self.lost_threshold),
            lost_iterations=int(self.lost_iterations), max_refocus=int(self.max_refocus),
            velocity_window_s=float(self.velocity_window), should_stop=self.should_stop,
            on_row=on_iteration, clock=self.clock()))
        self.outcome = outcome
        x, y, z = (float(v) for v in outcome.final_um)
        vx, vy, vz = (float(v) for v in np.asarray(outcome.drift_um_per_s))
        prev = last["row"] or {}
        self.emit("results", {
            C.ITERATION: int(outcome.iterations), C.ELAPSED: float(outcome.duration_s),
            C.X: x, C.Y: y, C.Z: z, C.RATE: float(prev.get(C.RATE, float("nan"))),
            C.INTENSITY: float(outcome.mean_intensity), C.VX: vx, C.VY: vy, C.VZ: vz,
            C.REFOCUS: int(outcome.refocus_count), C.STATUS: str(outcome.status),
            C.REASON: " ".join(str(outcome.reason).replace(",", ";").split())[:300] or "-"})
        self._safe_um = np.asarray(outcome.final_um, dtype=float)
        self._completed = True
        log.info("TrackProcedure: %s", outcome.summary())
