"""Honest units: t_focus is given in measurements and in seconds, never in bare
iterations. An iteration is seven measurements of FiND-6 ("paper") but one of ``ml-placed``, so
a bare count compares nothing. Checked for both kinds of method in the outcome's summary, the
focus CSV's summary row and the CLI line, the survey rows, summary line and report, and the
report's histogram.

NEEDS_FOCUS_FILL (said in their docstrings): the focus CLI tests (both methods) and the
``ml-placed`` survey test read ``FocusOutcome.t_focus_measurements`` and ``t_focus_s``, which
``loops/focus.py`` fills; the survey of a centre method (``paper``) converts its retrospective
t_focus (an iteration) itself and does not need that.
"""

from __future__ import annotations

import argparse
import math
import re

import numpy as np
import pytest
from pymeasure.experiment import Results

from find_plugin.cli.commands import (
    add_focus_arguments,
    run_focus_cli,
)
from find_plugin.cli.survey_command import add_survey_arguments, run_survey_cli
from find_plugin.loops import columns as C
from find_plugin.loops.outcome import (
    Ending,
    FocusOutcome,
    Status,
    describe_t_focus,
    format_seconds,
)
from find_plugin.loops.survey import read_survey_rows
from find_plugin.sim.scenarios import make_scenario

METHODS = ["paper", "ml-placed"]
#: "t_focus 17 measurements (0.52 s)" or "t_focus -"
T_FOCUS_TEXT = re.compile(r"t_focus (?:(\d+) measurements? \(([0-9.e+-]+) s\)|-)")
#: a bare number after "t_focus" (an iteration count without its unit)
BARE = re.compile(r"t_focus (?:of \w+ )?-?\d+(?! measurement)(?:[,;)\s]|$)")


def _outcome(**kw) -> FocusOutcome:
    base = dict(status=Status.FOCUSED, ending=Ending.FOCUSED, reason="", t_focus=3,
                iterations=3, start_um=np.zeros(3), final_um=np.full(3, 50.0),
                best_um=np.full(3, 50.0), best_intensity=0.97, final_intensity=0.98, delta=1.0,
                learning_rate=None, elapsed_s=0.61, trajectory_um=np.zeros((4, 3)),
                centre_rates_cps=np.zeros(4), times_s=np.linspace(0, 0.6, 4),
                method="ml-placed", measurements=18)
    base.update(kw)
    return FocusOutcome(**base)


def _check_line(line: str) -> tuple[int, float] | None:
    """Return (measurements, s) of the line's t_focus (None for "t_focus -"); fail on a bare
    number."""
    assert not BARE.search(line), f"t_focus without its unit: {line!r}"
    match = T_FOCUS_TEXT.search(line)
    assert match, f"no t_focus in measurements and s: {line!r}"
    return None if match.group(1) is None else (int(match.group(1)), float(match.group(2)))


# -- the words ---------------------------------------------------------------------------------
def test_describe_t_focus_gives_measurements_and_seconds_or_a_dash():
    assert describe_t_focus(17, 0.5234) == "17 measurements (0.523 s)"
    assert describe_t_focus(1, 0.01) == "1 measurement (0.01 s)"
    assert describe_t_focus(17.0, float("nan")) == "17 measurements"
    for never in (-1, float("nan"), None, "", "nan", "-"):
        assert describe_t_focus(never, 0.5) == "-"
    assert describe_t_focus("22", "0.2216") == "22 measurements (0.222 s)"  # CSV cells
    assert format_seconds(1234.5) == "1234 s" and format_seconds(float("nan")) == "? s"


def test_the_outcome_summary_says_t_focus_in_measurements_and_seconds():
    """The outcome's fields are filled by loops/focus.py; here they are given directly."""
    line = _outcome(t_focus_measurements=17, t_focus_s=0.52).summary()
    assert "t_focus 17 measurements (0.52 s)" in line
    assert "after 18 measurements in 0.61 s (3 iterations)" in line
    assert _check_line(line) == (17, 0.52)
    never = _outcome(status=Status.NOT_FOCUSED, ending=Ending.MAX_ITERATIONS,
                     reason="max iterations", t_focus=-1).summary()
    assert "t_focus -" in never and _check_line(never) is None
    # the defaults: never in zone (no number a reader could take for iterations)
    assert _outcome().t_focus_measurements == -1 and math.isnan(_outcome().t_focus_s)


def test_the_report_histogram_is_in_measurements_with_seconds():
    from find_plugin.reports.figures import t_focus_histogram

    t = np.array([8.0, 15.0, 15.0, 22.0, 29.0])
    fig = t_focus_histogram(t, 29.0, t * 0.03, 0.87)
    ax = fig.axes[0]
    assert ax.get_xlabel() == "t_focus (measurements)"
    assert "median 15 measurements (0.45 s)" in ax.get_title()
    labels = [text.get_text() for text in ax.get_legend().get_texts()]
    assert labels == ["90 % within 29 measurements (0.87 s)"]
    assert "iteration" not in (ax.get_xlabel() + ax.get_title() + "".join(labels)).lower()


# -- the focus: summary row and CLI line ------------------------------------------------------
@pytest.mark.parametrize("method", METHODS)
def test_focus_cli_line_and_summary_row_give_t_focus_in_measurements_and_s(tmp_path, capsys,
                                                                        method):
    """NEEDS_FOCUS_FILL: the summary row holds the outcome's t_focus_measurements/_s."""
    path = tmp_path / "f.csv"
    args = add_focus_arguments(argparse.ArgumentParser()).parse_args(
        ["--output", str(path), "--seed", "3", "--quiet", "--method", method])
    assert run_focus_cli(args) == 0
    line = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("focus ended")]
    assert len(line) == 1 and line[0].startswith("focus ended focused")
    measured = _check_line(line[0])
    data = Results.load(str(path)).data
    assert C.LEGACY_T_FOCUS_ITERATIONS not in data.columns
    final = data.iloc[-1]
    assert measured is not None
    assert measured[0] == final[C.T_FOCUS_MEASUREMENTS] > 0
    assert measured[1] == pytest.approx(final[C.T_FOCUS_S], rel=5e-3)
    assert 0 < final[C.T_FOCUS_S] <= final[C.ELAPSED]
    assert final[C.T_FOCUS_MEASUREMENTS] <= final[C.MEASUREMENTS]
    # counted as the rows count: never fewer than the rows had when one was first in zone
    in_zone = data.iloc[:-1][data.iloc[:-1][C.IN_ZONE] == 1.0]
    assert len(in_zone) and final[C.T_FOCUS_MEASUREMENTS] >= in_zone[C.MEASUREMENTS].iloc[0]


# -- the survey: rows, summary line, report ---------------------------------------------------
@pytest.fixture(scope="module")
def emitter_list(tmp_path_factory):
    lines = make_scenario("field", 0).emitter_list_csv().strip().splitlines()[:6]
    path = tmp_path_factory.mktemp("list") / "emitters.csv"
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def _survey(tmp_path, capsys, emitter_list, method):
    out = tmp_path / "s.csv"
    args = add_survey_arguments(argparse.ArgumentParser()).parse_args(
        ["--emitters", str(emitter_list), "--output", str(out), "--quiet", "--method", method,
         "--trace-periods", "10"])
    assert run_survey_cli(args) == 0
    return out, capsys.readouterr().out


def _focus_table(html: str) -> dict[str, str]:
    """Return the report's t_focus table: {label: data-value}."""
    table = re.search(r'<table id="focus">(.*?)</table>', html, re.S)
    assert table, "no t_focus table in the report"
    return dict(re.findall(r'<tr><td>([^<]*)</td><td class="num" data-value="([^"]*)">',
                           table.group(1)))


# "paper": the retrospective t_focus, converted by the survey itself; "ml-placed": the run's
# own t_focus fields (NEEDS_FOCUS_FILL)
@pytest.mark.parametrize("method", METHODS)
def test_survey_rows_summary_and_report_give_t_focus_in_measurements_and_s(
        tmp_path, capsys, emitter_list, method):
    """The ml-placed case NEEDS_FOCUS_FILL (the run's own t_focus_measurements / t_focus_s)."""
    out, printed = _survey(tmp_path, capsys, emitter_list, method)
    header = [ln for ln in out.read_text().splitlines() if not ln.startswith("#")][0]
    assert C.LEGACY_T_FOCUS_ITERATIONS not in header.split(",")
    rows = read_survey_rows(out)
    focused = [r for r in rows if r[C.OUTCOME] == "focused"]
    assert len(focused) >= 4
    for r in rows:
        if r[C.OUTCOME] != "focused":
            assert r[C.T_FOCUS_MEASUREMENTS] == -1 and math.isnan(r[C.T_FOCUS_S])
            continue
        m, s = r[C.T_FOCUS_MEASUREMENTS], r[C.T_FOCUS_S]
        assert 0 < m <= r[C.MEASUREMENTS] and 0 < s <= r[C.DURATION]
        if method == "paper":  # an iteration k of FiND-6 is 1 + 7 k measurements
            assert (m - 1) % 7 == 0
    summary = [ln for ln in printed.splitlines() if ln.startswith("survey of")]
    assert len(summary) == 1
    median = _check_line(summary[0])
    assert median is not None
    assert median[0] == round(np.median([r[C.T_FOCUS_MEASUREMENTS] for r in focused]))
    assert median[1] == pytest.approx(np.median([r[C.T_FOCUS_S] for r in focused]), rel=5e-3)

    html = out.with_name("s_report.html").read_text(encoding="utf-8")
    focus = _focus_table(html)
    assert float(focus["median t_focus of the focused emitters (measurements)"]) == \
        np.median([r[C.T_FOCUS_MEASUREMENTS] for r in focused])
    assert float(focus["median t_focus of the focused emitters (s)"]) == pytest.approx(
        np.median([r[C.T_FOCUS_S] for r in focused]), rel=1e-4)
    assert not any("iteration" in label for label in focus)
    caption = html.split('id="fig-tfocus"')[1].split("</figcaption>")[0]
    assert "in measurements" in caption and " s)." in caption


# -- files written before: read, not an error ---------------------------------------------------
def test_a_survey_csv_with_t_focus_in_iterations_is_read_without_the_new_columns(tmp_path):
    from find_plugin.loops.survey_csv import SurveyCsv
    from find_plugin.procedures.survey import read_resume_rows

    old = [c if c != C.T_FOCUS_MEASUREMENTS else C.LEGACY_T_FOCUS_ITERATIONS
           for c in C.SURVEY_COLUMNS if c != C.T_FOCUS_S]
    cells = {C.NAME: "E1", C.LEGACY_T_FOCUS_ITERATIONS: "3", C.OUTCOME: "focused",
             C.REASON: "-", C.SEARCH: "-", C.METHOD: "paper", C.FALLBACK: "-"}
    path = tmp_path / "old.csv"
    path.write_text("#Data:\n" + ",".join(old) + "\n"
                    + ",".join(cells.get(c, "1.0") for c in old) + "\n", encoding="utf-8")
    (row,) = read_resume_rows([path])  # what a resume copies: the new columns are absent
    assert row[C.NAME] == "E1" and C.T_FOCUS_MEASUREMENTS not in row
    with pytest.raises(ValueError, match="its columns differ"):
        SurveyCsv(path)  # no rows of the new layout appended under the old header
