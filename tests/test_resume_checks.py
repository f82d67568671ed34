"""Resume validates what it resumes.

A survey CSV edited by hand (a column renamed, a unit changed) or written with other options is
refused with one line and exit 2, and nothing is written; before, the renamed column's values
were silently dropped (the resumed file's outcomes all ``nan``).
"""

from __future__ import annotations

from pathlib import Path

import pytest

from find_plugin.cli import main
from find_plugin.loops import columns as C
from find_plugin.loops.survey import read_survey_rows
from find_plugin.procedures.resume_check import ResumeMismatch, check_resumable
from find_plugin.procedures.survey import SurveyProcedure
from find_plugin.sim.scenarios import make_scenario


@pytest.fixture(scope="module")
def done_survey(tmp_path_factory) -> tuple[Path, Path]:
    """A finished 3-emitter survey (its list, its CSV)."""
    root = tmp_path_factory.mktemp("resume")
    lines = make_scenario("field", 0).emitter_list_csv().strip().splitlines()[:4]
    listed = root / "emitters.csv"
    listed.write_text("\n".join(lines) + "\n", encoding="utf-8")
    out = root / "done" / "s.csv"
    out.parent.mkdir()
    assert main(_argv(listed, out, "--no-report")) == 0
    return listed, out


def _argv(listed: Path, out: Path, *more: str) -> list[str]:
    return ["survey", "--emitters", str(listed), "--output", str(out), "--quiet",
            "--trace-periods", "5", "--max-iterations", "20", *more]


def _edited(done: Path, directory: Path, old: str, new: str) -> Path:
    directory.mkdir()
    path = directory / "s.csv"
    text = done.read_text(encoding="utf-8")
    assert old in text
    path.write_text(text.replace(old, new, 1), encoding="utf-8")
    return path


def _refused(capsys, argv: list[str], directory: Path, *words: str) -> None:
    before = sorted(directory.iterdir())
    code = main(argv)
    captured = capsys.readouterr()
    assert code == 2, captured
    errors = [ln for ln in captured.err.splitlines() if ln.startswith("error: ")]
    assert len(errors) == 1 and "Traceback" not in captured.err, captured.err
    for word in words:
        assert word in errors[0], (word, errors[0])
    assert sorted(directory.iterdir()) == before  # nothing written


def test_a_renamed_column_is_refused_not_dropped(done_survey, tmp_path, capsys):
    listed, done = done_survey
    path = _edited(done, tmp_path / "renamed", f",{C.OUTCOME},", ",Result,")
    _refused(capsys, _argv(listed, path), path.parent, "--output", "'Result'",
             "not a survey column")


def test_a_changed_unit_is_refused(done_survey, tmp_path, capsys):
    listed, done = done_survey
    path = _edited(done, tmp_path / "unit", "Final x (um)", "Final x (nm)")
    _refused(capsys, _argv(listed, path), path.parent, "'Final x (nm)'", "unit")


def test_other_options_are_refused(done_survey, tmp_path, capsys):
    listed, done = done_survey
    directory = tmp_path / "options"
    directory.mkdir()
    path = directory / "s.csv"
    path.write_bytes(done.read_bytes())
    _refused(capsys, _argv(listed, path, "--dwell", "0.02"), directory, "Dwell", "0.01 s",
             "0.02 s")


def test_the_same_command_resumes(done_survey, tmp_path, capsys):
    listed, done = done_survey
    directory = tmp_path / "same"
    directory.mkdir()
    path = directory / "s.csv"
    path.write_bytes(done.read_bytes())
    proc = SurveyProcedure(emitter_file=str(listed), trace_periods=5, max_iterations=20,
                           resume_from=str(path))
    proc.validate()
    check_resumable(path, proc)  # no mismatch
    assert main(_argv(listed, path, "--no-report")) == 0
    rows = read_survey_rows(directory / "s_1.csv")
    assert len(rows) == 3 and all(r[C.OUTCOME] == "focused" for r in rows)


def test_a_file_without_names_is_refused(tmp_path):
    path = tmp_path / "x.csv"
    path.write_text("#Procedure: <X>\na,b\n1,2\n", encoding="utf-8")
    with pytest.raises(ResumeMismatch, match="no 'Name' column"):
        check_resumable(path, SurveyProcedure())
