"""A survey emitter's shape test on the stage: one emitter, a resolved pair, or a blend.

After the final check has confirmed a focus, :func:`measure_shape` measures rounds of the lateral
ring of :mod:`find_plugin.core.survey.pair_fit` (the centre and eight points at 1.25 calibrated
sigmas, in the focal plane) and fits one and two emitters to the counts. A single emitter's fitted
widths teach the survey's :class:`~find_plugin.core.survey.pair_fit.WidthPopulation`; a pair is
*resolved* when both fitted members lie, with probability >= :data:`MEMBER_PROBABILITY`, inside
the target zone of the positions the survey records for them, else it is a blend the survey
must not call focused. A candidate the coarse map flagged as a close pair gets more rounds.

Positions in µm, rates in counts/s, times in s.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..core import Calibration, TargetZone
from ..core.survey.pair_fit import (
    PAIR_THRESHOLD,
    SINGLE_THRESHOLD,
    ShapeFit,
    WidthPopulation,
    fit_shape,
    ring_offsets,
)
from .safety import SafeCounter, SafeStage

#: Both members of a pair are recorded as focused only when each lies in the target zone of
#: its recorded position with at least this probability (as the final check's 0.98).
MEMBER_PROBABILITY = 0.98
#: Rounds of the ring: at least (a flagged close pair: ``FLAGGED_ROUNDS``), at most.
MIN_ROUNDS, FLAGGED_ROUNDS, MAX_ROUNDS = 2, 4, 8
#: Rounds at most once the ring shows two emitters: measured on until both are located.
PAIR_ROUNDS = 14
#: A pair is recorded as two focused emitters only when its evidence exceeds this many times
#: the pair threshold (on single flickering emitters the evidence reaches the threshold now
#: and then; twice it, rarely).
RESOLVED_EVIDENCE = 2.0
#: Below this dispersion (the counts' spread over Poisson's) a low ratio after the minimum
#: rounds is called single at once.
QUIET_DISPERSION = 1.5
#: The members' unknown depth offset from the blend's focus (normalised z sd): the ring is
#: measured in one focal plane, and a close pair's members lie within about +-sigma_z / 4 of
#: their common focus.
MEMBER_Z_SD = 0.15


@dataclass(frozen=True)
class ShapeVerdict:
    """What the shape test found.

    ``kind``: "single", "pair" (resolved: ``members_um`` (2, 3) µm, the brighter first, their
    ``amplitudes_cps`` (2,) and ``p_in_zone`` (2,)) or "blend" (two emitters that cannot be
    located apart); ``fit``: the last fit; ``measurements``: dwells spent.
    """

    kind: str
    fit: ShapeFit | None
    measurements: int
    rounds: int
    members_um: np.ndarray | None = None
    amplitudes_cps: np.ndarray | None = None
    p_in_zone: np.ndarray | None = None

    def describe(self) -> str:
        """Return the verdict for people (one line, no commas)."""
        if self.fit is None:
            return "shape not tested"
        f = self.fit
        head = (f"two emitters {f.separation:.2g} sigma apart (likelihood ratio "
                f"{f.ratio:.3g} in {self.rounds} ring rounds)")
        if self.kind == "pair":
            return head + "; both located"
        if self.kind == "blend":
            return head + "; not separable: the blend's peak is recorded"
        return f"one emitter (likelihood ratio {f.ratio:.2g} in {self.rounds} ring rounds)"


def _members_p_in_zone(fit: ShapeFit, z_sd: float, eps: float) -> np.ndarray:
    """P(each member lies in the zone of its fitted position), in the fitted PSF's sigmas."""
    w = np.exp(fit.pair_log_width)
    cov = np.zeros((2, 3, 3))
    cov[:, :2, :2] = fit.pair_covariance / np.outer(w, w)[None]
    cov[:, 2, 2] = z_sd**2 + MEMBER_Z_SD**2
    return np.asarray(TargetZone(eps).probability_inside(np.zeros((2, 3)), cov), dtype=float)


def measure_shape(transit: SafeStage, counter: SafeCounter, calibration: Calibration, focus_um,
                  population: WidthPopulation, *, flagged: bool, eps: float, z_sd: float,
                  settle_timeout_s: float, should_stop: Callable[[], bool],
                  inside: Callable[[np.ndarray], bool] = lambda p: True) -> ShapeVerdict | None:
    """Measure the ring around ``focus_um`` (µm) and judge the peak; None when stopped.

    ``z_sd``: the focus's normalised z uncertainty (the final check's); ``inside(p)``: whether
    a point (µm) lies in the emitter's bounding box (a probe outside is not measured, a pair
    member outside is not located); the stage ends back at ``focus_um``.
    """
    focus = np.asarray(focus_um, dtype=float)
    one = [d for d in ring_offsets() if inside(_in_plane_um(focus, calibration, d))]
    if len(one) < 7:  # the focus at the box's edge: no ring to judge its shape by
        return ShapeVerdict("untested", None, 0, 0)
    ring = _Ring(transit, counter, calibration, focus, one, settle_timeout_s, should_stop)
    measured = ring.measure(population.prior(), FLAGGED_ROUNDS if flagged else MIN_ROUNDS,
                            z_sd, eps)
    if measured is None or not transit.travel_to_um(focus, should_stop, settle_timeout_s):
        return None
    fit, rounds = measured
    if fit.ratio <= PAIR_THRESHOLD:
        population.add(fit.log_width, fit.log_width_sd)
        return ShapeVerdict("single", fit, ring.measurements, rounds)
    p = _members_p_in_zone(fit, z_sd, eps)
    members = _in_plane_um(focus, calibration, fit.pair_centres)
    located = _located(fit, p) and all(inside(m) for m in members)
    return ShapeVerdict("pair" if located else "blend", fit, ring.measurements, rounds, members,
                        fit.pair_amplitudes / calibration.dwell_s, p)


def _in_plane_um(focus_um: np.ndarray, calibration: Calibration, offsets) -> np.ndarray:
    """Positions (µm) at normalised lateral ``offsets`` ((2,) or (n, 2)) from the focus, in
    its focal plane (the calibration's one conversion)."""
    xy = np.asarray(offsets, dtype=float)
    return focus_um + calibration.to_um(np.concatenate([xy, np.zeros(xy.shape[:-1] + (1,))],
                                                       axis=-1))


def _located(fit: ShapeFit, p_in_zone: np.ndarray) -> bool:
    """Whether a pair's two members are located well enough to be two focused rows: each in
    its zone with P >= MEMBER_PROBABILITY, and strong evidence (a false pair makes two false
    claims; weaker evidence only withholds the claim, "pair (unresolved)")."""
    return bool(np.all(p_in_zone >= MEMBER_PROBABILITY)
                and fit.ratio > RESOLVED_EVIDENCE * PAIR_THRESHOLD)


class _Ring:
    """The ring's rounds around one focus: the probes measured (counts scaled to the asked
    dwell), the shape fitted every second round from ``least`` on."""

    def __init__(self, transit: SafeStage, counter: SafeCounter, calibration: Calibration,
                 focus: np.ndarray, probes: list, settle_timeout_s: float,
                 should_stop: Callable[[], bool]) -> None:
        self.transit, self.counter, self.calibration = transit, counter, calibration
        self.focus, self.probes = focus, probes
        self.settle_timeout_s, self.should_stop = settle_timeout_s, should_stop
        self.offsets: list = []
        self.counts: list[float] = []
        self.measurements = 0

    def measure(self, prior, least: int, z_sd: float, eps: float
                ) -> tuple[ShapeFit, int] | None:
        """Measure rounds until the verdict is clear or the rounds are spent: (the last fit,
        rounds), None when stopped."""
        fit, rounds, limit = None, 0, MAX_ROUNDS
        while rounds < limit:
            if not self._round() or self.should_stop():
                return None
            rounds += 1
            if rounds < least or (rounds - least) % 2:  # judged every second round
                continue
            fit = self._fit(prior)
            # clear evidence ends early; a flickering emitter (counts spread well beyond
            # Poisson) says little per round, so it is measured for all the rounds before it
            # is called single
            if fit.ratio < SINGLE_THRESHOLD and fit.dispersion < QUIET_DISPERSION:
                break
            if fit.ratio > PAIR_THRESHOLD:  # a pair: measure on until both are located
                limit = PAIR_ROUNDS
                if _located(fit, _members_p_in_zone(fit, z_sd, eps)):
                    break
        assert fit is not None
        return fit, rounds

    def _round(self) -> bool:
        """Measure every probe once; False when a move was stopped."""
        dwell = self.calibration.dwell_s
        for dxy in self.probes:
            goal = _in_plane_um(self.focus, self.calibration, dxy)
            if not self.transit.travel_to_um(goal, self.should_stop, self.settle_timeout_s):
                return False
            n = self.counter.counts(dwell)
            self.measurements += 1
            achieved = self.counter.achieved_dwell_s(dwell)
            self.offsets.append(dxy)
            self.counts.append(float(n) * dwell / achieved if achieved > 0 else math.nan)
        return True

    def _fit(self, prior) -> ShapeFit:
        ok = np.isfinite(self.counts)
        return fit_shape(np.array(self.offsets)[ok], np.array(self.counts)[ok],
                         self.calibration.background_cps * self.calibration.dwell_s, prior)
