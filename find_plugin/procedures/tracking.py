"""Continuous FiND tracking: :func:`track` keeps the focus on a drifting emitter.

Each iteration is the same :class:`~.focusing.FindLoop` iteration :func:`~.focusing.focus` uses
(the core Focuser's ask/tell, never a copied rule). The drift velocity (µm/s) is a least-squares
line through the centre positions of the last ``velocity_window_s`` seconds.

Emitter faults: an emitter whose intensity stays under ``lost_threshold`` for
``lost_iterations`` iterations (every measurement of an iteration under it, see
:func:`~.focusing.iteration_signal`, so that blinking is not taken for a loss) is re-focused
with :func:`~.focusing.focus`; after ``max_refocus`` re-focus attempts the run gives up with
status "bleached" (the intensity fell to background after the emitter had been seen), "lost"
(some signal left) or "not found" (never seen). Detector overload: stop counting, go back to the
last position that was in zone (or the start) and end with status "detector overload". A
hardware fault (a communication failure the recovery could not mend) ends the run with status
"error". Memory is bounded: nothing grows with the run's duration.
"""

from __future__ import annotations

import logging
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..core import Calibration, Focuser, TargetZone
from ..instruments.interfaces import Counter, Stage
from . import columns as C
from .focusing import (
    BLEACHED,
    ERROR,
    LOST,
    NOT_FOUND,
    FindLoop,
    FocusError,
    _classify_loss,
    focus,
    iteration_signal,
    move_cap_um,
    resolve_find_parameters,
)
from .recovery import InstrumentFault
from .safety import DetectorOverload, MotionRefused, SafeCounter, SafeStage, halt_quietly

log = logging.getLogger(__name__)

TRACKING = "tracking"
FINISHED = "finished"
STOPPED = "stopped"
REFOCUSING = "refocusing"


@dataclass
class TrackOutcome:
    """Summary of a :func:`track` run (µm, counts/s, s)."""

    status: str  # finished/stopped/lost/bleached/not found/detector overload/motion refused/error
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


class DriftEstimator:
    """Least-squares drift velocity (µm/s) over a sliding time window of positions."""

    def __init__(self, window_s: float = 30.0) -> None:
        if not window_s > 0:
            raise ValueError(f"velocity_window_s must be > 0 s, got {window_s!r}")
        self.window_s = float(window_s)
        self._t: deque[float] = deque()
        self._p: deque[np.ndarray] = deque()

    def add(self, t_s: float, position_um) -> np.ndarray:
        """Add a sample and return the current (3,) velocity estimate in µm/s (0 if < 3)."""
        self._t.append(float(t_s))
        self._p.append(np.asarray(position_um, dtype=float))
        while self._t and self._t[0] < t_s - self.window_s:
            self._t.popleft()
            self._p.popleft()
        return self.velocity()

    def velocity(self) -> np.ndarray:
        """Return the slope of position vs time per axis (µm/s)."""
        if len(self._t) < 3:
            return np.zeros(3)
        t = np.asarray(self._t)
        t = t - t.mean()
        denom = float(t @ t)
        if denom <= 0:
            return np.zeros(3)
        p = np.asarray(self._p)
        return (t @ (p - p.mean(axis=0))) / denom


def track(
    stage: Stage,
    counter: Counter,
    calibration: Calibration,
    duration_s: float,
    *,
    delta=None,
    learning_rate=None,
    snr=None,
    eps: float = 0.1,
    bounding_box_um: float = 10.0,
    max_step_um: float = 0.5,
    max_rate_cps: float = 5e6,
    lost_threshold: float = 0.3,
    lost_iterations: int = 5,
    max_refocus: int = 3,
    refocus_iterations: int = 60,
    intensity_window: int = 3,
    velocity_window_s: float = 30.0,
    should_stop: Callable[[], bool] = lambda: False,
    on_iteration: Callable[[dict], object] | None = None,
    settle_timeout_s: float = 0.5,
    clock=None,
) -> TrackOutcome:
    """Track the emitter near the stage's target for ``duration_s`` seconds (of ``clock``).

    Rows (TRACK_COLUMNS, floats except Status) go to ``on_iteration``; see the module docstring
    for the drift estimate and the lost-emitter rule. ``bounding_box_um`` is the half-size of
    the box around the start that tracking may never leave (drift included).
    """
    if not (np.isfinite(duration_s) and duration_s > 0):
        raise ValueError(f"duration_s must be > 0 s, got {duration_s!r}")
    if not 0 < lost_threshold < 1:
        raise ValueError(f"lost_threshold must be in (0, 1), got {lost_threshold!r}")
    if int(lost_iterations) < 1:
        raise ValueError(f"lost_iterations must be >= 1, got {lost_iterations!r}")
    if int(max_refocus) < 0:
        raise ValueError(f"max_refocus must be >= 0, got {max_refocus!r}")
    zone = TargetZone(eps)
    d, lam, snr_value = resolve_find_parameters(calibration, delta, learning_rate, snr, zone.eps)
    now = clock.now if clock is not None else time.monotonic
    t0 = now()
    start = np.asarray(stage.target_um(), dtype=float)
    safe = SafeStage.around(stage, start, bounding_box_um,
                            move_cap_um(calibration, d, max_step_um))
    safe_counter = SafeCounter(counter, max_rate_cps)
    drift = DriftEstimator(velocity_window_s)
    window: deque[float] = deque(maxlen=int(intensity_window))

    def new_loop(centre_um: np.ndarray) -> FindLoop:
        focuser = Focuser(calibration.to_normalised(centre_um - start), delta=d,
                          learning_rate=lam, max_step=max_step_um,
                          step_scale=calibration.sigma, keep_trajectory=False)
        return FindLoop(safe, safe_counter, calibration, focuser, start, should_stop,
                        settle_timeout_s)

    loop = new_loop(start)
    iteration, refocus_count, low_run = 0, 0, 0
    intensity_sum, n_intensity = 0.0, 0
    status, reason = FINISHED, ""
    velocity = np.zeros(3)
    peak_seen = -np.inf
    try:
        while now() - t0 < duration_s:
            result = loop.iterate()
            if result is None:
                status, reason = STOPPED, "stopped"
                break
            sample_rates, _, centre_rate = result
            iteration += 1
            centre = loop.centre_um()
            t = now()
            velocity = drift.add(t, centre)
            intensity = float(calibration.normalise_rate(centre_rate))
            window.append(intensity)
            intensity_sum += intensity
            n_intensity += 1
            smoothed = float(np.mean(window))
            signal = iteration_signal(calibration, sample_rates, centre_rate)
            peak_seen = max(peak_seen, signal)
            low_run = low_run + 1 if signal < lost_threshold else 0
            label = TRACKING
            if smoothed >= 1.0 - zone.eps:
                safe.mark_safe(centre)
            if low_run >= lost_iterations:
                if refocus_count < max_refocus:
                    label = REFOCUSING
                else:
                    label, why = _classify_loss(peak_seen, signal, lost_threshold)
            _emit(on_iteration, iteration, t - t0, centre, centre_rate, intensity, velocity,
                  refocus_count, label)
            if label in (LOST, BLEACHED, NOT_FOUND):
                status = label
                reason = (f"{why}; under {lost_threshold:g} for {lost_iterations} iterations "
                          f"after {refocus_count} re-focus")
                break
            if label == REFOCUSING:
                refocus_count += 1
                log.info("tracking: emitter lost, re-focus %d of %d", refocus_count, max_refocus)
                outcome = focus(safe, safe_counter, calibration, delta=d, learning_rate=lam,
                                snr=snr_value, eps=zone.eps, max_iterations=refocus_iterations,
                                bounding_box_um=bounding_box_um, max_step_um=max_step_um,
                                max_rate_cps=max_rate_cps, should_stop=should_stop,
                                settle_timeout_s=settle_timeout_s, clock=clock)
                if outcome.reason == "stopped":
                    status, reason = STOPPED, "stopped"
                    break
                if outcome.status == ERROR or outcome.fault is not None:
                    status, reason = ERROR, f"re-focus: {outcome.reason}"
                    break
                if outcome.reason.startswith("detector overload"):  # focus() went back
                    status, reason = "detector overload", outcome.reason
                    break
                loop = new_loop(safe.target_um())
                window.clear()
                low_run = 0
    except DetectorOverload as exc:
        status, reason = "detector overload", str(exc)
        safe.retreat(settle_timeout_s)
    except MotionRefused as exc:
        status, reason = "motion refused", str(exc)
        halt_quietly(safe)
    except FocusError as exc:
        status, reason = ERROR, str(exc)
        halt_quietly(safe)
    except InstrumentFault as exc:
        status, reason = ERROR, f"hardware fault: {exc}"
        halt_quietly(safe)
    except BaseException:
        if halt_quietly(safe):
            safe.retreat(settle_timeout_s)
        raise
    if status == STOPPED:
        halt_quietly(safe)
    outcome = TrackOutcome(
        status=status, reason=reason, iterations=iteration, refocus_count=refocus_count,
        duration_s=float(now() - t0),
        mean_intensity=intensity_sum / n_intensity if n_intensity else float("nan"),
        final_um=safe.target_um(), drift_um_per_s=velocity)
    log.info("track: %s", outcome.summary())
    return outcome


def _emit(on_iteration, iteration, elapsed_s, centre_um, rate_cps, intensity, velocity,
          refocus_count, status) -> None:
    if on_iteration is None:
        return
    on_iteration({
        C.ITERATION: int(iteration), C.ELAPSED: float(elapsed_s),
        C.X: float(centre_um[0]), C.Y: float(centre_um[1]), C.Z: float(centre_um[2]),
        C.RATE: float(rate_cps), C.INTENSITY: float(intensity),
        C.VX: float(velocity[0]), C.VY: float(velocity[1]), C.VZ: float(velocity[2]),
        C.REFOCUS: int(refocus_count), C.STATUS: status})
