"""The shared base of the FiND procedures: parameters, validation hooks and the lifecycle.

:class:`FindProcedure` holds what every FiND procedure shares: hardware parameters (opened in
``startup()``, never in ``__init__``, which PyMeasure calls in the GUI thread every few
seconds), calibration and focusing parameters (the method by name, delta and lambda "auto"
from the theory), and a ``shutdown()`` that always halts and leaves the stage at a known safe
position before closing both instruments.

Calibration rule (:meth:`FindProcedure.calibration`): a value given wins; "auto" (Sigma and
I_max 0, Background -1, the defaults) means on the simulator the scenario's own value (what a
user who calibrated that sample would have, :func:`~find_plugin.sim.scenarios.
scenario_calibration`), on real hardware the built-in defaults (the paper's sigma 0.12, 0.10,
0.37 µm, I_max 200 kcps, background 1100 cps); an auto-calibration replaces all of them. The
CSV's "Calibration" metadata says which values were used and where each came from.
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
    check_addresses,
    open_hardware,
)
from ..loops.options import AutoCalibrationOptions
from ..loops.safety import SafeStage
from ..sim.optics import DEFAULT_PSF, psf_names
from ..sim.scenarios import make_scenario, scenario_calibration, scenario_names
from .validation import AutoFloatParameter, ParameterError, validate_parameter

log = logging.getLogger(__name__)

#: Scenario names offered by the procedures (those of the simulator).
SCENARIOS = scenario_names()
#: The calibration "auto" means on real hardware (the paper's sigma; counts/s; dwell: the run's).
HARDWARE_DEFAULTS = Calibration(sigma_um=PAPER_SIGMA_UM, peak_rate_cps=200e3,
                                background_cps=1100.0)
#: The parameter values that mean "auto" (see the module docstring).
AUTO_VALUES = {"sigma_x": 0.0, "sigma_y": 0.0, "sigma_z": 0.0, "peak_rate": 0.0,
               "background": -1.0}
_AUTO_TEXT = ("auto: the scenario's on the simulator, {hw} on real hardware; or a value in "
              "{lo:g}..{hi:g} {unit}")


def fmt_um(p) -> str:
    """Return (x, y, z) µm as text for metadata and logs."""
    return "(" + ", ".join(f"{float(v):.6f}" for v in p) + ")"



def _sigma_parameter(axis: str, hardware_default: str) -> AutoFloatParameter:
    """Return the PSF sigma parameter of one axis (µm; 0 = auto, written "auto")."""
    return AutoFloatParameter(f"Sigma {axis}", units="um", default=0.0, minimum=0.0,
                              maximum=10.0, auto_value=0.0, auto_text="auto",
                              description="PSF sigma; 0 = " + _AUTO_TEXT.format(
                                  hw=hardware_default, lo=1e-3, hi=10, unit="um"))

class FindProcedure(Procedure):
    """Shared parameters and lifecycle of the FiND procedures (not queued by itself)."""

    # -- hardware -----------------------------------------------------------------------
    stage_address = Parameter("Stage address", default=SIMULATED,
                              description="'simulated' or the E-727 address "
                                          "(socket://host:50000, /dev/ttyUSB0, VISA resource)")
    counter_address = Parameter("Counter address", default=SIMULATED,
                                description="'simulated' or the photon counter's address")
    scenario = ListParameter("Scenario", choices=SCENARIOS, default="default")
    psf = ListParameter("PSF", choices=psf_names(), default=DEFAULT_PSF,
                        description="simulator: the PSF the sample is seen through (gaussian: "
                                    "the scenario's own; others: vectorial presets, docs/psf.md)")
    seed = IntegerParameter("Seed", default=0, minimum=0, maximum=2**31 - 1)
    realtime = BooleanParameter("Real-time simulation", default=False)
    # -- calibration --------------------------------------------------------------------
    # "auto" (0, or -1 for the background) is written "auto" in the CSV header, not as a number
    sigma_x = _sigma_parameter("x", "0.12 um")
    sigma_y = _sigma_parameter("y", "0.10 um")
    sigma_z = _sigma_parameter("z", "0.37 um")
    peak_rate = AutoFloatParameter("I_max", units="cps", default=0.0, minimum=0.0, maximum=1e8,
                                   auto_value=0.0, auto_text="auto",
                                   description="peak rate above background; 0 = " + _AUTO_TEXT
                                   .format(hw="200000 cps", lo=1, hi=1e8, unit="cps"))
    background = AutoFloatParameter("Background", units="cps", default=-1.0, minimum=-1.0,
                                    maximum=1e8, auto_value=-1.0, auto_text="auto",
                                    description="-1 = " + _AUTO_TEXT.format(
                                        hw="1100 cps", lo=0, hi=1e8, unit="cps"))
    snr = AutoFloatParameter("SNR", default=0.0, minimum=0.0, maximum=1e6, auto_value=0.0,
                             auto_text="auto",
                             description="assumed SNR per dwell (0: from the calibration's "
                                         "counts, shot noise on the background)")
    # -- focusing ----------------------------------------------------------------------
    method = ListParameter("Method", choices=method_names(), default=DEFAULT_METHOD,
                           description="focusing method (find-plugin's registry)")
    delta = AutoFloatParameter("Delta", default=0.0, minimum=0.0, maximum=5.0, auto_value=0.0,
                               auto_text="auto",
                               description="normalised step size; 0 = auto from the theory")
    learning_rate = AutoFloatParameter("Learning rate", default=0.0, minimum=0.0, maximum=100.0,
                                       auto_value=0.0, auto_text="auto",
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
    learning_rate_used = Metadata("Learning rate used", default="-")  # "none": no such rate
    snr_used = Metadata("SNR used", default=0.0, fmt="%.6g")
    calibration_used = Metadata("Calibration", default="unknown")
    sigma_used = Metadata("Sigma used (um)", default="unknown")
    peak_rate_used = Metadata("I_max used (cps)", default=0.0, fmt="%.6g")
    background_used = Metadata("Background used (cps)", default=0.0, fmt="%.6g")
    psf_profile = Metadata("PSF profile", default="-")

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
        self._scenario_cache: tuple[tuple[str, int, str], object] | None = None
        self.auto_result = None  # the AutoCalibrationResult of auto_calibrate()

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
        check_addresses(str(self.stage_address), str(self.counter_address),
                        "Stage address (stage_address)", "Counter address (counter_address)")
        self._check_calibration_values()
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

    def _check_calibration_values(self) -> None:
        """A calibration value is "auto" or inside its range (ParameterError naming it)."""
        ranges = {"sigma_x": (1e-3, 10.0), "sigma_y": (1e-3, 10.0), "sigma_z": (1e-3, 10.0),
                  "peak_rate": (1.0, 1e8), "background": (0.0, 1e8)}
        for name, (lo, hi) in ranges.items():
            value = float(getattr(self, name))
            if value != AUTO_VALUES[name] and not lo <= value <= hi:
                parameter = self._parameters[name]
                raise ParameterError(name, parameter.name, value,
                                     f"{AUTO_VALUES[name]:g} ({parameter.description})")

    def is_simulated(self) -> bool:
        """Return whether the run's addresses are the simulator's."""
        return str(self.stage_address).strip().lower() == SIMULATED

    def simulated_scenario(self):
        """Return the simulator's Scenario of this run (the opened microscope's, else built
        from the Scenario and Seed parameters, cached); None on real hardware."""
        if not self.is_simulated():
            return None
        hw = self.hardware
        if hw is not None and hw.microscope is not None:
            return hw.microscope.scenario
        key = (str(self.scenario), int(self.seed), str(self.psf))
        if self._scenario_cache is None or self._scenario_cache[0] != key:
            self._scenario_cache = (key, make_scenario(*key))
        return self._scenario_cache[1]

    def calibration_sources(self) -> tuple[Calibration, dict[str, str]]:
        """Return the calibration of the run and, per value (sigma, I_max, background), where
        it came from: "auto-calibration", "given", "scenario <name>" or "default" (module
        docstring)."""
        dwell = float(self.dwell)
        if self.auto_calibration is not None:
            return self.auto_calibration, dict.fromkeys(("sigma", "I_max", "background"),
                                                        "auto-calibration")
        scenario = self.simulated_scenario()
        if scenario is not None:
            base, origin = scenario_calibration(scenario, dwell), f"scenario {scenario.name}"
        else:
            base, origin = HARDWARE_DEFAULTS, "default"
        sigma_given = [float(getattr(self, f"sigma_{a}")) for a in "xyz"]
        sigma = tuple(v if v != AUTO_VALUES["sigma_x"] else d
                      for v, d in zip(sigma_given, base.sigma_um, strict=True))
        peak, background = float(self.peak_rate), float(self.background)
        given = {"sigma": sigma_given != [AUTO_VALUES["sigma_x"]] * 3,
                 "I_max": peak != AUTO_VALUES["peak_rate"],
                 "background": background != AUTO_VALUES["background"]}
        sources = {k: ("given" if v else origin) for k, v in given.items()}
        if given["sigma"] and AUTO_VALUES["sigma_x"] in sigma_given:
            sources["sigma"] = f"given, else {origin}"
        cal = Calibration(sigma_um=sigma,
                          peak_rate_cps=peak if given["I_max"] else base.peak_rate_cps,
                          background_cps=background if given["background"]
                          else base.background_cps, dwell_s=dwell)
        return cal, sources

    def calibration(self) -> Calibration:
        """Return the Calibration: auto-calibrated when that ran, else the values given, the
        rest "auto" (the scenario's on the simulator, the defaults on hardware)."""
        return self.calibration_sources()[0]

    def calibration_text(self) -> str:
        """Return the calibration used and where each value came from, in one line."""
        cal, src = self.calibration_sources()
        sigma = ", ".join(f"{v:.4g}" for v in cal.sigma_um)
        return (f"sigma ({sigma}) um [{src['sigma']}], I_max {cal.peak_rate_cps:.6g} cps "
                f"[{src['I_max']}], background {cal.background_cps:.6g} cps "
                f"[{src['background']}], dwell {cal.dwell_s:.6g} s")

    def run_parameters(self) -> RunParameters:
        """Return the resolved focusing parameters ("auto" (0) from the theory), once per run
        (again after an auto-calibration)."""
        if self._run_parameters is None:
            # after an auto-calibration its measured SNR replaces the SNR parameter; it reaches
            # only the methods that choose their parameters from an SNR (the model-based ones
            # keep the photon counts of the measured calibration): resolve_parameters
            snr = 0.0 if self.auto_snr is not None else self.snr
            self._run_parameters = resolve_parameters(
                self.calibration(), str(self.method), snr=snr, delta=self.delta,
                learning_rate=self.learning_rate, eps=float(self.eps),
                max_step_um=float(self.max_step), measured_snr=self.auto_snr, **self.KNOWLEDGE)
        return self._run_parameters

    def auto_calibrate(self) -> None:
        """Measure I_max, background, SNR and the PSF sigma per axis at the current position
        (:func:`~find_plugin.loops.autocalibrate.autocalibrate_detailed`: a background
        trace beside the emitter, three line scans, an in-focus trace), inside the bounding box;
        the calibration's sigma (given, or the scenario's / the default) is the first guess.
        Later :meth:`calibration` and :meth:`run_parameters` use it; the measured profiles are
        logged, kept in :attr:`auto_result` and the CSV's "PSF profile", and a profile the
        Gaussian does not describe is a warning.
        """
        from ..loops.autocalibrate import autocalibrate_detailed

        assert self.hardware is not None and self._start_um is not None
        half = float(self.box_half_size)
        box = SafeStage(self.hardware.stage, box_lower_um=self._start_um - half,
                        box_upper_um=self._start_um + half, max_step_um=2 * half * 3**0.5)
        guess = self.calibration().sigma_um
        result = autocalibrate_detailed(box, self.hardware.counter, AutoCalibrationOptions(
            dwell_s=float(self.dwell), sigma_guess_um=guess, should_stop=self.should_stop))
        self.auto_result = result
        self.auto_calibration = result.calibration
        self.auto_snr = float(result.snr)
        self._run_parameters = None
        cal = result.calibration
        log.info("auto-calibrated in %.0f measurements: sigma %s µm, I_max %.4g cps, "
                 "background %.4g cps, SNR %.3g", result.measurements,
                 fmt_um(cal.sigma_um), cal.peak_rate_cps, cal.background_cps, self.auto_snr)
        log.info("auto-calibration profiles (noise %.2fx Poisson): %s", result.noise_factor,
                 result.profile_text())
        self.psf_profile = (result.profile_text("um") + "; " + (
            result.model_mismatch or "the Gaussian model fits every profile"))
        if result.model_mismatch:
            log.warning("auto-calibration: %s", result.model_mismatch)
        self._record_parameters()

    def _record_parameters(self) -> None:
        p = self.run_parameters()
        self.delta_used, self.snr_used = p.delta, p.snr
        self.learning_rate_used = (f"{p.learning_rate:.6g}" if p.learning_rate is not None
                                   else "none")
        cal = self.calibration()
        self.calibration_used = self.calibration_text()
        self.sigma_used = fmt_um(cal.sigma_um)
        self.peak_rate_used, self.background_used = cal.peak_rate_cps, cal.background_cps
        log.info("calibration: %s", self.calibration_used)

    def clock(self):
        """Return the clock of the run (the simulator's, else None for wall-clock time)."""
        return self.hardware.clock if self.hardware is not None else None

    def open(self) -> Hardware:
        """Open the hardware from the parameters (validated first)."""
        return open_hardware(str(self.stage_address), str(self.counter_address),
                             scenario=str(self.scenario), seed=int(self.seed),
                             realtime=bool(self.realtime), psf=str(self.psf))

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
            + (f" psf {self.psf}" if str(self.psf) != DEFAULT_PSF else "")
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
