"""The shared base of the FiND procedures: parameters, validation hooks and the lifecycle.

:class:`FindProcedure` holds what every FiND procedure shares: hardware parameters (opened in
``startup()``, never in ``__init__``, which PyMeasure calls in the GUI thread every few
seconds), calibration and focusing parameters (the method by name, delta and lambda "auto"
from the theory), and a ``shutdown()`` that always halts and leaves the stage at a known safe
position before closing both instruments.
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
from ..core.methods import DEFAULT_METHOD, method_names
from ..core.parameters import RunParameters, resolve_parameters
from ..hardware import (
    SIMULATED,
    Hardware,
    HardwareError,
    OpenError,
    check_address,
    open_hardware,
)
from ..loops.safety import SafeStage
from ..sim.scenarios import scenario_names
from .validation import validate_parameter

log = logging.getLogger(__name__)

#: Scenario names offered by the procedures (those of the simulator).
SCENARIOS = scenario_names()


def fmt_um(p) -> str:
    """Return (x, y, z) µm as text for metadata and logs."""
    return "(" + ", ".join(f"{float(v):.6f}" for v in p) + ")"


class FindProcedure(Procedure):
    """Shared parameters and lifecycle of the FiND procedures (not queued by itself)."""

    # -- hardware -----------------------------------------------------------------------
    stage_address = Parameter("Stage address", default=SIMULATED,
                              description="'simulated' or the E-727 address "
                                          "(socket://host:50000, /dev/ttyUSB0, VISA resource)")
    counter_address = Parameter("Counter address", default=SIMULATED,
                                description="'simulated' or the photon counter's address")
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
    snr = FloatParameter("SNR", default=0.0, minimum=0.0, maximum=1e6,
                         description="assumed SNR per dwell (0: from the calibration's counts, "
                                     "shot noise on the background)")
    # -- focusing ----------------------------------------------------------------------
    method = ListParameter("Method", choices=method_names(), default=DEFAULT_METHOD,
                           description="focusing method (find-plugin's registry)")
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
    #: (lower, upper) travel limits of the opened stage, each (x, y, z) in µm (prepare()).
    travel_um: tuple[np.ndarray, np.ndarray] | None = None

    def __init__(self, **kwargs) -> None:
        super().__init__(**kwargs)
        self.hardware: Hardware | None = None
        self.closed_hardware: Hardware | None = None
        self._start_um: np.ndarray | None = None
        self._safe_um: np.ndarray | None = None
        self._completed = False
        self._run_parameters: RunParameters | None = None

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
        counter = check_address("Counter address (counter_address)", str(self.counter_address),
                                "counter")
        if (stage == SIMULATED) != (counter == SIMULATED):
            raise HardwareError(
                "Stage address (stage_address) and Counter address (counter_address) must both "
                f"be 'simulated' or both real addresses (got {self.stage_address!r} and "
                f"{self.counter_address!r})")
        self.calibration()  # ValueError naming sigma/I_max/background/dwell
        self._run_parameters = None
        self.run_parameters()  # ValueError naming snr/delta/learning_rate
        self._validate_more()

    def _validate_more(self) -> None:
        """Subclass hook: checks that involve several parameters or files."""

    # -- helpers ------------------------------------------------------------------------
    #: Set by :meth:`auto_calibrate` (None: use the calibration parameters as given).
    auto_calibration: Calibration | None = None
    auto_snr: float | None = None

    #: What the procedure's method is told beyond the calibration (``resolve_parameters``
    #: knowledge fields; a survey's emitters are of unknown brightness).
    KNOWLEDGE: dict = {}

    def calibration(self) -> Calibration:
        """Return the Calibration: auto-calibrated when that ran, else from the parameters."""
        if self.auto_calibration is not None:
            return self.auto_calibration
        return Calibration(sigma_um=(float(self.sigma_x), float(self.sigma_y),
                                     float(self.sigma_z)),
                           peak_rate_cps=float(self.peak_rate),
                           background_cps=float(self.background), dwell_s=float(self.dwell))

    def run_parameters(self) -> RunParameters:
        """Return the resolved focusing parameters ("auto" (0) from the theory), once per run
        (again after an auto-calibration)."""
        if self._run_parameters is None:
            snr = self.auto_snr if self.auto_snr is not None else self.snr
            self._run_parameters = resolve_parameters(
                self.calibration(), str(self.method), snr=snr, delta=self.delta,
                learning_rate=self.learning_rate, eps=float(self.eps),
                max_step_um=float(self.max_step), **self.KNOWLEDGE)
        return self._run_parameters

    def auto_calibrate(self) -> None:
        """Measure I_max, background, SNR and the PSF sigma per axis at the current position
        (:func:`~find_plugin.procedures.autocalibrate.autocalibrate_detailed`: a background
        trace beside the emitter, three line scans, an in-focus trace), inside the bounding box;
        the sigma parameters are the first guess. Later calibration()/find_parameters() use it.
        """
        from ..loops.autocalibrate import autocalibrate_detailed

        assert self.hardware is not None and self._start_um is not None
        half = float(self.box_half_size)
        box = SafeStage(self.hardware.stage, box_lower_um=self._start_um - half,
                        box_upper_um=self._start_um + half, max_step_um=2 * half * 3**0.5)
        guess = (float(self.sigma_x), float(self.sigma_y), float(self.sigma_z))
        result = autocalibrate_detailed(box, self.hardware.counter, dwell_s=float(self.dwell),
                                        sigma_guess_um=guess, should_stop=self.should_stop)
        self.auto_calibration = result.calibration
        self.auto_snr = float(result.snr)
        self._run_parameters = None
        cal = result.calibration
        log.info("auto-calibrated in %.0f measurements: sigma %s µm, I_max %.4g cps, "
                 "background %.4g cps, SNR %.3g", result.measurements,
                 fmt_um(cal.sigma_um), cal.peak_rate_cps, cal.background_cps, self.auto_snr)
        self._record_parameters()

    def _record_parameters(self) -> None:
        p = self.run_parameters()
        self.delta_used, self.snr_used = p.delta, p.snr
        self.learning_rate_used = p.learning_rate if p.learning_rate is not None else 0.0

    def clock(self):
        """Return the clock of the run (the simulator's, else None for wall-clock time)."""
        return self.hardware.clock if self.hardware is not None else None

    def open(self) -> Hardware:
        """Open the hardware from the parameters (validated first)."""
        return open_hardware(str(self.stage_address), str(self.counter_address),
                             scenario=str(self.scenario), seed=int(self.seed),
                             realtime=bool(self.realtime))

    # -- lifecycle ----------------------------------------------------------------------
    def prepare(self) -> None:
        """Validate, open the hardware and check all that needs it, before any file is made.

        The headless runner calls this before it creates the Results file, so that a bad value,
        a device that cannot be opened (:class:`~find_plugin.hardware.OpenError`), a servo that
        is off or a position outside the stage travel leaves no file behind; ``startup()``
        calls it when it has not run yet (the windows). Reads the travel limits
        (:attr:`travel_um`, µm) and runs :meth:`_prepare_more`. On failure the hardware is
        closed again (kept as ``closed_hardware``) and the error raised. Nothing moves here.
        """
        if self.hardware is not None:
            return
        self.validate()  # one clear ValueError before anything is opened or moved
        self.run_parameters()
        hw = self.open()
        self.hardware = hw
        try:
            servo = self._ask_stage(hw, "SVO?", hw.stage.servo_on)
            if not servo:
                raise HardwareError(
                    f"stage {self.stage_address}: the closed-loop servo is off; switch it on "
                    "(SVO) first: find-plugin never moves an open-loop stage")
            lower, upper = self._ask_stage(hw, "TMN?/TMX?", hw.stage.limits_um)
            self.travel_um = (np.asarray(lower, dtype=float), np.asarray(upper, dtype=float))
            self._prepare_more()
        except BaseException:
            self.release_hardware()
            raise

    def _ask_stage(self, hw: Hardware, what: str, query):
        """Return ``query()``; a device that cannot answer it becomes an OpenError."""
        try:
            return query()
        except (HardwareError, ValueError):
            raise
        except Exception as exc:  # noqa: BLE001 - the stage is not usable: say so in one line
            raise OpenError("stage", str(self.stage_address),
                            f"it did not answer {what} ({' '.join(str(exc).split())})",
                            "check the controller and its address") from exc

    def _prepare_more(self) -> None:
        """Subclass hook of :meth:`prepare`: checks against the opened hardware (travel)."""

    def release_hardware(self) -> None:
        """Close the hardware opened by :meth:`prepare` without moving (a run that never
        started); kept as ``closed_hardware``."""
        hw, self.hardware = self.hardware, None
        if hw is not None:
            self.closed_hardware = hw
            hw.close()

    def startup(self) -> None:
        """Prepare (validate and open) unless done, and record where the run starts."""
        self.prepare()
        assert self.hardware is not None
        self._start_um = np.asarray(self.hardware.stage.target_um(), dtype=float)
        self._safe_um = self._start_um.copy()
        self.hardware_used = (
            f"simulated scenario {self.scenario} seed {self.seed}"
            if self.hardware.microscope is not None
            else f"stage {self.stage_address} counter {self.counter_address}")
        self.start_position = fmt_um(self._start_um)
        self._record_parameters()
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
                log.info("returned to the safe position %s µm", fmt_um(self._safe_um))
        except Exception:  # noqa: BLE001 - shutdown must still close the instruments
            log.exception("could not halt / return to the safe position")
        finally:
            hw.close()
