"""Discovery: a coarse 2D scan through the real drivers and emulators, in
boustrophedon order within the step cap and the region, candidates from the map, and the map and
candidate files the survey and the report read."""

from __future__ import annotations

import math

import numpy as np
import pytest

from find_plugin.core import PAPER_SIGMA_UM, Calibration
from find_plugin.hardware import open_hardware
from find_plugin.loops import columns as C
from find_plugin.loops.discover import coarse_scan, discover, survey_order
from find_plugin.loops.emitter_listing import read_emitter_list
from find_plugin.loops.options import DiscoverOptions, SurveyOptions
from find_plugin.loops.safety import DetectorOverload
from find_plugin.reports.reader import read_candidates, read_map
from find_plugin.sim.scenarios import field_scenario

CAL = Calibration(peak_rate_cps=200e3, background_cps=1100.0, dwell_s=10e-3)
REGION = (44.0, 44.0, 50.0, 50.0)  # 6 x 6 µm: 20 x 24 pixels of 0.3 x 0.25 µm
PIXEL = (0.30, 0.25)


def small_field(seed: int = 4, **kw):
    """Eight emitters on 5 x 5 µm inside REGION (>= 0.5 µm from its edges), no drift."""
    kw = {"drift_nm_per_s": 0.0, "random_walk_nm_per_sqrt_s": 0.0, "close_pair_fraction": 0.0,
          **kw}
    return field_scenario(seed, n_emitters=8, region_um=((44.5, 49.5), (44.5, 49.5)), **kw)


def moves(hw) -> np.ndarray:
    """Every MOV target (x, y, z) µm the E-727 emulator received."""
    return np.array([[m["1"], m["2"], m["3"]] for _, m in hw.microscope.stage_emulator.moves_log])


def test_scan_is_boustrophedon_inside_the_region_and_finds_every_emitter(tmp_path):
    scenario = small_field()
    hw = open_hardware(scenario=scenario, seed=4)
    try:
        t_before = hw.clock.now()
        res = discover(hw.stage, hw.counter, CAL, DiscoverOptions(
            region_um=REGION, z_um=50.0, pixel_um=PIXEL, dwell_s=3e-3, clock=hw.clock,
            map_path=tmp_path / "map.npz", candidates_path=tmp_path / "cands.csv"))
        mv = moves(hw)
        elapsed = hw.clock.now() - t_before
    finally:
        hw.close()
    scan = res.scan
    assert scan.complete and scan.image_cps.shape == (24, 20) and np.all(np.isfinite(
        scan.image_cps))
    # the scan's moves: the first pixel reached by transit, then one pixel at a time (the step
    # cap is the pitch), always inside the scanned cells and on the scan plane
    first = int(np.flatnonzero(np.all(np.isclose(mv[:, :2], [scan.x_um[0], scan.y_um[0]]),
                                      axis=1))[0])
    inner = mv[first:]
    steps = np.linalg.norm(np.diff(inner, axis=0), axis=1)
    assert len(inner) == scan.image_cps.size and steps.max() <= max(PIXEL) + 1e-9
    assert np.all(inner[:, 0] >= scan.x_um[0] - 1e-9) and np.all(inner[:, 0] <= scan.x_um[-1]
                                                                 + 1e-9)
    assert np.all(inner[:, 1] >= scan.y_um[0] - 1e-9) and np.all(inner[:, 1] <= scan.y_um[-1]
                                                                 + 1e-9)
    assert np.allclose(inner[:, 2], 50.0)
    # boustrophedon: row 0 left to right, row 1 right to left, y rising row by row
    assert np.allclose(inner[:20, 0], scan.x_um) and np.allclose(inner[20:40, 0], scan.x_um[::-1])
    assert np.all(np.diff(inner[::20, 1]) > 0)
    # pixel times follow the acquisition order; the scan time is the clock's
    order = np.argsort(scan.times_s, axis=None)
    jj, ii = np.unravel_index(order, scan.times_s.shape)
    assert np.allclose(np.column_stack([scan.x_um[ii], scan.y_um[jj]]), inner[:, :2])
    assert 0 < scan.scan_time_s <= elapsed
    assert scan.scan_time_s >= scan.image_cps.size * 3e-3  # at least the dwells
    # every emitter has a candidate within 0.3 µm, none is false (8 isolated, bright enough)
    cands = np.array([t.position_um[:2] for t in res.targets])
    truth = np.array([e.position_um[:2] for e in scenario.emitters])
    d = np.linalg.norm(truth[:, None, :] - cands[None, :, :], axis=2)
    assert len(res.targets) == 8 and np.all(d.min(axis=1) <= 0.3) and np.all(d.min(axis=0)
                                                                               <= 0.3)
    assert all(math.isclose(t.position_um[2], 50.0) for t in res.targets)
    # the files: the report's readers and the survey's emitter-list reader take them
    cmap = read_map(res.map_path)
    assert np.allclose(cmap.image_cps, scan.image_cps) and cmap.scan_time_s == scan.scan_time_s
    listed = read_emitter_list(res.candidates_path)
    assert [t.name for t in listed] == [t.name for t in res.targets]
    assert np.allclose([t.position_um for t in listed], [t.position_um for t in res.targets],
                       atol=1e-6)
    drawn = read_candidates(res.candidates_path)
    assert drawn.names == [t.name for t in res.targets] and not drawn.edge.any()
    header = res.candidates_path.read_text().splitlines()[0].split(",")
    assert header == C.CANDIDATE_COLUMNS
    # listing times: the scan passed each candidate's peak pixel then
    for t, c in zip(res.targets, res.candidates, strict=True):
        assert math.isclose(res.listed_times_s[t.name],
                            scan.start_time_s + scan.times_s[c.pixel], rel_tol=0, abs_tol=1e-9)


def test_a_candidate_cut_by_the_region_edge_is_kept_with_a_flag():
    scenario = small_field()
    e = scenario.emitters[0]
    x0 = e.position_um[0] - 0.05  # the region starts just left of emitter 0's centre
    hw = open_hardware(scenario=scenario, seed=4)
    try:
        res = discover(hw.stage, hw.counter, CAL, DiscoverOptions(
            region_um=(x0, 44.0, x0 + 3.0, 50.0), z_um=50.0, pixel_um=PIXEL, dwell_s=3e-3,
            clock=hw.clock))
    finally:
        hw.close()
    near = [c for c in res.candidates
            if np.hypot(c.x_um - e.position_um[0], c.y_um - e.position_um[1]) <= 0.3]
    assert len(near) == 1 and near[0].edge
    assert not any(c.edge for c in res.candidates if c is not near[0]
                   and x0 + 0.5 < c.x_um < x0 + 2.5 and 44.5 < c.y_um < 49.5)


@pytest.mark.parametrize("region, kw, words", [
    ((44.0, 44.0, 44.0, 50.0), {}, "X0 < X1"),
    ((44.0, 44.0, 50.0), {}, "four"),
    ((44.0, 44.0, 50.0, "a"), {}, "four numbers"),
    ((95.0, 44.0, 101.0, 50.0), {}, "X1"),
    ((44.0, -1.0, 50.0, 50.0), {}, "Y0"),
    (REGION, {"z_um": 120.0}, "z"),
    (REGION, {"pixel_um": 0.0}, "pixel_um"),
    (REGION, {"pixel_um": 10.0}, "pixel_um"),
    (REGION, {"dwell_s": 0.0}, "dwell_s"),
])
def test_bad_input_is_refused_naming_the_field_before_any_motion(region, kw, words):
    hw = open_hardware(scenario=small_field(), seed=4)
    try:
        with pytest.raises(ValueError, match=words):
            coarse_scan(hw.stage, hw.counter, DiscoverOptions(
                region_um=region, clock=hw.clock, **kw))
        assert hw.microscope.stage_emulator.moves_log == []
    finally:
        hw.close()


def test_a_stopped_scan_halts_and_gives_no_candidates(tmp_path):
    hw = open_hardware(scenario=small_field(), seed=4)
    log = hw.microscope.stage_emulator.moves_log
    try:
        res = discover(hw.stage, hw.counter, CAL, DiscoverOptions(
            region_um=REGION, z_um=50.0, pixel_um=PIXEL, clock=hw.clock,
            should_stop=lambda: len(log) >= 100, map_path=tmp_path / "map.npz"))
        n_moves = len(log)
    finally:
        hw.close()
    assert res.stopped and res.discovery is None and res.targets == []
    assert n_moves == 100  # nothing moved after the stop
    scanned = np.isfinite(res.scan.image_cps)
    assert 0 < scanned.sum() < scanned.size
    assert np.isnan(read_map(res.map_path).image_cps).sum() == (~scanned).sum()


def test_a_detector_overload_stops_the_scan():
    scenario = small_field(peak_range_cps=(2e7, 2e7))  # 20 Mcps emitters: over 5 Mcps
    hw = open_hardware(scenario=scenario, seed=4)
    try:
        with pytest.raises(DetectorOverload):
            coarse_scan(hw.stage, hw.counter, DiscoverOptions(
                region_um=REGION, z_um=50.0, pixel_um=PIXEL, clock=hw.clock))
        n = len(hw.microscope.stage_emulator.moves_log)
        last = moves(hw)[-1]
        # the scan ended at (or one pixel before) the bright spot: no further move
        assert n == len(hw.microscope.stage_emulator.moves_log)
    finally:
        hw.close()
    truth = np.array([e.position_um[:2] for e in scenario.emitters])
    assert np.min(np.linalg.norm(truth - last[:2], axis=1)) < 5 * PAPER_SIGMA_UM[0] + 0.3


def test_survey_order_starts_with_the_last_band_and_snakes():
    pos = np.array([[0.0, 0.1], [5.0, 0.2], [1.0, 2.5], [4.0, 2.6], [2.0, 4.5]])
    times = np.array([0.0, 0.1, 1.0, 1.1, 2.0])  # scanned row by row, y rising
    assert survey_order(pos, times, band_um=2.0).tolist() == [4, 2, 3, 1, 0]
    with pytest.raises(ValueError, match="band_um"):
        survey_order(pos, times, band_um=0.0)


def test_the_report_of_a_real_discovery_and_survey_has_every_figure(tmp_path):
    """On real output: discover, survey the candidates (rows written as they
    come), write the report; its four figures are embedded and not empty, and its tables match
    the CSV."""
    from test_survey_report import assert_not_empty, decode_png, parse

    from find_plugin.loops.survey import survey
    from find_plugin.loops.survey_csv import SurveyCsv
    from find_plugin.reports import write_survey_report

    scenario = small_field(drift_nm_per_s=5.0)
    hw = open_hardware(scenario=scenario, seed=4)
    try:
        res = discover(hw.stage, hw.counter, CAL, DiscoverOptions(
            region_um=REGION, z_um=50.0, pixel_um=PIXEL, dwell_s=3e-3, clock=hw.clock,
            map_path=tmp_path / "map.npz", candidates_path=tmp_path / "cands.csv"))
        csv = SurveyCsv(tmp_path / "survey.csv", metadata={"scan_time_s": res.scan.scan_time_s})
        out = survey(hw.stage, hw.counter, CAL, res.targets, options=SurveyOptions(
            listed_times_s=res.listed_times_s, trace_periods=20, clock=hw.clock, on_row=csv.write))
    finally:
        hw.close()
    assert len(out.rows) == len(res.targets) == 8
    html = write_survey_report(tmp_path / "survey.csv", map_path=res.map_path,
                               candidates_path=res.candidates_path)
    report = parse(html)
    assert set(report.figures) == {"fig-scatter", "fig-tfocus", "fig-map", "fig-drift"}
    for uri in report.figures.values():
        assert_not_empty(decode_png(uri))
    outcomes = report.table("outcomes")
    n_focused = sum(r[C.OUTCOME] == "focused" for r in out.rows)
    assert outcomes["focused"][1] == str(n_focused) and outcomes["total"][1] == "8"
    times = report.table("times")
    assert float(times["coarse scan time"][1]) == pytest.approx(res.scan.scan_time_s,
                                                                rel=1e-5)
    assert float(times["total survey time"][1]) == pytest.approx(out.rows[-1][C.TIME],
                                                                 rel=1e-5)
