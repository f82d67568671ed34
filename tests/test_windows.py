"""The FiND windows under pytest-qt (offscreen, real Qt, real PyMeasure Manager and Worker).

Each window is opened, a run is queued by clicking Queue, waited for, and its plot items are
checked against the CSV it wrote; a screenshot is written (see SCREENSHOTS). The cleanup fixture in
conftest.py (and the windows' own closeEvent) make the process exit with code 0 under PySide6.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np
import pytest
from pymeasure.display.Qt import QtCore, QtWidgets
from pymeasure.experiment import IntegerParameter, Procedure, Results

from find_plugin.core import TargetZone, optimal_parameters
from find_plugin.gui.results_tab import OTHER_OUTCOME_COLOR, OUTCOME_COLORS, rolling_decimate
from find_plugin.gui.windows import (
    FocusWindow,
    SurveyWindow,
    TrackWindow,
    parameter_names,
)
from find_plugin.loops import columns as C
from find_plugin.procedures.focus import FocusProcedure
from find_plugin.sim.scenarios import make_scenario

# Screenshots go to tests/_artifacts/screenshots (ignored by git); to refresh the README's:
#   FIND_PLUGIN_SCREENSHOTS=docs/screenshots python -m pytest tests/test_windows.py
SCREENSHOTS = Path(os.environ.get(
    "FIND_PLUGIN_SCREENSHOTS",
    Path(__file__).resolve().parent / "_artifacts" / "screenshots"))
LEFT = QtCore.Qt.MouseButton.LeftButton
RUN_TIMEOUT_MS = 90_000  # a survey of 40 emitters runs ~10 s of CPU: generous on a loaded machine


# -- helpers ---------------------------------------------------------------------------------

def _open(qtbot, window_class, tmp_path, procedure_class=None, **kwargs):
    window = window_class(procedure_class, directory=tmp_path, **kwargs)
    qtbot.addWidget(window)
    window.show()
    qtbot.waitExposed(window)
    return window


def _click_queue_and_wait(qtbot, window):
    with qtbot.waitSignal(window.manager.finished, timeout=RUN_TIMEOUT_MS) as blocker:
        qtbot.mouseClick(window.queue_button, LEFT)
    return blocker.args[0]


def _check_t_focus_title(window, data):
    """The intensity plot's title gives t_focus in measurements and in s, as the summary row
    (needs loops/focus.py to fill FocusOutcome.t_focus_measurements / t_focus_s)."""
    final = data.iloc[-1]
    title = window.tab.intensity_plot.titleLabel.text
    expected = (f"t_focus {int(final[C.T_FOCUS_MEASUREMENTS])} measurements "
                f"({final[C.T_FOCUS_S]:.3g} s)")
    assert final[C.T_FOCUS_MEASUREMENTS] > 0 and expected in title, title


def _screenshot(qtbot, window, name):
    qtbot.wait(300)  # let the tab timers and the layout settle
    _nothing_clipped(window.tab)
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    path = SCREENSHOTS / name
    assert window.grab().save(str(path))
    assert path.stat().st_size > 10_000


def _nothing_clipped(tab):
    """Every plot, colour bar and legend of the tab lies inside its view (a title or a label
    too wide for its column pushes the last column off the tab's right edge)."""
    view = tab.graphics
    width, height = view.viewport().width(), view.viewport().height()
    for item in view.ci.items:
        rect = view.mapFromScene(item.sceneBoundingRect()).boundingRect()
        assert rect.left() >= -1 and rect.right() <= width + 1, (type(item).__name__, rect,
                                                                  width)
        assert rect.bottom() <= height + 1, (type(item).__name__, rect, height)


def _field_list(tmp_path, n, seed=0):
    """Write the first ``n`` emitters of the simulated field's coarse list; return the path."""
    lines = make_scenario("field", seed).emitter_list_csv().strip().splitlines()
    path = tmp_path / "emitters.csv"
    path.write_text("\n".join(lines[: n + 1]) + "\n", encoding="utf-8")
    return path, [line.split(",") for line in lines[1: n + 1]]


# -- Focus -----------------------------------------------------------------------------------

def _check_zone(view, data, procedure):
    """The zone: an ellipse of radius r_eps * sigma (µm) around where the stage was left."""
    sigma = procedure.calibration().sigma  # the sigma it ran with (auto: the scenario's)
    r_eps = TargetZone(procedure.eps).radius
    final = data[[C.X, C.Y, C.Z]].to_numpy()[-1]
    np.testing.assert_allclose(view.state["zone_center_um"], final)
    zx, zy = view.items["xy_zone"].getData()
    assert zx.max() - zx.min() == pytest.approx(2 * r_eps * sigma[0], rel=1e-3)
    assert zy.max() - zy.min() == pytest.approx(2 * r_eps * sigma[1], rel=1e-3)
    assert (zx.max() + zx.min()) / 2 == pytest.approx(final[0], abs=1e-9)
    _, zz = view.items["xz_zone"].getData()
    assert zz.max() - zz.min() == pytest.approx(2 * r_eps * sigma[2], rel=1e-3)
    np.testing.assert_allclose(view.items["xz_path"].getData()[1], data[C.Z])


def test_focus_window_draws_the_samples_and_the_estimate_of_the_default_method(qtbot,
                                                                               tmp_path):
    window = _open(qtbot, FocusWindow, tmp_path)
    assert window.procedure_class is FocusProcedure
    assert window.inputs.method.value() == "ml-placed"
    experiment = _click_queue_and_wait(qtbot, window)
    procedure = experiment.procedure
    assert procedure.status == Procedure.FINISHED
    assert Path(experiment.data_filename).parent == tmp_path
    data = experiment.results.data
    summary = data[C.T_FOCUS_MEASUREMENTS].notna()
    assert summary.sum() == 1 and summary.iloc[-1]
    assert data[C.STATUS].iloc[-1] == "focused"
    steps = data[~summary].iloc[1:]  # the start row has no sample
    view = window.tab.views[0]
    _check_t_focus_title(window, data)
    # the final check's rounds (centre and +-1 sigma probes, their rates in the ±x/y/z
    # columns) come last; before them one placed sample per iteration
    checks = steps[C.STATUS].isin(["confirming", "in zone"]) & steps[C.SAMPLE_X].isna()
    assert checks.any() and checks.iloc[-1]
    assert steps[checks][list(C.SAMPLE_RATES)].notna().all().all()
    last = steps.iloc[-1]
    steps = steps[~checks]
    # one placed sample per iteration: its position and intensity are drawn
    cal = procedure.calibration()
    sx, sy = view.items["xy_samples"].getData()
    np.testing.assert_allclose(sx, steps[C.SAMPLE_X])
    np.testing.assert_allclose(sy, steps[C.SAMPLE_Y])
    np.testing.assert_allclose(view.items["xz_samples"].getData()[1], steps[C.SAMPLE_Z])
    _, intensity = view.items["sample_intensity"].getData()
    np.testing.assert_allclose(
        intensity, (steps[C.SAMPLE_RATE] - cal.background_cps) / cal.peak_rate_cps)
    assert steps[list(C.SAMPLE_RATES)].isna().all().all()  # not a ±delta stencil
    # the latest estimate (the final check's confirmed position) with its 1-sigma ellipse
    centre = last[[C.EST_X, C.EST_Y, C.EST_Z]].to_numpy(float)
    sd = last[[C.EST_SD_X, C.EST_SD_Y, C.EST_SD_Z]].to_numpy(float)
    assert np.all(sd > 0) and last[C.P_ZONE] >= 0.97
    ex, ey = view.items["xy_estimate"].getData()
    np.testing.assert_allclose([ex[0], ey[0]], centre[:2])
    ux, uz = view.items["xz_estimate_sd"].getData()
    assert ux.max() - ux.min() == pytest.approx(2 * sd[0], rel=1e-3)
    assert uz.max() - uz.min() == pytest.approx(2 * sd[2], rel=1e-3)
    _check_zone(view, data, procedure)
    # no learning rate: no operating point on the force map
    assert view.items["operating_point"].getData()[0].size == 0
    labels = [label.text for _, label in window.tab.xy_legend.items]
    assert any("estimate" in t for t in labels) and any("samples" in t for t in labels)
    _screenshot(qtbot, window, "focus.png")


def test_focus_window_runs_the_paper_step_and_draws_zone_and_force_map(qtbot, tmp_path):
    window = _open(qtbot, FocusWindow, tmp_path)
    window.inputs.method.setValue("paper")
    experiment = _click_queue_and_wait(qtbot, window)
    procedure = experiment.procedure
    assert procedure.status == Procedure.FINISHED
    data = experiment.results.data
    summary = data[C.T_FOCUS_MEASUREMENTS].notna()
    assert data[C.STATUS].iloc[-1] == "focused"
    steps = data[~summary]

    tab = window.tab
    view = tab.views[0]
    x, y = view.items["intensity"].getData()
    np.testing.assert_allclose(x, steps[C.MEASUREMENTS])  # against measurements
    np.testing.assert_allclose(y, steps[C.INTENSITY])
    assert view.state["outcome"] == "focused"
    _check_t_focus_title(window, data)
    assert view.items["eps_line"].value() == pytest.approx(1 - procedure.eps)
    assert view.items["xy_samples"].getData()[0].size == 0  # samples: the Rate ±x/y/z
    # FiND-6 keeps no estimate; the final check's position and its 1-sigma are drawn
    checked = steps[steps[C.EST_X].notna()]
    assert (checked[C.STATUS].isin(["confirming", "in zone"])).all()
    np.testing.assert_allclose(view.state["estimate"][0],
                               checked.iloc[-1][[C.EST_X, C.EST_Y, C.EST_Z]].to_numpy(float))
    _check_zone(view, data, procedure)
    # Force map for the run's SNR with its (auto: optimal) operating point marked.
    params = procedure.run_parameters()
    delta, lam, snr = params.delta, params.learning_rate, params.snr
    assert tab.force_snr == pytest.approx(snr)
    assert tab.force_values.shape == (tab.DELTAS.size, tab.LEARNING_RATES.size)
    assert (tab.force_values > 0).any() and (tab.force_values <= 0).any()
    alpha = tab.force_image.image[..., 3]
    assert (alpha == 0).any() and (alpha == 255).any()  # the repulsive part is left blank
    ox, oy = view.items["operating_point"].getData()
    assert (ox[0], oy[0]) == (pytest.approx(lam), pytest.approx(delta))
    best = optimal_parameters(snr, eps=procedure.eps)
    bx, by = tab.optimum.getData()
    assert (bx[0], by[0]) == (pytest.approx(best.learning_rate), pytest.approx(best.delta))
    _screenshot(qtbot, window, "focus_paper.png")


def test_manual_operating_point_is_marked_off_the_optimum(qtbot, tmp_path):
    window = _open(qtbot, FocusWindow, tmp_path, enable_file_input=False)
    window.inputs.method.setValue("paper")  # the force map is FiND-6's
    window.inputs.delta.setValue(0.5)
    window.inputs.learning_rate.setValue(2.5)
    experiment = _click_queue_and_wait(qtbot, window)
    ox, oy = window.tab.views[0].items["operating_point"].getData()
    assert (ox[0], oy[0]) == (pytest.approx(2.5), pytest.approx(0.5))
    assert Path(experiment.data_filename).parent == tmp_path


def test_queue_never_reuses_a_file_and_works_without_file_input(qtbot, tmp_path):
    window = _open(qtbot, FocusWindow, tmp_path, enable_file_input=False)
    names = []
    for _ in range(2):
        with qtbot.waitSignal(window.manager.finished, timeout=RUN_TIMEOUT_MS) as blocker:
            window.queue()
        assert blocker.args[0].procedure.status == Procedure.FINISHED
        names.append(blocker.args[0].data_filename)
    assert names[0] != names[1]
    assert all(Path(n).parent == tmp_path and Path(n).name.startswith("focus_") for n in names)
    assert all(len(Results.load(n).data) >= 2 for n in names)


def test_queue_emitters_queues_one_focus_run_per_emitter(qtbot, tmp_path):
    window = _open(qtbot, FocusWindow, tmp_path)
    window.inputs.scenario.setValue("field")
    path, rows = _field_list(tmp_path, 3)
    queued = window.queue_emitters(path)
    assert [p.emitter_name for p in queued] == [r[0] for r in rows]
    assert all(type(p) is FocusProcedure and p.scenario == "field" and p.go_to_start
               for p in queued)
    assert window.manager.experiments.queue[-1].procedure is queued[-1]
    # Wait for the manager too: a procedure's status turns FINISHED in the worker thread before
    # the manager has handled the run's end; a window deleted in between gets late signals.
    qtbot.waitUntil(lambda: all(p.status == Procedure.FINISHED for p in queued)
                    and not window.manager.is_running(), timeout=RUN_TIMEOUT_MS)
    files = [e.data_filename for e in window.manager.experiments.queue]
    assert len(set(files)) == 3
    for (name, *coarse), filename in zip(rows, files, strict=True):
        assert f"_{name}_" in Path(filename).name
        loaded = Results.load(filename)
        assert isinstance(loaded.procedure, FocusProcedure)
        assert loaded.procedure.emitter_name == name
        first = loaded.data[[C.X, C.Y, C.Z]].to_numpy()[0]
        # iteration 0 is at the emitter's coarse position
        np.testing.assert_allclose(first, np.array(coarse, dtype=float), atol=1e-3)
    assert len(window.tab.views) == 3


def test_emitters_menu_action_reports_a_malformed_list_and_queues_nothing(qtbot, tmp_path,
                                                                         monkeypatch):
    window = _open(qtbot, FocusWindow, tmp_path)
    bad = tmp_path / "bad.csv"
    bad.write_text("name,x_um,y_um,z_um\nE1,1,2,3\nE2,1,two,3\n", encoding="utf-8")
    with pytest.raises(ValueError, match="line 3, field 'y"):
        window.queue_emitters(bad)
    # The menu action: file dialog -> queue_emitters -> a warning naming line and field.
    warnings = []
    monkeypatch.setattr(QtWidgets.QFileDialog, "getOpenFileName",
                        staticmethod(lambda *a, **k: (str(bad), "")))
    monkeypatch.setattr(QtWidgets.QMessageBox, "warning",
                        staticmethod(lambda parent, title, text: warnings.append(text)))
    window.add_emitters_action.trigger()
    assert len(warnings) == 1 and "line 3" in warnings[0] and "'y" in warnings[0]
    assert len(window.manager.experiments.queue) == 0


def test_abort_mid_run_leaves_aborted_run_and_valid_csv(qtbot, tmp_path):
    window = _open(qtbot, FocusWindow, tmp_path)
    window.inputs.max_iterations.setValue(5000)
    window.inputs.stop_when_focused.setValue(False)
    # real time: the run lasts minutes of wall time, however fast the simulated chain is, so the
    # abort always lands mid-run
    window.inputs.realtime.setValue(True)
    with qtbot.waitSignal(window.manager.running, timeout=RUN_TIMEOUT_MS) as blocker:
        qtbot.mouseClick(window.queue_button, LEFT)
    experiment = blocker.args[0]
    qtbot.waitUntil(lambda: len(experiment.results.data) >= 5, timeout=RUN_TIMEOUT_MS)
    with qtbot.waitSignal(window.manager.abort_returned, timeout=RUN_TIMEOUT_MS):
        qtbot.mouseClick(window.abort_button, LEFT)
    assert experiment.procedure.status == Procedure.ABORTED
    assert window.abort_button.text() == "Resume"
    reloaded = Results.load(experiment.data_filename).data
    steps = reloaded[reloaded[C.T_FOCUS_MEASUREMENTS].isna()]
    assert 5 <= len(steps) < 5000
    np.testing.assert_array_equal(steps[C.ITERATION], np.arange(len(steps)))
    assert np.isfinite(reloaded[[C.X, C.Y, C.Z]].to_numpy()).all()
    # the default method places one sample per iteration (after the start row)
    assert np.isfinite(steps[C.SAMPLE_RATE].to_numpy()[1:]).all()
    qtbot.wait(3 * int(window.tab.refresh_time * 1e3))  # the tab draws the last rows once more
    assert window.tab.views[0].items["sample_intensity"].getData()[0].size == len(steps) - 1


# -- Track -----------------------------------------------------------------------------------

def test_track_window_rolls_and_decimates(qtbot, tmp_path):
    window = _open(qtbot, TrackWindow, tmp_path)
    window.inputs.duration.setValue(8.0)  # the default tracker: a row per measurement
    window.tab.window_rows, window.tab.max_points = 120, 40
    experiment = _click_queue_and_wait(qtbot, window)
    assert experiment.procedure.status == Procedure.FINISHED
    data = experiment.results.data
    assert len(data) > 150
    view = window.tab.views[0]
    assert view.state["rows_total"] == len(data)
    assert view.state["rows_drawn"] <= 41
    t, intensity = view.items["intensity"].getData()
    assert t.size == view.state["rows_drawn"] > 20
    assert t[-1] == data[C.ELAPSED].iloc[-1]  # the newest row is always drawn
    assert t[0] >= data[C.ELAPSED].iloc[-120]  # nothing older than the window
    assert np.all(np.diff(t) >= 0)
    for role, column in (("x", C.X), ("y", C.Y), ("z", C.Z)):
        values = view.items[role].getData()[1]
        assert values.size == t.size and values[-1] == data[column].iloc[-1]
    assert np.mean(data[C.INTENSITY]) > 0.8  # it kept the emitter in focus
    window.tab.window_rows, window.tab.max_points = 6000, 1500
    window.tab.refresh(view)
    _screenshot(qtbot, window, "track.png")


def test_rolling_decimate_bounds():
    np.testing.assert_array_equal(rolling_decimate(10, 100, 50), np.arange(10))
    assert rolling_decimate(0, 100, 50).size == 0
    rows = rolling_decimate(1_000_000, 6000, 1500)
    assert rows.size <= 1501 and rows[-1] == 999_999 and rows[0] >= 1_000_000 - 6000
    stride = rows[1] - rows[0]
    assert np.all(rows[:-1] % stride == 0)  # aligned to absolute rows: no shimmer
    with pytest.raises(ValueError):
        rolling_decimate(10, 0, 50)


# -- Survey ----------------------------------------------------------------------------------

def test_survey_window_scatter_by_outcome_and_histogram(qtbot, tmp_path):
    window = _open(qtbot, SurveyWindow, tmp_path)
    path, rows = _field_list(tmp_path, 40)
    window.inputs.emitter_file.setValue(str(path))
    experiment = _click_queue_and_wait(qtbot, window)
    assert experiment.procedure.status == Procedure.FINISHED
    data = experiment.results.data
    assert list(data[C.NAME]) == [r[0] for r in rows]
    view = window.tab.views[0]
    finite = data[C.I_MAX].notna() & data[C.SNR].notna()
    points = view.items["scatter"].points()
    assert len(points) == finite.sum() >= 10
    x, y = view.items["scatter"].getData()
    np.testing.assert_allclose(x, data.loc[finite, C.I_MAX] / 1e3)
    np.testing.assert_allclose(y, data.loc[finite, C.SNR])
    expected = {OUTCOME_COLORS.get(o, OTHER_OUTCOME_COLOR) for o in data.loc[finite, C.OUTCOME]}
    assert {p.brush().color().name() for p in points} == expected
    focused = data[(data[C.OUTCOME] == "focused") & (data[C.T_FOCUS_MEASUREMENTS] >= 0)]
    edges, counts = view.items["histogram"].getData()
    assert counts.sum() == len(focused) > 0
    # t_focus in measurements (the axis) and the median in measurements and s (the title)
    assert window.tab.histogram_plot.getAxis("bottom").labelText == "t_focus (measurements)"
    assert edges[-1] >= focused[C.T_FOCUS_MEASUREMENTS].max()
    title = window.tab.histogram_plot.titleLabel.text
    median_s = f"{focused[C.T_FOCUS_S].median():.3g} s"
    assert "measurements (" in title and median_s in title, title
    _screenshot(qtbot, window, "survey.png")


def test_survey_window_scans_a_region_and_draws_map_candidates_drift(qtbot, tmp_path):
    """A region survey from the window: the coarse map (µm axes, colour bar levels from the
    counts), the candidates it found as circles, every emitter's final position, and the
    drift applied to each start against the survey clock."""
    from find_plugin.reports.reader import read_candidates, read_map

    window = _open(qtbot, SurveyWindow, tmp_path)
    window.inputs.region.setValue("45,45,50,50")
    window.inputs.scan_z.setValue(50.0)
    experiment = _click_queue_and_wait(qtbot, window)
    assert experiment.procedure.status == Procedure.FINISHED
    csv = Path(experiment.results.data_filename)
    cmap = read_map(csv.with_name(f"{csv.stem}_map.npz"))
    found = read_candidates(csv.with_name(f"{csv.stem}_candidates.csv"))
    data = experiment.results.data
    assert list(data[C.NAME]) == found.names and len(found.names) >= 2
    tab = window.tab
    tab.refresh(tab.views[0])
    image = tab.map_image.image
    assert image.shape == cmap.image_cps.shape
    rect = tab.map_image.mapRectToParent(tab.map_image.boundingRect())
    assert rect.left() < cmap.x_um[0] < cmap.x_um[-1] < rect.right()
    assert rect.top() < cmap.y_um[0] < cmap.y_um[-1] < rect.bottom()
    low, high = tab.colorbar.levels()
    assert np.nanmin(cmap.image_cps) <= low < high <= np.nanmax(cmap.image_cps)
    x, y = tab.candidates.getData()
    np.testing.assert_allclose(x, found.x_um)
    np.testing.assert_allclose(y, found.y_um)
    view = tab.views[0]
    fx, fy = view.items["final"].getData()
    np.testing.assert_allclose(fx, data[C.FINAL_X])
    np.testing.assert_allclose(fy, data[C.FINAL_Y])
    t, dz = view.items[C.DRIFT_Z].getData()
    np.testing.assert_allclose(t, data[C.TIME])
    np.testing.assert_allclose(dz, data[C.DRIFT_Z])
    _screenshot(qtbot, window, "survey_region.png")


# -- teardown --------------------------------------------------------------------------------

class _WithEstimator(Procedure):
    """Overrides get_estimates, so ManagedWindowBase starts an EstimatorThread."""

    steps = IntegerParameter("Steps", default=3)
    DATA_COLUMNS = C.FOCUS_COLUMNS

    def get_estimates(self):
        return [("Steps", str(self.steps))]

    def execute(self):
        for i in range(self.steps):
            self.emit("results", {C.ITERATION: i, C.INTENSITY: 1.0})


def test_close_stops_estimator_and_removes_log_handler(qtbot, tmp_path):
    window = _open(qtbot, FocusWindow, tmp_path, procedure_class=_WithEstimator)
    handler = window.log_widget.handler
    assert handler in logging.getLogger().handlers
    assert window.use_estimator and window.estimator.update_thread.isRunning()
    _click_queue_and_wait(qtbot, window)
    window.close()
    assert handler not in logging.getLogger().handlers
    assert not window.estimator.update_thread.isRunning()


def test_parameter_names_keep_declaration_order():
    names = parameter_names(FocusProcedure)
    assert names[:2] == ["stage_address", "counter_address"]
    assert names[-6:] == ["emitter_name", "go_to_start", "start_x", "start_y", "start_z",
                          "transit_step"]


def test_queue_refuses_invalid_parameters_with_one_message(qtbot, tmp_path, monkeypatch):
    window = _open(qtbot, FocusWindow, tmp_path, enable_file_input=False)
    warnings = []
    monkeypatch.setattr(QtWidgets.QMessageBox, "warning",
                        staticmethod(lambda parent, title, text: warnings.append(text)))
    procedure = window.make_procedure()
    procedure.stage_address = "no such thing"
    assert window.queue(procedure=procedure) is None
    procedure = window.make_procedure()
    procedure.start_x = float("nan")
    assert window.queue(procedure=procedure) is None
    assert len(warnings) == 2
    assert "Stage address (stage_address)" in warnings[0]
    assert "Start x (start_x) = nan" in warnings[1] and "[-100000, 100000] um" in warnings[1]
    assert len(window.manager.experiments.queue) == 0


def test_queue_refuses_the_same_address_for_stage_and_counter(qtbot, tmp_path, monkeypatch):
    """The window runs the one address check (hardware.check_addresses) the command line runs:
    one device given as both stage and counter is refused before a file is made."""
    window = _open(qtbot, FocusWindow, tmp_path, enable_file_input=False)
    warnings = []
    monkeypatch.setattr(QtWidgets.QMessageBox, "warning",
                        staticmethod(lambda parent, title, text: warnings.append(text)))
    procedure = window.make_procedure()
    procedure.stage_address = procedure.counter_address = "socket://127.0.0.1:50000"
    assert window.queue(procedure=procedure) is None
    assert len(warnings) == 1 and "the same address 'socket://127.0.0.1:50000'" in warnings[0]
    assert "Counter address (counter_address)" in warnings[0]
    assert len(window.manager.experiments.queue) == 0 and not list(tmp_path.iterdir())


def test_focus_run_goes_to_its_start_and_records_the_snr_used(qtbot, tmp_path):
    window = _open(qtbot, FocusWindow, tmp_path, enable_file_input=False)
    start = make_scenario("default", 0).start_um + np.array([3.0, -2.0, 1.0])
    procedure = window.make_procedure()
    procedure.set_parameters({"go_to_start": True, "start_x": start[0], "start_y": start[1],
                              "start_z": start[2], "transit_step": 1.0, "emitter_name": "NV0",
                              "snr": 0.0})
    with qtbot.waitSignal(window.manager.finished, timeout=RUN_TIMEOUT_MS) as blocker:
        window.queue(procedure=procedure)
    experiment = blocker.args[0]
    assert experiment.procedure.status == Procedure.FINISHED
    assert "_NV0_" in Path(experiment.data_filename).name
    loaded = Results.load(experiment.data_filename)
    np.testing.assert_allclose(loaded.data[[C.X, C.Y, C.Z]].to_numpy()[0], start, atol=1e-6)
    snr = experiment.procedure.run_parameters().snr  # snr 0: the shot-noise estimate
    assert float(loaded.procedure.snr_used) == pytest.approx(snr, rel=1e-5) and snr > 0
    emulator = experiment.procedure.closed_hardware.microscope.stage_emulator
    moves = np.array([[m["1"], m["2"], m["3"]] for _, m in emulator.moves_log if len(m) == 3])
    arrived = int(np.flatnonzero(np.linalg.norm(moves - start, axis=1) < 1e-6)[0])
    steps = np.diff(moves[:arrived + 1], axis=0)
    assert len(steps) >= 3  # 3.7 µm away (the log starts with the first step)
    assert np.linalg.norm(steps, axis=1).max() <= 1.0 + 1e-6  # transit in 1 µm steps
