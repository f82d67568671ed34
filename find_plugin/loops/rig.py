"""What every hardware loop shares: its setup, one iteration on hardware, and one fault ladder.

- :func:`make_rig`: the stage and counter wrapped in the safety layer (a bounding box around
  the start, the step cap of the resolved parameters, the detector's maximum rate), the clock
  and the parameters, built once per run.
- :class:`FindLoop`: one iteration of a method's core :class:`~find_plugin.core.Focuser` (N = 1)
  on hardware: ask for sample positions, move, wait on target, count, normalise through the
  :class:`~find_plugin.core.Calibration` (the only unit conversion), tell, and measure at the
  new centre when the method wants it. Positions in the core are normalised per axis and
  relative to the start.
- :func:`guarded`: runs a loop body and turns every exception a run can meet into a typed
  :class:`Halt` after leaving the stage safe (halted; after a detector overload or an
  unexpected error, back at the last safe position).

Positions in µm, rates in counts/s, times in s.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..core import Calibration
from ..core.methods import Method
from ..core.parameters import RunParameters
from ..instruments.interfaces import Counter, Stage
from .options import RunOptions
from .outcome import Ending, Status
from .recovery import InstrumentFault
from .safety import DetectorOverload, MotionRefused, SafeCounter, SafeStage, ServoOff, halt_quietly

log = logging.getLogger(__name__)


class FocusError(RuntimeError):
    """A focusing run could not continue (e.g. the stage never settled); carries the reason."""


class Stopped(Exception):
    """should_stop() became true."""


class EstimateOutside(Exception):
    """A model-based method's estimate of the emitter left the bounding box or the travel.

    ``where``: the limit and the estimate's coordinate (for people); ``seen_cps``: the
    brightest sample's rate (counts/s) when a sample saw an emitter's light, so the peak may lie
    beyond the box; None when none did: no emitter in the region the run may search."""

    def __init__(self, where: str, seen_cps: float | None = None) -> None:
        self.where, self.seen_cps = where, seen_cps
        left = f"the emitter estimate left the region the run may search ({where})"
        if seen_cps is None:
            super().__init__(f"{left}: no emitter there")
        else:
            super().__init__(f"{left}, though a sample saw {seen_cps / 1e3:.3g} kcps: the "
                             f"emitter's peak may lie beyond the box (widen the bounding box, "
                             f"or check the start's depth)")


@dataclass(frozen=True)
class Halt:
    """How a run was cut short: the typed ``ending``, a ``reason`` for people, and the
    hardware-state ``fault`` (servo off, a failed recovery) that a survey must stop on."""

    ending: Ending
    reason: str
    fault: BaseException | None = None
    status: Status | None = None  # the status this halt implies, when it implies one


@dataclass
class Rig:
    """The hardware of one run behind the safety layer, its parameters and its clock."""

    safe: SafeStage
    counter: SafeCounter
    calibration: Calibration
    params: RunParameters
    start_um: np.ndarray
    should_stop: Callable[[], bool]
    settle_timeout_s: float
    now: Callable[[], float]

    def loop(self, centre_um=None, params: RunParameters | None = None) -> FindLoop:
        """Return a new :class:`FindLoop` (a fresh method: the run's, or that of ``params``)
        centred at ``centre_um`` (default: the start)."""
        centre = self.start_um if centre_um is None else np.asarray(centre_um, dtype=float)
        params = self.params if params is None else params
        method = params.build()
        focuser = method.focuser(self.calibration.to_normalised(centre - self.start_um),
                                 max_step=params.max_step_um,
                                 step_scale=self.calibration.sigma, keep_trajectory=False)
        return FindLoop(self, method, focuser, params)


def make_rig(stage: Stage, counter: Counter, calibration: Calibration, params: RunParameters,
             options: RunOptions) -> Rig:
    """Wrap ``stage``/``counter`` for one run starting at the stage's current target: the
    options' bounding box around it, the detector's maximum rate, stop predicate, settle
    timeout and clock."""
    start = np.asarray(stage.target_um(), dtype=float)
    safe = SafeStage.around(stage, start, options.bounding_box_um, params.move_cap_um)
    return Rig(safe=safe, counter=SafeCounter(counter, options.max_rate_cps),
               calibration=calibration, params=params, start_um=start,
               should_stop=options.should_stop, settle_timeout_s=options.settle_timeout_s,
               now=options.now())


class FindLoop:
    """One method iteration on hardware (see the module docstring)."""

    def __init__(self, rig: Rig, method: Method, focuser,
                 params: RunParameters | None = None) -> None:
        self.rig = rig
        self.params = rig.params if params is None else params
        self.method = method
        self.wants_centre = method.wants_centre
        self.focuser = focuser
        self.measurements = 0  # dwells counted so far (samples and centre measurements)
        self.measured_um = np.full(3, np.nan)  # where the last sample was measured, µm

    def centre_um(self) -> np.ndarray:
        """Get the focuser's current centre in µm."""
        return self.rig.start_um + self.rig.calibration.to_um(self.focuser.position[0])

    def measure_at(self, position_um: np.ndarray) -> float:
        """Move (in capped steps when further than the step cap, e.g. to a sample a model-based
        method placed around a new estimate), wait on target and count; raises Stopped when
        should_stop() is true."""
        rig = self.rig
        if rig.should_stop():
            raise Stopped
        target = np.asarray(position_um, dtype=float)
        far = np.linalg.norm(target - rig.safe.target_um()) > rig.safe.max_step_um
        if far:
            arrived = rig.safe.travel_to_um(target, rig.should_stop, rig.settle_timeout_s)
        else:
            rig.safe.move_to_um(target)
            arrived = rig.safe.wait_on_target(rig.settle_timeout_s, rig.should_stop)
        if not arrived:
            if rig.should_stop():
                raise Stopped
            raise FocusError(f"stage not on target within {rig.settle_timeout_s} s at "
                             f"{np.round(target, 4).tolist()} µm")
        self.measurements += 1
        return float(rig.counter.rate_cps(rig.calibration.dwell_s))

    def evidence(self, sample_rates, centre_rate: float) -> np.ndarray:
        """Return each measurement's evidence that the emitter is there, in units of its peak:
        the normalised rates of the samples and the centre; for a method that places its
        samples delta from its estimate (no centre measurement), the amplitude each sample
        implies (its intensity over exp(-delta^2 / 2))."""
        cal = self.rig.calibration
        samples = cal.normalise_rate(np.asarray(sample_rates, dtype=float))
        if self.wants_centre:
            return np.append(samples, float(cal.normalise_rate(centre_rate)))
        delta = float(np.max(np.asarray(self.params.delta)))
        return samples / np.exp(-0.5 * delta**2)

    def posterior_um(self, zone) -> tuple[np.ndarray, np.ndarray, float] | None:
        """Return the method's (estimate µm (3,), 1-sigma per axis µm (3,), posterior
        probability that the estimate is in ``zone``, the PSF width known to the method's
        ``sigma_spread``), or None without an estimate."""
        post = self.method.posterior()
        if post is None:
            return None
        estimate, cov = post
        cal = self.rig.calibration
        spread = self.method.sigma_spread
        p = float(zone.probability_inside(np.zeros_like(estimate), cov, spread)[0])
        sd = cal.to_um(np.sqrt(np.maximum(np.diagonal(cov[0]), 0.0)))
        return self.rig.start_um + cal.to_um(estimate[0]), sd, p

    def measure_centre(self) -> float:
        """Move to the centre and return its rate (counts/s)."""
        return self.measure_at(self.centre_um())

    def iterate(self) -> tuple[np.ndarray, float, float]:
        """Run one iteration; return (sample rates cps, step µm, centre rate cps: NaN when the
        method takes no centre measurement)."""
        cal = self.rig.calibration
        samples = self.rig.start_um + cal.to_um(self.focuser.ask()[0])
        estimate = self.method.estimate
        if not self.wants_centre and estimate is not None:  # is the estimate still in reach?
            try:
                self.rig.safe.check_target_only(self.rig.start_um + cal.to_um(estimate[0]))
            except MotionRefused as exc:
                raise EstimateOutside(f"{exc.reason}: axis {exc.axis} at "
                                      f"{exc.value_um:.4g} µm") from exc
        measured = samples
        if not self.wants_centre:  # a model-based method fits where the samples really were:
            lower, upper = self.rig.safe.limits_um()  # one outside the box is measured at its edge
            measured = np.clip(samples, lower, upper)
        rates = np.array([self.measure_at(p) for p in measured])
        self.measured_um = measured[-1].copy()  # where the (last) sample was measured, µm
        step = self.focuser.tell(cal.normalise_rate(rates)[None, :],
                                 measured_at=cal.to_normalised(measured - self.rig.start_um)[None])
        step_um = float(np.linalg.norm(cal.to_um(step[0])))
        centre_rate = self.measure_centre() if self.wants_centre else float("nan")
        return rates, step_um, centre_rate


def guarded(rig: Rig, body: Callable[[], object]) -> Halt | None:
    """Run ``body()``; return None when it returns, else the :class:`Halt` it ended with.

    Every expected exception leaves the stage halted (after a detector overload: back at the
    last safe position, counting stopped); anything unexpected halts, retreats and re-raises.
    """
    safe = rig.safe
    try:
        body()
        return None
    except Stopped:
        halt_quietly(safe)
        return Halt(Ending.STOPPED, "stopped")
    except EstimateOutside as exc:
        halt_quietly(safe)
        return Halt(Ending.EMITTER, str(exc), status=Status.NOT_FOUND)
    except DetectorOverload as exc:
        safe.retreat(rig.settle_timeout_s)
        return Halt(Ending.DETECTOR_OVERLOAD, str(exc))
    except ServoOff as exc:
        halt_quietly(safe)
        return Halt(Ending.SERVO_OFF, str(exc), exc)
    except MotionRefused as exc:
        halt_quietly(safe)
        return Halt(Ending.MOTION_REFUSED, str(exc))
    except FocusError as exc:
        halt_quietly(safe)
        return Halt(Ending.NOT_SETTLED, str(exc))
    except InstrumentFault as exc:
        halt_quietly(safe)
        return Halt(Ending.HARDWARE_FAULT, f"hardware fault: {exc}", exc)
    except BaseException:
        if halt_quietly(safe):
            safe.retreat(rig.settle_timeout_s)
        raise
