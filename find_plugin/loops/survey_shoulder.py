"""A listed emitter whose focus climbed to a brighter listed neighbour, located in that
neighbour's shoulder (:mod:`find_plugin.core.survey.shoulder_fit`) instead of left as
"neighbour".

When the survey's first focus (and its retry) of a target ended on a listed neighbour's peak
1.2-3.5 lateral sigmas from the target's start, :func:`locate_in_shoulder` measures rounds of
the designed probes in the start's plane, fits the two emitters (the neighbour about where its
focus ended), moves to the own emitter's fitted lateral position, centres its depth with the
neighbour's modelled light taken off (:func:`~.survey_axial.centre_depth`), records the trace
there and checks the fit on fresh counts around it. The emitter is focused only when

- the own emitter's evidence over the neighbour alone is at least :data:`SHOULDER_EVIDENCE`;
- the point lies in its target zone with probability >= :data:`ZONE_PROBABILITY` (the fit's
  lateral covariance, :data:`COVARIANCE_INFLATION` times, and the depth centring's sd);
- the check (:data:`CHECK_POINTS`' counts around the point) agrees with the fit's prediction
  (the same false-alarm rate as a resolved pair's members' check);

otherwise the first verdict stands. The survey then judges the point as any focus (its own
start, the listed neighbours, the peaks of earlier rows). Positions in µm, rates in counts/s,
times in s.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..core import Calibration, TargetZone
from ..core.survey.shoulder_fit import ShoulderFit, fit_shoulder, shoulder_design
from ..core.survey.widths import WidthPopulation
from .outcome import Status
from .probe import count_at
from .safety import SafeCounter, SafeStage, halt_quietly
from .survey_axial import centre_depth
from .survey_emitter import EmitterResult, EmitterSettings
from .survey_reference import HARDWARE_FAULTS
from .survey_rows import clean_text
from .survey_trace import trace_stats

log = logging.getLogger(__name__)

#: The neighbour's peak lies this far from the target's start (lateral sigmas): nearer, the
#: two are a close pair (the ring test's); farther, the own emitter makes a peak of its own.
NEAREST, FARTHEST = 0.5, 3.5
#: Rounds of the designed probes: at least, at most; they end early once the own emitter's
#: lateral sd is at most :data:`GOAL_SD` (lateral sigmas) on both axes, or, after
#: :data:`GIVE_UP_ROUNDS`, when its evidence is below :data:`HOPELESS_EVIDENCE`.
MIN_ROUNDS, MAX_ROUNDS, GOAL_SD = 3, 20, 0.1
GIVE_UP_ROUNDS, HOPELESS_EVIDENCE = 4, 6.0
#: The own emitter must be fitted at least this far from the neighbour's fitted centre (lateral
#: sigmas): nearer, the two are a close pair, and an aberrated peak split in two fits as one
#: (air-0.95-cover+40um, the own emitter absent: a phantom 1.1 sigma from the neighbour at
#: 39 % of its light, likelihood ratio 119).
MIN_SEPARATION = 1.5
#: The least evidence (twice the log likelihood ratio over the neighbour alone; 3 parameters
#: more) for an emitter located in the shoulder: as a resolved pair's, since a false one is a
#: false claim.
SHOULDER_EVIDENCE = 24.0
#: The located point's in-zone probability (the final check's).
ZONE_PROBABILITY = 0.98
#: The fit's lateral covariance is taken this many times over: the neighbour's light at the
#: own emitter is modelled as a Gaussian tail, which a realistic PSF's is not.
COVARIANCE_INFLATION = 2.0
#: The depth centring's sd is taken at least this (axial sigmas): the neighbour's light it
#: takes off is modelled along z as a Gaussian about its focus, which a realistic PSF's is
#: not (air-0.95-cover-20um, a dim emitter 2.7 sigma beside one 4.2 times brighter: centred
#: 0.42 axial sigmas deep, the statistical sd 0.05).
DEPTH_MODEL_SD = 0.15
#: Rounds of the check points (lateral sigmas from the located point, in its plane).
CHECK_ROUNDS, CHECK_STEP = 2, 0.75
CHECK_POINTS = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]]) * CHECK_STEP
#: The check's chi-square limit is its 1 - 1e-3 quantile (a resolved pair's members' check's
#: false alarm, :data:`~find_plugin.core.survey.pair_probes.CHECK_FALSE_ALARM`).
_CHECK_Z = 3.0902


@dataclass(frozen=True)
class ShoulderResult:
    """What :func:`locate_in_shoulder` found: ``located`` whether the emitter is claimed at
    ``final_um`` (µm; else the reason why not in ``reason``); ``i_max_cps`` its own rate (the
    trace's above the background and the neighbour's modelled light), ``snr`` the raw trace's,
    ``focus_time_s`` when the trace ended; ``measurements`` the dwells spent; ``fit``."""

    located: bool
    reason: str
    final_um: np.ndarray
    measurements: int
    i_max_cps: float = math.nan
    snr: float = math.nan
    focus_time_s: float = math.nan
    fit: ShoulderFit | None = None


def worth_locating(start_um, neighbour_peak_um, calibration: Calibration) -> bool:
    """Whether the neighbour's peak lies :data:`NEAREST`-:data:`FARTHEST` lateral sigmas
    from the target's start."""
    d = calibration.to_normalised(np.asarray(neighbour_peak_um, dtype=float)
                                  - np.asarray(start_um, dtype=float))[:2]
    return bool(np.all(np.isfinite(d)) and NEAREST <= float(np.hypot(*d)) <= FARTHEST)


@dataclass(frozen=True)
class ShoulderStage:
    """The stage, counter and settings :func:`locate_in_shoulder` works with."""

    transit: SafeStage
    counter: SafeCounter
    calibration: Calibration
    inside: Callable[[np.ndarray], bool]
    settle_timeout_s: float
    should_stop: Callable[[], bool]
    trace_periods: int
    trace_dwell_s: float
    now: Callable[[], float]
    eps: float = 0.1


def shoulder_stage(transit: SafeStage, counter: SafeCounter, calibration: Calibration,
                   settings: EmitterSettings, start_um, should_stop: Callable[[], bool],
                   eps: float) -> ShoulderStage:
    """The :class:`ShoulderStage` of a survey's emitter settings, its box around ``start_um``
    (µm) and a trace of at least 20 periods (the check's own rate)."""
    begin = np.asarray(start_um, dtype=float)
    box = settings.bounding_box_um
    return ShoulderStage(transit, counter, calibration,
                         inside=lambda p: bool(np.all(np.abs(np.asarray(p) - begin) <= box)),
                         settle_timeout_s=settings.settle_timeout_s, should_stop=should_stop,
                         trace_periods=max(settings.trace_periods, 20),
                         trace_dwell_s=settings.trace_dwell_s, now=settings.now, eps=eps)


def shoulder_result(found: ShoulderResult, first: EmitterResult, neighbour: str
                    ) -> EmitterResult:
    """The focused result of a located ``found`` (after ``first``, whose focus climbed to
    ``neighbour``; its measurements include ``found``'s)."""
    reason = found.reason.replace("neighbour,", f"neighbour {neighbour},", 1)
    return EmitterResult(Status.FOCUSED, found.final_um, reason=clean_text(reason),
                         i_max=found.i_max_cps, snr=found.snr,
                         measurements=first.measurements,
                         search_measurements=first.search_measurements, search=first.search,
                         focus_time_s=found.focus_time_s, focus_s=first.focus_s,
                         beside_peak_um=np.asarray(first.final_um, dtype=float).copy())


@dataclass(frozen=True)
class LocatedTwo:
    """The two emitters a shoulder fit located, as the naming of a pair takes them
    (:func:`~.survey_naming.pair_names_both`): ``members_um`` (2, 3) µm, the own first."""

    members_um: np.ndarray


def locate_in_shoulder(rig: ShoulderStage, start_um, neighbour_peak_um,
                       population: WidthPopulation, name: str = "") -> ShoulderResult | None:
    """Locate the target ``name`` listed at ``start_um`` (µm, its corrected start) beside the
    neighbour whose focus ended at ``neighbour_peak_um`` (µm); None when stopped. A hardware
    fault is raised; any other failure halts the stage and is a result not located."""
    try:
        return _locate(rig, start_um, neighbour_peak_um, population)
    except HARDWARE_FAULTS:
        raise
    except Exception as exc:  # noqa: BLE001 - a failed location leaves the first verdict
        log.exception("survey: emitter %s: locating it beside the neighbour failed", name)
        halt_quietly(rig.transit)
        return ShoulderResult(False, f"{type(exc).__name__}: {exc}",
                              np.asarray(start_um, dtype=float), 0)


def _locate(rig: ShoulderStage, start_um, neighbour_peak_um,
            population: WidthPopulation) -> ShoulderResult | None:
    cal = rig.calibration
    start = np.asarray(start_um, dtype=float)
    offset = cal.to_normalised(np.asarray(neighbour_peak_um, dtype=float) - start)
    design = shoulder_design(offset[:2])
    points = [start + cal.to_um(np.append(xy, 0.0)) for xy in design]
    if not all(rig.inside(p) for p in points):
        return ShoulderResult(False, "a probe outside the emitter's box", start, 0)
    dwell = cal.dwell_s
    background = cal.background_cps * dwell
    rounds: list[list[float]] = []
    fit: ShoulderFit | None = None
    while len(rounds) < MAX_ROUNDS:
        row = _round(rig, points, dwell)
        if row is None:
            return None
        rounds.append(row)
        if len(rounds) < MIN_ROUNDS:
            continue
        fit = fit_shoulder(design, np.array(rounds), background, offset[:2], offset[2],
                           population.prior())
        if len(rounds) >= GIVE_UP_ROUNDS and fit.evidence < HOPELESS_EVIDENCE:
            break
        if fit.evidence >= SHOULDER_EVIDENCE and np.all(fit.own_sd <= GOAL_SD):
            break
    spent = len(rounds) * len(points)
    assert fit is not None
    if not fit.evidence >= SHOULDER_EVIDENCE:
        return ShoulderResult(False, f"no emitter beside the neighbour (likelihood ratio "
                              f"{fit.evidence:.3g} in {len(rounds)} rounds)", start, spent,
                              fit=fit)
    apart = float(np.hypot(*(fit.own_xy - fit.neighbour_xy)))
    if not apart >= MIN_SEPARATION:
        return ShoulderResult(False, f"the emitter fitted {apart:.2g} sigma from the neighbour: "
                              "a close pair's, not a shoulder's", start, spent, fit=fit)
    return _visit(rig, start, fit, spent, len(rounds))


def _round(rig: ShoulderStage, points, dwell: float) -> list[float] | None:
    row = []
    for p in points:
        n = count_at(rig.transit, rig.counter, p, dwell, should_stop=rig.should_stop,
                     settle_timeout_s=rig.settle_timeout_s)
        if n is None:
            return None
        row.append(n)
    return row


def _visit(rig: ShoulderStage, start: np.ndarray, fit: ShoulderFit, spent: int,
           n_rounds: int) -> ShoulderResult | None:
    """Go to the fitted own emitter, centre its depth, trace and check there."""
    cal = rig.calibration
    located = start + cal.to_um(np.append(fit.own_xy, 0.0))
    if not rig.inside(located):
        return ShoulderResult(False, "the located emitter outside its box", start, spent,
                              fit=fit)

    def neighbour(point_um) -> float:
        return float(fit.neighbour_counts(cal.to_normalised(np.asarray(point_um) - start))[0])

    centred = centre_depth(rig.transit, rig.counter, cal, located, inside=rig.inside,
                           settle_timeout_s=rig.settle_timeout_s, should_stop=rig.should_stop,
                           known_counts=neighbour)
    if centred is None:
        return None
    point, offsets, dwells = centred
    spent += dwells
    depth_sd = max(offsets[-1].sd, DEPTH_MODEL_SD) if offsets else math.inf
    trace = rig.counter.trace_cps(rig.trace_periods, rig.trace_dwell_s)
    spent += rig.trace_periods
    t_trace = rig.now()
    stats = trace_stats(trace, cal.background_cps)
    own_cps = stats.i_max_cps - neighbour(point) / cal.dwell_s
    cov = np.zeros((3, 3))
    cov[:2, :2] = COVARIANCE_INFLATION * fit.own_cov
    cov[2, 2] = depth_sd**2
    p_zone = float(TargetZone(rig.eps).probability_inside_exact(cov)[0])
    head = (f"located beside the brighter neighbour, in its shoulder (no peak of its own), by "
            f"a fit of the two (likelihood ratio {fit.evidence:.3g} in {n_rounds} rounds)")
    if not p_zone >= ZONE_PROBABILITY:
        return ShoulderResult(False, f"{head}, but in its zone with P {p_zone:.2f} only", point,
                              spent, fit=fit)
    checked = _check(rig, point, start, fit, own_cps * cal.dwell_s, neighbour)
    if checked is None:
        return None
    chi2, limit, dwells = checked
    spent += dwells
    if not chi2 <= limit:
        return ShoulderResult(False, f"{head}, but the counts around it do not fit (chi-square "
                              f"{chi2:.3g} > {limit:.3g})", point, spent, fit=fit)
    return ShoulderResult(True, f"{head}; checked around it", point, spent,
                          i_max_cps=own_cps, snr=stats.snr, focus_time_s=t_trace, fit=fit)


def _check(rig: ShoulderStage, point: np.ndarray, start: np.ndarray, fit: ShoulderFit,
           own_counts: float, neighbour: Callable) -> tuple[float, float, int] | None:
    """The chi-square of fresh counts at :data:`CHECK_POINTS` around ``point`` (µm) against
    the fit's prediction (the own emitter at ``own_counts`` per dwell there), its limit
    (:data:`~find_plugin.core.survey.pair_probes.CHECK_FALSE_ALARM`) and the dwells spent."""
    cal = rig.calibration
    here = cal.to_normalised(point - start)
    goals = [point + cal.to_um(np.append(step, 0.0)) for step in CHECK_POINTS]
    goals = [g for g in goals if rig.inside(g)]
    if not goals:
        return math.inf, 0.0, 0
    counts = []
    for _ in range(CHECK_ROUNDS):
        row = _round(rig, goals, cal.dwell_s)
        if row is None:
            return None
        counts.append(row)
    n = np.mean(counts, axis=0)
    xy = np.array([cal.to_normalised(g - start)[:2] for g in goals])
    profile = fit.own_profile(xy) / float(fit.own_profile(here[None, :2])[0])
    background = cal.background_cps * cal.dwell_s
    lam = background + np.array([neighbour(g) for g in goals]) + max(own_counts, 0.0) * profile
    # the prediction's own error: the own emitter's position (the fit's covariance, inflated)
    w2 = np.exp(2.0 * fit.parameters[6:8])
    grad = max(own_counts, 0.0) * profile[:, None] * (xy - fit.own_xy) / w2
    pred_var = COVARIANCE_INFLATION * np.einsum("mi,ij,mj->m", grad, fit.own_cov, grad)
    var = (np.maximum(lam + fit.flicker_sq * (lam - background) ** 2, 1.0) / CHECK_ROUNDS
           + pred_var)
    chi2 = float(np.sum((n - lam) ** 2 / var))
    k = len(goals)
    limit = k * (1.0 - 2.0 / (9.0 * k) + _CHECK_Z * math.sqrt(2.0 / (9.0 * k))) ** 3
    return chi2, float(limit), CHECK_ROUNDS * k
