"""pyqtgraph tabs for the FiND windows (PyMeasure ``TabWidget`` subclasses, see
:mod:`.results_tab` for how PyMeasure drives them). Tabs:

- :class:`FocusTab`: intensity against measurements (dwells, the one unit of every method) with
  the 1 - eps line: the intensity at the position or estimate (FiND-6's centre measurements, the
  final check's at a model's estimate) as a line, every sample as a separate mark (a model's
  placed samples: open circles; the ±delta stencil's, FiND-6's and the final check's probes:
  open triangles) and the final, verified intensity as a diamond (its value in the title); XY
  and XZ trajectory with the target zone (ellipse of normalised radius r_eps = sqrt(2 eps),
  i.e. r_eps * sigma in µm, around the current estimate of the focus: the latest position), the
  start (triangle) and end (square) marked; for a model-based method also the samples and the
  estimate with its 1-sigma ellipse; the force map -F_res(lambda, delta) at r_eps for the run's
  SNR, transparent where the force is repulsive, with the run's operating point and the
  theoretical optimum marked (the paper's Fig. 3c). One legend for the four plots, in a row of
  its own below them (it covers no data).
- :class:`TrackTab`: intensity and x, y, z vs time, rolling and decimated (see its docstring).
- :class:`~.survey_tab.SurveyTab` (in :mod:`.survey_tab`): the survey's outcomes, drift and
  coarse map.
"""

from __future__ import annotations

import numpy as np
import pyqtgraph as pg
from pymeasure.display.Qt import QtCore

from ..core.calibration import Calibration
from ..core.theory import force_map, optimal_parameters
from ..core.zone import TargetZone
from ..loops import columns as col
from ..loops.outcome import describe_t_focus
from .results_tab import (
    _FOREGROUND,
    ResultsTab,
    RunView,
    _column,
    _finite,
    ellipse_xy,
    find_parameters,
    procedure_eps,
    procedure_rate_scale,
    procedure_sigma_um,
    rolling_decimate,
)


class FocusTab(ResultsTab):
    """Focus run: intensity, XY / XZ trajectory with the target zone, and the force map.

    The target zone is drawn around the latest position (FiND's estimate of the focus) with the
    run's sigma (µm) and eps; the force map is computed for the SNR and eps of the most recently
    loaded run, with each run's operating point (lambda, delta) marked by a star in its colour and
    the theory's optimum by a cross.
    """

    #: Marks of a run's first and last position in the trajectory plots.
    START_SYMBOL, END_SYMBOL, MARK_SIZE = "t1", "s", 12
    #: Marks of a model-based method's samples and its estimate, of the ±delta stencil's samples
    #: (FiND-6's six points, the final check's probes) and of the final, verified intensity.
    SAMPLE_SIZE, ESTIMATE_SYMBOL, PROBE_SYMBOL, FINAL_SYMBOL = 6, "x", "t", "d"
    #: The intensity plot's vertical range always holds 0 and this (room above 1 - eps).
    INTENSITY_TOP = 1.12

    #: Grid of the force map, normalised units.
    LEARNING_RATES = np.linspace(0.02, 3.0, 150)
    DELTAS = np.linspace(0.05, 3.0, 150)

    def __init__(self, name: str = "FiND focus", refresh_time: float = 0.3, parent=None):
        super().__init__(name, refresh_time=refresh_time, parent=parent)

    def _build_plots(self) -> None:
        self.intensity_plot = self._plot(0, 0, "Intensity", "Measurements (dwells)",
                                         "Normalised intensity")
        self.force_plot = self._plot(0, 1, "Force map -F_res(r_eps)", "learning rate lambda",
                                     "step size delta")
        self.xy_plot = self._plot(1, 0, "Trajectory XY", "x (µm)", "y (µm)")
        self.xz_plot = self._plot(1, 1, "Trajectory XZ", "x (µm)", "z (µm)")
        for plot in (self.xy_plot, self.xz_plot):
            plot.setAspectLocked(True)
        # one legend for every plot, one entry per kind of mark (not per run), in its own row
        # below the plots: it never covers data
        self.xy_legend = self._shared_legend()
        self.force_image = pg.ImageItem()
        self.force_plot.addItem(self.force_image)
        self.force_zero = pg.IsocurveItem(level=0.0, pen=pg.mkPen("#444444", width=1,
                                                                   style=QtCore.Qt.DashLine))
        self.force_zero.setParentItem(self.force_image)
        self.force_bar = pg.ColorBarItem(values=(0.0, 1.0), colorMap=pg.colormap.get("viridis"),
                                         interactive=False,
                                         label="-F_res (attraction; blank: repulsive)")
        self.graphics.addItem(self.force_bar, row=0, col=2)
        self.optimum = pg.ScatterPlotItem(symbol="+", size=14, pen=pg.mkPen("#000000", width=2),
                                          brush=pg.mkBrush("#000000"))
        self.optimum.setZValue(10)
        self.force_plot.addItem(self.optimum)
        self.force_plot.setXRange(self.LEARNING_RATES[0], self.LEARNING_RATES[-1], padding=0)
        self.force_plot.setYRange(self.DELTAS[0], self.DELTAS[-1], padding=0)
        self.force_snr: float | None = None

    def _shared_legend(self) -> pg.LegendItem:
        """The legend of all four plots, in a row of its own under them."""
        legend = pg.LegendItem(colCount=3, labelTextColor=_FOREGROUND, horSpacing=20,
                               brush=pg.mkBrush(255, 255, 255, 0), pen=None)
        self.graphics.addItem(legend, row=2, col=0, colspan=3)
        grey, black = pg.mkPen("#555555"), pg.mkPen("#000000")
        dashed = pg.mkPen("#555555", width=1.5, style=QtCore.Qt.DashLine)
        scatter = {"pen": grey, "brush": None, "size": self.SAMPLE_SIZE + 2}
        for item, label in (
                (pg.PlotDataItem(pen=grey, symbol="o", symbolSize=5, symbolBrush="#555555"),
                 "intensity at the position / estimate"),
                (pg.ScatterPlotItem(symbol="o", **scatter), "samples (model-based methods)"),
                (pg.ScatterPlotItem(symbol=self.PROBE_SYMBOL, **scatter),
                 "±delta samples (FiND-6, final check)"),
                (pg.ScatterPlotItem(symbol=self.FINAL_SYMBOL, size=12, pen=black,
                                    brush=pg.mkBrush("#555555")), "final intensity (verified)"),
                (pg.PlotDataItem(pen=pg.mkPen("#555555", width=1, style=QtCore.Qt.DashLine)),
                 "1 - eps: in the zone above"),
                (pg.PlotDataItem(pen=dashed), "target zone (r_eps around the focus)"),
                (pg.ScatterPlotItem(symbol=self.START_SYMBOL, size=self.MARK_SIZE,
                                    brush=pg.mkBrush("#555555"), pen=black), "start"),
                (pg.ScatterPlotItem(symbol=self.END_SYMBOL, size=self.MARK_SIZE,
                                    brush=pg.mkBrush("#555555"), pen=black), "end"),
                (pg.PlotDataItem(pen=pg.mkPen("#555555", width=1)),
                 "estimate ± 1 sd (model-based methods)"),
                (pg.ScatterPlotItem(symbol="+", size=12, pen=pg.mkPen("#000000", width=2)),
                 "force map: theory optimum"),
                (pg.ScatterPlotItem(symbol="star", size=14, pen=black,
                                    brush=pg.mkBrush("#555555")),
                 "force map: the run's operating point")):
            legend.addItem(item, label)
        return legend

    def _build_view(self, view: RunView) -> None:
        procedure = view.results.procedure
        eps = procedure_eps(procedure)
        lam, delta, snr, _ = find_parameters(procedure)
        view.state.update(eps=eps, snr=snr, sigma_um=procedure_sigma_um(procedure),
                          radius=TargetZone(eps).radius, learning_rate=lam, delta=delta,
                          rate_scale=procedure_rate_scale(procedure))
        view.add("intensity", self.intensity_plot,
                 pg.PlotDataItem(symbol="o", symbolSize=5))
        view.add("sample_intensity", self.intensity_plot,
                 pg.ScatterPlotItem(symbol="o", size=self.SAMPLE_SIZE, brush=None))
        view.add("probe_intensity", self.intensity_plot,
                 pg.ScatterPlotItem(symbol=self.PROBE_SYMBOL, size=self.SAMPLE_SIZE, brush=None))
        final = pg.ScatterPlotItem(symbol=self.FINAL_SYMBOL, size=14)
        final.setZValue(8)
        view.add("final", self.intensity_plot, final)
        # invisible: keeps 0 and room above 1 - eps in the automatic range
        view.add("range", self.intensity_plot,
                 pg.ScatterPlotItem([0.0, 0.0], [0.0, self.INTENSITY_TOP], size=0, pen=None,
                                    brush=None))
        for plane, plot in (("xy", self.xy_plot), ("xz", self.xz_plot)):
            view.add(f"{plane}_samples", plot,
                     pg.ScatterPlotItem(symbol="o", size=self.SAMPLE_SIZE, brush=None))
            view.add(f"{plane}_estimate_sd", plot, pg.PlotDataItem())
            estimate = pg.ScatterPlotItem(symbol=self.ESTIMATE_SYMBOL, size=self.MARK_SIZE)
            estimate.setZValue(6)
            view.add(f"{plane}_estimate", plot, estimate)
        view.add("eps_line", self.intensity_plot,  # its meaning is in the legend
                 pg.InfiniteLine(pos=1.0 - eps, angle=0, movable=False))
        view.add("xy_path", self.xy_plot, pg.PlotDataItem(symbol="o", symbolSize=4))
        view.add("xz_path", self.xz_plot, pg.PlotDataItem(symbol="o", symbolSize=4))
        view.add("xy_zone", self.xy_plot, pg.PlotDataItem())
        view.add("xz_zone", self.xz_plot, pg.PlotDataItem())
        for plane, plot in (("xy", self.xy_plot), ("xz", self.xz_plot)):
            for mark, symbol in (("start", self.START_SYMBOL), ("end", self.END_SYMBOL)):
                item = pg.ScatterPlotItem(symbol=symbol, size=self.MARK_SIZE)
                item.setZValue(5)
                view.add(f"{plane}_{mark}", plot, item)
        # a model-based method has no learning rate: no operating point on the force map
        point = ([lam], [delta]) if lam is not None else ([], [])
        view.add("operating_point", self.force_plot,
                 pg.ScatterPlotItem(*point, symbol="star", size=20))

    def restyle(self, view: RunView) -> None:
        pen = self._pen(view)
        for role in ("intensity", "xy_path", "xz_path"):
            item = view.items[role]
            item.setPen(pen)
            item.setSymbolPen(pen)
            item.setSymbolBrush(view.color)
        for role in ("xy_zone", "xz_zone"):
            view.items[role].setPen(self._pen(view, 1.5, QtCore.Qt.DashLine))
        for role in ("sample_intensity", "probe_intensity", "xy_samples", "xz_samples"):
            view.items[role].setPen(pen)
        view.items["final"].setPen(pg.mkPen("#000000", width=1))
        view.items["final"].setBrush(view.color)
        for plane in ("xy", "xz"):
            view.items[f"{plane}_estimate_sd"].setPen(self._pen(view, 1.0))
            view.items[f"{plane}_estimate"].setPen(pg.mkPen(view.color, width=2))
            view.items[f"{plane}_estimate"].setBrush(view.color)
        view.items["eps_line"].setPen(pg.mkPen("#555555", width=1, style=QtCore.Qt.DashLine))
        for plane in ("xy", "xz"):
            for mark in ("start", "end"):
                item = view.items[f"{plane}_{mark}"]
                item.setPen(pg.mkPen("#000000", width=1))
                item.setBrush(view.color)
        view.items["operating_point"].setPen(pg.mkPen("#000000", width=1))
        view.items["operating_point"].setBrush(view.color)

    def _on_load(self, view: RunView) -> None:
        self.set_force_map(view.state["snr"], view.state["eps"],
                           gradient_method=view.state["learning_rate"] is not None)

    def set_force_map(self, snr: float, eps: float, gradient_method: bool = True) -> None:
        """Draw -F_res(lambda, delta) at r_eps for ``snr``; transparent where repulsive
        (``gradient_method`` False: the run's method has no lambda, the title says so)."""
        attraction = force_map(self.LEARNING_RATES, self.DELTAS, snr, eps=eps)  # (delta, lam)
        self.force_values = attraction
        peak = float(np.max(attraction))
        scaled = np.clip(attraction / peak, 0.0, 1.0) if peak > 0 else np.zeros_like(attraction)
        rgba = pg.colormap.get("viridis").map(scaled.ravel(), mode="byte")
        rgba = rgba.reshape(*attraction.shape, 4)
        rgba[attraction <= 0, 3] = 0
        # ImageItem indexes [x, y]: x = lambda (columns of the map), y = delta (rows).
        self.force_image.setImage(np.transpose(rgba, (1, 0, 2)), autoLevels=False)
        lam0, lam1 = self.LEARNING_RATES[0], self.LEARNING_RATES[-1]
        d0, d1 = self.DELTAS[0], self.DELTAS[-1]
        self.force_image.setRect(QtCore.QRectF(lam0, d0, lam1 - lam0, d1 - d0))
        self.force_zero.setData(attraction.T)  # a child of the image: pixel coordinates
        self.force_bar.setLevels((0.0, max(peak, 1e-12)))
        best = optimal_parameters(snr, eps=eps)
        self.optimum.setData([best.learning_rate], [best.delta])
        self.force_snr = float(snr)
        # short titles: a wider one widens its column and pushes the colour bar off the tab
        title = (f"Force map -F_res(r_eps), SNR {snr:.3g}" if gradient_method
                 else f"FiND-6's force map -F_res(r_eps), SNR {snr:.3g}")
        self.force_plot.titleLabel.setText(title, color=_FOREGROUND)

    def _draw(self, view: RunView, data) -> None:
        # A FocusProcedure ends with a summary row (t_focus filled, X/Y/Z = where the stage was
        # left): it is the zone centre and the trajectory's last point, not an intensity sample.
        # (A file written before t_focus was counted in measurements has the iterations one.)
        summary = (np.isfinite(_column(data, col.T_FOCUS_MEASUREMENTS))
                   | np.isfinite(_column(data, col.LEGACY_T_FOCUS_ITERATIONS)))
        # Intensity against measurements (dwells), the one unit of every method: the centre
        # measurements (FiND-6's every iteration; the final check's at a model's estimate),
        # the samples as separate marks, the final verified intensity as a diamond.
        measured = _column(data, col.MEASUREMENTS)
        if not np.isfinite(measured).any():  # a file written before measurements were counted
            measured = _column(data, col.ITERATION)
        intensity = np.where(summary, np.nan, _column(data, col.INTENSITY))
        x, y, z = (_column(data, c) for c in (col.X, col.Y, col.Z))
        view.items["intensity"].setData(*_finite(measured, intensity))
        self._draw_model(view, data, measured)
        self._draw_probes(view, data, measured, summary)
        final = np.flatnonzero(summary)[-1:]
        view.items["final"].setData(*_finite(measured[final],
                                             _column(data, col.INTENSITY)[final]))
        if summary.any() and col.STATUS in data:
            k = int(final[0])
            view.state["outcome"] = str(data[col.STATUS].iloc[k])
            m = _column(data, col.T_FOCUS_MEASUREMENTS)[k]
            view.state["t_focus"] = describe_t_focus(m, _column(data, col.T_FOCUS_S)[k])
            view.state["t_focus_measurements"] = int(m) if np.isfinite(m) else -1
            level = _column(data, col.INTENSITY)[k]
            view.state["final_intensity"] = float(level)
            at = f" at {level:.3g}" if np.isfinite(level) else ""
            self.intensity_plot.titleLabel.setText(
                f"Intensity: {view.state['outcome']}{at}, t_focus {view.state['t_focus']}",
                color=_FOREGROUND)
        view.items["xy_path"].setData(*_finite(x, y))
        view.items["xz_path"].setData(*_finite(x, z))
        xs, ys, zs = _finite(x, y, z)
        ends = [0, -1] if len(xs) else []
        for plane, other in (("xy", ys), ("xz", zs)):
            view.items[f"{plane}_start"].setData(xs[ends[:1]], other[ends[:1]])
            view.items[f"{plane}_end"].setData(xs[ends[1:]], other[ends[1:]])
        if len(xs) == 0:
            view.items["xy_zone"].setData([], [])
            view.items["xz_zone"].setData([], [])
            view.state["zone_center_um"] = None
            return
        center = np.array([xs[-1], ys[-1], zs[-1]])
        radii = Calibration(sigma_um=view.state["sigma_um"]).to_um(
            np.full(3, view.state["radius"]))
        view.state["zone_center_um"] = center
        view.items["xy_zone"].setData(*ellipse_xy(center[[0, 1]], radii[[0, 1]]))
        view.items["xz_zone"].setData(*ellipse_xy(center[[0, 2]], radii[[0, 2]]))

    def _draw_probes(self, view: RunView, data, measured: np.ndarray,
                     summary: np.ndarray) -> None:
        """Draw the ±delta stencil's samples (FiND-6's six points of each iteration, the final
        check's probes: the Rate ±x/y/z columns) at the measurements of their row."""
        peak, background = view.state["rate_scale"]
        rates = np.column_stack([_column(data, c) for c in col.SAMPLE_RATES])
        rates[summary] = np.nan
        at = np.repeat(measured[:, None], rates.shape[1], axis=1)
        view.items["probe_intensity"].setData(
            *_finite(at.ravel(), ((rates - background) / peak).ravel()))

    def _draw_model(self, view: RunView, data, measured: np.ndarray) -> None:
        """Draw a model-based method's samples (positions; intensities at the measurement each
        was) and its latest estimate with the 1-sigma ellipse; nothing for the six-point
        methods (NaN columns)."""
        peak, background = view.state["rate_scale"]
        sample_rate = _column(data, col.SAMPLE_RATE)
        view.items["sample_intensity"].setData(
            *_finite(measured, (sample_rate - background) / peak))
        sx, sy, sz = (_column(data, c) for c in col.SAMPLE_COLUMNS[:3])
        view.items["xy_samples"].setData(*_finite(sx, sy))
        view.items["xz_samples"].setData(*_finite(sx, sz))
        estimate = np.column_stack([_column(data, c) for c in col.ESTIMATE_COLUMNS[:6]])
        rows = np.flatnonzero(np.all(np.isfinite(estimate), axis=1))
        if rows.size == 0:
            view.state["estimate"] = None
            for plane in ("xy", "xz"):
                view.items[f"{plane}_estimate"].setData([], [])
                view.items[f"{plane}_estimate_sd"].setData([], [])
            return
        k = int(rows[-1])
        centre, sd = estimate[k, :3], estimate[k, 3:]
        view.state["estimate"] = (centre, sd, float(_column(data, col.P_ZONE)[k]))
        for plane, other in (("xy", 1), ("xz", 2)):
            view.items[f"{plane}_estimate"].setData([centre[0]], [centre[other]])
            view.items[f"{plane}_estimate_sd"].setData(
                *ellipse_xy(centre[[0, other]], sd[[0, other]]))


# -- Track ------------------------------------------------------------------------------------

class TrackTab(ResultsTab):
    """Tracking run: intensity and x, y, z vs time, rolling and decimated.

    PyMeasure re-reads the CSV on each refresh (``Results.data`` appends the new rows to a pandas
    frame, a copy whose cost grows with the file), and pyqtgraph redraws every point it is given.
    After hours of tracking (10^5-10^6 rows) that would freeze the window, so this tab:

    - refreshes every ``refresh_time`` = 1 s by default (PyMeasure's plots use 0.2 s);
    - draws only the last ``window_rows`` rows (a rolling window: the last ~10 min at 10 it/s);
    - decimates that window by a stride to at most ``max_points`` points per curve, with the
      stride aligned to absolute row numbers so the picture does not shimmer;
    - lets pyqtgraph clip to the visible range and peak-downsample further.

    The full data stay in the CSV; only the display is reduced.
    """

    def __init__(self, name: str = "FiND tracking", refresh_time: float = 1.0,
                 window_rows: int = 6000, max_points: int = 1500, parent=None):
        if window_rows < 1 or max_points < 2:
            raise ValueError("window_rows must be >= 1 and max_points >= 2")
        self.window_rows = int(window_rows)
        self.max_points = int(max_points)
        super().__init__(name, refresh_time=refresh_time, parent=parent)

    _SERIES = (("intensity", col.INTENSITY), ("x", col.X), ("y", col.Y), ("z", col.Z))

    def _build_plots(self) -> None:
        self.intensity_plot = self._plot(0, 0, "Intensity", "Time (s)", "Normalised intensity")
        self.x_plot = self._plot(1, 0, "x", "Time (s)", "x (µm)")
        self.y_plot = self._plot(2, 0, "y", "Time (s)", "y (µm)")
        self.z_plot = self._plot(3, 0, "z", "Time (s)", "z (µm)")
        for plot in (self.x_plot, self.y_plot, self.z_plot):
            plot.setXLink(self.intensity_plot)
        self.plots = {"intensity": self.intensity_plot, "x": self.x_plot, "y": self.y_plot,
                      "z": self.z_plot}

    def _build_view(self, view: RunView) -> None:
        for role, _ in self._SERIES:
            item = pg.PlotDataItem()
            item.setClipToView(True)
            item.setDownsampling(auto=True, method="peak")
            view.add(role, self.plots[role], item)

    def _draw(self, view: RunView, data) -> None:
        part = data.iloc[rolling_decimate(len(data), self.window_rows, self.max_points)]
        time_s = _column(part, col.ELAPSED)
        for role, name in self._SERIES:
            view.items[role].setData(*_finite(time_s, _column(part, name)))
        view.state["rows_total"] = len(data)
        view.state["rows_drawn"] = len(part)
