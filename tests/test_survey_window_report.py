"""A survey run from the window writes the same HTML report as
``find-plugin survey`` (``<stem>_report.html`` beside its CSV)."""

from __future__ import annotations

from pathlib import Path

from pymeasure.experiment import Procedure

from find_plugin.gui.windows import SurveyWindow
from find_plugin.sim.scenarios import make_scenario

RUN_TIMEOUT_MS = 60_000


def _field_list(tmp_path: Path, n: int) -> Path:
    lines = make_scenario("field", 0).emitter_list_csv().strip().splitlines()
    path = tmp_path / "emitters.csv"
    path.write_text("\n".join(lines[: n + 1]) + "\n", encoding="utf-8")
    return path


def test_a_survey_from_the_window_writes_its_html_report(qtbot, tmp_path):
    from pymeasure.display.Qt import QtCore
    from test_survey_report import parse

    window = SurveyWindow(directory=tmp_path / "data")
    qtbot.addWidget(window)
    window.show()
    qtbot.waitExposed(window)
    window.inputs.emitter_file.setValue(str(_field_list(tmp_path, 3)))
    window.inputs.trace_periods.setValue(20)
    with qtbot.waitSignal(window.manager.finished, timeout=RUN_TIMEOUT_MS) as blocker:
        qtbot.mouseClick(window.queue_button, QtCore.Qt.MouseButton.LeftButton)
    experiment = blocker.args[0]
    assert experiment.procedure.status == Procedure.FINISHED
    csv = Path(experiment.results.data_filename)
    report = csv.with_name(f"{csv.stem}_report.html")
    assert report.is_file()
    parsed = parse(report)
    assert int(parsed.table("outcomes")["total"][1]) == 3
    assert "fig-scatter" in parsed.figures
    assert f"survey CSV: {csv}" in report.read_text(encoding="utf-8")
