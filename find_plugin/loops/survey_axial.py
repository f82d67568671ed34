"""A survey emitter's axial test on the stage: is the focused peak one emitter along z, or two
emitters at different depths that the lateral ring took for one
(:mod:`find_plugin.core.survey.axial_profile`)?

After the shape test has found one emitter (or one beside a neighbour) and the trace has been
recorded at the focus, :func:`measure_axial` measures rounds of two probes, one calibrated
axial sigma above and below the focus, until the axial height says "one emitter" or "blend" or
the rounds are spent, and returns the stage to the focus. :func:`centre_depth` measures the same
probes around a "beside" verdict's emitter and moves the stage to the depth they centre
(:func:`~find_plugin.core.survey.axial_profile.axial_offset`). The trace gives the centre's rate and
the emitter's flicker; without one, :data:`CENTRE_DWELLS` dwells at the focus do.

Positions in µm, rates in counts/s, times in s.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TypeVar

import numpy as np

from ..core import Calibration
from ..core.survey.axial_profile import (
    PROBE_Z,
    AxialOffset,
    AxialProfile,
    axial_offset,
    axial_profile,
    centre_from_trace,
)
from .probe import count_at
from .safety import SafeCounter, SafeStage

T = TypeVar("T", AxialProfile, AxialOffset)

#: Dwells at the focus that stand for the trace when none was recorded.
CENTRE_DWELLS = 20


def measure_axial(transit: SafeStage, counter: SafeCounter, calibration: Calibration,
                  focus_um, trace_cps: np.ndarray, trace_dwell_s: float, *,
                  inside: Callable[[np.ndarray], bool], settle_timeout_s: float,
                  should_stop: Callable[[], bool]) -> tuple[AxialProfile | None, int] | None:
    """Measure the axial test around ``focus_um`` (µm); return (the profile, dwells spent),
    the profile None when a probe lies outside the emitter's box (``inside``), or None when
    stopped. ``trace_cps``: the trace recorded at the focus (counts/s per period of
    ``trace_dwell_s``); the stage ends back at ``focus_um``."""
    focus = np.asarray(focus_um, dtype=float)
    dz = np.array([0.0, 0.0, PROBE_Z * float(calibration.sigma_um[2])])
    points = (focus + dz, focus - dz)
    if not all(inside(p) for p in points):
        return None, 0
    dwell = calibration.dwell_s
    background = calibration.background_cps * dwell
    spent = 0
    trace = np.asarray(trace_cps, dtype=float)
    if trace.size < CENTRE_DWELLS:
        trace = np.array([counter.rate_cps(dwell) for _ in range(CENTRE_DWELLS)])
        trace_dwell_s, spent = dwell, CENTRE_DWELLS
    centre = centre_from_trace(trace * trace_dwell_s, dwell / trace_dwell_s, background)
    measured = _probe_rounds(transit, counter, points, dwell,
                             lambda rounds: axial_profile(rounds, centre, background),
                             settle_timeout_s=settle_timeout_s, should_stop=should_stop)
    if measured is None or not transit.travel_to_um(focus, should_stop, settle_timeout_s):
        return None
    profile, dwells = measured
    return profile, spent + dwells


def _probe_rounds(transit: SafeStage, counter: SafeCounter, points, dwell_s: float,
                  judge: Callable[[np.ndarray], T], *, settle_timeout_s: float,
                  should_stop: Callable[[], bool]) -> tuple[T, int] | None:
    """Measure rounds of one dwell at each of ``points`` (µm) until ``judge`` of the rounds'
    counts ((k, len(points)) per dwell) is ``decided`` or a stop is asked for; return (the
    last judgement, dwells spent), or None when stopped mid-round."""
    rounds: list[list[float]] = []
    while True:
        row = []
        for goal in points:
            counts = count_at(transit, counter, goal, dwell_s, should_stop=should_stop,
                              settle_timeout_s=settle_timeout_s)
            if counts is None:
                return None
            row.append(counts)
        rounds.append(row)
        judged = judge(np.array(rounds))
        if judged.decided or should_stop():
            return judged, len(rounds) * len(points)


#: Corrections :func:`centre_depth` makes at most (the second only after a first of more than
#: :data:`SECOND_LOOK` axial sigmas, whose probes no longer bracketed the peak evenly).
CENTRE_STEPS = 2
SECOND_LOOK = 0.3


def centre_depth(transit: SafeStage, counter: SafeCounter, calibration: Calibration, at_um, *,
                 inside: Callable[[np.ndarray], bool], settle_timeout_s: float,
                 should_stop: Callable[[], bool],
                 known_counts: Callable[[np.ndarray], float] | None = None
                 ) -> tuple[np.ndarray, list[AxialOffset], int] | None:
    """Centre the depth of the point ``at_um`` (µm) on the peak the two axial probes see:
    return (the point the stage ends at, µm; the offsets measured; dwells spent), or None when
    stopped. A probe or a corrected point outside the emitter's box (``inside``) ends the
    corrections where the stage is. ``known_counts(point_um)``: counts per dwell of light
    known not to be this emitter's (a neighbour's modelled light), taken off with the
    background."""
    point = np.asarray(at_um, dtype=float).copy()
    sigma_z = float(calibration.sigma_um[2])
    dz = np.array([0.0, 0.0, PROBE_Z * sigma_z])
    dwell = calibration.dwell_s
    background = calibration.background_cps * dwell
    offsets: list[AxialOffset] = []
    spent = 0
    for _ in range(CENTRE_STEPS):
        probes = (point + dz, point - dz)
        if not all(inside(p) for p in probes):
            break
        under = background + (np.zeros(2) if known_counts is None
                              else np.array([known_counts(p) for p in probes], dtype=float))
        measured = _probe_rounds(transit, counter, probes, dwell,
                                 lambda rounds, under=under: axial_offset(rounds, under),
                                 settle_timeout_s=settle_timeout_s, should_stop=should_stop)
        if measured is None:
            return None
        found, dwells = measured
        spent += dwells
        offsets.append(found)
        moved = point + np.array([0.0, 0.0, found.move * sigma_z])
        if found.move == 0.0 or not inside(moved):
            break
        point = moved
        if abs(found.move) <= SECOND_LOOK:
            break
    if not transit.travel_to_um(point, should_stop, settle_timeout_s):
        return None
    return point, offsets, spent
