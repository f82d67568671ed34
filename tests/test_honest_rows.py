"""Honest survey rows and reports.

Each emitter's intensity normalised to its own I_max (the trace's) in its row and log line; a
"Focus time (s)" that is a duration, the moment in "Focused at (s)" (older files still read and
resumed); header values that are values or words, not sentinels; figures rounded to their
precision; SNR never inf (``trace_periods=0``); the window's survey writes the
report; ``find-plugin report`` refuses what is not a survey and finds the map beside the CSV.
"""

from __future__ import annotations

import importlib
import logging
import math
import re
from pathlib import Path

import numpy as np
import pytest

import find_plugin.loops.survey_emitter as survey_emitter
from find_plugin.core import Calibration
from find_plugin.hardware import open_hardware
from find_plugin.loops import columns as C
from find_plugin.loops import outcome as _outcome
from find_plugin.loops.emitters import EmitterTarget
from find_plugin.loops.options import SurveyOptions
from find_plugin.loops.survey import read_survey_rows, survey
from find_plugin.loops.survey_csv import SurveyCsv
from find_plugin.reports.reader import read_survey_csv


def format_figure(value, digits=3):
    return _outcome.format_figure(value, digits)  # looked up when a test runs


def format_rate(value):
    return _outcome.format_rate(value)


def describe_signal(row):
    return importlib.import_module("find_plugin.loops.survey_rows").describe_signal(row)


CAL = Calibration(peak_rate_cps=200e3, background_cps=1100.0, dwell_s=10e-3)
EMITTER = np.array([50.0, 50.0, 50.0])  # the "default" scenario's one emitter


def _survey(monkeypatch, method="ml-placed", trace_periods=20, n=2):
    """Survey the default scenario's emitter ``n`` times; return (outcome, focus outcomes)."""
    seen = []
    real = survey_emitter.focus

    def spy(*args, **kwargs):
        seen.append(real(*args, **kwargs))
        return seen[-1]

    monkeypatch.setattr(survey_emitter, "focus", spy)
    start = EMITTER + np.array([0.05, -0.04, 0.1])
    hw = open_hardware(scenario="default", seed=3)
    try:  # one survey per name: two names listed at one spot would be an unresolved pair
        t0, runs = hw.clock.now(), []
        for k in range(n):
            began = hw.clock.now()
            runs.append((began, survey(hw.stage, hw.counter, CAL,
                                       [EmitterTarget(f"E{k}", tuple(start))], method,
                                       SurveyOptions(trace_periods=trace_periods,
                                                     clock=hw.clock))))
    finally:
        hw.close()
    out = runs[0][1]
    for began, run in runs[1:]:  # times from the first survey's start, as one survey's
        for row in run.rows:
            row[C.FOCUSED_AT] += began - t0
            row[C.TIME] += began - t0
        out.rows.extend(run.rows)
    return out, seen


# -- 1. intensity normalised to the emitter's own I_max ------------------------------------------
def test_rows_and_log_lines_normalise_to_the_emitters_own_i_max(monkeypatch, caplog):
    caplog.set_level(logging.INFO, logger="find_plugin")
    out, seen = _survey(monkeypatch)
    assert [r[C.OUTCOME] for r in out.rows] == ["focused", "focused"]
    for row, outcome in zip(out.rows, seen, strict=True):
        own = outcome.final_intensity * CAL.peak_rate_cps / row[C.I_MAX]
        assert row[C.INTENSITY_OWN] == pytest.approx(own)
        assert 0.7 < row[C.INTENSITY_OWN] < 1.3  # the emitter's own peak, whatever nominal
    info = [r.getMessage() for r in caplog.records if r.levelno >= logging.INFO]
    # the focus runs' summaries (normalised to the nominal I_max) are not the survey's lines
    assert not [m for m in info if m.startswith("focus: ")], info
    lines = [m for m in info if m.startswith("survey: emitter ")]
    assert len(lines) == 2
    for line, row in zip(lines, out.rows, strict=True):
        own = format_figure(row[C.INTENSITY_OWN], 2)
        assert f"intensity at focus {own} of its own I_max" in line, line
        assert f"I_max {format_rate(row[C.I_MAX])}," in line, line  # e.g. "I_max 189 kcps"
        assert f"{row[C.I_MAX]:.0f}" not in line and f"{row[C.SNR]:.6g}" not in line


def test_a_focus_summary_says_what_its_intensity_is_normalised_to(monkeypatch):
    _, seen = _survey(monkeypatch, n=1)
    text = seen[0].summary()
    assert re.search(r"intensity \d\.\d+ of the calibration's I_max", text), text


# -- 2. Focus time is a duration; the moment has its own column ----------------------------------
def test_focus_time_is_a_duration_and_focused_at_the_moment(monkeypatch):
    out, seen = _survey(monkeypatch, n=3)
    assert C.FOCUS_DURATION == "Focus time (s)" and C.FOCUSED_AT == "Focused at (s)"
    assert C.SURVEY_COLUMNS.index(C.FOCUS_DURATION) < C.SURVEY_COLUMNS.index(C.FOCUSED_AT)
    for row, outcome in zip(out.rows, seen, strict=True):
        assert row[C.FOCUS_DURATION] == pytest.approx(outcome.elapsed_s)
        assert 0 < row[C.FOCUS_DURATION] < row[C.DURATION]
        assert row[C.FOCUSED_AT] <= row[C.TIME]
    at = [r[C.FOCUSED_AT] for r in out.rows]
    assert np.all(np.diff(at) > 0)  # moments grow along the survey, durations do not
    assert at[-1] > 2 * max(r[C.FOCUS_DURATION] for r in out.rows)


def _previous_file(path: Path, n: int = 2) -> Path:
    """An older survey CSV (no 'Focused at (s)'): 'Focus time (s)' held the moment focused."""
    cols = list(C.PREVIOUS_SURVEY_COLUMNS)
    rows = []
    for k in range(n):
        cells = {C.NAME: f"E{k}", C.OUTCOME: "focused", C.REASON: "-", C.SEARCH: "-",
                 C.METHOD: "ml-placed", C.FALLBACK: "-", C.TIME: f"{10.0 * (k + 1)}",
                 C.LEGACY_FOCUS_TIME: f"{10.0 * (k + 1) - 1.5}"}
        rows.append(",".join(cells.get(c, "1") for c in cols))
    path.write_text("#Procedure: <find_plugin.procedures.survey.SurveyProcedure>\n#Data:\n"
                    + ",".join(cols) + "\n" + "\n".join(rows) + "\n", encoding="utf-8")
    return path


def test_an_older_csv_is_read_with_its_focus_time_as_the_moment(tmp_path):
    from find_plugin.procedures.survey import read_resume_rows

    path = _previous_file(tmp_path / "old.csv")
    table = read_survey_csv(path)  # the report's reader
    assert C.FOCUSED_AT in table.numbers and C.FOCUS_DURATION not in table.numbers
    np.testing.assert_allclose(table.numbers[C.FOCUSED_AT], [8.5, 18.5])
    assert any("is the moment each emitter was focused" in n for n in table.notes)
    for rows in (read_survey_rows(path), read_resume_rows([path])):  # what a resume copies
        assert [r[C.FOCUSED_AT] for r in rows] == [8.5, 18.5]
        assert all(C.FOCUS_DURATION not in r for r in rows)  # written again: nan


def test_an_older_csv_is_resumed_in_its_own_layout(tmp_path):
    path = _previous_file(tmp_path / "old.csv", n=1)
    csv = SurveyCsv(path)  # refused before: "its columns differ"
    csv.write({C.NAME: "E9", C.OUTCOME: "focused", C.FOCUSED_AT: 33.25, C.FOCUS_DURATION: 0.5,
               C.INTENSITY_OWN: 0.99, C.TIME: 34.0})
    lines = [ln for ln in path.read_text(encoding="utf-8").splitlines()
             if not ln.startswith("#")]
    assert lines[0] == ",".join(C.PREVIOUS_SURVEY_COLUMNS) and len(lines) == 3
    rows = read_survey_rows(path)
    assert [r[C.FOCUSED_AT] for r in rows] == [8.5, 33.25]  # the moment, under its old name
    new = tmp_path / "new.csv"
    SurveyCsv(new).write({C.NAME: "A", C.FOCUSED_AT: 3.0, C.FOCUS_DURATION: 0.25})
    (row,) = read_survey_rows(new)
    assert row[C.FOCUSED_AT] == 3.0 and row[C.FOCUS_DURATION] == 0.25
    assert math.isnan(row[C.SNR])  # a missing key is written as nan


# -- 3. header values are values or words -------------------------------------------------------
def test_the_survey_header_says_stage_z_and_auto_not_sentinels(tmp_path):
    from pymeasure.experiment import Results

    from find_plugin.procedures.survey import SurveyProcedure

    path = tmp_path / "s.csv"
    Results(SurveyProcedure(region="45,45,50,50"), str(path))
    header = dict(line[2:].split(": ", 1) for line in path.read_text().splitlines()
                  if line.startswith("#\t"))
    assert header["Scan z"] == "stage z"
    assert header["Background"] == "auto" and header["I_max"] == "auto"
    assert header["Sigma x"] == "auto" and header["SNR"] == "auto"
    assert header["Delta"] == "auto" and header["Learning rate"] == "auto"
    assert header["Reference interval"] == "never" and header["Search budget"] == "auto"
    assert not [k for k, v in header.items() if v.startswith("-1")], header
    loaded = Results.load(str(path)).procedure  # read back: the words are the values again
    assert loaded.scan_z == -1.0 and loaded.background == -1.0 and loaded.search_budget == 0
    given = tmp_path / "g.csv"
    Results(SurveyProcedure(scan_z=50.0, background=900.0, sigma_x=0.11), str(given))
    text = given.read_text()
    assert "Scan z: 50 um" in text and "Background: 900 cps" in text
    assert "Sigma x: 0.11 um" in text


def test_a_given_sentinel_text_validates_as_its_value():
    from find_plugin.procedures.survey import SurveyProcedure

    proc = SurveyProcedure(scan_z="stage z", reference_interval="never")
    proc.validate()
    assert proc.scan_z == -1.0 and proc.reference_interval == 0.0


# -- 4. figures rounded to their precision -------------------------------------------------------
@pytest.mark.parametrize(("value", "figure", "rate"), [
    (241857.044546851, "242000", "242 kcps"), (27.899633, "27.9", "27.9 cps"),
    (0.98345, "0.983", "0.983 cps"), (999.7, "1000", "1.00 kcps"), (5e6, "5000000", "5.00 Mcps"),
    (0.0012345, "0.00123", "0.00123 cps"), (math.nan, "-", "? cps"), (None, "-", "? cps"),
])
def test_figures_are_rounded_to_three_significant_digits(value, figure, rate):
    assert format_figure(value) == figure and format_rate(value) == rate


def test_the_signal_text_of_a_row_is_rounded():
    row = {C.I_MAX: 241857.044546851, C.SNR: 13.417353217219992, C.INTENSITY_OWN: 0.9957}
    assert describe_signal(row) == ("; I_max 242 kcps, SNR 13.4, intensity at focus 1.0 of "
                                    "its own I_max")
    assert describe_signal({C.I_MAX: math.nan, C.SNR: math.nan}) == ""
    assert describe_signal({C.I_MAX: 5e4, C.SNR: math.nan}) == "; I_max 50.0 kcps, SNR -"


def test_the_report_shows_seconds_to_their_precision(tmp_path):
    from test_survey_report import NEW_COLUMNS, parse, synthetic_rows, write_csv

    from find_plugin.reports.survey_report import write_survey_report

    rows = synthetic_rows(20)
    for k, r in enumerate(rows):
        if r[C.OUTCOME] == "focused":
            r[C.T_FOCUS_S] = 0.123456789 + k / 7
    out = write_survey_report(write_csv(tmp_path / "s.csv", rows, NEW_COLUMNS))
    focus = parse(out).table("focus")
    seconds = {label: t for label, (t, _) in focus.items() if label.endswith("(s)")}
    assert seconds and all(len(t.replace(".", "").lstrip("0")) <= 3 or t == "not reached"
                           for t in seconds.values()), seconds
    # the data-value keeps the full figure
    assert any(len(v or "") > 5 for label, (_, v) in focus.items() if label.endswith("(s)"))


# -- 7. SNR never inf -----------------------------------------------------------------------------
@pytest.mark.parametrize("method", ["ml-placed", "paper"])
def test_no_trace_gives_no_infinite_snr(monkeypatch, method, tmp_path):
    out, _ = _survey(monkeypatch, method=method, trace_periods=0, n=1)
    (row,) = out.rows
    assert not math.isinf(row[C.SNR]), row
    path = tmp_path / "s.csv"
    SurveyCsv(path).write(row)
    assert "inf" not in path.read_text().split("\n")[-2]


# -- 6. find-plugin report: surveys only; the map and candidates found beside the CSV -----------
def _focus_csv(path: Path, procedure_line: bool = True) -> Path:
    """A focus run's CSV (one row per iteration), as FocusProcedure writes it."""
    head = ("#Procedure: <find_plugin.procedures.focus.FocusProcedure>\n#Parameters:\n"
            "#\tDwell: 0.002 s\n#Data:\n" if procedure_line else "")
    row = ",".join("focused" if c == C.STATUS else "-" if c == C.FALLBACK else "1"
                   for c in C.FOCUS_COLUMNS)
    path.write_text(head + ",".join(C.FOCUS_COLUMNS) + "\n" + row + "\n", encoding="utf-8")
    return path


@pytest.mark.parametrize("procedure_line", [True, False])
def test_report_refuses_a_csv_that_is_not_a_survey(tmp_path, capsys, procedure_line):
    from find_plugin.cli import main

    path = _focus_csv(tmp_path / "focus_1.csv", procedure_line)
    before = sorted(tmp_path.iterdir())
    assert main(["report", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(path) in err and "not a survey CSV" in err, err
    if procedure_line:
        assert "FocusProcedure" in err, err
    assert sorted(tmp_path.iterdir()) == before  # no report written


def test_report_finds_the_map_and_candidates_beside_the_csv(tmp_path, capsys):
    from test_survey_report import (
        NEW_COLUMNS,
        parse,
        synthetic_rows,
        write_candidates,
        write_csv,
        write_map,
    )

    from find_plugin.cli import main

    rows = synthetic_rows(12)
    csv_path = write_csv(tmp_path / "s.csv", rows, NEW_COLUMNS)
    write_map(tmp_path / "s_map.npz", rows)
    write_candidates(tmp_path / "s_candidates.csv", rows)
    assert main(["report", str(csv_path)]) == 0
    out = capsys.readouterr().out
    assert f"using the coarse map beside the CSV: {tmp_path / 's_map.npz'}" in out
    assert f"using the candidates beside the CSV: {tmp_path / 's_candidates.csv'}" in out
    report = parse(tmp_path / "s_report.html")
    assert "fig-map" in report.figures
    text = (tmp_path / "s_report.html").read_text(encoding="utf-8")
    assert "2 not surveyed" in text and str(tmp_path / "s_candidates.csv") in text
    # a resumed survey's numbered CSV: the map its first run wrote
    resumed = write_csv(tmp_path / "s_1.csv", rows, NEW_COLUMNS)
    assert main(["report", str(resumed)]) == 0
    assert "fig-map" in parse(tmp_path / "s_1_report.html").figures
    # a broken file beside the CSV is skipped with a warning, not an error
    (tmp_path / "t_map.npz").write_text("not a map", encoding="utf-8")
    other = write_csv(tmp_path / "t.csv", rows, NEW_COLUMNS)
    capsys.readouterr()
    assert main(["report", str(other)]) == 0
    captured = capsys.readouterr()
    assert "report: warning: skipped the map found beside the CSV" in captured.err
    assert "fig-map" not in parse(tmp_path / "t_report.html").figures
