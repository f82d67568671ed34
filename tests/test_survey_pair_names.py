"""Close pairs 1-2 lateral sigmas apart in a survey: both members located and named, each by
one row only (loops/survey_pair.py ``measure_shape`` on a simulated stage and counter, and
loops/survey.py's rows on the simulator).

A focus on a pair up to 2 sigma apart climbs to its one peak, near the brighter member: the
dimmer one then lies up to about 2 sigma from the focus. The shape test must locate it there
(not hold it at the edge of the ring's reach and give up on a blend), and a member an earlier
row already named must not be claimed by a second row. Fixed seeds; the tolerances are
binomial over the cases of each test.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from find_plugin.core import PAPER_SIGMA_UM, Calibration, TargetZone
from find_plugin.core.survey.drift import DriftTracker
from find_plugin.core.survey.widths import WidthPopulation
from find_plugin.hardware import open_hardware
from find_plugin.loops import columns as C
from find_plugin.loops import survey_pair
from find_plugin.loops.emitters import EmitterTarget
from find_plugin.loops.options import SurveyOptions
from find_plugin.loops.survey import survey
from find_plugin.loops.survey_pair import measure_shape
from find_plugin.sim.scenarios import field_scenario

SIGMA = np.array(PAPER_SIGMA_UM)  # µm
CAL = Calibration(peak_rate_cps=200e3, background_cps=1100.0, dwell_s=10e-3)
ZONE = TargetZone(0.1)


class _Pair:
    """A stage and counter over two Gaussian emitters ((3,) µm, counts/s) on the calibration's
    background: Poisson counts at wherever the stage was last sent."""

    def __init__(self, rng: np.random.Generator, emitters, flicker: float = 0.0) -> None:
        self.rng, self.emitters, self.at, self.flicker = rng, emitters, np.zeros(3), flicker

    def rate_cps(self, p, flickering: bool = False) -> float:
        """The mean rate at ``p`` (µm); ``flickering``: each emitter's brightness drawn once
        (relative sd ``flicker``), as in one dwell."""
        def gain() -> float:
            return max(1.0 + self.flicker * self.rng.standard_normal(), 0.0) if flickering else 1.0
        return CAL.background_cps + sum(
            a * gain() * float(np.exp(-0.5 * np.sum(((p - q) / SIGMA) ** 2)))
            for q, a in self.emitters)

    def travel_to_um(self, goal, should_stop=None, settle_timeout_s=None) -> bool:
        self.at = np.asarray(goal, dtype=float)
        return True

    def counts(self, dwell_s: float) -> int:
        return int(self.rng.poisson(self.rate_cps(self.at, self.flicker > 0) * dwell_s))

    def achieved_dwell_s(self, dwell_s: float) -> float:
        return dwell_s


def _peak(scene: _Pair, start: np.ndarray) -> np.ndarray:
    """The pair's one maximum (µm) from ``start``, by a fine hill climb (a confirmed focus)."""
    p = start.copy()
    for step in (0.2, 0.05, 0.01):
        moved = True
        while moved:
            moved = False
            for d in np.vstack([np.eye(3), -np.eye(3)]) * step * SIGMA:
                if scene.rate_cps(p + d) > scene.rate_cps(p):
                    p, moved = p + d, True
    return p


def _judged(scene: _Pair, focus: np.ndarray, calibration: Calibration = CAL, listing=None):
    """The shape test at ``focus`` (µm) on ``scene``, after the survey has judged singles of
    the calibration's widths; ``listing``: the other listed positions (µm) or None."""
    widths = WidthPopulation()
    for _ in range(5):
        widths.add(np.zeros(2), np.full(2, 0.03))
    return measure_shape(scene, scene, calibration, focus, widths, flagged=False, eps=0.1,
                         z_sd=0.1, settle_timeout_s=1.0, should_stop=lambda: False,
                         neighbours_um=listing)


def _shape_case(seed: int, separation: float, ratio: float, *, flicker: float = 0.0,
                calibration: Calibration = CAL):
    """The shape test on a pair ``separation`` sigmas apart, the brighter ``ratio`` times the
    dimmer, focused at its peak: (the verdict, the members' true positions µm). ``flicker``:
    each emitter's relative brightness sd per dwell; ``calibration``: what the survey knows
    (the truth: PAPER_SIGMA_UM)."""
    rng = np.random.default_rng(seed)
    angle = rng.uniform(0.0, 2.0 * np.pi)
    bright = np.array([50.0, 50.0, 50.0])
    dim = bright + SIGMA * [separation * np.cos(angle), separation * np.sin(angle),
                            rng.uniform(-0.25, 0.25)]
    total = 250e3
    scene = _Pair(rng, [(bright, total * ratio / (1 + ratio)), (dim, total / (1 + ratio))],
                  flicker)
    focus = _peak(scene, bright) + rng.normal(0.0, 0.05, 3) * SIGMA
    return _judged(scene, focus, calibration), (bright, dim)


def _members_right(verdict, truth) -> bool:
    """Each fitted member in the target zone of a different true member."""
    hits = [[bool(ZONE.contains((m - t) / SIGMA)) for t in truth] for m in verdict.members_um]
    return (hits[0][0] and hits[1][1]) or (hits[0][1] and hits[1][0])


def test_the_dimmer_member_2_sigma_from_the_focus_is_located():
    """30 pairs 1.8-2 sigma apart, the brighter 3 times the dimmer (the focus ends near it, the
    dimmer member ~2 sigma off): each must be located as a pair with both members in their
    zones in >= 24 of 30 (measured 30 of 30; with the fit's centres bounded at 1.4 sigma, 6:
    the other 24 were blends). A wrong location is a false claim: at most 1 of 30."""
    cases = [_shape_case(seed, 1.8 + 0.2 * seed / 30, 3.0) for seed in range(30)]
    located = [(v, t) for v, t in cases if v.kind == "pair"]
    right = sum(_members_right(v, t) for v, t in located)
    assert right >= 24, [v.kind for v, _ in cases]
    assert len(located) - right <= 1


def test_a_dim_member_is_not_misplaced_by_flicker_and_a_wrong_axial_sigma():
    """16 pairs 1.3-1.6 sigma apart, the brighter 6 times the dimmer, 10 % flicker per dwell,
    the calibration's axial sigma 6 % too wide (a user's is known to +-10 %): a located pair's
    members must both lie in their zones (none wrong: in 150 such simulated cases 0 of 75
    located were; before the profile test along the pair's axis and the refit on the members'
    check counts, 9 of 61), and at least 2 must be located (measured 3 with the ring at 1.25
    sigma, 1 on the code before these checks, at least 5 with a ring at 2 sigma)."""
    wide = Calibration(sigma_um=tuple(SIGMA * [1.0, 1.0, 1.06]), peak_rate_cps=200e3,
                       background_cps=1100.0, dwell_s=10e-3)
    cases = [_shape_case(300 + seed, 1.3 + 0.3 * seed / 16, 6.0, flicker=0.1, calibration=wide)
             for seed in range(16)]
    located = [(v, t) for v, t in cases if v.kind == "pair"]
    assert all(_members_right(v, t) for v, t in located), [
        (v.fit.separation, v.p_in_zone) for v, t in located if not _members_right(v, t)]
    assert len(located) >= 2, [v.kind for v, _ in cases]


def test_an_emitter_beside_a_neighbour_is_located_not_called_a_blend():
    """12 emitters with a neighbour 2.8-3.4 sigma off (as bright, or twice as bright), focused
    on their own peak, which the neighbour's tail pulls aside: the ring, 2 sigma out, sees the
    neighbour. The emitter must be located beside it (its fitted position in its own zone) in
    >= 5 of 12 (measured 6 with the ring at 1.25 sigma; 11 with a ring at 2 sigma before the
    members' check was asked of it too), never recorded
    anywhere else (before, every one was a "pair (unresolved)": an isolated emitter lost)."""
    cases = [_shape_case(500 + seed, 2.8 + 0.6 * seed / 12, 1.0 if seed % 2 else 0.5)
             for seed in range(12)]
    beside = [(v, t) for v, t in cases if v.kind == "beside"]
    right = [bool(ZONE.contains((v.members_um[v.near_member] - t[0]) / SIGMA))
             for v, t in beside]
    assert all(right), [v.describe() for v, _ in beside]
    assert len(beside) >= 5, [v.kind for v, _ in cases]


def test_a_dim_member_on_the_ring_is_located_by_rounds_designed_on_the_hint():
    """24 pairs 1.2 sigma apart, 3.5 : 1, 15 % flicker per dwell: the dimmer member lies on the
    ring, whose one-emitter fit takes up much of its light, so the ring's evidence grows
    slowly. Once it hints at a pair the rounds are designed on the hint: both members located
    and right in >= 10 of 24 (measured 13; the ring alone, 4: P(>= 10 of 24) is 1 % at that
    rate), none wrong."""
    cases = [_shape_case(2000 + seed, 1.21, 3.5, flicker=0.15) for seed in range(24)]
    located = [(v, t) for v, t in cases if v.kind == "pair"]
    right = sum(_members_right(v, t) for v, t in located)
    assert right == len(located), [v.describe() for v, _ in located]
    assert right >= 10, [v.kind for v, _ in cases]


def test_a_flickering_pair_is_measured_on_until_its_members_are_located():
    """24 pairs 1.3 sigma apart, 5 : 1, 15 % flicker per dwell: the dimmer member is located
    slowly, so a pair the ring has shown is measured up to ``PAIR_ROUNDS`` (40) rounds (after
    ``LATE_ROUNDS``, 24, on a stricter third-emitter limit). None located wrong (each round
    that says "located" is a chance to stop on a wrong fit), and at most 2 left a blend
    (measured 1, 8 located; with 24 rounds 4 blends, 5 located: over 240 simulated pairs 1-1.5
    sigma apart, 3-8 : 1, 10-15 % flicker, blends 25 -> 6, so 3 or more of 24 has P 0.02 at
    the new rate)."""
    cases = [_shape_case(4200 + seed, 1.3, 5.0, flicker=0.15) for seed in range(24)]
    located = [(v, t) for v, t in cases if v.kind == "pair"]
    assert all(_members_right(v, t) for v, t in located), [v.describe() for v, _ in located]
    assert sum(v.kind == "blend" for v, _ in cases) <= 2, [v.describe() for v, _ in cases]


def test_a_pair_located_late_is_judged_on_the_late_limits(monkeypatch):
    """Every verdict that locates members (a pair, an emitter beside a neighbour) asks the
    late limit once the ring has measured more than ``LATE_ROUNDS`` rounds: with every round
    late and a third-emitter limit no fit can pass (and the rounds cut to 8), 6 clean pairs
    1.5 sigma apart (3 : 1) that the first limits locate are each left a blend."""
    cases = [(1.5, 3.0, seed) for seed in range(6)]
    first = [_shape_case(seed, sep, ratio)[0].kind for sep, ratio, seed in cases]
    assert first.count("pair") >= 5, first
    monkeypatch.setattr(survey_pair, "LATE_ROUNDS", 0)
    monkeypatch.setattr(survey_pair, "LATE_TRIPLE_EVIDENCE", -1.0)
    monkeypatch.setattr(survey_pair, "PAIR_ROUNDS", 8)
    late = [_shape_case(seed, sep, ratio)[0].kind for sep, ratio, seed in cases]
    assert late.count("pair") == 0 and "beside" not in late, late


def test_a_pair_refitted_two_peaks_apart_is_no_pair(monkeypatch):
    """A located pair whose refit (on the members' check counts too) puts its members
    ``SEPARATE_PEAK`` or more apart is two peaks: the far one is a neighbour ("beside"), or
    the fit is a blend, never two focused rows (air-0.95-cover+40um, seed 36: a bright
    neighbour's aberrated tail 4.5 sigma off refitted 2.56 fitted widths from the dim emitter
    and claimed as its partner). With the limit lowered to 1.4, 6 pairs 1.5 sigma apart
    (3 : 1) that are located at the default are none of them a pair."""
    cases = [(1.5, 3.0, seed) for seed in range(6)]
    first = [_shape_case(seed, sep, ratio)[0].kind for sep, ratio, seed in cases]
    assert first.count("pair") >= 5, first
    monkeypatch.setattr(survey_pair, "SEPARATE_PEAK", 1.4)
    apart = [_shape_case(seed, sep, ratio)[0].kind for sep, ratio, seed in cases]
    assert "pair" not in apart and "beside" in apart, apart


def _pair_beside_a_third(seed: int, listed: bool):
    """The shape test on an equal pair 1.15 sigma apart (0.4 axial sigma in depth), a third
    emitter twice as bright 3.9 sigma beyond one member on the pair's axis: (the verdict, the
    members). ``listed``: the survey passes the three listed positions (0.3 sigma off)."""
    rng = np.random.default_rng(seed)
    angle = rng.uniform(0.0, 2.0 * np.pi)
    axis = np.array([np.cos(angle), np.sin(angle), 0.0])
    a = np.array([50.0, 50.0, 50.0])
    b = a + SIGMA * (1.15 * axis + [0.0, 0.0, 0.4])
    third = a - SIGMA * 3.9 * axis
    scene = _Pair(rng, [(a, 100e3), (b, 100e3), (third, 200e3)], 0.05)
    focus = _peak(scene, (a + b) / 2) + rng.normal(0.0, 0.05, 3) * SIGMA
    listing = np.array([third, a, b]) + SIGMA * rng.normal(0.0, 0.3, (3, 3)) if listed else None
    return _judged(scene, focus, listing=listing), (a, b)


def test_a_listed_third_emitter_does_not_push_a_pair_member_off():
    """A third emitter's tail at the designed probes beyond a member is light the two-emitter
    model takes as that member's: without the listing, 8 of the 12 located pairs had a member
    outside its zone, stated P >= 0.98 (a false claim each). With the third emitter listed,
    the probes keep clear of its light: none wrong (measured 12 of 12 located and right), and
    at least 10 of 12 located."""
    blind = [_pair_beside_a_third(700 + seed, False) for seed in range(12)]
    wrong = sum(v.kind == "pair" and not _members_right(v, t) for v, t in blind)
    assert wrong >= 3  # the hazard the listing guards against
    cases = [_pair_beside_a_third(700 + seed, True) for seed in range(12)]
    located = [(v, t) for v, t in cases if v.kind == "pair"]
    assert all(_members_right(v, t) for v, t in located), [v.describe() for v, _ in located]
    assert len(located) >= 10, [v.kind for v, _ in cases]

def _pair_beside_a_close_third(seed: int):
    """The shape test on an equal pair 1.2 sigma apart (0.2 axial sigma in depth) with a third
    emitter 1.5 times as bright 2 sigma from the pair's middle, 60-120 degrees off its axis,
    the survey's listing (0.3 sigma off) holding the blend and the third: (the verdict, the
    three emitters, the focus)."""
    rng = np.random.default_rng(seed)
    angle = rng.uniform(0.0, 2.0 * np.pi)
    axis = np.array([np.cos(angle), np.sin(angle), 0.0])
    across = np.array([-axis[1], axis[0], 0.0])
    middle = np.array([50.0, 50.0, 50.0])
    a = middle - SIGMA * 0.6 * axis
    b = middle + SIGMA * (0.6 * axis + [0.0, 0.0, 0.2])
    phi = np.deg2rad(rng.uniform(60.0, 120.0))
    third = middle + SIGMA * 2.0 * (np.cos(phi) * axis + np.sin(phi) * across)
    scene = _Pair(rng, [(a, 100e3), (b, 100e3), (third, 150e3)], 0.05)
    focus = _peak(scene, middle) + rng.normal(0.0, 0.05, 3) * SIGMA
    listing = np.array([middle, third]) + SIGMA * rng.normal(0.0, 0.3, (2, 3))
    listing = listing[np.linalg.norm((listing - focus) / SIGMA, axis=1) > 0.9]  # not its own
    return _judged(scene, focus, listing=listing), (a, b, third), focus


def _false_claims(verdict, emitters, focus) -> int:
    """The positions a verdict would record as focused that lie in no emitter's zone."""
    claims = {"pair": lambda: list(verdict.members_um),
              "beside": lambda: [verdict.members_um[verdict.near_member]],
              "single": lambda: [focus]}.get(verdict.kind, lambda: [])()
    return sum(not any(ZONE.contains((c - e) / SIGMA) for e in emitters) for c in claims)


def test_a_pair_beside_a_close_third_emitter_is_not_claimed_at_its_blend(monkeypatch):
    """Two emitters fit a close pair beside a third with one member at the pair's blend, in
    neither member's zone, stated P(in zone) 1: without the third-emitter test 6 of 6 such
    "pairs" made a false claim (asserted >= 4, the hazard). With it, at most 1 of 8 (measured
    1: the rest are blends, "pair (unresolved)")."""
    monkeypatch.setattr(survey_pair, "TRIPLE_EVIDENCE", np.inf)
    blind = sum(_false_claims(*_pair_beside_a_close_third(900 + seed)) for seed in range(6))
    assert blind >= 4
    monkeypatch.undo()
    cases = [_pair_beside_a_close_third(900 + seed) for seed in range(8)]
    assert sum(_false_claims(*case) for case in cases) <= 1, [v.describe() for v, _, _ in cases]


def _crowd_case(seed: int):
    """The shape test on a crowd: a pair 0.8-1 sigma apart (90-120 and 60-90 kcps, 0.4 axial
    sigma apart in depth) with a third emitter (100-140 kcps) 2.6-3.2 sigma from the pair's
    middle and 1.5-2 axial sigmas deeper or shallower, unlisted (a region survey's merged
    candidate), 5 % flicker, focused at the blend's peak: (the verdict, the three emitters, the
    focus)."""
    rng = np.random.default_rng(seed)
    angle = rng.uniform(0.0, 2.0 * np.pi)
    axis = np.array([np.cos(angle), np.sin(angle), 0.0])
    across = np.array([-axis[1], axis[0], 0.0])
    middle, half = np.array([50.0, 50.0, 50.0]), rng.uniform(0.8, 1.0) / 2
    a = middle + SIGMA * (-half * axis + [0.0, 0.0, 0.2])
    b = middle + SIGMA * (half * axis - [0.0, 0.0, 0.2])
    phi, d = np.deg2rad(rng.uniform(0.0, 360.0)), rng.uniform(2.6, 3.2)
    depth = rng.choice([-1.0, 1.0]) * rng.uniform(1.5, 2.0)
    third = middle + SIGMA * (d * (np.cos(phi) * axis + np.sin(phi) * across) + [0, 0, depth])
    amplitudes = rng.uniform(90e3, 120e3), rng.uniform(60e3, 90e3), rng.uniform(100e3, 140e3)
    scene = _Pair(rng, list(zip((a, b, third), amplitudes, strict=True)), 0.05)
    focus = _peak(scene, middle) + rng.normal(0.0, 0.05, 3) * SIGMA
    return _judged(scene, focus), (a, b, third), focus


def test_a_crowd_hinted_at_is_measured_on_before_its_blend_is_claimed(monkeypatch):
    """A close pair beside a third emitter fits as one emitter (at the pair's blend, in neither
    member's zone) beside a neighbour, with a third emitter's evidence below the refusal's: 4
    of 60 such crowds (seeds 0-59) made a false claim, 6.9-13.5, 3 of them among the seeds
    here (asserted: at least 2). Measured on while the evidence hints at a crowd (above 5,
    the neighbour within the fit's lateral reach), 1 of 60 (the neighbour held at the lateral
    bound); none here. The cost: a single emitter beside a deeper neighbour (seeds 1200-1259)
    is located in 46 of 60 against 49."""
    seeds = (5, 20, 29)
    monkeypatch.setattr(survey_pair, "CROWD_HINT", np.inf)
    assert sum(_false_claims(*_crowd_case(seed)) for seed in seeds) >= 2
    monkeypatch.undo()
    assert sum(_false_claims(*_crowd_case(seed)) for seed in seeds) == 0


def _dim_member_case(seed: int):
    """The shape test on a dim member (25-50 kcps) 1-1.6 sigma beside a bright one (80-240
    kcps), 5 % flicker, focused at the peak: (the verdict, the members' true positions µm)."""
    rng = np.random.default_rng(seed)
    separation, angle = rng.uniform(1.0, 1.6), rng.uniform(0.0, 2.0 * np.pi)
    bright = np.array([50.0, 50.0, 50.0])
    dim = bright + SIGMA * [separation * np.cos(angle), separation * np.sin(angle),
                            rng.uniform(-0.25, 0.25)]
    scene = _Pair(rng, [(bright, rng.uniform(80e3, 240e3)), (dim, rng.uniform(25e3, 50e3))],
                  0.05)
    focus = _peak(scene, bright) + rng.normal(0.0, 0.05, 3) * SIGMA
    return _judged(scene, focus), (bright, dim)


def test_a_pair_the_refit_no_longer_locates_is_measured_on_not_given_up():
    """40 dim members beside bright ones: the rounds stop at the first fit that locates both,
    which chance favours, so the refit on the members' check counts often loses the dim
    member's profile by a little. Measured on in the pair's rounds left and judged once more:
    both located and right in >= 32 of 40 (measured 34; judged once, 29: 6 blends), none
    wrong."""
    cases = [_dim_member_case(3000 + seed) for seed in range(40)]
    located = [(v, t) for v, t in cases if v.kind == "pair"]
    right = sum(_members_right(v, t) for v, t in located)
    assert right == len(located), [v.describe() for v, _ in located]
    assert right >= 32, [v.kind for v, _ in cases]


def _deeper_neighbour_case(seed: int):
    """The shape test on an emitter (40-200 kcps) with a neighbour 0.5-1.5 times as bright
    1.8-2.4 lateral sigmas off and 1.2-2 axial sigmas deeper or shallower (a drop-cast field's
    chance neighbour), 5 % flicker, both listed (0.3 sigma off): (the verdict, the emitters,
    the focus)."""
    rng = np.random.default_rng(seed)
    own = np.array([50.0, 50.0, 50.0])
    d, phi = rng.uniform(1.8, 2.4), rng.uniform(0.0, 2.0 * np.pi)
    depth = rng.choice([-1.0, 1.0]) * rng.uniform(1.2, 2.0)
    other = own + SIGMA * [d * np.cos(phi), d * np.sin(phi), depth]
    a = rng.uniform(40e3, 200e3)
    scene = _Pair(rng, [(own, a), (other, a * rng.uniform(0.5, 1.5))], 0.05)
    focus = _peak(scene, own) + rng.normal(0.0, 0.05, 3) * SIGMA
    listing = np.array([own, other]) + SIGMA * rng.normal(0.0, 0.3, (2, 3)) * [1, 1, 0]
    listing = listing[np.linalg.norm((listing - focus) / SIGMA, axis=1) > 0.9]  # not its own
    return _judged(scene, focus, listing=listing), (own, other), focus


def _own_located(verdict, own, focus) -> bool:
    """Whether the verdict records a position in the own emitter's zone."""
    at = {"pair": lambda: list(verdict.members_um),
          "beside": lambda: [verdict.members_um[verdict.near_member]],
          "single": lambda: [focus]}.get(verdict.kind, lambda: [])()
    return any(ZONE.contains((p - own) / SIGMA) for p in at)


def test_an_emitter_beside_a_deeper_neighbour_is_located():
    """20 emitters with a neighbour 1.8-2.4 lateral sigmas off and 1.2-2 axial sigmas apart in
    depth: with the fitted depths bounded at 1 axial sigma the neighbour was held at the
    bound, its model wrong, and the counts' misfit (a "third emitter") refused the own emitter:
    12 of 20 located (8 blends). Bounded at 2 beyond 2 lateral sigmas from the focus
    (``emitter_model.depth_bound``): >= 16 of 20 (measured 19; 54 of 60 over seeds 1200-1259,
    41 at 1), no position recorded in no emitter's zone."""
    cases = [_deeper_neighbour_case(1200 + seed) for seed in range(20)]
    assert sum(_false_claims(v, emitters, focus) for v, emitters, focus in cases) == 0
    located = sum(_own_located(v, emitters[0], focus) for v, emitters, focus in cases)
    assert located >= 16, [v.describe() for v, _, _ in cases]


def test_a_pair_1_sigma_apart_is_still_located():
    """20 pairs 1.2 sigma apart of 1.5 : 1 (the focus between them): located with both
    members in their zones in >= 16 (measured 20)."""
    cases = [_shape_case(100 + seed, 1.2, 1.5) for seed in range(20)]
    right = sum(v.kind == "pair" and _members_right(v, t) for v, t in cases)
    assert right >= 16


def _pair_survey(seed: int, order: tuple[int, int]):
    """Survey a steady pair 1.9 sigma apart listed twice, once on each member (the candidates
    a coarse map gives a pair that far apart, their precision stated: 0.3 sigma), in
    ``order``: the rows and the true members."""
    scenario = field_scenario(seed, n_emitters=2, region_um=((49.0, 51.0), (49.0, 51.0)),
                              close_pair_fraction=1.0, close_pair_sigmas=(1.9, 1.9),
                              drift_nm_per_s=0.0, random_walk_nm_per_sqrt_s=0.0,
                              peak_range_cps=(150e3, 200e3), snr_range=(400.0, 400.0))
    pos = np.array([e.position_um for e in scenario.emitters])
    targets = [EmitterTarget(f"C{k}", tuple(pos[k] + SIGMA * [0.2, -0.1, 0.1])) for k in order]
    hw = open_hardware(scenario=scenario, seed=seed)
    try:
        out = survey(hw.stage, hw.counter, CAL, targets, options=SurveyOptions(
            trace_periods=10, clock=hw.clock, follow_drift=False,
            drift_tracker=DriftTracker(measurement_sigma_um=0.3 * SIGMA)))
    finally:
        hw.close()
    return out.rows, pos


def test_two_listed_members_of_a_pair_are_each_claimed_by_one_row():
    """Both members focused and named, and no member claimed by two focused rows, whichever
    candidate comes first (two seeds, both orders)."""
    for seed, order in ((1, (0, 1)), (2, (1, 0))):
        rows, pos = _pair_survey(seed, order)
        claims = [[k for k in range(2) if ZONE.contains((np.array(
            [r[C.FINAL_X], r[C.FINAL_Y], r[C.FINAL_Z]]) - pos[k]) / SIGMA)]
            for r in rows if r[C.OUTCOME] == "focused"]
        on = [k for c in claims for k in c]
        assert sorted(on) == [0, 1], [(r[C.NAME], r[C.OUTCOME], r[C.PAIR]) for r in rows]
        assert all(len(c) == 1 for c in claims)


def test_a_resolved_pair_is_counted_once_whichever_rows_name_it():
    """bench survey's count: a pair's two rows naming each other, or one row naming an earlier
    row on its partner's peak, is one resolved pair; an unresolved row's Pair is none."""
    from find_plugin.bench.survey_pairs import resolved_pairs

    def row(name, pair, outcome="focused"):
        return {C.NAME: name, C.PAIR: pair, C.OUTCOME: outcome}

    rows = [row("A", "A.b"), row("A.b", "A"), row("B", "-"), row("C", "B"),
            row("D", "E", "pair (unresolved)")]
    assert resolved_pairs(rows) == 2


def test_a_pair_refused_unchecked_says_so_not_that_its_model_missed():
    """A located pair whose members' check points lie mostly outside the box or in a listed
    neighbour's light is refused unchecked ((inf, 0)): its reason says that, not that the
    model missed counts it never measured."""
    verdict, _ = _shape_case(100, 1.6, 1.5)
    assert verdict.kind == "pair"
    unchecked = replace(verdict, kind="blend", check_failed=(math.inf, 0.0))
    assert "too few of its members' check points" in unchecked.describe()
    assert "missed" not in unchecked.describe()
    missed = replace(verdict, kind="blend", check_failed=(52.0, 39.4))
    assert "missed the counts at its members (chi-square 52 over 39.4)" in missed.describe()
