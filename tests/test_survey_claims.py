"""A survey row says "focused" only under the right name: neighbours, moved-off focuses, close
pairs (loops/survey_place.py, loops/survey_pair.py) on the simulator and on the judge itself."""

from __future__ import annotations

import math

import numpy as np
import pytest

from find_plugin.core import PAPER_SIGMA_UM, Calibration, TargetZone
from find_plugin.core.survey.identity import SearchLedger
from find_plugin.hardware import open_hardware
from find_plugin.loops import columns as C
from find_plugin.loops.emitters import EmitterTarget
from find_plugin.loops.lost_start import SearchResult
from find_plugin.loops.options import SurveyOptions
from find_plugin.loops.shape_verdict import ShapeVerdict
from find_plugin.loops.survey import survey
from find_plugin.loops.survey_place import (
    ListedPositions,
    PeakRegistry,
    judge_place,
    record_search,
)
from find_plugin.loops.survey_retry import refused_peak_again
from find_plugin.sim.scenarios import field_scenario, scenario_calibration

SIGMA = np.array(PAPER_SIGMA_UM)
CAL = Calibration(peak_rate_cps=200e3, background_cps=1100.0, dwell_s=10e-3)
EMITTER = np.array([50.0, 50.0, 50.0])  # the "default" scenario's one emitter


def final(row) -> np.ndarray:
    return np.array([row[C.FINAL_X], row[C.FINAL_Y], row[C.FINAL_Z]])


# -- the judge ----------------------------------------------------------------------------------
def judge(final_um, start_um, others=(), searched=None, start_sd=SIGMA):
    listed = ListedPositions([("A", np.asarray(start_um, float))] + [
        (n, np.asarray(p, float)) for n, p in others])
    return judge_place("A", final_um, start_um, np.zeros(3), start_sd, listed, sigma_um=SIGMA,
                       searched_radius=searched)


def test_a_focus_at_its_own_start_is_its_own():
    start = EMITTER + SIGMA * [0.8, -0.5, 0.6]
    assert judge(EMITTER, start, [("B", EMITTER + SIGMA * [6, 0, 0])]).kind == "own"


def test_a_focus_nearer_another_listed_position_is_that_neighbour():
    start = EMITTER + SIGMA * [2.5, 0.0, 0.0]
    place = judge(EMITTER, start, [("B", EMITTER + SIGMA * [0.2, 0.1, 0.0])])
    assert place.kind == "neighbour" and place.neighbour == "B" and "B" in place.reason


def test_about_as_near_two_listed_positions_is_not_known():
    start = EMITTER + SIGMA * [0.6, 0.0, 0.0]
    place = judge(EMITTER, start, [("B", EMITTER - SIGMA * [0.7, 0.0, 0.0])])
    assert place.kind == "ambiguous" and place.neighbour == "B"


def test_far_beyond_the_start_error_is_moved_off_unless_a_search_went_there():
    start = EMITTER + SIGMA * [6.0, 0.0, 0.0]
    assert judge(EMITTER, start).kind == "moved off"
    assert judge(EMITTER, start, searched=5.0).kind == "own"
    assert judge(EMITTER, start, searched=3.0).kind == "moved off"
    # a start error stated as large (a drift not yet learnt) explains it
    assert judge(EMITTER, start, start_sd=SIGMA * 3).kind == "own"


def test_an_earlier_row_on_the_same_peak_is_found_allowing_for_drift():
    peaks = PeakRegistry()
    peaks.add("E1", EMITTER, np.zeros(3))
    drift = np.array([0.3, -0.2, 0.0])
    assert peaks.same_peak(EMITTER + drift + SIGMA * 0.2, drift, SIGMA) == "E1"
    assert peaks.same_peak(EMITTER + SIGMA * [1.5, 0, 0], np.zeros(3), SIGMA) == ""


# -- on the simulator ---------------------------------------------------------------------------
def test_a_neighbours_name_never_gets_its_focus():
    """A listed 0.1 sigma from the emitter, B 3 sigma off it (within a FiND capture range, and
    far enough that A's focus is A's with a likelihood ratio > 49 at a listing error of one
    sigma): B's focus climbs to the emitter, which is A's: B's row must say neighbour A."""
    targets = [EmitterTarget("A", tuple(EMITTER + SIGMA * [0.1, 0.0, 0.1])),
               EmitterTarget("B", tuple(EMITTER + SIGMA * [3.0, 0.3, 0.0]))]
    hw = open_hardware(scenario="default", seed=4)
    try:
        out = survey(hw.stage, hw.counter, CAL, targets, options=SurveyOptions(
            trace_periods=10, clock=hw.clock, follow_drift=False))
    finally:
        hw.close()
    a, b = out.rows
    assert a[C.OUTCOME] == "focused" and a[C.NEIGHBOUR] == "-"
    assert b[C.OUTCOME] != "focused"
    if b[C.OUTCOME] == "neighbour":  # (else the focus did not climb there: not focused either)
        assert b[C.NEIGHBOUR] == "A" and "A's listed position" in b[C.REASON]


def test_a_close_pair_is_never_one_focused_emitter():
    """Two bright, steady emitters 1.6 sigma apart, listed once at their midpoint: the survey
    must either resolve them (two focused rows, each in a member's zone) or call the row a pair
    (unresolved); never one "focused" row on the blend. Three seeds."""
    zone = TargetZone(0.1)
    for seed in (1, 2, 3):
        scenario = field_scenario(seed, n_emitters=2, region_um=((49.0, 51.0), (49.0, 51.0)),
                                  close_pair_fraction=1.0, close_pair_sigmas=(1.6, 1.6),
                                  drift_nm_per_s=0.0, random_walk_nm_per_sqrt_s=0.0,
                                  peak_range_cps=(180e3, 200e3), snr_range=(400.0, 400.0))
        pos = np.array([e.position_um for e in scenario.emitters])
        mid = pos.mean(axis=0)
        hw = open_hardware(scenario=scenario, seed=seed)
        try:
            t0 = hw.clock.now()
            out = survey(hw.stage, hw.counter, CAL, [EmitterTarget("P", tuple(mid))],
                         options=SurveyOptions(trace_periods=10, clock=hw.clock,
                                               follow_drift=False))
            truth = [[hw.microscope.true_emitter_position_um(k, r[C.FOCUSED_AT] + t0)
                      for k in range(2)] for r in out.rows]
        finally:
            hw.close()
        outcomes = [r[C.OUTCOME] for r in out.rows]
        assert outcomes in (["focused", "focused"], ["pair (unresolved)"]), outcomes
        assert math.isfinite(out.rows[0][C.PAIR_SEPARATION])
        if len(out.rows) == 2:
            assert out.rows[1][C.NAME] == "P.b" and out.rows[0][C.PAIR] == "P.b"
            hits = [[bool(zone.contains((final(r) - t) / SIGMA)) for t in ts]
                    for r, ts in zip(out.rows, truth, strict=True)]
            assert sorted(h.index(True) for h in hits if any(h)) == [0, 1], hits


# -- a lost-start search's hit: the own emitter or another ----------------------------------
def ledger_of(outcomes) -> SearchLedger:
    """A ledger at the survey field's density (per normalised area) with ``outcomes``:
    (found, normalised reach) per earlier search."""
    ledger = SearchLedger(0.0012)
    for found, reach in outcomes:
        ledger.record(found, reach)
    return ledger


def test_a_searched_hit_is_another_emitter_when_the_surveys_searches_find_nothing():
    start = EMITTER + SIGMA * [3.0, 2.0, 0.0]
    fruitless = ledger_of([(False, 6.0)] * 10)
    place = judge_place("A", EMITTER, start, np.zeros(3), SIGMA, None, sigma_um=SIGMA,
                        searched_radius=6.0, searches=fruitless)
    assert place.kind == "moved off"
    assert "P(own) 0.00" in place.reason and "0 of the latest 10 searches" in place.reason
    finding = ledger_of([(True, 3.5)] * 10)
    assert judge_place("A", EMITTER, start, np.zeros(3), SIGMA, None, sigma_um=SIGMA,
                       searched_radius=6.0, searches=finding).kind == "own"
    # beyond the search's reach it moved off whatever the ledger says
    far = EMITTER + SIGMA * [8.0, 0.0, 0.0]
    assert judge_place("A", EMITTER, far, np.zeros(3), SIGMA, None, sigma_um=SIGMA,
                       searched_radius=6.0, searches=finding).kind == "moved off"


def test_a_listed_neighbour_still_comes_before_the_ledger():
    start = EMITTER + SIGMA * [3.0, 0.0, 0.0]
    listed = ListedPositions([("A", start), ("B", EMITTER + SIGMA * [0.2, 0.0, 0.0])])
    place = judge_place("A", EMITTER, start, np.zeros(3), SIGMA, listed, sigma_um=SIGMA,
                        searched_radius=6.0, searches=ledger_of([(True, 3.0)] * 10))
    assert place.kind == "neighbour" and place.neighbour == "B"


def test_every_search_is_recorded_from_its_row():
    ledger = SearchLedger(0.0012)
    start = EMITTER + SIGMA * [0.0, 3.0, 0.0]
    nothing = SearchResult(False, None, None, 507, 0, 5.9).describe()
    found = SearchResult(True, EMITTER, np.array([0.0, -3.1, 0.0]), 40, 0, 3.0).describe()
    record_search(ledger, f"no signal at the start: {nothing}", 507, start, start, SIGMA, 6.0)
    record_search(ledger, f"no signal at the start: {found}", 40, EMITTER, start, SIGMA, 6.0)
    record_search(ledger, "-", 0, EMITTER, start, SIGMA, 6.0)  # no search ran: not recorded
    record_search(ledger, f"not focused from the start: {found}", 40, np.full(3, np.nan),
                  start, SIGMA, 6.0)  # a hit without a final position: at the search's radius
    assert ledger.found == [False, True, True]
    assert ledger.reaches == pytest.approx([5.9, 3.0, 6.0])


def test_only_a_neighbour_beyond_doubt_is_decisive():
    """A focus that ended at a neighbour far from its own start is the neighbour's beyond
    doubt (the survey retries it beside the neighbour); one merely nearer the neighbour than
    its start is not (a retry would leave an own emitter it may have found)."""
    far = judge(EMITTER, EMITTER + SIGMA * [3.5, 0.0, 0.0],
                [("B", EMITTER + SIGMA * [0.1, 0.0, 0.0])])
    near = judge(EMITTER, EMITTER + SIGMA * [1.2, 0.0, 0.0],
                 [("B", EMITTER + SIGMA * [0.1, 0.0, 0.0])])
    assert far.kind == near.kind == "neighbour"
    assert far.decisive_neighbour and far.margin_chi2 > 7.8
    assert not near.decisive_neighbour and near.margin_chi2 < 7.8


def _b_listed_towards_a(seed: int, peak_range_cps: tuple[float, float]):
    """Survey two emitters 4 sigma apart, A listed at itself and B 0.6 of the way towards A
    (1.6 sigma from A, 2.4 from B), drift-free: (B's row, B's true position µm, its sigmas)."""
    scenario = field_scenario(seed, n_emitters=2, region_um=((49.0, 51.0), (49.0, 51.0)),
                              close_pair_fraction=1.0, close_pair_sigmas=(4.0, 4.0),
                              drift_nm_per_s=0.0, random_walk_nm_per_sqrt_s=0.0,
                              peak_range_cps=peak_range_cps, snr_range=(400.0, 400.0))
    a, b = (np.array(e.position_um) for e in scenario.emitters)
    targets = [EmitterTarget("A", tuple(a)), EmitterTarget("B", tuple(b + 0.6 * (a - b)))]
    hw = open_hardware(scenario=scenario, seed=seed)
    try:
        out = survey(hw.stage, hw.counter, scenario_calibration(scenario), targets,
                     options=SurveyOptions(trace_periods=10, clock=hw.clock,
                                           follow_drift=False))
    finally:
        hw.close()
    row = next(r for r in out.rows if r[C.NAME] == "B")
    return row, b, np.array(scenario.emitters[1].sigma_um)


def test_a_focus_that_climbed_to_a_neighbour_never_claims_it():
    """Two emitters 4 sigma apart; B listed 0.6 of the way towards A, so that its focus climbs
    to A (seeds 1 and 5): B's row is never focused on A (focused only in B's own zone, after a
    retry beside A or not)."""
    zone = TargetZone(0.1)
    for seed in (1, 5):
        row, b, sigma = _b_listed_towards_a(seed, (180e3, 200e3))
        if row[C.OUTCOME] == "focused":
            assert zone.contains((final(row) - b) / sigma), seed


def test_a_focus_merely_nearer_a_neighbour_is_retried_beside_it():
    """Two emitters 4 sigma apart; B listed 0.6 of the way towards A (1.6 sigma from A, 2.4
    from B), so that its first focus climbs to A, nearer A's listing but not beyond doubt (a
    chi-square margin of ~2.5, not 7.8): the retry from B's start moved away from A's peak
    focuses B itself in at least 2 of 3 seeds (measured 3; without the retry 1 of 3, the
    others "neighbour" rows), and B's row is never focused off its own zone."""
    zone = TargetZone(0.1)
    own = 0
    for seed in (0, 1, 2):
        row, b, sigma = _b_listed_towards_a(seed, (200e3, 200e3))
        if row[C.OUTCOME] == "focused":
            assert zone.contains((final(row) - b) / sigma), seed
            own += 1
    assert own >= 2


def test_a_retry_on_a_peak_refused_for_a_third_emitter_is_no_new_evidence():
    """A retry whose ring was centred on the peak where the first focus's counts showed a third
    emitter under two tests the same crowd again: it is not taken. Elsewhere, after a blend
    refused for something else (the members' check: the retry may locate a dim member the
    first missed), after a first test that refused nothing, or with no shape test, it may be."""
    def verdict(kind, at_sigmas, third=math.nan):
        return ShapeVerdict(kind, None, 0, 0, focus_um=EMITTER + SIGMA * np.asarray(at_sigmas),
                            third_evidence=third)
    crowded = verdict("blend", [0.0, 0.0, 0.0], third=16.9)
    assert refused_peak_again(crowded, verdict("pair", [0.5, 0.3, 0.2]), CAL)
    assert not refused_peak_again(crowded, verdict("pair", [1.5, 0.0, 0.0]), CAL)
    assert not refused_peak_again(verdict("blend", [0.0, 0.0, 0.0]),
                                  verdict("pair", [0.1, 0.0, 0.0]), CAL)
    assert not refused_peak_again(verdict("single", [0.0, 0.0, 0.0]),
                                  verdict("pair", [0.1, 0.0, 0.0]), CAL)
    assert not refused_peak_again(None, verdict("pair", [0.1, 0.0, 0.0]), CAL)
    assert not refused_peak_again(crowded, None, CAL)
