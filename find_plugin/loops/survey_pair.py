"""A survey emitter's shape test on the stage: one emitter, a resolved pair, one emitter beside
a neighbour, or a blend.

After the final check has confirmed a focus, :func:`measure_shape` measures rounds of the lateral
ring of :mod:`find_plugin.core.survey.pair_fit` (the centre and eight points at 1.25
calibrated sigmas, in the focal plane) and fits one and two emitters to the counts. Single
emitters' fitted widths teach the survey's ``WidthPopulation``; a pair is *resolved* when both
fitted members lie, with probability >= :data:`MEMBER_PROBABILITY`, inside the target zone of
the positions the survey records for them and the counts show no third emitter under the two,
else it is a blend the survey must not call focused. A candidate the coarse map flagged as a
close pair gets more rounds.

Positions in µm, rates in counts/s, times in s.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace

import numpy as np

from ..core import Calibration, TargetZone
from ..core.survey.pair_fit import (
    PAIR_THRESHOLD,
    SINGLE_THRESHOLD,
    ShapeFit,
    fit_shape,
    ring_offsets,
)
from ..core.survey.pair_probes import (
    check_points,
    clear_of_third,
    member_design,
    members_check,
)
from ..core.survey.triple_fit import third_emitter_evidence, third_emitter_tested
from ..core.survey.widths import WidthPopulation
from .probe import count_at
from .safety import SafeCounter, SafeStage
from .shape_verdict import ShapeVerdict

#: Both members of a pair are recorded as focused only when each lies in the target zone of
#: its recorded position with at least this probability (as the final check's 0.98).
MEMBER_PROBABILITY = 0.98
#: Rounds of the members' check points a located pair is measured at before its two rows
#: are claimed (the pair's model must predict counts it was not fitted to).
CHECK_ROUNDS = 2
#: Rounds of the ring: at least (a flagged close pair: ``FLAGGED_ROUNDS``), at most.
MIN_ROUNDS, FLAGGED_ROUNDS, MAX_ROUNDS = 2, 4, 8
#: Rounds at most once the ring shows two emitters: measured on until both are located. A
#: flickering pair's dimmer member is located slowly: in 240 simulated pairs 1-1.5 sigma
#: apart, 3-8 : 1, 10-15 % flicker, 40 rounds (with :data:`LATE_ROUNDS`' limit) located 100
#: (right) against 81 with 24, the blends left 25 -> 6, none wrong with either; 0.6-1 sigma
#: apart, 27 of 54 against 24, none wrong. (Before the members' check and the refit on its
#: counts, more rounds had located more pairs with more false claims, bench survey's pairs
#: part, seed 7101: each round that says "located" is a chance to stop on a wrong fit, which
#: the check's fresh counts now refuse.)
PAIR_ROUNDS = 40
#: A pair first located after this many rounds is claimed only when the counts show no hint
#: of a third emitter (:data:`LATE_TRIPLE_EVIDENCE`): it has been judged on every round since
#: the ring first showed two emitters, and each look is a chance for a crowd's fit to pass a
#: marginal limit once. (With 40 rounds and the first limits alone, bench survey's discovery,
#: seed 2026, claimed a false pair partner located at round 39, beside a third emitter 2.8
#: sigma off, its third-emitter evidence 12.2. Of 168 simulated flickering pairs 1-1.5 sigma
#: apart, 3-8 : 1, the 11 located after round 24 were all right, with evidence 0-2.4; their
#: profiles were 5.7-7.8, just past :data:`PROFILE_CHI2`, as every sequential test's
#: statistic is when it stops, so a stricter profile would refuse them all.)
LATE_ROUNDS = 24
#: A pair is recorded as two focused emitters only when its evidence exceeds this (a single
#: emitter's evidence, about chi-square with 4 degrees of freedom, exceeds it with probability
#: 1e-4: a false pair makes two false claims).
RESOLVED_EVIDENCE = 24.0
#: A located pair's fit must beat its best rival configuration (:attr:`ShapeFit.rival_chi2`)
#: by this chi-square: a likelihood ratio of 100.
RIVAL_CHI2 = 9.2
#: Neither member of a located pair may lie a zone's radius off along the pair's axis at a
#: chi-square rise below this (:attr:`ShapeFit.profile_chi2`; chi-square, 1 degree of
#: freedom: 5.4 is its 98 % quantile, as :data:`MEMBER_PROBABILITY`).
PROFILE_CHI2 = 5.4
#: Neither a located pair nor an emitter located beside a neighbour is claimed when the
#: counts show a third emitter under the two beyond this evidence
#: (:func:`~find_plugin.core.survey.triple_fit.third_emitter_evidence`, on the scale of the pair's
#: :data:`~find_plugin.core.survey.pair_fit.PAIR_THRESHOLD`): a close pair beside a third
#: emitter fits as two emitters with one member at the pair's blend, in neither member's zone.
TRIPLE_EVIDENCE = 15.0
#: :data:`TRIPLE_EVIDENCE` for a pair located after :data:`LATE_ROUNDS` rounds: no more than
#: a hint (twice :data:`CROWD_HINT`).
LATE_TRIPLE_EVIDENCE = 10.0
#: An emitter located beside a neighbour whose counts hint at a third emitter (evidence above
#: this, but not yet :data:`TRIPLE_EVIDENCE`) is measured ``CROWD_ROUNDS`` designed rounds more
#: and judged again: a crowd's evidence grows with the counts, chance's does not. (Beside a
#: pair 0.8-1 sigma apart with a third emitter 2.6-3.2 sigma off, 4 of 60 simulated crowds
#: claimed the pair's blend with evidence 6.9-13.5, 1 with the rounds; 46 of 60 emitters
#: beside a deeper neighbour were located against 49.) Not for a neighbour held at the fit's
#: lateral bound or farther than ``CROWD_REACH`` fitted widths (beyond the designed probes'
#: reach, seen in its tail only), whose misfit grows with the counts too (an emitter beside a
#: neighbour 3.3 sigma off, measured on, was refused as a blend in bench survey's discovery,
#: seed 3141).
CROWD_HINT, CROWD_ROUNDS, CROWD_REACH = 5.0, 6, 3.0
#: Two emitters at least this far apart (lateral, fitted widths) make two peaks (the sum of
#: two equal Gaussians has two maxima beyond 2 sigma; the margin is for the fit's error): the
#: fit's far member is then a neighbour of the focused emitter, not half of a blend
#: ("beside"). (At 2.2, 3 of 40 simulated pairs 1.2-2 sigma apart were taken for one.)
SEPARATE_PEAK = 2.5
#: A ring whose evidence is above this (a chi-square of 4 degrees of freedom exceeds 8 with P
#: 0.09) but not yet a pair's is measured on in rounds designed on its two-emitter fit (where
#: one and two emitters differ most, as a pair's are) and up to ``SUGGESTIVE_ROUNDS`` rounds: a
#: dim member beside a bright one, flickering or not, shows only slowly in the ring, whose
#: points pass over it (a member 1.2 sigma from the focus lies on the ring and the one-emitter
#: fit's shift and widths take up much of its light). In simulated pairs 1.1-1.4 sigma apart,
#: 3.5-7 : 1, 39 of 64 were located with the ring alone, 49 with the designed rounds; 24
#: single emitters (2 % or 20 % flicker) stayed single with both.
SUGGESTIVE_EVIDENCE, SUGGESTIVE_ROUNDS = 8.0, 14
#: Below this dispersion (the counts' spread over Poisson's) a low ratio after the minimum
#: rounds is called single at once.
QUIET_DISPERSION = 1.5
#: The members' unknown depth offset from the blend's focus (normalised z sd, the prior of
#: the fit, with the focus's own z error): a close pair's members lie within about
#: +-sigma_z / 2 of each other, and the focus ends near the brighter one, so the dimmer one
#: may lie up to sigma_z / 2 from it (sd 0.3 covers that; at 0.15 the dimmer member's depth
#: was pulled to the focus's and 2 of 281 simulated pairs 1-2 sigma apart were claimed with a
#: member outside its zone, at 0.3 none of 284).
MEMBER_Z_SD = 0.3
#: Where the rounds after the ring first shows two emitters may probe (normalised): lateral
#: offsets on a grid of this step within this radius of the focus, in the focal plane and one
#: axial sigma above and below it (each inside the emitter's box).
DESIGN_STEP, DESIGN_RADIUS, DESIGN_DEPTHS = 0.25, 2.25, (-1.0, 0.0, 1.0)


def _members_p_in_zone(fit: ShapeFit, eps: float) -> np.ndarray:
    """P(each member lies in the zone of its fitted position), in the fitted PSF's sigmas (the
    depth's uncertainty, the fit's, includes its prior: the focus's z error and the members'
    spread about it). Exact for the covariance's shape: a dim member's error is long along
    the pair's axis (:meth:`~find_plugin.core.TargetZone.probability_inside_exact`)."""
    scale = np.exp(-np.append(fit.pair_log_width, fit.pair_log_axial))
    cov = fit.pair_covariance * np.outer(scale, scale)[None]
    return TargetZone(eps).probability_inside_exact(cov)


def _depth_sd(z_sd: float) -> float:
    """The fit's prior sd of a member's depth offset from the focal plane (normalised)."""
    return math.hypot(z_sd, MEMBER_Z_SD)


def _design_candidates(focus: np.ndarray, calibration: Calibration,
                       inside: Callable[[np.ndarray], bool]) -> np.ndarray:
    """The normalised offsets (c, 3) the member design may choose from, inside the box."""
    steps = np.arange(-DESIGN_RADIUS, DESIGN_RADIUS + 1e-9, DESIGN_STEP)
    gx, gy = np.meshgrid(steps, steps)
    lateral = np.column_stack([gx.ravel(), gy.ravel()])
    lateral = lateral[np.hypot(lateral[:, 0], lateral[:, 1]) <= DESIGN_RADIUS + 1e-9]
    grid = np.vstack([np.column_stack([lateral, np.full(len(lateral), z)])
                      for z in DESIGN_DEPTHS])
    keep = [inside(focus + calibration.to_um(d)) for d in grid]
    return grid[np.asarray(keep, dtype=bool)]


def measure_shape(transit: SafeStage, counter: SafeCounter, calibration: Calibration, focus_um,
                  population: WidthPopulation, *, flagged: bool, eps: float, z_sd: float,
                  settle_timeout_s: float, should_stop: Callable[[], bool],
                  inside: Callable[[np.ndarray], bool] = lambda p: True,
                  neighbours_um: np.ndarray | None = None) -> ShapeVerdict | None:
    """Measure the ring around ``focus_um`` (µm) and judge the peak; None when stopped.

    ``z_sd``: the focus's normalised z uncertainty (the final check's); ``inside(p)``: whether
    a point (µm) lies in the emitter's bounding box (a probe outside is not measured, a pair
    member outside is not located); ``neighbours_um`` (k, 3): the other listed emitters'
    positions near the focus (µm, drift-corrected), whose light the designed and check probes
    keep clear of (:func:`~find_plugin.core.survey.pair_probes.clear_of_third`); the
    stage ends back at ``focus_um``.
    """
    focus = np.asarray(focus_um, dtype=float)
    verdict = _measure_shape(transit, counter, calibration, focus, population, flagged, eps,
                             z_sd, settle_timeout_s, should_stop, inside, neighbours_um)
    if verdict is None:
        return None
    fit = verdict.fit
    crowded = (verdict.kind == "blend" and fit is not None and third_emitter_tested(fit)
               and not _two_only(fit))
    return replace(verdict, focus_um=focus.copy(),
                   third_evidence=third_emitter_evidence(fit) if crowded else math.nan)


def _measure_shape(transit: SafeStage, counter: SafeCounter, calibration: Calibration,
                   focus: np.ndarray, population: WidthPopulation, flagged: bool, eps: float,
                   z_sd: float, settle_timeout_s: float, should_stop: Callable[[], bool],
                   inside: Callable[[np.ndarray], bool],
                   neighbours_um: np.ndarray | None) -> ShapeVerdict | None:
    """:func:`measure_shape`'s rounds and verdict (``focus`` µm)."""
    one = [np.append(d, 0.0) for d in ring_offsets()
           if inside(_in_plane_um(focus, calibration, d))]
    if len(one) < 7:  # the focus at the box's edge: no ring to judge its shape by
        return ShapeVerdict("untested", None, 0, 0)
    ring = _Ring(transit, counter, calibration, focus, one, settle_timeout_s, should_stop)
    ring.candidates = _design_candidates(focus, calibration, inside)
    ring.inside = inside
    if neighbours_um is not None and len(neighbours_um):
        ring.neighbours = calibration.to_normalised(
            np.asarray(neighbours_um, dtype=float).reshape(-1, 3) - focus)
    judging = _PairJudging(ring, population, z_sd, eps)
    measured = ring.measure(population.prior(), FLAGGED_ROUNDS if flagged else MIN_ROUNDS,
                            judging.depth_sd, eps)
    if measured is None or not ring.back():
        return None
    fit, rounds = measured
    if fit.ratio <= PAIR_THRESHOLD:
        population.add(fit.log_width, fit.log_width_sd)
        return ShapeVerdict("single", fit, ring.measurements, rounds)
    verdict = judging.pair(fit, rounds)
    if verdict is None or verdict.kind != "blend" or verdict.check_failed is not None:
        return verdict
    if _beside(fit, verdict.p_in_zone, verdict.members_um, inside, eps, _late(ring.rounds)) is None:
        return verdict
    return judging.beside(fit, rounds)


class _PairJudging:
    """Judging a ring's two-emitter fit as a located pair or a blend (the members' check and
    the refit on its fresh counts included)."""

    def __init__(self, ring: _Ring, population: WidthPopulation, z_sd: float, eps: float):
        self.ring, self.population, self.eps = ring, population, eps
        self.depth_sd = _depth_sd(z_sd)

    def refit(self):
        """Fit the shape again on all of the ring's counts (the members' check's included):
        the fit, its members' P(in zone) and their positions (µm). A pair located on the round
        that first said so is there partly by chance (the rounds stop when it does); fresh
        counts confirm it or not."""
        fit = self.ring._fit(self.population.prior(), self.depth_sd)
        return fit, _members_p_in_zone(fit, self.eps), self.ring._members_um(fit)

    def beside(self, fit: ShapeFit, rounds: int) -> ShapeVerdict | None:
        """The verdict on a fit that locates the focused emitter beside a neighbour: confirmed
        on :data:`CHECK_ROUNDS` fresh rounds and the members' check (as a located pair is),
        "beside"; else the rounds a pair has left, then judged as one ("pair" or "blend").
        None when stopped."""
        ring = self.ring
        refitted = self._designed_rounds(fit, CHECK_ROUNDS)
        if refitted is None:
            return None
        fit, p, members = refitted
        late = _late(ring.rounds)
        near = _beside(fit, p, members, ring.inside, self.eps, late)
        if (near is not None and fit.member_within_lateral_reach(1 - near)
                and fit.separation < CROWD_REACH and third_emitter_evidence(fit) > CROWD_HINT):
            refitted = self._designed_rounds(fit, CROWD_ROUNDS)  # a crowd, or chance?
            if refitted is None:
                return None
            fit, p, members = refitted
            near = _beside(fit, p, members, ring.inside, self.eps, late)
        if near is not None:  # and the model predicts the counts at both members' check points
            checked = _check_members(ring, fit, ring.inside)
            if checked is None or not ring.back():
                return None
            near = near if checked[0] <= checked[1] else None
        amplitudes = fit.pair_amplitudes / ring.calibration.dwell_s
        if near is not None:
            return ShapeVerdict("beside", fit, ring.measurements, rounds, members, amplitudes,
                                p, near_member=near)
        if ring.rounds >= PAIR_ROUNDS:
            return ShapeVerdict("blend", fit, ring.measurements, rounds, members, amplitudes, p)
        return self._measured_on()  # not beside a neighbour: a pair after all?

    def _designed_rounds(self, fit: ShapeFit, rounds: int):
        """Measure ``rounds`` rounds designed on ``fit``, travel back to the focus and return
        :meth:`refit`; None when stopped."""
        ring = self.ring
        for _ in range(rounds):
            if not ring._round(ring._designed(fit)) or ring.should_stop():
                return None
        return self.refit() if ring.back() else None

    def _measured_on(self, *, again: bool = True) -> ShapeVerdict | None:
        """The pair's rounds left, measured from where the ring stopped, and their last fit
        judged as a pair (:meth:`pair`); None when stopped."""
        measured = self.ring.measure(self.population.prior(), MIN_ROUNDS, self.depth_sd,
                                     self.eps, beside=False)
        if measured is None or not self.ring.back():
            return None
        return self.pair(*measured, again=again)

    def pair(self, fit: ShapeFit, rounds: int, *, again: bool = True) -> ShapeVerdict | None:
        """The verdict on ``fit``: "pair" when both members are located, inside the box, the
        members' check counts fit and the refit with them locates both, less than
        :data:`SEPARATE_PEAK` apart (beyond: "beside" or "blend"); else "blend". A refit that
        no longer locates both (``again``) is measured on and judged once more; None: stopped."""
        ring = self.ring
        p, members = _members_p_in_zone(fit, self.eps), ring._members_um(fit)
        late = _late(ring.rounds)
        located = _located(fit, p, self.eps, late) and all(ring.inside(m) for m in members)
        failed = near = None
        if located:  # two focused rows are claimed only where the model predicts fresh counts
            checked = _check_members(ring, fit, ring.inside)
            if checked is None or not ring.back():
                return None
            if checked[0] > checked[1]:
                located, failed = False, checked
            else:  # and where all the counts, the fresh ones too, still locate both members
                fit, p, members = self.refit()
                located = (_located(fit, p, self.eps, late)
                           and all(ring.inside(m) for m in members))
                if located and fit.separation >= SEPARATE_PEAK:  # two peaks: a neighbour
                    near, located = _beside(fit, p, members, ring.inside, self.eps, late), False
                if not located and near is None and again and ring.rounds < PAIR_ROUNDS:
                    return self._measured_on(again=False)
        kind = "beside" if near is not None else "pair" if located else "blend"
        return ShapeVerdict(kind, fit, ring.measurements, rounds, members,
                            fit.pair_amplitudes / ring.calibration.dwell_s, p, failed,
                            near_member=near or 0)


def _beside(fit: ShapeFit, p_in_zone: np.ndarray, members_um: np.ndarray,
            inside: Callable[[np.ndarray], bool], eps: float, late: bool = False) -> int | None:
    """The member of an unlocated two-emitter fit that is the focused emitter, when the other is
    a neighbour with a peak of its own (at least :data:`SEPARATE_PEAK` fitted widths away, or
    held at the fit's bound: the tail of something farther) and the near one is located as a
    pair's member must be (in its zone with P >= MEMBER_PROBABILITY, clear of the bounds, no
    rival configuration, its profile along the axis; no third emitter, ``late``: on the limit of
    a pair located late); None otherwise."""
    lateral = fit.pair_centres / np.exp(fit.pair_log_width)
    k = int(np.argmin(np.hypot(lateral[:, 0], lateral[:, 1])))
    apart = fit.separation >= SEPARATE_PEAK or not fit.member_within_reach(1 - k)
    if not (apart and inside(members_um[k]) and _trusted(fit)
            and _member_located(fit, p_in_zone, k, eps) and _two_only(fit, late)):
        return None
    return k


def _late(rounds: int) -> bool:
    """Whether a pair judged after ``rounds`` ring rounds is judged on the late limits
    (:data:`LATE_ROUNDS`)."""
    return rounds > LATE_ROUNDS


def _check_members(ring: _Ring, fit: ShapeFit, inside: Callable[[np.ndarray], bool]
                   ) -> tuple[float, float] | None:
    """Measure :data:`CHECK_ROUNDS` rounds at the members' check points inside the box and
    return (chi-square, limit) of :func:`~find_plugin.core.survey.pair_fit.members_check`;
    None when stopped. Fewer than half the points inside the box: (inf, 0), unchecked."""
    points = [p for p in ring.clear_of_neighbours(fit, check_points(fit))
              if inside(ring.focus + ring.calibration.to_um(p))]
    if 2 * len(points) < len(check_points(fit)):
        return math.inf, 0.0
    first = len(ring.counts)
    for _ in range(CHECK_ROUNDS):
        if not ring._round(points) or ring.should_stop():
            return None
    return members_check(fit, np.array(ring.offsets[first:]), np.array(ring.counts[first:]))


def _in_plane_um(focus_um: np.ndarray, calibration: Calibration, offsets) -> np.ndarray:
    """Positions (µm) at normalised lateral ``offsets`` ((2,) or (n, 2)) from the focus, in
    its focal plane (the calibration's one conversion)."""
    xy = np.asarray(offsets, dtype=float)
    return focus_um + calibration.to_um(np.concatenate([xy, np.zeros(xy.shape[:-1] + (1,))],
                                                       axis=-1))


def _located(fit: ShapeFit, p_in_zone: np.ndarray, eps: float, late: bool = False) -> bool:
    """Whether a pair's two members are located well enough to be two focused rows: each in
    its zone with P >= MEMBER_PROBABILITY, clear of the fit's bounds, strong evidence (a
    false pair makes two false claims; weaker evidence only withholds the claim, "pair
    (unresolved)") and no third emitter under the two."""
    return (_trusted(fit) and all(_member_located(fit, p_in_zone, k, eps) for k in (0, 1))
            and _two_only(fit, late))


def _two_only(fit: ShapeFit, late: bool = False) -> bool:
    """Whether the counts show no third emitter under the fit's two (:data:`TRIPLE_EVIDENCE`,
    ``late``: :data:`LATE_TRIPLE_EVIDENCE`; asked for last: it refits)."""
    return third_emitter_evidence(fit) <= (LATE_TRIPLE_EVIDENCE if late else TRIPLE_EVIDENCE)


def _trusted(fit: ShapeFit) -> bool:
    """Whether a two-emitter fit may place members at all: strong evidence (a false pair makes
    two false claims) and no rival configuration nearly as good."""
    return fit.ratio > RESOLVED_EVIDENCE and fit.rival_chi2 > RIVAL_CHI2


def _member_located(fit: ShapeFit, p_in_zone: np.ndarray, k: int, eps: float) -> bool:
    """Whether member ``k`` of the fit is located: in its zone with P >= MEMBER_PROBABILITY,
    clear of the fit's bounds, and not a zone's radius off along the pair's axis at a
    chi-square below :data:`PROFILE_CHI2` (the profile, asked for last: it refits)."""
    return bool(p_in_zone[k] >= MEMBER_PROBABILITY and fit.member_within_reach(k)
                and fit.profile_chi2(k, TargetZone(eps).radius) > PROFILE_CHI2)


class _Ring:
    """The ring's rounds around one focus: the probes measured (counts scaled to the asked
    dwell), the shape fitted every second round from ``least`` on; once the fit shows two
    emitters, each further round is designed on the last fit to locate its members
    (:func:`~find_plugin.core.survey.pair_fit.member_design` among ``candidates``) and judged."""

    def __init__(self, transit: SafeStage, counter: SafeCounter, calibration: Calibration,
                 focus: np.ndarray, probes: list, settle_timeout_s: float,
                 should_stop: Callable[[], bool]) -> None:
        self.transit, self.counter, self.calibration = transit, counter, calibration
        self.focus, self.probes = focus, probes
        self.settle_timeout_s, self.should_stop = settle_timeout_s, should_stop
        self.candidates = np.zeros((0, 3))
        self.inside: Callable[[np.ndarray], bool] = lambda p: True
        self.neighbours = np.zeros((0, 3))  # other listed emitters (normalised, from the focus)
        self.rounds, self.limit = 0, MAX_ROUNDS  # measured so far, and at most
        self.offsets: list = []
        self.counts: list[float] = []
        self.measurements = 0

    def measure(self, prior, least: int, depth_sd: float, eps: float, *,
                beside: bool = True) -> tuple[ShapeFit, int] | None:
        """Measure rounds until the verdict is clear or the rounds are spent: (the last fit,
        rounds), None when stopped. ``beside``: a fit that locates the focused emitter beside
        a neighbour ends the rounds too. Called again (``beside`` False) it measures on from
        where it stopped."""
        fit, rounds, probes = None, self.rounds, self.probes
        if rounds:  # measuring on: the pair rounds again, designed on the last fit
            fit = self._fit(prior, depth_sd)
            probes = self._designed(fit)
        while rounds < self.limit:
            if not self._round(probes) or self.should_stop():
                return None
            rounds += 1
            designed = probes is not self.probes
            if not designed and (rounds < least or (rounds - least) % 2):
                continue  # the ring is judged every second round
            fit = self._fit(prior, depth_sd)
            probes = self._next_probes(fit, rounds, designed, eps, beside)
            if probes is None:
                break
        assert fit is not None
        self.rounds = rounds
        return fit, rounds

    def _next_probes(self, fit: ShapeFit, rounds: int, designed: bool, eps: float,
                     beside: bool) -> list | None:
        """The next round's probes after ``fit`` (None: the verdict is clear), raising the
        rounds' limit where the fit asks for more."""
        # clear evidence ends early; a flickering emitter (counts spread well beyond Poisson)
        # says little per round, so it is measured for all the rounds before it is called
        # single
        if fit.ratio < SINGLE_THRESHOLD and fit.dispersion < QUIET_DISPERSION:
            return None
        if fit.ratio > PAIR_THRESHOLD:  # a pair: measure on until both are located
            self.limit = PAIR_ROUNDS  # (or the focused one beside a neighbour)
            p = _members_p_in_zone(fit, eps)
            late = _late(rounds)
            if _located(fit, p, eps, late) or (beside and _beside(
                    fit, p, self._members_um(fit), self.inside, eps, late) is not None):
                return None
            return self._designed(fit)
        if fit.ratio > SUGGESTIVE_EVIDENCE:  # a hint of a pair: more rounds, designed on it
            if rounds >= self.limit:
                self.limit = max(self.limit, SUGGESTIVE_ROUNDS)
            return self._designed(fit)
        return self.probes  # (after designed rounds: the evidence fell back, the ring again)

    def back(self) -> bool:
        """Travel back to the focus; False when stopped."""
        return self.transit.travel_to_um(self.focus, self.should_stop, self.settle_timeout_s)

    def _members_um(self, fit: ShapeFit) -> np.ndarray:
        """The fit's two members' positions (2, 3) in µm."""
        return self.focus + self.calibration.to_um(np.column_stack([fit.pair_centres,
                                                                    fit.pair_depths]))

    def _designed(self, fit: ShapeFit) -> list:
        """The next round's probes: designed to locate the members (the ring without
        candidates)."""
        candidates = self.clear_of_neighbours(fit, self.candidates)
        if len(candidates) == 0:
            return self.probes
        return list(member_design(fit, candidates, len(self.probes)))

    def clear_of_neighbours(self, fit: ShapeFit, offsets) -> np.ndarray:
        """The normalised ``offsets`` (m, 3) clear of the listed neighbours' light
        (:func:`~find_plugin.core.survey.pair_probes.clear_of_third`)."""
        return clear_of_third(offsets, fit.pair_centres, self.neighbours[:, :2])

    def _round(self, probes: list) -> bool:
        """Measure every probe once; False when a move was stopped."""
        dwell = self.calibration.dwell_s
        for offset in probes:
            counts = count_at(self.transit, self.counter,
                              self.focus + self.calibration.to_um(offset), dwell,
                              should_stop=self.should_stop,
                              settle_timeout_s=self.settle_timeout_s)
            if counts is None:
                return False
            self.measurements += 1
            self.offsets.append(offset)
            self.counts.append(counts)
        return True

    def _fit(self, prior, depth_sd: float) -> ShapeFit:
        ok = np.isfinite(self.counts)
        return fit_shape(np.array(self.offsets)[ok], np.array(self.counts)[ok],
                         self.calibration.background_cps * self.calibration.dwell_s, prior,
                         depth_sd)
