"""FiND focusing on hardware: the one public entry, :func:`focus`.

A small loop around the core :class:`~find_plugin.core.Focuser` (N = 1): ask for six sample
positions, move a :class:`~.safety.SafeStage` to each, count, normalise through the
:class:`~find_plugin.core.Calibration` (the only unit conversion), tell, move to the new centre
and measure there. Positions in the core are normalised per axis and relative to the start.

In-zone estimator (hardware cannot see the emitter): the centre's normalised intensity averaged
over the last ``zone_window`` iterations (a full window, the start counting as iteration 0) is
>= 1 - eps. Inside the target zone the noiseless intensity is >= exp(-eps) ~ 1 - eps, so the
window mean estimates "inside" with a noise of 1 / (SNR sqrt(zone_window)).
"""

from __future__ import annotations

import logging
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ..core import Calibration, Focuser, TargetZone, optimal_parameters
from ..instruments.interfaces import Counter, Stage
from . import columns as C
from .recovery import InstrumentFault
from .safety import (
    DetectorOverload,
    MotionRefused,
    SafeCounter,
    SafeStage,
    ServoOff,
    halt_quietly,
    travel_quietly,
)

log = logging.getLogger(__name__)

#: Outcome statuses (the CSV "Outcome"/"Status" values).
FOCUSED = "focused"
NOT_FOCUSED = "not focused"
BLEACHED = "bleached"
LOST = "lost"
NOT_FOUND = "not found"
ERROR = "error"


class FocusError(RuntimeError):
    """A focusing run could not continue (e.g. the stage never settled); carries the reason."""


@dataclass
class FocusOutcome:
    """Result of one :func:`focus` run (positions µm, rates counts/s, times s).

    ``status``: focused / not focused / bleached / lost / not found / error; ``reason`` says
    why a run did not focus (max iterations, stopped, detector overload, motion refused,
    hardware fault, ...). ``fault``: the hardware-state exception that ended the run (an
    :class:`~.recovery.InstrumentFault` after a failed recovery, or servo off), else None: a
    caller running many emitters should stop, not go on to the next one.
    ``t_focus``: first iteration flagged in zone (-1: never). ``trajectory_um`` (T+1, 3) and
    ``centre_rates_cps`` (T+1,) are the centre position and rate at iterations 0..T.
    """

    status: str
    reason: str
    t_focus: int
    iterations: int
    start_um: np.ndarray
    final_um: np.ndarray
    best_um: np.ndarray
    best_intensity: float
    final_intensity: float
    delta: float
    learning_rate: float
    elapsed_s: float
    trajectory_um: np.ndarray = field(repr=False)
    centre_rates_cps: np.ndarray = field(repr=False)
    times_s: np.ndarray = field(repr=False)
    fault: BaseException | None = field(default=None, repr=False)

    @property
    def focused(self) -> bool:
        """Get whether the run ended focused."""
        return self.status == FOCUSED

    def summary(self) -> str:
        """Return a one-line human summary."""
        x, y, z = self.final_um
        why = "" if self.focused else f" ({self.reason})"
        return (f"{self.status}{why} after {self.iterations} iterations, t_focus={self.t_focus}, "
                f"final position ({x:.4f}, {y:.4f}, {z:.4f}) µm, intensity "
                f"{self.final_intensity:.3f}")


def resolve_find_parameters(calibration: Calibration, delta=None, learning_rate=None,
                            snr=None, eps: float = 0.1) -> tuple[float, float, float]:
    """Return (delta, learning_rate, snr) in per-axis normalised units.

    ``None``, 0 or "auto" picks the theory's optimum (core.theory.optimal_parameters) for ``snr``
    (default: the calibration's shot-noise SNR), applied as one scalar in per-axis-normalised
    coordinates.
    """
    def auto(v) -> bool:
        return v is None or (isinstance(v, str) and v.strip().lower() == "auto") or v == 0

    snr_value = calibration.shot_noise_snr if auto(snr) else float(snr)
    if not snr_value > 0:
        raise ValueError(f"snr must be > 0, got {snr!r}")
    if auto(delta) or auto(learning_rate):
        opt = optimal_parameters(snr_value, eps)
    d = opt.delta if auto(delta) else float(delta)
    lam = opt.learning_rate if auto(learning_rate) else float(learning_rate)
    if not (np.isfinite(d) and d > 0):
        raise ValueError(f"delta must be > 0 (normalised), got {delta!r}")
    if not (np.isfinite(lam) and lam > 0):
        raise ValueError(f"learning_rate must be > 0 (normalised), got {learning_rate!r}")
    return float(d), float(lam), float(snr_value)


def move_cap_um(calibration: Calibration, delta: float, max_step_um: float) -> float:
    """Return the longest legitimate single move in one iteration (µm): step + 2 delta sigma."""
    return float(max_step_um + 2.0 * np.max(calibration.delta_um(delta)))


class FindLoop:
    """One FiND iteration on hardware, shared by :func:`focus` and tracking.

    The Focuser works in per-axis-normalised coordinates relative to ``origin_um``.
    """

    def __init__(self, stage: SafeStage, counter: Counter, calibration: Calibration,
                 focuser: Focuser, origin_um: np.ndarray, should_stop: Callable[[], bool],
                 settle_timeout_s: float = 0.5) -> None:
        self.stage = stage
        self.counter = counter
        self.calibration = calibration
        self.focuser = focuser
        self.origin_um = np.asarray(origin_um, dtype=float)
        self.should_stop = should_stop
        self.settle_timeout_s = float(settle_timeout_s)
        self.stopped = False

    def centre_um(self) -> np.ndarray:
        """Get the focuser's current centre in µm."""
        return self.origin_um + self.calibration.to_um(self.focuser.position[0])

    def _measure_at(self, position_um: np.ndarray) -> float | None:
        """Move, wait on target, count; None when stopped."""
        if self.should_stop():
            self.stopped = True
            return None
        self.stage.move_to_um(position_um)
        if not self.stage.wait_on_target(self.settle_timeout_s, self.should_stop):
            if self.should_stop():
                self.stopped = True
                return None
            raise FocusError(f"stage not on target within {self.settle_timeout_s} s at "
                             f"{np.round(position_um, 4).tolist()} µm")
        return float(self.counter.rate_cps(self.calibration.dwell_s))

    def measure_centre(self) -> float | None:
        """Move to the centre and return its rate (counts/s); None when stopped."""
        return self._measure_at(self.centre_um())

    def iterate(self) -> tuple[np.ndarray, float, float] | None:
        """Run one iteration; return (six sample rates cps, step µm, centre rate cps) or None."""
        samples = self.origin_um + self.calibration.to_um(self.focuser.ask()[0])
        rates = np.empty(len(samples))
        for k, p in enumerate(samples):
            r = self._measure_at(p)
            if r is None:
                return None
            rates[k] = r
        step = self.focuser.tell(self.calibration.normalise_rate(rates)[None, :])
        step_um = float(np.linalg.norm(self.calibration.to_um(step[0])))
        centre_rate = self.measure_centre()
        if centre_rate is None:
            return None
        return rates, step_um, centre_rate


def _row(iteration: int, elapsed_s: float, centre_um, rate_cps: float, intensity: float,
         sample_rates, step_um: float, in_zone: bool, status: str) -> dict:
    row = {C.ITERATION: int(iteration), C.ELAPSED: float(elapsed_s),
           C.X: float(centre_um[0]), C.Y: float(centre_um[1]), C.Z: float(centre_um[2]),
           C.RATE: float(rate_cps), C.INTENSITY: float(intensity),
           C.STEP: float(step_um), C.IN_ZONE: float(in_zone), C.STATUS: status}
    for name, value in zip(C.SAMPLE_RATES, sample_rates, strict=True):
        row[name] = float(value)
    return row


def focus(
    stage: Stage,
    counter: Counter,
    calibration: Calibration,
    *,
    delta=None,
    learning_rate=None,
    snr=None,
    max_iterations: int = 60,
    eps: float = 0.1,
    bounding_box_um: float = 2.0,
    max_step_um: float = 0.5,
    max_rate_cps: float = 5e6,
    zone_window: int = 3,
    stop_when_focused: bool = True,
    lost_threshold: float | None = 0.3,
    lost_iterations: int = 5,
    should_stop: Callable[[], bool] = lambda: False,
    on_iteration: Callable[[dict], object] | None = None,
    settle_timeout_s: float = 0.5,
    clock=None,
) -> FocusOutcome:
    """Focus on the emitter near the stage's current target with FiND.

    Args:
        stage, counter: any Stage / Counter (wrapped here in SafeStage / SafeCounter).
        calibration: PSF sigma per axis (µm), I_max and background (counts/s), dwell (s).
        delta, learning_rate: normalised FiND parameters; None/"auto" from the theory.
        snr: SNR used for "auto" (default: the calibration's shot-noise SNR).
        max_iterations: iterations before giving up (>= 1).
        eps: intensity tolerance of the target zone (0 < eps < 1).
        bounding_box_um: half-size (µm) of the box around the start no move may leave.
        max_step_um: cap (µm) on the centre's displacement per iteration.
        max_rate_cps: detector protection; above it the run stops (detector overload).
        zone_window: iterations averaged by the in-zone estimator.
        stop_when_focused: stop at the first iteration flagged in zone.
        lost_threshold: normalised intensity under which the emitter counts as lost when ALL
            seven measurements of an iteration (six samples and the centre) stay under it for
            ``lost_iterations`` iterations in a row (None: never declare lost). Using every
            measurement keeps a blinking emitter (off for a whole iteration only rarely) from
            being taken for a bleached one.
        should_stop: polled before every sample point; True ends the run ("stopped").
        on_iteration: called with one FOCUS_COLUMNS row (dict of floats) per iteration.
        settle_timeout_s: wait for on-target per move (s).
        clock: object with ``now()`` in s (default: time.monotonic).

    Returns a :class:`FocusOutcome`; a run that does not focus ends at the best position seen.
    """
    max_iterations = int(max_iterations)
    if max_iterations < 1:
        raise ValueError(f"max_iterations must be >= 1, got {max_iterations!r}")
    zone = TargetZone(eps)
    if int(zone_window) < 1:
        raise ValueError(f"zone_window must be >= 1, got {zone_window!r}")
    if not (np.isfinite(max_step_um) and max_step_um > 0):
        raise ValueError(f"max_step_um must be > 0 µm, got {max_step_um!r}")
    if lost_threshold is not None and not 0 < lost_threshold < 1:
        raise ValueError(f"lost_threshold must be in (0, 1) or None, got {lost_threshold!r}")
    d, lam, _ = resolve_find_parameters(calibration, delta, learning_rate, snr, zone.eps)
    now = clock.now if clock is not None else time.monotonic
    t0 = now()

    start = np.asarray(stage.target_um(), dtype=float)
    safe = SafeStage.around(stage, start, bounding_box_um, move_cap_um(calibration, d,
                                                                       max_step_um))
    safe_counter = SafeCounter(counter, max_rate_cps)
    focuser = Focuser(np.zeros(3), delta=d, learning_rate=lam, max_step=max_step_um,
                      step_scale=calibration.sigma, keep_trajectory=False)
    loop = FindLoop(safe, safe_counter, calibration, focuser, start, should_stop,
                    settle_timeout_s)

    trajectory = [start.copy()]
    rates: list[float] = []
    times: list[float] = []
    window: deque[float] = deque(maxlen=int(zone_window))
    best_um, best_i = start.copy(), -np.inf
    t_focus, status, reason = -1, NOT_FOCUSED, "max iterations"
    fault: BaseException | None = None
    low_run, peak_seen = 0, -np.inf
    iteration = 0

    def emit(sample_rates, step_um: float, in_zone: bool, label: str) -> None:
        if on_iteration is not None:
            rate = rates[-1]
            on_iteration(_row(iteration, times[-1] - t0, trajectory[-1], rate,
                              float(calibration.normalise_rate(rate)), sample_rates, step_um,
                              in_zone, label))

    try:
        rate0 = loop.measure_centre()
        if rate0 is None:
            raise _Stopped
        rates.append(rate0)
        times.append(now())
        window.append(float(calibration.normalise_rate(rate0)))
        emit([np.nan] * 6, 0.0, False, "start")
        while iteration < max_iterations:
            result = loop.iterate()
            if result is None:
                raise _Stopped
            sample_rates, step_um, centre_rate = result
            iteration += 1
            centre = loop.centre_um()
            trajectory.append(centre)
            rates.append(centre_rate)
            times.append(now())
            window.append(float(calibration.normalise_rate(centre_rate)))
            smoothed = float(np.mean(window))
            in_zone = len(window) == window.maxlen and smoothed >= 1.0 - zone.eps
            if smoothed > best_i and len(window) == window.maxlen:
                best_i, best_um = smoothed, centre.copy()
            signal = iteration_signal(calibration, sample_rates, centre_rate)
            peak_seen = max(peak_seen, signal)
            if in_zone and t_focus < 0:
                t_focus = iteration
                safe.mark_safe(centre)
            label = "in zone" if in_zone else "searching"
            if lost_threshold is not None:
                low_run = low_run + 1 if signal < lost_threshold else 0
                if low_run >= lost_iterations:
                    status, reason = _classify_loss(peak_seen, signal, lost_threshold)
                    label = status
            emit(sample_rates, step_um, in_zone, label)
            if status != NOT_FOCUSED:
                break
            if in_zone and stop_when_focused:
                status, reason = FOCUSED, ""
                break
        if status == NOT_FOCUSED and t_focus >= 0 and not stop_when_focused:
            status, reason = FOCUSED, ""
    except _Stopped:
        status, reason = NOT_FOCUSED, "stopped"
        halt_quietly(safe)
    except DetectorOverload as exc:
        # stop counting (nothing more is measured) and go back to the last safe position
        status, reason = NOT_FOCUSED, str(exc)
        safe.retreat(settle_timeout_s)
    except MotionRefused as exc:
        status, reason = NOT_FOCUSED, f"motion refused: {exc}"
        fault = exc if isinstance(exc, ServoOff) else None
        halt_quietly(safe)
    except FocusError as exc:
        status, reason = NOT_FOCUSED, str(exc)
        halt_quietly(safe)
    except InstrumentFault as exc:
        status, reason, fault = ERROR, f"hardware fault: {exc}", exc
        halt_quietly(safe)
    except BaseException:
        # anything unexpected: halt and go back to the last safe position, then re-raise
        if halt_quietly(safe):
            safe.retreat(settle_timeout_s)
        raise

    if status != FOCUSED and fault is None and not reason.startswith("detector overload"):
        if best_i == -np.inf and rates:
            best_um = start.copy()
        travel_quietly(safe, best_um, settle_timeout_s)
    final = safe.target_um()
    final_i = float(np.mean(window)) if window else float("nan")
    outcome = FocusOutcome(
        status=status, reason=reason, t_focus=int(t_focus), iterations=iteration,
        start_um=start, final_um=final, best_um=np.asarray(best_um, dtype=float),
        best_intensity=float(best_i) if np.isfinite(best_i) else float("nan"),
        final_intensity=final_i, delta=d, learning_rate=lam, elapsed_s=float(now() - t0),
        trajectory_um=np.array(trajectory), centre_rates_cps=np.array(rates),
        times_s=np.array(times) - t0, fault=fault)
    log.info("focus: %s", outcome.summary())
    return outcome


class _Stopped(Exception):
    """Internal: should_stop() became true."""


def iteration_signal(calibration: Calibration, sample_rates, centre_rate: float) -> float:
    """Return the highest normalised intensity of one iteration's seven measurements (six
    samples and the centre): the evidence that the emitter is still there and on."""
    rates = np.append(np.asarray(sample_rates, dtype=float), float(centre_rate))
    return float(np.max(calibration.normalise_rate(rates)))


def _classify_loss(peak_seen: float, smoothed: float, threshold: float) -> tuple[str, str]:
    """Return (status, reason) for an intensity that stayed under ``threshold``: ``peak_seen``
    the highest intensity seen in the run, ``smoothed`` the intensity now.

    From intensities alone a bleached emitter and one that left the focal volume at once look
    the same (background everywhere nearby): both are "bleached", the reason says so. "lost"
    keeps some signal (between background and the threshold); "not found" never had any.
    """
    if peak_seen >= 2.0 * threshold and smoothed < BACKGROUND_LEVEL:
        return BLEACHED, (f"intensity fell from {peak_seen:.2f} to background ({smoothed:.2f}): "
                          f"bleached (or gone from the focal volume)")
    if peak_seen >= threshold:
        return LOST, f"emitter lost: intensity stayed under {threshold:g} (now {smoothed:.2f})"
    return NOT_FOUND, f"intensity never reached {threshold:g} (best {peak_seen:.2f})"


#: Normalised intensity under which only background is seen (the emitter is not there).
BACKGROUND_LEVEL = 0.1


def retrospective_t_focus(trajectory_um, rates_cps, calibration: Calibration, peak_rate_cps,
                          eps: float = 0.1, n_average: int = 10) -> tuple[int, np.ndarray | None]:
    """Return (t_focus, emitter position estimate µm) as the paper's Methods do.

    The emitter location is estimated by averaging the centre positions of the ``n_average``
    iterations from the first one whose intensity, normalised to ``peak_rate_cps`` (above the
    calibration's background), exceeds 1 - eps; t_focus is the first iteration whose centre lies
    in the target zone around that estimate (-1 and None if the intensity never exceeds 1 - eps).
    """
    traj = np.asarray(trajectory_um, dtype=float)
    rates = np.asarray(rates_cps, dtype=float)
    if not peak_rate_cps > 0:
        return -1, None
    intensity = (rates - calibration.background_cps) / float(peak_rate_cps)
    zone = TargetZone(eps)
    above = np.flatnonzero(intensity >= 1.0 - zone.eps)
    if above.size == 0:
        return -1, None
    k0 = int(above[0])
    estimate = traj[k0:k0 + int(n_average)].mean(axis=0)
    offsets = calibration.to_normalised(traj - estimate)[:, None, :]
    return int(zone.t_focus(offsets)[0]), estimate
