"""Continuous tracking: :func:`track` keeps the focus on a drifting emitter.

Each iteration is the same :class:`~.rig.FindLoop` iteration :func:`~.focus.focus` uses (the
method's core Focuser ask/tell, never a copied rule). The drift velocity (µm/s) is a
least-squares line through the centre positions of the last ``velocity_window_s`` seconds.

A tracking method (one that follows a moving emitter from a focus, e.g. "kalman") first
acquires the emitter with the default focusing method's samples until that method's posterior
puts it in the target zone, without the final check (a drifting emitter would move away during
the check's rounds; the tracker checks the focus by tracking it), and tracks from there; when
that fit contradicts the calibration (a blinking emitter looks dim to it) the tracker, which
models the blinks, starts where the run started; when no estimate comes within the budget,
the full :func:`~.focus.focus` acquires it. For a method that takes no centre measurement the
row's intensity is the model's (the estimated amplitude times the PSF at the focus), and the
lost-emitter evidence is the amplitude each sample implies (its intensity over the PSF at its
planned distance delta from the estimate).

Emitter faults: an emitter whose intensity stays under ``lost_threshold`` for
``lost_iterations`` x 7 measurements (:class:`~.loss.LossWatch`: every measurement's evidence
under it, so that blinking is not taken for a loss) is re-focused with :func:`~.focus.focus`
from where it was last seen (a measurement's evidence >= :data:`SEEN_EVIDENCE`), moved on by
the drift velocity measured then; after ``max_refocus`` re-focus attempts the run gives up
with status "bleached" (the intensity fell to background after the emitter had been seen),
"lost" (some signal left) or "not found" (never seen). Detector overload: stop counting, go
back to the last position that was in zone (or the start) and end with status "detector
overload". A hardware fault (a communication failure the recovery could not mend) ends the
run with status "error".
Memory is bounded: nothing grows with the run's duration.
"""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Callable

import numpy as np

from ..core import Calibration, TargetZone
from ..core.drift_velocity import DriftVelocity
from ..core.methods import DEFAULT_METHOD, DEFAULT_TRACKING_METHOD
from ..core.parameters import RunParameters
from ..instruments.interfaces import Counter, Stage
from . import columns as C
from .focus import focus
from .loss import LossWatch
from .options import FocusOptions, TrackOptions
from .outcome import EMITTER_GONE, Ending, Status, TrackOutcome
from .rig import Halt, Rig, Stopped, guarded, make_rig
from .safety import MotionRefused

log = logging.getLogger(__name__)

#: A tracking method's quick acquisition (:meth:`_TrackRun._quick_acquire`): the posterior
#: probability of the target zone that hands over to the tracker, and the most measurements.
ACQUIRE_PROBABILITY = 0.95
ACQUIRE_MIN = 12
ACQUIRE_MEASUREMENTS = 60
#: A measurement whose evidence (:meth:`~.rig.FindLoop.evidence`, in units of the peak) reaches
#: this saw the emitter where the method expected it: a re-focus starts from the last such
#: centre, moved on by the drift velocity measured then.
SEEN_EVIDENCE = 0.5

#: The tracking status after each way a run can be cut short.
_HALT_STATUS = {Ending.STOPPED: Status.STOPPED, Ending.DETECTOR_OVERLOAD: Status.DETECTOR_OVERLOAD,
                Ending.MOTION_REFUSED: Status.MOTION_REFUSED,
                Ending.SERVO_OFF: Status.MOTION_REFUSED}


def track(
    stage: Stage,
    counter: Counter,
    calibration: Calibration,
    method: str | RunParameters = DEFAULT_TRACKING_METHOD,
    options: TrackOptions | None = None,
) -> TrackOutcome:
    """Track the emitter near the stage's target for ``options.duration_s`` seconds (of its
    clock).

    Rows (TRACK_COLUMNS, floats except Status) go to ``options.on_row``; see the module
    docstring for the drift estimate and the lost-emitter rule, and
    :class:`~.options.TrackOptions` for the options (``duration_s`` is required).
    ``method``: as for :func:`~.focus.focus`.
    """
    if not isinstance(options, TrackOptions):
        raise TypeError("track needs TrackOptions (with duration_s), got "
                        f"{type(options).__name__}")
    o = options
    parameters = o.resolve(calibration, method)
    rig = make_rig(stage, counter, calibration, parameters, o)
    run = _TrackRun(rig, o, DriftVelocity(o.velocity_window_s))
    halt = guarded(rig, run.body)
    return run.finish(halt)


def _model_intensity(loop) -> float:
    """Return the method's modelled intensity at the focus (amplitude x PSF), NaN without."""
    method = loop.method
    estimate = method.estimate
    if estimate is None:
        return float("nan")
    amplitude = float(np.asarray(1.0 if method.amplitude is None else method.amplitude).ravel()[0])
    offset = loop.focuser.position[0] - estimate[0]
    return amplitude * float(np.exp(-0.5 * offset @ offset))


class _TrackRun:
    """The state of one :func:`track` run (its body runs inside :func:`~.rig.guarded`)."""

    def __init__(self, rig: Rig, options: TrackOptions, drift: DriftVelocity) -> None:
        self.rig, self.options, self.duration_s = rig, options, options.duration_s
        self.lost_threshold, self.lost_iterations = (options.lost_threshold,
                                                     options.lost_iterations)
        self.max_refocus = options.max_refocus
        self.window: deque[float] = deque(maxlen=options.intensity_window)
        self.drift = drift
        self.on_iteration = options.on_row
        self.zone = TargetZone(rig.params.eps)
        self.t0 = rig.now()
        self.iteration, self.refocus_count = 0, 0
        self.intensity_sum, self.n_intensity = 0.0, 0
        self.status, self.ending, self.reason = Status.FINISHED, Ending.FINISHED, ""
        self.velocity = np.zeros(3)
        #: the last tracked centre (a tracking method's estimate), where the run leaves the stage
        self.estimate_um: np.ndarray | None = None
        #: where and when the emitter was last seen (and the drift velocity then, µm/s): where
        #: a re-focus starts (the start until then)
        self.seen_um, self.seen_t, self.seen_v = rig.safe.target_um(), self.t0, np.zeros(3)
        self.refocus_since_seen = 0

    def _acquire(self) -> np.ndarray | None:
        """A tracking method starts from a focus: acquire it; return where it ended (None
        when the run must end). First the quick acquisition (:meth:`_quick_acquire`), else
        the full :func:`~.focus.focus` with its final check."""
        quick = self._quick_acquire()
        if quick is not None:
            return quick
        return self.rig.safe.target_um() if self._focus_once() else None

    def _quick_acquire(self) -> np.ndarray | None:
        """Return where the tracker starts, or None for the full focus: the default focusing
        method's own samples until its posterior puts the emitter in the target zone with
        probability >= :data:`ACQUIRE_PROBABILITY` (after at least :data:`ACQUIRE_MIN`, at
        most :data:`ACQUIRE_MEASUREMENTS` measurements): that estimate (µm). No final check:
        the tracker checks the focus by tracking it (its loss rule re-focuses with the full
        check), and a drifting emitter moves away during a check's rounds (at 700 nm/s a
        round of seven measurements is ~1 lateral sigma). When the fit contradicts the
        calibration (its amplitude far under I_max: a blinking emitter, dark half of the time,
        looks dim to a fit that assumes it is always on) the tracker, which models the blinks,
        starts where the run started; without an estimate, or no decision within the budget:
        None."""
        rig = self.rig
        start = rig.safe.target_um()
        params = rig.params.with_method(DEFAULT_METHOD, rig.calibration)
        loop = rig.loop(start, params)
        while loop.measurements < ACQUIRE_MEASUREMENTS:
            loop.iterate()
            conflict = loop.method.fit_conflict()
            if conflict and conflict[0]:
                return start
            post = loop.posterior_um(self.zone)
            if post is None:
                return None
            if post[2] >= ACQUIRE_PROBABILITY and loop.measurements >= ACQUIRE_MIN:
                return post[0]
        return None

    def body(self) -> None:
        rig, cal = self.rig, self.rig.calibration
        tracker = rig.params.info.tracks
        start = self._acquire() if tracker else None
        if tracker and start is None:
            return
        loop = rig.loop(start)
        watch = LossWatch(self.lost_threshold, self.lost_iterations)
        while rig.now() - self.t0 < self.duration_s:
            sample_rates, _, centre_rate = loop.iterate()
            self.iteration += 1
            centre = loop.centre_um()
            self.estimate_um = centre
            t = rig.now()
            self.velocity = self.drift.add(t, centre)
            intensity = (float(cal.normalise_rate(centre_rate)) if loop.wants_centre
                         else _model_intensity(loop))
            self.window.append(intensity)
            self.intensity_sum += intensity
            self.n_intensity += 1
            evidence = loop.evidence(sample_rates, centre_rate)
            gone = watch.add(evidence)
            if float(np.nanmax(evidence, initial=-np.inf)) >= SEEN_EVIDENCE:
                self.seen_um, self.seen_t, self.seen_v = centre.copy(), t, self.velocity.copy()
                self.refocus_since_seen = 0
            label, why = Status.TRACKING, ""
            if float(np.mean(self.window)) >= 1.0 - self.zone.eps:
                rig.safe.mark_safe(centre)
            if gone:
                if self.refocus_count < self.max_refocus:
                    label = Status.REFOCUSING
                else:
                    label, why = watch.classify()
            self._emit(t, centre, centre_rate, intensity, label)
            if label in EMITTER_GONE:
                self.status, self.ending = label, Ending.EMITTER
                self.reason = (f"{why}; under {self.lost_threshold:g} for "
                               f"{self.lost_iterations} iterations after {self.refocus_count} "
                               f"re-focus")
                return
            if label == Status.REFOCUSING:
                self.estimate_um = None  # a re-focus leaves the stage at its own estimate
                if not self._refocus():
                    return
                loop = rig.loop(rig.safe.target_um())
                self.window.clear()
                watch.reset()

    def _refocus(self) -> bool:
        """Re-focus a lost emitter from where it was last seen, moved on by the drift velocity
        measured then; False (with the run's status set) when the run must end."""
        self.refocus_count += 1
        log.info("tracking: emitter lost, re-focus %d of %d", self.refocus_count,
                 self.max_refocus)
        self._go_where_last_seen()
        return self._focus_once()

    def _go_where_last_seen(self) -> None:
        """Travel to where the emitter is expected: last seen at ``seen_um`` (``seen_t``),
        drifting at ``seen_v`` since; from the second re-focus without a sighting in between
        (the velocity may be the tracker's own error running away), or when the extrapolation
        leaves the box, that position itself."""
        rig = self.rig
        self.refocus_since_seen += 1
        goal = self.seen_um + (self.seen_v * (rig.now() - self.seen_t)
                               if self.refocus_since_seen == 1 else 0.0)
        try:
            rig.safe.check_target_only(goal)
        except MotionRefused:
            goal = self.seen_um
        rig.safe.travel_to_um(goal, None, rig.settle_timeout_s)

    def _focus_once(self) -> bool:
        """Focus (a tracking method with the default focusing method); return whether
        tracking can go on."""
        rig = self.rig
        params = rig.params
        if params.info.tracks:
            params = params.with_method(DEFAULT_METHOD, rig.calibration)
        outcome = focus(rig.safe, rig.counter, rig.calibration, params,
                        self.options.focus_options())
        return self._after_focus(outcome)

    def _after_focus(self, outcome) -> bool:
        """Return whether tracking can go on after a focus (else the run's status is set)."""
        if outcome.ending is Ending.STOPPED:
            raise Stopped
        if outcome.status == Status.ERROR or outcome.fault is not None:
            self.status, self.ending = Status.ERROR, outcome.ending
            self.reason = f"re-focus: {outcome.reason}"
            return False
        if outcome.ending is Ending.DETECTOR_OVERLOAD:  # focus() went back
            self.status, self.ending = Status.DETECTOR_OVERLOAD, outcome.ending
            self.reason = outcome.reason
            return False
        return True

    def _emit(self, t: float, centre_um, rate_cps: float, intensity: float,
              status: Status) -> None:
        if self.on_iteration is None:
            return
        v = self.velocity
        self.on_iteration({
            C.ITERATION: int(self.iteration), C.ELAPSED: float(t - self.t0),
            C.X: float(centre_um[0]), C.Y: float(centre_um[1]), C.Z: float(centre_um[2]),
            C.RATE: float(rate_cps), C.INTENSITY: float(intensity),
            C.VX: float(v[0]), C.VY: float(v[1]), C.VZ: float(v[2]),
            C.REFOCUS: int(self.refocus_count), C.STATUS: str(status)})

    def _leave_at_estimate(self) -> None:
        """Move the stage to the last tracked centre: a method that samples around its
        estimate (the Kalman tracker) last measured delta sigma away from it."""
        goal, rig = self.estimate_um, self.rig
        if goal is None or not np.all(np.isfinite(goal)):
            return
        if np.linalg.norm(goal - rig.safe.target_um()) <= 1e-9:
            return
        halt = guarded(rig, lambda: rig.safe.travel_to_um(goal, None, rig.settle_timeout_s))
        if halt is not None:
            log.warning("track: could not move to the final estimate: %s", halt.reason)

    def finish(self, halt: Halt | None) -> TrackOutcome:
        if halt is not None:
            self.ending, self.reason = halt.ending, halt.reason
            self.status = (Status.LOST if halt.status is Status.NOT_FOUND else
                           _HALT_STATUS.get(halt.ending, Status.ERROR))
        if (halt is None and self.ending in (Ending.FINISHED, Ending.EMITTER)) or (
                halt is not None and halt.ending is Ending.STOPPED):
            self._leave_at_estimate()
        outcome = TrackOutcome(
            status=self.status, ending=self.ending, reason=self.reason,
            iterations=self.iteration, refocus_count=self.refocus_count,
            duration_s=float(self.rig.now() - self.t0),
            mean_intensity=(self.intensity_sum / self.n_intensity if self.n_intensity
                            else float("nan")),
            final_um=self.rig.safe.target_um(), drift_um_per_s=self.velocity)
        log.info("track: %s", outcome.summary())
        return outcome


# -- tracking beside the user's own measurement ------------------------------------------------

#: The budget of a :func:`refocus` (iterations of the paper's six-point step).
REFOCUS_ITERATIONS = 30


def refocus(stage: Stage, counter: Counter, calibration: Calibration,
            method: str | RunParameters = DEFAULT_METHOD, options: FocusOptions | None = None):
    """Focus again on the emitter near the stage's target, e.g. between two points of a user's
    own measurement; return the :class:`~.outcome.FocusOutcome` (the stage is left at the
    focus, after :func:`~.focus.focus`'s final check). ``options``: the focus's (default:
    :class:`~.options.FocusOptions` with a budget of :data:`REFOCUS_ITERATIONS`)."""
    if options is None:
        options = FocusOptions(max_iterations=REFOCUS_ITERATIONS)
    return focus(stage, counter, calibration, method, options)


class KeepFocused:
    """Keep the emitter in focus beside a user's measurement (a context manager).

    The user's own loop (e.g. a PyMeasure Procedure's ``execute``) calls :meth:`check` between
    its points, passing the rate it just measured; :meth:`check` re-focuses (with
    :func:`refocus`) when ``every_s`` seconds of ``clock`` have passed since the last focus or
    when the rate fell below ``below`` times the rate seen right after it. The user's counting
    is paused meanwhile (check runs in the user's loop, between its points, and returns once
    the stage is back on the emitter), so the counter is never shared::

        with KeepFocused(stage, counter, cal, every_s=10, below=0.8,
                         options=FocusOptions(clock=clock)) as keep:
            for f in frequencies:
                rate = counter.rate_cps(dwell)        # the user's own point
                keep.check(rate)

    ``options``: each re-focus's :class:`~.options.FocusOptions` (default: a budget of
    :data:`REFOCUS_ITERATIONS`; its ``clock`` is the one ``every_s`` is measured on).
    ``on_refocus(outcome)`` is called after each re-focus; ``refocus_first`` focuses on entry.
    ``refocuses`` counts them and ``outcomes`` keeps the last ``keep_outcomes``.
    """

    def __init__(self, stage: Stage, counter: Counter, calibration: Calibration, *,
                 every_s: float | None = 30.0, below: float | None = 0.8,
                 method: str | RunParameters = DEFAULT_METHOD,
                 options: FocusOptions | None = None, refocus_first: bool = True,
                 on_refocus: Callable[[object], object] | None = None,
                 keep_outcomes: int = 20) -> None:
        if every_s is not None and not every_s > 0:
            raise ValueError(f"every_s must be > 0 s or None, got {every_s!r}")
        if below is not None and not 0 < below < 1:
            raise ValueError(f"below must be in (0, 1) or None, got {below!r}")
        self.stage, self.counter, self.calibration = stage, counter, calibration
        self.options = (FocusOptions(max_iterations=REFOCUS_ITERATIONS) if options is None
                        else options)
        self.every_s, self.below, self.clock = every_s, below, self.options.clock
        self.method, self.refocus_first, self.on_refocus = method, refocus_first, on_refocus
        self.refocuses = 0
        self.outcomes: deque = deque(maxlen=int(keep_outcomes))
        self.reference_cps: float | None = None
        self._last = float("-inf")

    def _now(self) -> float:
        import time

        return self.clock.now() if self.clock is not None else time.monotonic()

    def refocus(self):
        """Re-focus now; return the FocusOutcome."""
        outcome = refocus(self.stage, self.counter, self.calibration, self.method,
                          self.options)
        self.refocuses += 1
        self.outcomes.append(outcome)
        self._last = self._now()
        self.reference_cps = None  # the next user rate is the new reference
        log.info("keep focused: re-focus %d: %s", self.refocuses, outcome.status)
        if self.on_refocus is not None:
            self.on_refocus(outcome)
        return outcome

    def due(self, rate_cps: float | None = None) -> bool:
        """Return whether a re-focus is due (time, or ``rate_cps`` under the fraction)."""
        if self.every_s is not None and self._now() - self._last >= self.every_s:
            return True
        if rate_cps is None or self.below is None or self.reference_cps is None:
            return False
        return float(rate_cps) < self.below * self.reference_cps

    def check(self, rate_cps: float | None = None) -> bool:
        """Call between the user's points with the rate just measured (optional); re-focus
        when due. Return whether it re-focused."""
        if self.due(rate_cps):
            self.refocus()
            return True
        if rate_cps is not None and self.reference_cps is None and np.isfinite(rate_cps):
            self.reference_cps = float(rate_cps)
        return False

    def __enter__(self) -> KeepFocused:
        if self.refocus_first:
            self.refocus()
        else:
            self._last = self._now()
        return self

    def __exit__(self, *exc) -> None:
        return None
