"""The survey loop: both kinds of method, the lost-start search (recovery,
cost, bounding box), a hardware fault mid-search, and a resume through the plain survey CSV."""

from __future__ import annotations

import math

import numpy as np
import pytest

import find_plugin.loops.survey_emitter as survey_emitter
from find_plugin.core import PAPER_SIGMA_UM, Calibration, TargetZone
from find_plugin.core.methods import DEFAULT_METHOD
from find_plugin.core.survey.lost_start import ShellSearch
from find_plugin.hardware import open_hardware
from find_plugin.loops import columns as C
from find_plugin.loops.emitters import EmitterTarget
from find_plugin.loops.options import SurveyOptions
from find_plugin.loops.safety import ServoOff
from find_plugin.loops.survey import done_names_from_csv, read_survey_rows, survey
from find_plugin.loops.survey_csv import SurveyCsv
from find_plugin.reports.reader import read_survey_csv
from find_plugin.sim.scenarios import field_scenario

SIGMA = np.array(PAPER_SIGMA_UM)
CAL = Calibration(peak_rate_cps=200e3, background_cps=1100.0, dwell_s=10e-3)
EMITTER = np.array([50.0, 50.0, 50.0])  # the "default" scenario's one emitter (200 kcps)


def final(row) -> np.ndarray:
    return np.array([row[C.FINAL_X], row[C.FINAL_Y], row[C.FINAL_Z]])


def in_zone(row, truth=EMITTER) -> bool:
    return bool(TargetZone(0.1).contains((final(row) - truth) / SIGMA))


def spy_on(monkeypatch, name: str) -> list:
    """Record everything ``survey_emitter.<name>`` returns to the survey."""
    seen = []
    real = getattr(survey_emitter, name)

    def spy(*args, **kwargs):
        seen.append(real(*args, **kwargs))
        return seen[-1]

    monkeypatch.setattr(survey_emitter, name, spy)
    return seen


@pytest.mark.parametrize("method", ["paper", "ml-placed"])
def test_both_kinds_of_method_give_their_own_final_position_and_t_focus(monkeypatch, method):
    """A centre-measuring method ends at the mean of its last centre positions with the
    paper's retrospective t_focus; a model-based one at its estimate with its own t_focus."""
    seen = spy_on(monkeypatch, "focus")
    axial = spy_on(monkeypatch, "measure_axial")
    hw = open_hardware(scenario="default", seed=2)
    try:
        start = EMITTER + SIGMA * np.array([0.6, -0.6, 0.5])
        out = survey(hw.stage, hw.counter, CAL, [EmitterTarget("A", tuple(start))], method,
                     SurveyOptions(snr=None, trace_periods=20, clock=hw.clock))
    finally:
        hw.close()
    (row,), (outcome,) = out.rows, seen
    assert row[C.OUTCOME] == "focused" and in_zone(row) and row[C.METHOD] == method
    assert row[C.SEARCH_MEASUREMENTS] == 0 and row[C.SEARCH] == "-"
    # the focus, the start probe, the shape test's rounds of the ring (centre + 8) and the
    # axial test's rounds of two probes (one emitter: at least two rounds)
    ((profile, spent),) = axial
    assert spent == 2 * profile.measured >= 4 and profile.single and not profile.blend
    ring = row[C.MEASUREMENTS] - outcome.measurements - 1 - spent
    assert ring % 9 == 0 and 2 <= ring // 9 <= 14 and math.isfinite(row[C.PAIR_EVIDENCE])
    if method == "paper":
        assert np.allclose(final(row), outcome.trajectory_um[-10:].mean(axis=0), atol=1e-9)
        assert outcome.iterations == 30
        # the retrospective t_focus (an iteration k) in measurements: the first centre, then
        # six samples and a centre per iteration; in s: the run's clock at iteration k
        k = (row[C.T_FOCUS_MEASUREMENTS] - 1) // 7
        assert row[C.T_FOCUS_MEASUREMENTS] == 1 + 7 * k and 0 <= k <= 30
        assert row[C.T_FOCUS_S] == pytest.approx(outcome.times_s[k])
        assert np.all(np.isnan(outcome.estimate_um))
    else:  # needs loops/focus.py to fill FocusOutcome.t_focus_measurements / t_focus_s
        assert np.allclose(final(row), outcome.estimate_um, atol=1e-9)
        assert outcome.t_focus >= 0
        assert row[C.T_FOCUS_MEASUREMENTS] == outcome.t_focus_measurements > 0
        assert row[C.T_FOCUS_S] == outcome.t_focus_s > 0
        assert outcome.measurements < 7 * outcome.iterations  # no centre measurements


def displaced(u_norm) -> tuple:
    return tuple(EMITTER + SIGMA * np.asarray(u_norm, dtype=float))


def test_a_lost_start_is_found_by_the_search_within_the_box():
    hw = open_hardware(scenario="default", seed=2)
    box = 2.0
    start = np.array(displaced([3.0, -2.5, 2.0]))  # 4.4 sigma off: no light at the start
    try:
        out = survey(hw.stage, hw.counter, CAL, [EmitterTarget("A", tuple(start))],
                     options=SurveyOptions(trace_periods=20, bounding_box_um=box,
                                           follow_drift=False, clock=hw.clock))
        moves = np.array([[m["1"], m["2"], m["3"]]
                          for _, m in hw.microscope.stage_emulator.moves_log])
    finally:
        hw.close()
    (row,) = out.rows
    assert row[C.OUTCOME] == "focused" and in_zone(row)
    assert 0 < row[C.SEARCH_MEASUREMENTS] <= ShellSearch(6.0).budget
    assert row[C.SEARCH].startswith("no signal at the start: found")
    # every move after the stage reached the start stayed in the box around it
    arrived = int(np.flatnonzero(np.all(np.isclose(moves, start), axis=1))[0])
    assert np.all(np.abs(moves[arrived:] - start) <= box + 1e-9)
    assert "1 needed a search" in out.summary()


def test_without_the_search_the_same_start_is_not_found():
    hw = open_hardware(scenario="default", seed=2)
    try:
        # the paper's FiND-6 cannot climb from 4 sigma (the default method may)
        out = survey(hw.stage, hw.counter, CAL,
                     [EmitterTarget("A", displaced([3.0, -2.5, 2.0]))], "paper", SurveyOptions(
                         snr=10.0, trace_periods=20, follow_drift=False, search=False,
                         clock=hw.clock))
    finally:
        hw.close()
    (row,) = out.rows
    assert row[C.OUTCOME] != "focused" and not in_zone(row)
    assert row[C.SEARCH_MEASUREMENTS] == 0 and row[C.SEARCH] == "-"


def test_a_search_that_finds_nothing_says_so_and_costs_at_most_its_budget():
    hw = open_hardware(scenario="default", seed=2)
    try:
        out = survey(hw.stage, hw.counter, CAL, [EmitterTarget("EMPTY", (30.0, 30.0, 50.0))],
                     options=SurveyOptions(trace_periods=20, search_budget=40, clock=hw.clock))
    finally:
        hw.close()
    (row,) = out.rows
    assert row[C.OUTCOME] == "not found" and row[C.SEARCH_MEASUREMENTS] <= 40
    assert "nothing within" in row[C.SEARCH] and row[C.REASON] != "-"


def test_a_hardware_fault_during_the_search_stops_the_survey_without_a_row(monkeypatch):
    hw = open_hardware(scenario="default", seed=2)
    real = survey_emitter.search_lost_start

    def servo_drops(*args, **kwargs):  # the servo trips as the search begins
        hw.microscope.stage_emulator.set_servo("2", False)
        return real(*args, **kwargs)

    monkeypatch.setattr(survey_emitter, "search_lost_start", servo_drops)
    rows: list[dict] = []
    targets = [EmitterTarget("OK", displaced([0.5, 0.5, 0.5])),
               EmitterTarget("LOST", displaced([3.0, -2.5, 2.0])),
               EmitterTarget("NEXT", displaced([0.5, 0.5, 0.5]))]
    try:
        with pytest.raises(ServoOff):
            survey(hw.stage, hw.counter, CAL, targets, options=SurveyOptions(
                trace_periods=20, on_row=rows.append, clock=hw.clock))
        n_moves = len(hw.microscope.stage_emulator.moves_log)
        assert hw.stage.target_um() is not None  # the link still answers
    finally:
        hw.close()
    assert [r[C.NAME] for r in rows] == ["OK"]  # no row for LOST, NEXT never started
    assert n_moves == len(hw.microscope.stage_emulator.moves_log)


def test_a_stopped_survey_resumes_from_its_csv_with_one_row_per_emitter(tmp_path):
    scenario = field_scenario(5, n_emitters=5, region_um=((45.0, 50.0), (45.0, 50.0)),
                              drift_nm_per_s=0.0, random_walk_nm_per_sqrt_s=0.0,
                              close_pair_fraction=0.0)
    targets = [EmitterTarget(e.name, tuple(p)) for e, p in
               zip(scenario.emitters, scenario.coarse_positions_um, strict=True)]
    path = tmp_path / "survey.csv"
    hw = open_hardware(scenario=scenario, seed=5)
    try:
        first = SurveyCsv(path, metadata={"scan_time_s": 12.5, "seed": 5})
        out = survey(hw.stage, hw.counter, CAL, targets, options=SurveyOptions(
            trace_periods=10, clock=hw.clock, on_row=first.write,
            should_stop=lambda: len(out_rows(path)) >= 2))
        assert out.stopped and len(out.rows) == 2
        with path.open("a") as fh:
            fh.write("E9,1.0,2")  # a row cut short by a crash
        again = SurveyCsv(path)
        done = done_names_from_csv(path)
        out2 = survey(hw.stage, hw.counter, CAL, targets, options=SurveyOptions(
            trace_periods=10, clock=hw.clock, on_row=again.write, done_names=done))
    finally:
        hw.close()
    assert out2.skipped == 2 and len(out2.rows) == 3
    rows = read_survey_rows(path)
    assert sorted(r[C.NAME] for r in rows) == sorted(t.name for t in targets)
    table = read_survey_csv(path)  # the report's reader: every column, the scan time line
    assert table.columns == C.SURVEY_COLUMNS and len(table) == 5 and not table.notes
    assert table.scan_time_s() == 12.5
    assert all(isinstance(r[C.MEASUREMENTS], int) and r[C.METHOD] == DEFAULT_METHOD
               for r in rows)
    with pytest.raises(ValueError, match="not a survey CSV"):
        (tmp_path / "other.csv").write_text("a,b\n1,2\n")
        SurveyCsv(tmp_path / "other.csv")


def out_rows(path):
    return read_survey_rows(path) if path.exists() else []


@pytest.mark.parametrize("kw, name", [
    ({"search_budget": 0}, "search_budget"), ({"search_budget": 2.5}, "search_budget"),
    ({"search_radius": -1.0}, "search_radius"), ({"reference_interval_s": 0.0},
                                                   "reference_interval_s"),
    ({"listed_times_s": {"A": float("nan")}}, "listed_times_s"),
    ({"trace_periods": -1}, "trace_periods"), ({"method": "nope"}, "nope"),
])
def test_bad_survey_options_are_refused_before_any_motion(kw, name):
    hw = open_hardware(scenario="default", seed=2)
    kw = dict(kw)
    method = kw.pop("method", DEFAULT_METHOD)
    try:
        with pytest.raises(ValueError, match=name):
            survey(hw.stage, hw.counter, CAL, [EmitterTarget("A", tuple(EMITTER))], method,
                   SurveyOptions(clock=hw.clock, **kw))
        assert hw.microscope.stage_emulator.moves_log == []
    finally:
        hw.close()
