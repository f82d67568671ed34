"""FocusProcedure: one FiND focusing run as a PyMeasure Procedure (one CSV row per iteration).

:class:`FindProcedure` holds what every FiND procedure shares: hardware parameters (opened in
``startup()``, never in ``__init__``, which PyMeasure calls in the GUI thread every few
seconds), calibration and FiND parameters, and a ``shutdown()`` that always halts and leaves the
stage at a known safe position before closing both instruments.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
from pymeasure.experiment import (
    BooleanParameter,
    FloatParameter,
    IntegerParameter,
    ListParameter,
    Metadata,
    Parameter,
    Procedure,
)

from ..core import PAPER_SIGMA_UM, Calibration
from . import columns as C
from .focusing import focus, resolve_find_parameters
from .hardware import SIMULATED, Hardware, check_address, open_hardware
from .safety import SafeStage

log = logging.getLogger(__name__)

#: Scenario names offered by the procedures (kept literal so __init__ needs no simulator import).
SCENARIOS = ["default", "dim", "blinking", "bleaching", "drift", "field"]

#: Status values of the final summary row a procedure writes after its iteration rows.
FINAL_STATUSES = ("focused", "not focused", "bleached", "lost", "not found")


def _fmt_um(p) -> str:
    return "(" + ", ".join(f"{float(v):.6f}" for v in p) + ")"


class FindProcedure(Procedure):
    """Shared parameters and lifecycle of the FiND procedures (not queued by itself)."""

    # -- hardware -----------------------------------------------------------------------
    stage_address = Parameter("Stage address", default=SIMULATED,
                              description="'simulated' or the E-727 address "
                                          "(socket://host:50000, /dev/ttyUSB0, VISA resource)")
    counter_address = Parameter("Counter address", default=SIMULATED,
                                description="'simulated' or the SR400 address")
    scenario = ListParameter("Scenario", choices=SCENARIOS, default="default")
    seed = IntegerParameter("Seed", default=0, minimum=0, maximum=2**31 - 1)
    realtime = BooleanParameter("Real-time simulation", default=False)
    # -- calibration --------------------------------------------------------------------
    sigma_x = FloatParameter("Sigma x", units="um", default=PAPER_SIGMA_UM[0], minimum=1e-3,
                             maximum=10.0)
    sigma_y = FloatParameter("Sigma y", units="um", default=PAPER_SIGMA_UM[1], minimum=1e-3,
                             maximum=10.0)
    sigma_z = FloatParameter("Sigma z", units="um", default=PAPER_SIGMA_UM[2], minimum=1e-3,
                             maximum=10.0)
    peak_rate = FloatParameter("I_max", units="cps", default=200e3, minimum=1.0, maximum=1e8)
    background = FloatParameter("Background", units="cps", default=1100.0, minimum=0.0,
                                maximum=1e8)
    snr = FloatParameter("SNR", default=20.0, minimum=0.0, maximum=1e6,
                         description="SNR for 'auto' FiND parameters (0: shot-noise estimate)")
    # -- FiND ---------------------------------------------------------------------------
    delta = FloatParameter("Delta", default=0.0, minimum=0.0, maximum=5.0,
                           description="normalised step size; 0 = auto from the theory")
    learning_rate = FloatParameter("Learning rate", default=0.0, minimum=0.0, maximum=100.0,
                                   description="normalised learning rate; 0 = auto")
    dwell = FloatParameter("Dwell", units="s", default=2e-3, minimum=1e-5, maximum=10.0)
    eps = FloatParameter("Epsilon", default=0.1, minimum=1e-3, maximum=0.9)
    box_half_size = FloatParameter("Bounding box half-size", units="um", default=2.0,
                                   minimum=0.01, maximum=100.0)
    max_step = FloatParameter("Max step", units="um", default=0.5, minimum=1e-3,
                              maximum=10.0)
    max_rate = FloatParameter("Max count rate", units="cps", default=5e6, minimum=1.0,
                              maximum=1e9)

    hardware_used = Metadata("Hardware", default="unknown")
    start_position = Metadata("Start (um)", default="unknown")
    delta_used = Metadata("Delta used", default=0.0, fmt="%.6g")
    learning_rate_used = Metadata("Learning rate used", default=0.0, fmt="%.6g")

    #: Set by run_headless() / a window before the run: where the CSV goes (optional).
    output_path: Path | None = None

    def __init__(self, **kwargs) -> None:
        super().__init__(**kwargs)
        self.hardware: Hardware | None = None
        self.closed_hardware: Hardware | None = None
        self._start_um: np.ndarray | None = None
        self._safe_um: np.ndarray | None = None
        self._completed = False

    # -- helpers ------------------------------------------------------------------------
    def calibration(self) -> Calibration:
        """Return the Calibration built from the calibration parameters."""
        return Calibration(sigma_um=(float(self.sigma_x), float(self.sigma_y),
                                     float(self.sigma_z)),
                           peak_rate_cps=float(self.peak_rate),
                           background_cps=float(self.background), dwell_s=float(self.dwell))

    def find_parameters(self) -> tuple[float, float, float]:
        """Return (delta, learning_rate, snr), "auto" (0) resolved from the theory."""
        return resolve_find_parameters(self.calibration(), self.delta or None,
                                       self.learning_rate or None, self.snr or None,
                                       float(self.eps))

    def clock(self):
        """Return the clock of the run (the simulator's, else None for wall-clock time)."""
        return self.hardware.clock if self.hardware is not None else None

    def open(self) -> Hardware:
        """Open the hardware from the parameters (validated first)."""
        stage = check_address("Stage address", str(self.stage_address))
        counter = check_address("Counter address", str(self.counter_address))
        return open_hardware(stage, counter, scenario=str(self.scenario), seed=int(self.seed),
                             realtime=bool(self.realtime))

    # -- lifecycle ----------------------------------------------------------------------
    def startup(self) -> None:
        """Validate parameters, open the hardware and record where the run starts."""
        self.calibration()  # raises ValueError naming a bad parameter
        d, lam, _ = self.find_parameters()
        self.hardware = self.open()
        if not self.hardware.stage.servo_on():
            raise RuntimeError("closed-loop servo is off on the stage; switch it on first")
        self._start_um = np.asarray(self.hardware.stage.target_um(), dtype=float)
        self._safe_um = self._start_um.copy()
        self.hardware_used = (
            f"simulated scenario {self.scenario} seed {self.seed}"
            if self.hardware.microscope is not None
            else f"stage {self.stage_address} counter {self.counter_address}")
        self.start_position = _fmt_um(self._start_um)
        self.delta_used = d
        self.learning_rate_used = lam
        log.info("%s: hardware %s, start %s µm", type(self).__name__, self.hardware_used,
                 self.start_position)

    def shutdown(self) -> None:
        """Always: halt, and unless the run completed, go back to the safe position; close."""
        hw, self.hardware = self.hardware, None
        if hw is None:
            return
        self.closed_hardware = hw  # kept for inspection after the run (tests, windows)
        try:
            hw.stage.halt()
            if not self._completed and self._safe_um is not None:
                safe = SafeStage(hw.stage, max_step_um=float(self.max_step),
                                 safe_position_um=self._safe_um)
                safe.retreat()
                log.info("returned to the safe position %s µm", _fmt_um(self._safe_um))
        except Exception:  # noqa: BLE001 - shutdown must still close the instruments
            log.exception("could not halt / return to the safe position")
        finally:
            hw.close()


class FocusProcedure(FindProcedure):
    """Focus on the emitter near the current stage position with FiND (one row per iteration).

    The last row is a summary: Status is the outcome (focused / not focused / bleached / lost /
    not found), t_focus and Reason are filled, X/Y/Z is where the stage was left.
    """

    max_iterations = IntegerParameter("Max iterations", default=60, minimum=1, maximum=100000)
    zone_window = IntegerParameter("In-zone window", default=3, minimum=1, maximum=100)
    stop_when_focused = BooleanParameter("Stop when focused", default=True)

    DATA_COLUMNS = [*C.FOCUS_COLUMNS, C.T_FOCUS, C.REASON]

    def execute(self) -> None:
        """Run focusing.focus() and emit its rows, progress and the summary row."""
        assert self.hardware is not None
        d, lam, snr = self.find_parameters()
        total = int(self.max_iterations)

        def on_iteration(row: dict) -> None:
            self.emit("results", row)
            self.emit("progress", float(min(100.0, 100.0 * row[C.ITERATION] / total)))

        outcome = focus(self.hardware.stage, self.hardware.counter, self.calibration(),
                        delta=d, learning_rate=lam, snr=snr, max_iterations=total,
                        eps=float(self.eps), bounding_box_um=float(self.box_half_size),
                        max_step_um=float(self.max_step), max_rate_cps=float(self.max_rate),
                        zone_window=int(self.zone_window),
                        stop_when_focused=bool(self.stop_when_focused),
                        should_stop=self.should_stop, on_iteration=on_iteration,
                        clock=self.clock())
        self.outcome = outcome
        self._safe_um = np.asarray(outcome.final_um, dtype=float)
        self.emit("results", summary_row(outcome))
        self._completed = True
        log.info("FocusProcedure: %s", outcome.summary())


def summary_row(outcome) -> dict:
    """Return the final FOCUS row of a FocusOutcome (where the stage was left)."""
    x, y, z = (float(v) for v in outcome.final_um)
    rate = outcome.centre_rates_cps[-1] if len(outcome.centre_rates_cps) else float("nan")
    row = {C.ITERATION: int(outcome.iterations), C.ELAPSED: float(outcome.elapsed_s),
           C.X: x, C.Y: y, C.Z: z, C.RATE: float(rate),
           C.INTENSITY: float(outcome.final_intensity), C.STEP: 0.0,
           C.IN_ZONE: float(outcome.focused), C.STATUS: outcome.status,
           C.T_FOCUS: int(outcome.t_focus),
           C.REASON: " ".join(str(outcome.reason).replace(",", ";").split()) or "-"}
    for name in C.SAMPLE_RATES:
        row[name] = float("nan")
    return row
