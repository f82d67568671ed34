"""``find-plugin survey --region``: a coarse scan finds the emitters, the survey runs on them,
the candidates, map and report are written beside the CSV; bad regions are refused before any
file is made; a resumed region survey re-uses the earlier candidates (a real subprocess)."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from find_plugin.loops import columns as C
from find_plugin.loops.emitter_listing import read_emitter_list
from find_plugin.loops.survey import read_survey_rows
from find_plugin.procedures.survey import SurveyProcedure, parse_region
from find_plugin.sim.scenarios import make_scenario

REGION = "45,45,55,55"


def find_plugin(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "find_plugin", *args], capture_output=True,
                          text=True, timeout=timeout)


def test_a_region_survey_finds_focuses_and_reports_the_emitters_in_it(tmp_path):
    out = tmp_path / "s.csv"
    proc = find_plugin("survey", "--region", REGION, "--z", "50", "--output", str(out),
                       "--quiet")
    assert proc.returncode == 0, proc.stderr
    candidates, cmap = tmp_path / "s_candidates.csv", tmp_path / "s_map.npz"
    report = tmp_path / "s_report.html"
    for path in (out, candidates, cmap, report):
        assert f"wrote {path}" in proc.stdout and path.is_file()
    targets = read_emitter_list(candidates)
    rows = read_survey_rows(out)
    assert [r[C.NAME] for r in rows] == [t.name for t in targets]
    # the simulated field's emitters inside the region (at least 0.3 µm from its edges) are
    # found: a candidate within 0.3 µm laterally of each
    truth = np.array([e.position_um for e in make_scenario("field", 0).emitters])
    inside = truth[(truth[:, 0] > 45.3) & (truth[:, 0] < 54.7) & (truth[:, 1] > 45.3)
                   & (truth[:, 1] < 54.7)]
    found = np.array([t.position[:2] for t in targets])
    assert len(inside) >= 3
    for p in inside:
        assert np.min(np.linalg.norm(found - p[:2], axis=1)) <= 0.3
    focused = [r for r in rows if r[C.OUTCOME] == "focused"]
    assert len(focused) >= 0.9 * len(rows)
    with np.load(cmap) as m:
        assert m[C.MAP_IMAGE].shape == (m[C.MAP_Y].size, m[C.MAP_X].size)
        assert np.all(np.isfinite(m[C.MAP_IMAGE]))
    html = report.read_text(encoding="utf-8")
    assert html.count("data:image/png;base64,") >= 3

    # a neighbour queued beside a candidate but not surveyed when the survey stopped: its line
    # in the queue file (here at a dark spot of the region, 1.5 µm from every emitter)
    grid = np.stack(np.meshgrid(np.arange(45.5, 54.6, 0.25), np.arange(45.5, 54.6, 0.25)),
                    -1).reshape(-1, 2)
    clear = grid[np.min(np.linalg.norm(grid[:, None] - truth[None, :, :2], axis=2), 1) > 1.5]
    queue = tmp_path / "s_queued.csv"
    assert not queue.exists() or all(t.name in {r[C.NAME] for r in rows}
                                     for t in read_emitter_list(queue))
    if not queue.exists():
        queue.write_text("name,x_um,y_um,z_um\n")
    with queue.open("a") as fh:
        fh.write(f"{targets[0].name}.n,{clear[0][0]:.4f},{clear[0][1]:.4f},50.0\n")

    # rerun the same command: the survey resumes on the same candidates, no second scan, and
    # surveys the queued neighbour it had not reached
    before = candidates.read_bytes()
    again = find_plugin("survey", "--region", REGION, "--z", "50", "--output", str(out),
                        "--quiet")
    assert again.returncode == 0, again.stderr
    assert "resuming the survey" in again.stdout
    assert candidates.read_bytes() == before
    resumed = read_survey_rows(tmp_path / "s_1.csv")
    assert sorted(r[C.NAME] for r in resumed) == sorted(
        [r[C.NAME] for r in rows] + [f"{targets[0].name}.n"])
    assert {r[C.NAME]: r[C.OUTCOME] for r in resumed}[f"{targets[0].name}.n"] != "focused"
    assert f"used {candidates} (the earlier run's)" in again.stdout  # not "wrote": no scan
    assert "region scan of" not in again.stdout

    # a queue file mangled by hand: refused with one line naming its line, nothing written
    queue.write_text(queue.read_text() + "C009.n,47.0,not-a-number,50\n")
    bad = find_plugin("survey", "--region", REGION, "--z", "50", "--output", str(out),
                      "--quiet")
    assert bad.returncode == 2
    assert bad.stderr.count("\n") == 1 and f"{queue.name}: line " in bad.stderr, bad.stderr
    assert not (tmp_path / "s_2.csv").exists()


def test_no_follow_drift_and_no_search_reach_the_survey(tmp_path):
    out = tmp_path / "s.csv"
    proc = find_plugin("survey", "--region", "45,45,50,50", "--z", "50", "--no-follow-drift",
                       "--no-search", "--no-report", "--output", str(out), "--quiet")
    assert proc.returncode == 0, proc.stderr
    rows = read_survey_rows(out)
    assert rows
    for r in rows:
        assert all(r[name] == 0.0 for name in C.DRIFT_COLUMNS)
        assert r[C.SEARCH_MEASUREMENTS] == 0
    assert not (tmp_path / "s_report.html").exists()


def test_bad_regions_are_refused_before_any_file_is_made(tmp_path):
    cases = [
        (["--region", "1,2,3"], "is not X0,Y0,X1,Y1"),
        (["--region", "55,45,45,55"], "X0 < X1 and Y0 < Y1"),
        (["--region=-5,45,55,55"], "inside the stage travel (x from"),
        (["--region", REGION, "--z", "500"], "--z = '500'"),
        (["--region", REGION, "--pixel", "0"], "--pixel (x) = 0.0"),
        (["--region", REGION, "--scan-dwell", "-1"], "--scan-dwell = -1.0"),
    ]
    for args, message in cases:
        proc = find_plugin("survey", *args, "--output", str(tmp_path / "x.csv"), "--quiet")
        assert proc.returncode == 2, (args, proc.stderr)
        assert message in proc.stderr and "Traceback" not in proc.stderr, (args, proc.stderr)
    listed = tmp_path / "list.csv"
    listed.write_text("name,x_um,y_um,z_um\nA,50,50,50\n", encoding="utf-8")
    proc = find_plugin("survey", "--region", REGION, "--emitters", str(listed),
                       "--output", str(tmp_path / "x.csv"), "--quiet")
    assert proc.returncode == 2 and "give one of the two" in proc.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["list.csv"]


def test_parse_region_names_the_field():
    assert parse_region("") is None
    assert parse_region(" 1, 2, 3, 4 ") == (1.0, 2.0, 3.0, 4.0)
    for bad in ("1,2,3", "a,b,c,d", "1,2,inf,4", "3,2,1,4"):
        try:
            parse_region(bad)
        except ValueError as exc:
            assert "Region" in str(exc)
        else:  # pragma: no cover - the test fails here
            raise AssertionError(f"{bad!r} accepted")
    proc = SurveyProcedure(region="45,45,55,55")
    proc.validate()
    assert proc.region_um == (45.0, 45.0, 55.0, 55.0)


def test_the_survey_procedure_tells_its_method_what_the_survey_loop_does(tmp_path):
    """The Procedure's method gets the survey's knowledge (unknown brightness per emitter),
    exactly as survey() resolves it, and a region survey focuses with the background its coarse
    map measured, not the assumed one (here 5x too high)."""
    from find_plugin.core.parameters import resolve_parameters
    from find_plugin.loops.survey import SURVEY_KNOWLEDGE
    from find_plugin.procedures.headless import run_headless

    proc = SurveyProcedure(region="45,45,50,50", scan_z=50.0, background=5500.0,
                           trace_periods=10)
    proc.validate()
    before = proc.run_parameters()
    assert before.knowledge.amplitude_sd == SURVEY_KNOWLEDGE["amplitude_sd"] == 1.0
    expected = resolve_parameters(proc.calibration(), str(proc.method), eps=float(proc.eps),
                                  max_step_um=float(proc.max_step), **SURVEY_KNOWLEDGE)
    assert before == expected
    path = run_headless(proc, tmp_path, progress=False)
    assert read_survey_rows(path)
    sample = make_scenario("field", 0).sample
    truth = sample.background_cps + sample.detector.dark_cps
    assert proc.measured_background_cps == pytest.approx(truth, rel=0.15)
    assert proc.calibration().background_cps == proc.measured_background_cps
    after = proc.run_parameters().knowledge
    assert after.background == pytest.approx(proc.measured_background_cps * proc.dwell)
