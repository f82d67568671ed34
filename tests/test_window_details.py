"""The windows: an emitter list outside the stage travel is refused before anything
is queued; the browser shows the delta and learning rate a run uses; the focus trajectory has a
legend and start / end marks; the survey's "Results Graph" draws points, not a line."""

from __future__ import annotations

import numpy as np
import pytest
from pymeasure.display.Qt import QtCore

from find_plugin.core import optimal_parameters
from find_plugin.core.parameters import resolve_parameters
from find_plugin.gui.windows import FocusWindow, SurveyWindow
from find_plugin.loops import columns as C
from find_plugin.loops.emitters import EmitterListError

LEFT = QtCore.Qt.MouseButton.LeftButton
RUN_TIMEOUT_MS = 30_000


def _open(qtbot, window_class, tmp_path, **kwargs):
    window = window_class(None, directory=tmp_path, **kwargs)
    qtbot.addWidget(window)
    window.show()
    qtbot.waitExposed(window)
    return window


def _run(qtbot, window):
    with qtbot.waitSignal(window.manager.finished, timeout=RUN_TIMEOUT_MS) as blocker:
        qtbot.mouseClick(window.queue_button, LEFT)
    return blocker.args[0]


def _browser_text(window, experiment, name: str) -> str:
    column = list(window.browser.display_parameters).index(name) + 4
    return experiment.browser_item.text(column)


def test_an_emitter_outside_the_stage_travel_is_refused_before_anything_is_queued(qtbot,
                                                                                  tmp_path):
    window = _open(qtbot, FocusWindow, tmp_path)
    listed = tmp_path / "far.csv"
    listed.write_text("name,x_um,y_um,z_um\nA,50,50,50\nB,50,120,50\n", encoding="utf-8")
    with pytest.raises(EmitterListError, match=r"line 3, field 'y_um': 120 µm outside the "
                                               r"travel \[0, 100\]"):
        window.queue_emitters(listed)  # the travel is read from the (simulated) stage
    assert len(window.manager.experiments.queue) == 0
    assert not list(tmp_path.glob("*.csv"))[1:]  # only the list itself
    assert window.stage_travel_um()[1].tolist() == [100.0, 100.0, 100.0]


def test_the_browser_shows_the_delta_and_learning_rate_used(qtbot, tmp_path):
    window = _open(qtbot, FocusWindow, tmp_path, enable_file_input=False)
    experiment = _run(qtbot, window)
    procedure = experiment.procedure
    used = procedure.run_parameters()
    auto = resolve_parameters(procedure.calibration(), str(procedure.method), snr=procedure.snr,
                              eps=procedure.eps)
    assert used.delta == pytest.approx(auto.delta)  # "auto": the method's own choice
    assert _browser_text(window, experiment, "delta") == f"{used.delta:.3g} (auto)"
    rate = "-" if used.learning_rate is None else f"{used.learning_rate:.3g} (auto)"
    assert _browser_text(window, experiment, "learning_rate") == rate
    assert not _browser_text(window, experiment, "delta").startswith("0 ")
    window.inputs.method.setValue("paper")
    paper = _run(qtbot, window).procedure.run_parameters()
    best = optimal_parameters(paper.snr, eps=procedure.eps)
    assert paper.delta == pytest.approx(best.delta)  # FiND-6: the force model's optimum
    window.inputs.delta.setValue(0.5)
    window.inputs.learning_rate.setValue(2.5)
    manual = _run(qtbot, window)
    assert _browser_text(window, manual, "delta") == "0.5"
    assert _browser_text(window, manual, "learning_rate") == "2.5"


def test_the_trajectory_marks_start_and_end_and_has_a_legend(qtbot, tmp_path):
    window = _open(qtbot, FocusWindow, tmp_path, enable_file_input=False)
    experiment = _run(qtbot, window)
    data = experiment.results.data
    view = window.tab.views[0]
    xyz = data[[C.X, C.Y, C.Z]].to_numpy(float)
    for plane, k in (("xy", 1), ("xz", 2)):
        sx, sy = view.items[f"{plane}_start"].getData()
        ex, ey = view.items[f"{plane}_end"].getData()
        np.testing.assert_allclose([sx[0], sy[0]], xyz[0, [0, k]])
        np.testing.assert_allclose([ex[0], ey[0]], xyz[-1, [0, k]])
    labels = [label.text for _, label in window.tab.xy_legend.items]
    assert any("target zone" in t for t in labels)
    assert "start" in labels and "end" in labels


def test_the_survey_results_graph_draws_points_not_a_line(qtbot, tmp_path):
    window = _open(qtbot, SurveyWindow, tmp_path, enable_file_input=False)
    lines = ["name,x_um,y_um,z_um", "E1,50,50,50", "E2,60,40,50"]
    listed = tmp_path / "two.csv"
    listed.write_text("\n".join(lines) + "\n", encoding="utf-8")
    window.inputs.emitter_file.setValue(str(listed))
    window.inputs.trace_periods.setValue(5)
    experiment = _run(qtbot, window)
    assert window.tabs.currentWidget() is window.tab  # users land on the scatter tab
    curve = next(c for c in experiment.curve_list if getattr(c, "wdg", None)
                 is window.plot_widget)
    assert curve.opts["pen"].style() == QtCore.Qt.PenStyle.NoPen
    assert curve.opts["symbol"] == "o"


@pytest.mark.parametrize("window_class", [FocusWindow, SurveyWindow])
def test_legends_sit_in_a_row_of_their_own_not_over_the_data(qtbot, tmp_path, window_class):
    """Every window's legend is one item of the tab's layout, below the plots; no plot holds a
    legend of its own (a legend inside a plot's box covers the points under it)."""
    import pyqtgraph as pg

    window = _open(qtbot, window_class, tmp_path, enable_file_input=False)
    tab = window.tab
    legend = getattr(tab, "xy_legend", None) or tab.legend
    layout = tab.graphics.ci
    plots = [item for item in layout.items if isinstance(item, pg.PlotItem)]
    assert len(plots) >= 4 and all(p.legend is None for p in plots)  # (+ a colour bar)
    row = max(r for r, _ in layout.items[legend])
    assert row > max(max(r for r, _ in layout.items[p]) for p in plots)
    assert len(legend.items) >= 9
