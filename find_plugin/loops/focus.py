"""Focusing on hardware: the one public entry, :func:`focus`.

A small loop around a registered method's core :class:`~find_plugin.core.Focuser` (N = 1, see
:class:`~.rig.FindLoop`): ask for sample positions, move a safe stage to each, count,
normalise, tell, and (when the method wants it) measure at the new centre.

In-zone decision (hardware cannot see the emitter), then the final check:

- a method that keeps an estimate of the emitter (the model-based ones) proposes its estimate
  once the posterior probability that it lies within r_eps of the emitter is >= its
  ``decide_probability`` (0.97);
- a memoryless gradient method (which measures at the centre after each iteration) proposes
  its centre once the centre's normalised intensity averaged over the last ``zone_window``
  iterations is >= 1 - 2 eps (>= 1 - eps is its in-zone flag in the rows);
- "focused" is said only when the final check (:func:`~.confirm.confirm_focus`: the centre and
  six probes at +-1 sigma per round, no PSF model beyond a smooth peak) confirms the proposal;
  the run then ends at the check's polished focus. A check that finds the counts contradicting
  the calibration ends the run "not focused" (Ending.CALIBRATION); one that cannot confirm
  ends a model-based run "not focused" (Ending.NOT_CONFIRMED) and lets a gradient method step
  on. ``stop_when_focused=False`` (a survey, which judges its own runs) runs no check.
"""

from __future__ import annotations

import logging
import math
from collections import deque

import numpy as np

from ..core import Calibration, TargetZone
from ..core.methods import DEFAULT_METHOD, FALLBACK_METHOD
from ..core.parameters import RunParameters
from ..core.survey.lost_start import count_threshold
from ..core.verification import CONFIRMED, FocusCheck
from ..instruments.interfaces import Counter, Stage
from . import columns as C
from .confirm import MAX_ROUNDS, confirm_focus
from .loss import PAPER_ITERATION_MEASUREMENTS, LossWatch
from .options import FocusOptions
from .outcome import Ending, FocusOutcome, Status
from .rig import EstimateOutside, FindLoop, Halt, guarded, make_rig
from .safety import MotionRefused, travel_quietly

log = logging.getLogger(__name__)

#: Posterior probability of the estimate being in the target zone that counts as "in zone"
#: (a method may set its own, ``decide_probability``).
ZONE_PROBABILITY = 0.95
_NO_ESTIMATE = (np.full(3, np.nan), np.full(3, np.nan), float("nan"))

#: A centre method's focus is a candidate for the final check when its window's mean intensity
#: is >= 1 - CANDIDATE_EPS_FACTOR eps; the check gets CENTRE_METHOD_ROUNDS rounds before the
#: method steps on.
CANDIDATE_EPS_FACTOR = 2.0
CENTRE_METHOD_ROUNDS = 4
#: Rounds of the final check a run gets even when its budget is (nearly) spent.
MIN_CONFIRM_ROUNDS = 4
#: Rounds of the final check after a spent budget that ended near a peak (a centre method).
CONFIRM_AFTER_BUDGET_ROUNDS = 3
#: A sample whose counts background alone reaches with at most this (exact Poisson)
#: probability saw an emitter's light: a model-based estimate that leaves the box after it
#: does not mean "no emitter there" but a peak beyond the box (under an aberrated PSF, air 0.95
#: with cover glass +40 µm, simulated, 12 of ~400 survey starts; the six-point step from their
#: brightest sample climbed to the box's z edge in each).
LIGHT_FALSE_ALARM = 1e-6


def row(iteration: int, elapsed_s: float, centre_um, rate_cps: float, intensity: float,
        sample_rates, step_um: float, in_zone: bool, status: Status, measurements: int = 0,
        estimate=_NO_ESTIMATE, sample_um=None, fallback: str = "") -> dict:
    """Return one FOCUS_COLUMNS row (floats, except the status text); ``estimate`` is
    (estimate µm, 1-sigma µm, P in zone) of a model-based method; ``sample_um`` the position
    (µm) of a single placed sample, whose rate is then the Sample rate (not a ±delta rate);
    ``fallback`` why the run fell back to the six-point step ("-" in the row while it has not)."""
    out = {C.ITERATION: int(iteration), C.ELAPSED: float(elapsed_s),
           C.X: float(centre_um[0]), C.Y: float(centre_um[1]), C.Z: float(centre_um[2]),
           C.RATE: float(rate_cps), C.INTENSITY: float(intensity),
           C.STEP: float(step_um), C.IN_ZONE: float(in_zone), C.STATUS: str(status),
           C.MEASUREMENTS: int(measurements), C.P_ZONE: float(estimate[2])}
    for names, values in ((C.ESTIMATE_COLUMNS[:3], estimate[0]),
                          (C.ESTIMATE_COLUMNS[3:6], estimate[1])):
        for name, value in zip(names, values, strict=True):
            out[name] = float(value)
    placed = sample_um is not None and len(sample_rates) == 1
    rates = [] if placed else list(sample_rates)[:len(C.SAMPLE_RATES)]
    rates += [float("nan")] * (len(C.SAMPLE_RATES) - len(rates))
    for name, value in zip(C.SAMPLE_RATES, rates, strict=True):
        out[name] = float(value)
    where = np.asarray(sample_um, dtype=float).reshape(-1)[:3] if placed else np.full(3, np.nan)
    for name, value in zip(C.SAMPLE_COLUMNS[:3], where, strict=True):
        out[name] = float(value)
    out[C.SAMPLE_RATE] = float(sample_rates[0]) if placed else float("nan")
    out[C.FALLBACK] = fallback or "-"
    return out


def focus(
    stage: Stage,
    counter: Counter,
    calibration: Calibration,
    method: str | RunParameters = DEFAULT_METHOD,
    options: FocusOptions | None = None,
) -> FocusOutcome:
    """Focus on the emitter near the stage's current target.

    Args:
        stage, counter: any Stage / Counter (wrapped here in SafeStage / SafeCounter).
        calibration: PSF sigma per axis (µm), I_max and background (counts/s), dwell (s).
        method: a registered focusing method (:func:`~find_plugin.core.method_names`), resolved
            here with the options' delta, learning rate, SNR, eps and step cap, or one already
            resolved (:class:`~find_plugin.core.parameters.RunParameters`, built once per run).
        options: :class:`~.options.FocusOptions` (default: its defaults): the bounding box, step
            cap, budget, detector's maximum rate, settle timeout, stop predicate, clock, row
            callback (one FOCUS_COLUMNS row per iteration), in-zone window, lost-emitter rule.

    Returns a :class:`FocusOutcome`; a run that does not focus ends at the best position seen.
    """
    o = FocusOptions() if options is None else options
    if not isinstance(o, FocusOptions):
        raise TypeError(f"options must be FocusOptions, got {type(o).__name__}")
    parameters = o.resolve(calibration, method)
    rig = make_rig(stage, counter, calibration, parameters, o)
    loop = rig.loop()
    per_iteration = loop.focuser.measurements_per_iteration + (1 if loop.wants_centre else 0)
    if o.max_measurements is not None:
        max_iterations = max(1, o.max_measurements // per_iteration)
    else:
        max_iterations = o.max_iterations * max(1, PAPER_ITERATION_MEASUREMENTS // per_iteration)
    run = _FocusRun(rig, loop, TargetZone(parameters.eps), max_iterations, o)
    halt = guarded(rig, run.body)
    return run.finish(halt)


class _FocusRun:
    """The state of one :func:`focus` run (its body runs inside :func:`~.rig.guarded`)."""

    def __init__(self, rig, loop: FindLoop, zone: TargetZone, max_iterations: int,
                 options: FocusOptions) -> None:
        self.rig, self.loop, self.zone = rig, loop, zone
        self.max_iterations = max_iterations
        self.stop_when_focused = options.stop_when_focused
        self.lost_threshold, self.lost_iterations = (options.lost_threshold,
                                                     options.lost_iterations)
        self.on_iteration = options.on_row
        zone_window = options.zone_window
        self.t0 = rig.now()
        self.trajectory = [rig.start_um.copy()]
        self.rates: list[float] = []
        self.times: list[float] = []
        self.window: deque[float] = deque(maxlen=zone_window)
        self.best_um, self.best_i = rig.start_um.copy(), -np.inf
        self.estimate = _NO_ESTIMATE
        self.t_focus, self.iteration = -1, 0
        self.t_focus_measurements, self.t_focus_s = -1, float("nan")
        self.confirmation = None  # the final check's Confirmation (None: no check ran)
        self.fallback = ""  # why the run fell back to the six-point step ("": it did not)
        self.peak_cps = -math.inf  # the brightest sample so far (counts/s)
        self.status, self.ending, self.reason = Status.NOT_FOCUSED, Ending.MAX_ITERATIONS, \
            "max iterations"

    def _emit(self, sample_rates, step_um: float, in_zone: bool, label: Status) -> None:
        if self.on_iteration is not None:
            rate = self.rates[-1]
            self.on_iteration(row(self.iteration, self.times[-1] - self.t0, self.trajectory[-1],
                                  rate, float(self.rig.calibration.normalise_rate(rate)),
                                  sample_rates, step_um, in_zone, label,
                                  self.loop.measurements, self.estimate,
                                  self.loop.measured_um if len(sample_rates) == 1 else None,
                                  self.fallback))

    def _judge(self, centre: np.ndarray) -> bool:
        """Return whether the run is in the zone now (see the module docstring)."""
        post = self.loop.posterior_um(self.zone)
        if post is not None:
            self.estimate = post
            self.best_um = post[0]
            method = self.loop.method
            threshold = method.decide_probability
            return bool(post[2] >= (threshold or ZONE_PROBABILITY) and method.can_decide)
        smoothed = float(np.mean(self.window))
        full = len(self.window) == self.window.maxlen
        if full and smoothed > self.best_i:
            self.best_i, self.best_um = smoothed, centre.copy()
        return full and smoothed >= 1.0 - self.zone.eps

    def body(self) -> None:
        self._start(self.loop)
        watch = (LossWatch(self.lost_threshold, self.lost_iterations)
                 if self.lost_threshold is not None else None)
        while self.iteration < self.max_iterations:
            in_zone = self._iterate(self.loop, watch)  # self.loop: the fallback's after a conflict
            if self.ending is Ending.EMITTER:
                return
            if (self.stop_when_focused and self._candidate(in_zone)
                    and self._confirm(final=not self.loop.wants_centre)):
                return  # else a centre method goes on from its own centre
        self._after_budget()

    def _start(self, loop) -> None:
        """The first row: the centre measured at the start (a method that wants it)."""
        rate0 = loop.measure_centre() if loop.wants_centre else float("nan")
        self.rates.append(rate0)
        self.times.append(self.rig.now())
        self.window.append(float(self.rig.calibration.normalise_rate(rate0)))
        self._emit([], 0.0, False, Status.START)

    def _iterate(self, loop, watch: LossWatch | None) -> bool:
        """One iteration of ``loop`` (its fit checked, the fallback taken on a conflict), its
        row emitted; return whether the focus is in the zone. An emitter lost or bleached ends
        the run (``ending`` EMITTER)."""
        try:
            sample_rates, step_um, centre_rate = loop.iterate()
        except EstimateOutside as exc:
            raise self._outside(exc) from exc.__cause__
        if len(sample_rates) and np.any(np.isfinite(sample_rates)):
            self.peak_cps = max(self.peak_cps, float(np.nanmax(sample_rates)))
        self.iteration += 1
        if not self.fallback:
            loop = self._check_fit(loop)
        self.window.append(float(self.rig.calibration.normalise_rate(centre_rate)))
        in_zone = self._judge(loop.centre_um())
        # the centre of a model-based method is its estimate: where the run finishes
        centre = self.best_um.copy() if self._has_estimate() else loop.centre_um()
        self.trajectory.append(centre)
        self.rates.append(centre_rate)
        self.times.append(self.rig.now())
        if in_zone and self.t_focus < 0 and not self.stop_when_focused:
            self._mark_t_focus()
            if loop.wants_centre:  # measured there (an estimate is not, until the end)
                self.rig.safe.mark_safe(centre)
        label = Status.IN_ZONE if in_zone else Status.SEARCHING
        if watch is not None and watch.add(loop.evidence(sample_rates, centre_rate)):
            self.status, self.reason = watch.classify()
            self.ending = Ending.EMITTER
            label = self.status
        self._emit(sample_rates, step_um, in_zone, label)
        return in_zone

    def _outside(self, exc: EstimateOutside) -> EstimateOutside:
        """The error an estimate that left the box ends the run with: "no emitter there" only
        when no sample saw light (:data:`LIGHT_FALSE_ALARM`), else a peak beyond the box."""
        cal = self.rig.calibration
        if not math.isfinite(self.peak_cps):
            return exc
        counts = round(self.peak_cps * cal.dwell_s)
        if counts < count_threshold(cal.background_cps * cal.dwell_s, LIGHT_FALSE_ALARM):
            return exc
        return EstimateOutside(exc.where, seen_cps=self.peak_cps)

    def _after_budget(self) -> None:
        """The budget is spent: a fixed number of iterations that reached the zone is the
        caller's to judge (a survey); a centre method near a peak may still be confirmed;
        otherwise the run ends at its estimate."""
        if self.t_focus >= 0 and not self.stop_when_focused:
            self._focused()
        elif self.stop_when_focused and self.best_i >= 1.0 - CANDIDATE_EPS_FACTOR * self.zone.eps:
            self._confirm(max_rounds=CONFIRM_AFTER_BUDGET_ROUNDS)
            return
        self._go_to_estimate()

    def _mark_t_focus(self) -> None:
        self.t_focus = self.iteration
        self.t_focus_measurements = self.loop.measurements
        self.t_focus_s = float(self.rig.now() - self.t0)

    def _candidate(self, in_zone: bool) -> bool:
        """Return whether the focus is worth the final check now: a model-based method's own
        in-zone decision; for a centre method a full window whose mean intensity is >= 1 - 2
        eps (its own decision, >= 1 - eps of a calibrated I_max that may be 10 % off, would
        wait forever where the I_max is overestimated; the check needs no I_max)."""
        if not self.loop.wants_centre:
            return in_zone
        full = len(self.window) == self.window.maxlen
        return full and float(np.mean(self.window)) >= 1.0 - CANDIDATE_EPS_FACTOR * self.zone.eps

    def _flicker(self) -> dict:
        """The emitter's relative brightness noise the method measured in its counts beyond
        its noise model, and in how many samples (none when it assumes its model): the final
        check pools it with its rounds' own."""
        method = self.loop.method
        if method.flicker is None:
            return {}
        return {"flicker": float(np.atleast_1d(method.flicker)[0]),
                "flicker_samples": float(np.atleast_1d(method.flicker_samples)[0])}

    def _confirm(self, max_rounds: int | None = None, final: bool = True) -> bool:
        """Check the candidate focus with measurements (:func:`~.confirm.confirm_focus`) and
        return whether the run ends: it is "focused" only when the check confirms it (and
        ends where the check measured the peak); a contradiction of the calibration ends it;
        otherwise, when ``final`` (a model-based method, or the budget spent), it ends "not
        focused" with the check's reason, else it goes on (a centre method steps on from its
        own centre; the check's rounds count against the budget)."""
        loop = self.loop
        per_iteration = loop.focuser.measurements_per_iteration + int(loop.wants_centre)
        left = (self.max_iterations - self.iteration) * per_iteration
        if max_rounds is None:  # what is left of the budget, at least MIN_CONFIRM_ROUNDS
            max_rounds = min(MAX_ROUNDS, max(MIN_CONFIRM_ROUNDS,
                                              left // FocusCheck.MEASUREMENTS_PER_ROUND))
            if not final:
                max_rounds = min(max_rounds, CENTRE_METHOD_ROUNDS)
        model = self._has_estimate()
        candidate = self.estimate[0] if model else loop.centre_um()
        post = loop.method.posterior() if model else None
        amplitude = (float(np.atleast_1d(loop.method.amplitude)[0]) if model
                     and loop.method.fits_amplitude else 1.0)

        def on_round(check, where_um, rates) -> None:
            self.iteration += 1
            centre = self.rig.start_um + self.rig.calibration.to_um(check.position[0])
            sd = self.rig.calibration.to_um(check.offset_sd[0])
            self.estimate = (centre, sd, float(check.p_in_zone[0]))
            self.trajectory.append(centre)
            # the rate at the check's position: its centre measurements pooled over the rounds
            pooled = check.centre[0]
            self.rates.append(float(self.rig.calibration.rate_cps(pooled))
                              if np.isfinite(pooled) else float(rates[0]))
            self.times.append(self.rig.now())
            confirmed = bool(check.verdict[0] == CONFIRMED)
            self._emit(rates[1:], 0.0, confirmed,
                       Status.IN_ZONE if confirmed else Status.CONFIRMING)

        found = confirm_focus(loop, candidate, prior_covariance=None if post is None
                              else post[1][0], amplitude=max(amplitude, 0.05),
                              **(self._flicker() if model else {}),
                              max_rounds=max_rounds, on_round=on_round)
        self.best_um = found.position_um.copy()
        self.window.clear()
        if np.isfinite(found.intensity):
            self.window.append(found.intensity)
        self.confirmation = found
        if found.confirmed:  # the estimate is now the polished focus the check confirmed
            self.estimate = (found.position_um.copy(), self.estimate[1], found.p_in_zone)
            self._mark_t_focus()
            self._focused()
            travel_quietly(self.rig.safe, found.position_um, self.rig.settle_timeout_s)
            self.rig.safe.mark_safe(found.position_um)
            return True
        if not (final or found.contradiction or found.dark):
            self.estimate = _NO_ESTIMATE
            self.best_i = -np.inf
            log.info("focus: %s; stepping on", found.reason)
            return False
        self.status = Status.NOT_FOCUSED
        self.ending = Ending.CALIBRATION if found.contradiction else Ending.NOT_CONFIRMED
        self.reason = found.reason
        log.warning("focus: %s", found.reason)
        return True

    def _check_fit(self, loop: FindLoop) -> FindLoop:
        """Return the loop to go on with: after a model-based method's fit stopped describing
        the counts (:meth:`~find_plugin.core.methods.Method.fit_conflict`, e.g. a wrong
        calibration), the model-free :data:`~find_plugin.core.methods.FALLBACK_METHOD` (FiND-6)
        from the focus position with the rest of the budget in measurements, recorded as
        ``fallback``."""
        conflict = loop.method.fit_conflict()
        if not conflict or not conflict[0]:
            return loop
        rig = self.rig
        self.fallback = conflict[0]
        centre = loop.centre_um()
        per_iteration = loop.focuser.measurements_per_iteration
        left = max(0, (self.max_iterations - self.iteration) * per_iteration)
        new = rig.loop(centre, rig.params.with_method(FALLBACK_METHOD, rig.calibration))
        new.measurements = loop.measurements
        new.measured_um = loop.measured_um
        self.max_iterations = self.iteration + max(1, left // PAPER_ITERATION_MEASUREMENTS)
        self.estimate = _NO_ESTIMATE
        self.best_um, self.best_i = centre.copy(), -np.inf
        self.window.clear()
        log.warning("focus: %s; falling back to the six-point step (FiND-6) from %s µm",
                    self.fallback, np.round(centre, 4).tolist())
        self.loop = new
        self.window.append(float(rig.calibration.normalise_rate(new.measure_centre())))
        return new

    def _focused(self) -> None:
        self.status, self.ending, self.reason = Status.FOCUSED, Ending.FOCUSED, ""

    def _has_estimate(self) -> bool:
        return not self.loop.wants_centre and bool(np.all(np.isfinite(self.estimate[0])))

    def _go_to_estimate(self) -> None:
        """A model-based method finishes at its estimate (the last row's centre) and measures
        there once: the final rate and intensity."""
        if not self._has_estimate():
            return
        rate = self.loop.measure_at(self.estimate[0])
        self.rates[-1] = rate
        self.window.clear()
        self.window.append(float(self.rig.calibration.normalise_rate(rate)))

    def finish(self, halt: Halt | None) -> FocusOutcome:
        rig = self.rig
        fault = None
        if halt is not None:
            self.ending, fault = halt.ending, halt.fault
            self.status = halt.status or (Status.ERROR if halt.ending is Ending.HARDWARE_FAULT
                                          else Status.NOT_FOCUSED)
            self.reason = (f"motion refused: {halt.reason}" if halt.ending in (
                Ending.MOTION_REFUSED, Ending.SERVO_OFF) else halt.reason)
        # a run that did not focus goes back to the best position seen (not after an overload,
        # which already retreated, nor on a hardware fault: nothing more is sent then)
        if (self.status != Status.FOCUSED and fault is None
                and self.ending is not Ending.DETECTOR_OVERLOAD):
            if self.best_i == -np.inf and self.rates and self.loop.wants_centre:
                self.best_um = rig.start_um.copy()
            try:  # an estimate outside the box is no place to go: back to the start then
                rig.safe.check_target_only(self.best_um)
            except MotionRefused:
                self.best_um = rig.start_um.copy()
            travel_quietly(rig.safe, self.best_um, rig.settle_timeout_s)
        params = rig.params
        outcome = FocusOutcome(
            status=self.status, ending=self.ending, reason=self.reason, t_focus=int(self.t_focus),
            iterations=self.iteration, start_um=rig.start_um, final_um=rig.safe.target_um(),
            best_um=np.asarray(self.best_um, dtype=float),
            best_intensity=float(self.best_i) if np.isfinite(self.best_i) else float("nan"),
            final_intensity=float(np.mean(self.window)) if self.window else float("nan"),
            delta=params.delta, learning_rate=params.learning_rate,
            elapsed_s=float(rig.now() - self.t0), trajectory_um=np.array(self.trajectory),
            centre_rates_cps=np.array(self.rates), times_s=np.array(self.times) - self.t0,
            fault=fault, method=params.method, measurements=self.loop.measurements,
            estimate_um=self.estimate[0], estimate_sd_um=self.estimate[1],
            p_in_zone=self.estimate[2], fallback=self.fallback,
            t_focus_measurements=int(self.t_focus_measurements), t_focus_s=self.t_focus_s)
        if self.stop_when_focused:
            log.info("focus: %s", outcome.summary())
        else:  # a fixed number of iterations: the caller (e.g. a survey) judges the outcome
            log.debug("focus: %d fixed iterations done (the caller judges the outcome): %s",
                      self.iteration, outcome.summary())
        return outcome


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

