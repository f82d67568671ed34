"""FocusProcedure: one FiND focusing run as a PyMeasure Procedure (one CSV row per iteration).

:class:`FindProcedure` holds what every FiND procedure shares: hardware parameters (opened in
``startup()``, never in ``__init__``, which PyMeasure calls in the GUI thread every few
seconds), calibration and FiND parameters, and a ``shutdown()`` that always halts and leaves the
stage at a known safe position before closing both instruments.
"""

from __future__ import annotations

import logging
import math
import unicodedata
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
from .hardware import SIMULATED, Hardware, HardwareError, check_address, open_hardware
from .safety import SafeStage

log = logging.getLogger(__name__)

#: Scenario names offered by the procedures (kept literal so __init__ needs no simulator import).
SCENARIOS = ["default", "dim", "blinking", "bleaching", "drift", "field"]

#: Status values of the final summary row a procedure writes after its iteration rows.
FINAL_STATUSES = ("focused", "not focused", "bleached", "lost", "not found", "error")


def _fmt_um(p) -> str:
    return "(" + ", ".join(f"{float(v):.6f}" for v in p) + ")"


class ParameterError(ValueError):
    """A procedure parameter is missing or outside what it allows.

    Attributes: ``parameter`` (attribute name, e.g. ``"dwell"``), ``label`` (the name shown in the
    window, e.g. ``"Dwell"``), ``value`` (what was given) and ``allowed`` (a human description
    of the allowed values, with units).
    """

    def __init__(self, parameter: str, label: str, value: object, allowed: str) -> None:
        self.parameter = parameter
        self.label = label
        self.value = value
        self.allowed = allowed
        super().__init__(f"{label} ({parameter}) = {value!r}: must be {allowed}")


def _range_text(parameter, kind: str) -> str:
    units = f" {parameter.units}" if getattr(parameter, "units", None) else ""
    return f"{kind} in [{parameter.minimum:g}, {parameter.maximum:g}]{units}"


def _number(name: str, parameter, value, integer: bool):
    """Return ``value`` as a finite float/int inside the parameter's range (ParameterError)."""
    kind = "an integer" if integer else "a finite number"
    allowed = _range_text(parameter, kind)
    raw = value
    if isinstance(value, bool):
        raise ParameterError(name, parameter.name, raw, allowed)
    if isinstance(value, str):
        text, _, units = value.strip().partition(" ")
        if units and units != getattr(parameter, "units", None):
            raise ParameterError(name, parameter.name, raw,
                                 allowed + f" (units {units!r} do not match)")
        value = text
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ParameterError(name, parameter.name, raw, allowed) from None
    if not math.isfinite(number) or (integer and number != int(number)):
        raise ParameterError(name, parameter.name, raw, allowed)
    if not parameter.minimum <= number <= parameter.maximum:
        raise ParameterError(name, parameter.name, raw, allowed)
    return int(number) if integer else number


def check_text(name: str, label: str, value: object, max_length: int = 1000,
               forbidden: str = "") -> str:
    """Return ``value`` stripped if it is text fit for a PyMeasure CSV header line.

    Refuses (ParameterError) non-strings, control characters (newlines, tabs, NUL: they would
    break the header), the characters in ``forbidden`` and more than ``max_length`` characters.
    """
    extra = "".join(f", {c!r}" for c in forbidden)
    allowed = f"text of at most {max_length} characters without control characters{extra}"
    if not isinstance(value, str):
        raise ParameterError(name, label, value, allowed)
    text = value.strip()
    if (len(text) > max_length or any(c in text for c in forbidden)
            or any(unicodedata.category(c) == "Cc" for c in text)):
        raise ParameterError(name, label, value, allowed)
    return text


def validate_parameter(name: str, parameter: Parameter, value: object) -> object:
    """Return ``value`` converted for ``parameter`` (attribute ``name``); ParameterError naming
    the parameter and its allowed values (range and units) otherwise.

    Stricter than PyMeasure's own conversion: NaN and infinity are refused, an integer
    parameter refuses 2.5 instead of truncating it, and a boolean refuses anything but
    true/false/0/1.
    """
    if value is None:
        raise ParameterError(name, parameter.name, value, "a value (it is not set)")
    if isinstance(parameter, BooleanParameter):
        if isinstance(value, (bool, np.bool_)):
            return bool(value)
        if isinstance(value, str) and value.strip().lower() in ("true", "false"):
            return value.strip().lower() == "true"
        if isinstance(value, (int, float)) and value in (0, 1):
            return bool(value)
        raise ParameterError(name, parameter.name, value, "true or false")
    if isinstance(parameter, IntegerParameter):
        return _number(name, parameter, value, integer=True)
    if isinstance(parameter, FloatParameter):
        return _number(name, parameter, value, integer=False)
    if isinstance(parameter, ListParameter):
        choices = [str(c) for c in parameter.choices]
        if str(value) not in choices:
            raise ParameterError(name, parameter.name, value, "one of " + ", ".join(choices))
        return parameter.convert(value)
    return check_text(name, parameter.name, value)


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
    # at most 1 s: a count cannot be interrupted, and an abort must take effect within 1 s
    dwell = FloatParameter("Dwell", units="s", default=2e-3, minimum=1e-5, maximum=1.0)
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
    snr_used = Metadata("SNR used", default=0.0, fmt="%.6g")

    #: Set by run_headless() / a window before the run: where the CSV goes (optional).
    output_path: Path | None = None

    def __init__(self, **kwargs) -> None:
        super().__init__(**kwargs)
        self.hardware: Hardware | None = None
        self.closed_hardware: Hardware | None = None
        self._start_um: np.ndarray | None = None
        self._safe_um: np.ndarray | None = None
        self._completed = False

    # -- validation ---------------------------------------------------------------------
    def validate(self) -> None:
        """Check every parameter; raise one ValueError naming the first bad one.

        Called at the start of ``startup()`` (before any hardware is opened, so before any
        motion) and by the headless command line before a run is started. Each value is
        converted (see :func:`validate_parameter`: range, units, NaN/inf, integers) and stored
        back; then the addresses (both "simulated" or both real), the calibration and the FiND
        parameters are checked together. Subclasses extend :meth:`_validate_more`.
        """
        for name, parameter in self._parameters.items():
            value = validate_parameter(name, parameter, getattr(self, name))
            setattr(self, name, value)
        stage = check_address("Stage address (stage_address)", str(self.stage_address))
        counter = check_address("Counter address (counter_address)", str(self.counter_address))
        if (stage == SIMULATED) != (counter == SIMULATED):
            raise HardwareError(
                "Stage address (stage_address) and Counter address (counter_address) must both "
                f"be 'simulated' or both real addresses (got {self.stage_address!r} and "
                f"{self.counter_address!r})")
        self.calibration()  # ValueError naming sigma/I_max/background/dwell
        self.find_parameters()  # ValueError naming snr/delta/learning_rate
        self._validate_more()

    def _validate_more(self) -> None:
        """Subclass hook: checks that involve several parameters or files."""

    # -- helpers ------------------------------------------------------------------------
    #: Set by :meth:`auto_calibrate` (None: use the calibration parameters as given).
    auto_calibration: Calibration | None = None
    auto_snr: float | None = None

    def calibration(self) -> Calibration:
        """Return the Calibration: auto-calibrated when that ran, else from the parameters."""
        if self.auto_calibration is not None:
            return self.auto_calibration
        return Calibration(sigma_um=(float(self.sigma_x), float(self.sigma_y),
                                     float(self.sigma_z)),
                           peak_rate_cps=float(self.peak_rate),
                           background_cps=float(self.background), dwell_s=float(self.dwell))

    def find_parameters(self) -> tuple[float, float, float]:
        """Return (delta, learning_rate, snr), "auto" (0) resolved from the theory."""
        snr = self.auto_snr if self.auto_snr is not None else (self.snr or None)
        return resolve_find_parameters(self.calibration(), self.delta or None,
                                       self.learning_rate or None, snr, float(self.eps))

    def auto_calibrate(self) -> None:
        """Measure I_max, background, SNR and the PSF sigma per axis at the current position
        (:func:`~find_plugin.procedures.autocalibrate.autocalibrate_detailed`: a background
        trace beside the emitter, three line scans, an in-focus trace), inside the bounding box;
        the sigma parameters are the first guess. Later calibration()/find_parameters() use it.
        """
        from .autocalibrate import autocalibrate_detailed

        assert self.hardware is not None and self._start_um is not None
        half = float(self.box_half_size)
        box = SafeStage(self.hardware.stage, box_lower_um=self._start_um - half,
                        box_upper_um=self._start_um + half, max_step_um=2 * half * 3**0.5)
        guess = (float(self.sigma_x), float(self.sigma_y), float(self.sigma_z))
        result = autocalibrate_detailed(box, self.hardware.counter, dwell_s=float(self.dwell),
                                        sigma_guess_um=guess, should_stop=self.should_stop)
        self.auto_calibration = result.calibration
        self.auto_snr = float(result.snr)
        cal = result.calibration
        log.info("auto-calibrated in %.0f measurements: sigma %s µm, I_max %.4g cps, "
                 "background %.4g cps, SNR %.3g", result.measurements,
                 _fmt_um(cal.sigma_um), cal.peak_rate_cps, cal.background_cps, self.auto_snr)
        d, lam, snr = self.find_parameters()
        self.delta_used, self.learning_rate_used, self.snr_used = d, lam, snr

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
        self.validate()  # one clear ValueError before anything is opened or moved
        d, lam, snr = self.find_parameters()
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
        self.snr_used = snr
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
                # the way back may be long (a survey's start): use the transit step if larger
                step = max(float(self.max_step), float(getattr(self, "transit_step", 0.0)))
                safe = SafeStage(hw.stage, max_step_um=step, safe_position_um=self._safe_um)
                safe.retreat()
                log.info("returned to the safe position %s µm", _fmt_um(self._safe_um))
        except Exception:  # noqa: BLE001 - shutdown must still close the instruments
            log.exception("could not halt / return to the safe position")
        finally:
            hw.close()


class FocusProcedure(FindProcedure):
    """Focus on the emitter near the current stage position with FiND (one row per iteration).

    With "Go to start" the stage first travels to (Start x, Start y, Start z) µm in checked
    steps of at most "Transit step" µm inside the travel (as a survey does between emitters);
    the run then focuses from there (its bounding box is around that start), and an unfinished
    run returns there. "Emitter name" labels the run (e.g. one emitter of a list, see
    ``FocusWindow.queue_emitters``).

    The last row is a summary: Status is the outcome (focused / not focused / bleached / lost /
    not found), t_focus and Reason are filled, X/Y/Z is where the stage was left.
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

    DATA_COLUMNS = [*C.FOCUS_COLUMNS, C.T_FOCUS, C.REASON]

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

    def _travel_to_start(self) -> None:
        """Travel to the start position in checked transit steps (refused before any motion
        when it is outside the stage travel)."""
        assert self.hardware is not None
        goal = self.start_goal_um()
        lower, upper = (np.asarray(v, dtype=float) for v in self.hardware.stage.limits_um())
        for k, axis in enumerate("xyz"):
            if not lower[k] <= goal[k] <= upper[k]:
                raise ParameterError(f"start_{axis}", f"Start {axis}", float(goal[k]),
                                     f"a position inside the stage travel "
                                     f"[{lower[k]:g}, {upper[k]:g}] um")
        transit = SafeStage(self.hardware.stage, max_step_um=float(self.transit_step))
        label = f" {self.emitter_name}" if self.emitter_name else ""
        if not transit.travel_to_um(goal, self.should_stop, settle_timeout_s=1.0):
            if self.should_stop():
                return
            raise RuntimeError(f"stage did not reach the start{label} at "
                               f"{goal.tolist()} µm")
        self._start_um = goal.copy()
        self._safe_um = goal.copy()
        self.start_position = _fmt_um(goal)
        log.info("at the start%s, %s µm", label, self.start_position)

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
