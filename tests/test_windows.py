"""The FiND windows under pytest-qt (offscreen, real Qt, real PyMeasure Manager and Worker).

Each window is opened, a run is queued by clicking Queue, waited for, and its plot items are
checked against the CSV it wrote; a screenshot goes to docs/screenshots/. The cleanup fixture in
conftest.py (and the windows' own closeEvent) make the process exit with code 0 under PySide6.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np
import pytest
from pymeasure.display.log import LogHandler
from pymeasure.display.Qt import QtCore
from pymeasure.experiment import (
    FloatParameter,
    IntegerParameter,
    Parameter,
    Procedure,
    Results,
)

from find_plugin.core import TargetZone, optimal_parameters
from find_plugin.procedures import columns as C
from find_plugin.procedures.plots import rolling_decimate
from find_plugin.procedures.windows import (
    FocusWindow,
    SurveyWindow,
    TrackWindow,
    parameter_names,
)

SCREENSHOTS = Path(__file__).resolve().parents[1] / "docs" / "screenshots"
LEFT = QtCore.Qt.MouseButton.LeftButton
RUN_TIMEOUT_MS = 30_000
SIGMA_UM = np.array([0.12, 0.10, 0.37])


# -- private stand-in procedures (same columns as the real ones) --------------------------------

class _TinyFocus(Procedure):
    """Walks geometrically onto the origin; one FOCUS_COLUMNS row per iteration."""

    snr = FloatParameter("SNR", default=20.0)
    eps = FloatParameter("eps", default=0.1)
    delta = FloatParameter("delta", default=1.0)
    learning_rate = FloatParameter("Learning rate", default=1.2)
    start_x_um = FloatParameter("Start x", units="um", default=0.12)
    start_y_um = FloatParameter("Start y", units="um", default=-0.10)
    start_z_um = FloatParameter("Start z", units="um", default=0.30)
    max_iterations = IntegerParameter("Max iterations", default=12)
    dwell_s = FloatParameter("Dwell", units="s", default=0.005)

    DATA_COLUMNS = C.FOCUS_COLUMNS

    def get_estimates(self):  # makes ManagedWindowBase start an EstimatorThread
        return [("Duration", f"{self.max_iterations * self.dwell_s:.2f} s")]

    def execute(self):
        position = np.array([self.start_x_um, self.start_y_um, self.start_z_um])
        for i in range(self.max_iterations):
            u = position / SIGMA_UM
            intensity = float(np.exp(-0.5 * u @ u))
            self.emit("results", {
                C.ITERATION: i, C.ELAPSED: i * self.dwell_s, C.X: float(position[0]),
                C.Y: float(position[1]), C.Z: float(position[2]), C.RATE: intensity * 2e5,
                C.INTENSITY: intensity, C.STEP: 0.01, C.IN_ZONE: intensity > 0.9,
                C.STATUS: "running"})
            self.emit("progress", 100.0 * (i + 1) / self.max_iterations)
            position = 0.6 * position
            time.sleep(self.dwell_s)
            if self.should_stop():
                break


class _TinyTrack(Procedure):
    """A drifting emitter tracked for ``rows`` iterations, emitted in batches."""

    rows = IntegerParameter("Rows", default=4000)
    batch = IntegerParameter("Batch", default=500)
    dwell_s = FloatParameter("Dwell", units="s", default=0.01)

    DATA_COLUMNS = C.TRACK_COLUMNS

    def execute(self):
        rng = np.random.default_rng(1)
        for start in range(0, self.rows, self.batch):
            i = np.arange(start, min(start + self.batch, self.rows))
            t = i * 0.1
            self.emit("batch results", {
                C.ITERATION: i.tolist(), C.ELAPSED: t.tolist(),
                C.X: (0.005 * t + rng.normal(0, 0.005, i.size)).tolist(),
                C.Y: (0.002 * t).tolist(), C.Z: (0.1 * np.sin(t / 30)).tolist(),
                C.RATE: (2e5 * (0.95 + rng.normal(0, 0.02, i.size))).tolist(),
                C.INTENSITY: (0.95 + rng.normal(0, 0.02, i.size)).tolist(),
                C.VX: [0.005] * i.size, C.VY: [0.002] * i.size, C.VZ: [0.0] * i.size,
                C.REFOCUS: [0] * i.size, C.STATUS: ["tracking"] * i.size})
            self.emit("progress", 100.0 * i[-1] / self.rows)
            time.sleep(self.dwell_s)
            if self.should_stop():
                break


class _TinySurvey(Procedure):
    """Summary rows for ``emitters`` emitters drawn like the paper's Fig. 4."""

    emitters = IntegerParameter("Emitters", default=60)
    seed = IntegerParameter("Seed", default=3)
    emitter_file = Parameter("Emitter list", default="")

    DATA_COLUMNS = C.SURVEY_COLUMNS

    def execute(self):
        rng = np.random.default_rng(self.seed)
        for k in range(self.emitters):
            i_max = float(rng.uniform(25e3, 250e3))
            snr = float(rng.uniform(5, 50))
            focused = i_max > 40e3
            self.emit("results", {
                C.NAME: f"nd{k:03d}", C.START_X: 0.0, C.START_Y: 0.0, C.START_Z: 0.0,
                C.FINAL_X: 0.01, C.FINAL_Y: 0.0, C.FINAL_Z: 0.0,
                C.T_FOCUS: int(rng.integers(2, 30)) if focused else -1,
                C.OUTCOME: "focused" if focused else "not focused", C.I_MAX: i_max, C.SNR: snr,
                C.REASON: "" if focused else "max iterations"})
            self.emit("progress", 100.0 * (k + 1) / self.emitters)
            if self.should_stop():
                break


# -- helpers ---------------------------------------------------------------------------------

def _open(qtbot, window_class, procedure_class, tmp_path, **kwargs):
    window = window_class(procedure_class, directory=tmp_path, **kwargs)
    qtbot.addWidget(window)
    window.show()
    qtbot.waitExposed(window)
    return window


def _click_queue_and_wait(qtbot, window):
    with qtbot.waitSignal(window.manager.finished, timeout=RUN_TIMEOUT_MS) as blocker:
        qtbot.mouseClick(window.queue_button, LEFT)
    return blocker.args[0]


def _screenshot(qtbot, window, name):
    qtbot.wait(300)  # let the tab timers and the layout settle
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    path = SCREENSHOTS / name
    assert window.grab().save(str(path))
    assert path.stat().st_size > 10_000


# -- tests -----------------------------------------------------------------------------------

def test_focus_window_runs_and_draws_zone_and_force_map(qtbot, tmp_path):
    window = _open(qtbot, FocusWindow, _TinyFocus, tmp_path)
    assert window.use_estimator  # the teardown must stop its thread
    experiment = _click_queue_and_wait(qtbot, window)
    assert experiment.procedure.status == Procedure.FINISHED
    assert Path(experiment.data_filename).parent == tmp_path
    data = experiment.results.data
    assert len(data) == 12

    tab = window.tab
    view = tab.views[0]
    x, y = view.items["intensity"].getData()
    np.testing.assert_allclose(x, data[C.ITERATION])
    np.testing.assert_allclose(y, data[C.INTENSITY])
    assert view.items["eps_line"].value() == pytest.approx(0.9)
    # Zone: ellipse of radius r_eps * sigma around the last position.
    zx, zy = view.items["xy_zone"].getData()
    last = data[[C.X, C.Y, C.Z]].to_numpy()[-1]
    r_eps = TargetZone(0.1).radius
    assert zx.max() - zx.min() == pytest.approx(2 * r_eps * SIGMA_UM[0], rel=1e-3)
    assert zy.max() - zy.min() == pytest.approx(2 * r_eps * SIGMA_UM[1], rel=1e-3)
    assert (zx.max() + zx.min()) / 2 == pytest.approx(last[0], abs=1e-9)
    _, zz = view.items["xz_zone"].getData()
    assert zz.max() - zz.min() == pytest.approx(2 * r_eps * SIGMA_UM[2], rel=1e-3)
    px, pz = view.items["xz_path"].getData()
    np.testing.assert_allclose(pz, data[C.Z])
    # Force map for SNR 20 with the operating point (lambda 1.2, delta 1) and the optimum.
    assert tab.force_snr == 20.0
    assert tab.force_image.image is not None
    assert tab.force_values.shape == (tab.DELTAS.size, tab.LEARNING_RATES.size)
    assert (tab.force_values > 0).any() and (tab.force_values <= 0).any()
    alpha = tab.force_image.image[..., 3]
    assert (alpha == 0).any() and (alpha == 255).any()  # repulsive part left transparent
    ox, oy = view.items["operating_point"].getData()
    assert (ox[0], oy[0]) == (pytest.approx(1.2), pytest.approx(1.0))
    best = optimal_parameters(20.0, eps=0.1)
    bx, by = tab.optimum.getData()
    assert (bx[0], by[0]) == (pytest.approx(best.learning_rate), pytest.approx(best.delta))
    _screenshot(qtbot, window, "focus.png")


def test_queue_never_reuses_a_file_and_works_without_file_input(qtbot, tmp_path):
    window = _open(qtbot, FocusWindow, _TinyFocus, tmp_path, enable_file_input=False)
    names = []
    for _ in range(2):
        with qtbot.waitSignal(window.manager.finished, timeout=RUN_TIMEOUT_MS) as blocker:
            window.queue()
        names.append(blocker.args[0].data_filename)
        assert blocker.args[0].procedure.status == Procedure.FINISHED
    assert names[0] != names[1]
    assert all(Path(n).parent == tmp_path and Path(n).name.startswith("focus_") for n in names)
    assert all(len(Results.load(n, procedure_class=_TinyFocus).data) == 12 for n in names)


def test_track_window_rolls_and_decimates(qtbot, tmp_path):
    window = _open(qtbot, TrackWindow, _TinyTrack, tmp_path)
    window.tab.window_rows, window.tab.max_points = 1000, 250
    experiment = _click_queue_and_wait(qtbot, window)
    assert experiment.procedure.status == Procedure.FINISHED
    data = experiment.results.data
    assert len(data) == 4000
    view = window.tab.views[0]
    assert view.state["rows_total"] == 4000
    assert view.state["rows_drawn"] <= 250
    t, intensity = view.items["intensity"].getData()
    assert t.size == view.state["rows_drawn"] > 100
    assert t[-1] <= data[C.ELAPSED].iloc[-1] and t[0] >= data[C.ELAPSED].iloc[-1000]
    assert np.all(np.diff(t) > 0)
    for role in ("x", "y", "z"):
        assert view.items[role].getData()[1].size == t.size
    _screenshot(qtbot, window, "track.png")


def test_rolling_decimate_bounds():
    assert rolling_decimate(10, 100, 50) == slice(0, 10, 1)
    rows = rolling_decimate(1_000_000, 6000, 1500)
    picked = range(1_000_000)[rows]
    assert len(picked) <= 1500 and picked[-1] >= 1_000_000 - rows.step
    assert picked[0] >= 1_000_000 - 6000 and picked[0] % rows.step == 0
    with pytest.raises(ValueError):
        rolling_decimate(10, 0, 50)


def test_survey_window_scatter_by_outcome_and_histogram(qtbot, tmp_path):
    window = _open(qtbot, SurveyWindow, _TinySurvey, tmp_path)
    experiment = _click_queue_and_wait(qtbot, window)
    assert experiment.procedure.status == Procedure.FINISHED
    data = experiment.results.data
    view = window.tab.views[0]
    points = view.items["scatter"].points()
    assert len(points) == len(data) == 60
    x, y = view.items["scatter"].getData()
    np.testing.assert_allclose(x, data[C.I_MAX] / 1e3)
    np.testing.assert_allclose(y, data[C.SNR])
    colours = {p.brush().color().name() for p in points}
    assert colours == {"#2ca02c", "#d62728"}  # focused, not focused
    focused = data[data[C.OUTCOME] == "focused"]
    edges, counts = view.items["histogram"].getData()
    assert counts.sum() == len(focused) > 0
    _screenshot(qtbot, window, "survey.png")


def test_abort_mid_run_leaves_aborted_run_and_valid_csv(qtbot, tmp_path):
    window = _open(qtbot, FocusWindow, _TinyFocus, tmp_path)
    window.inputs.max_iterations.setValue(2000)
    window.inputs.dwell_s.setValue(0.01)
    with qtbot.waitSignal(window.manager.running, timeout=RUN_TIMEOUT_MS) as blocker:
        qtbot.mouseClick(window.queue_button, LEFT)
    experiment = blocker.args[0]
    qtbot.waitUntil(lambda: len(experiment.results.data) >= 5, timeout=RUN_TIMEOUT_MS)
    with qtbot.waitSignal(window.manager.abort_returned, timeout=RUN_TIMEOUT_MS):
        qtbot.mouseClick(window.abort_button, LEFT)
    assert experiment.procedure.status == Procedure.ABORTED
    assert window.abort_button.text() == "Resume"
    reloaded = Results.load(experiment.data_filename, procedure_class=_TinyFocus).data
    assert 5 <= len(reloaded) < 2000
    np.testing.assert_array_equal(reloaded[C.ITERATION], np.arange(len(reloaded)))
    assert np.isfinite(reloaded[[C.X, C.Y, C.Z, C.INTENSITY]].to_numpy()).all()
    qtbot.wait(2 * int(window.tab.refresh_time * 1e3))  # the tab draws the last rows once more
    assert window.tab.views[0].items["intensity"].getData()[0].size == len(reloaded)


def test_close_releases_estimator_and_log_handler(qtbot, tmp_path):
    window = _open(qtbot, FocusWindow, _TinyFocus, tmp_path)
    handler = window.log_widget.handler
    assert handler in logging.getLogger().handlers
    assert window.estimator.update_thread.isRunning()
    window.close()
    assert handler not in logging.getLogger().handlers
    assert not window.estimator.update_thread.isRunning()
    assert not any(isinstance(h, LogHandler) and h is handler for h in logging.getLogger().handlers)


def test_parameter_names_keep_declaration_order():
    assert parameter_names(_TinyFocus)[:3] == ["snr", "eps", "delta"]
