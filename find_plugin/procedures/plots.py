"""pyqtgraph tabs for the FiND windows (PyMeasure ``TabWidget`` subclasses).

PyMeasure drives every tab the same way: ``ManagedWindowBase.new_experiment`` calls
``new_curve(results, color=...)`` on each tab, the Manager calls ``curve.wdg.load(curve)`` when
the run is queued and ``curve.update_data()`` when it finishes, and unchecking a run in the
browser calls ``remove(curve)``. The "curve" a tab returns here is a :class:`RunView`: the
handful of pyqtgraph items that show ONE run in that tab.

The plots are file-driven, like PyMeasure's own: a ``QTimer`` (``refresh_time``, s) re-reads
``Results.data`` (the CSV the Worker writes) for every run that is RUNNING, plus once more when a
run changes status (so the last rows of an aborted run are drawn too). Nothing is passed from
the procedure to the window besides the CSV rows and the procedure's parameters.

Tabs:

- :class:`FocusTab`: intensity vs iteration with the 1 - eps line; XY and XZ trajectory with the
  target zone (ellipse of normalised radius r_eps = sqrt(2 eps), i.e. r_eps * sigma in µm, around
  the current estimate of the focus: the latest position); the force map -F_res(lambda, delta) at
  r_eps for the run's SNR, transparent where the force is repulsive, with the run's operating point
  and the theoretical optimum marked (the paper's Fig. 3c).
- :class:`TrackTab`: intensity and x, y, z vs time, rolling and decimated (see its docstring).
- :class:`SurveyTab`: SNR vs I_max scatter coloured by outcome (the paper's Fig. 4) and a
  histogram of t_focus.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pyqtgraph as pg
from pymeasure.display.Qt import QtCore, QtGui, QtWidgets
from pymeasure.display.widgets.tab_widget import TabWidget
from pymeasure.experiment import Procedure

from ..core.calibration import PAPER_SIGMA_UM, Calibration
from ..core.theory import force_map, optimal_parameters
from ..core.zone import TargetZone
from . import columns as col

#: Colours of the survey outcomes (column ``Outcome``); anything else is drawn grey.
OUTCOME_COLORS: dict[str, str] = {
    "focused": "#2ca02c",
    "not focused": "#d62728",
    "bleached": "#9467bd",
    "lost": "#ff7f0e",
    "not found": "#8c564b",
    "error": "#000000",
}
OTHER_OUTCOME_COLOR = "#7f7f7f"

_BACKGROUND = "#ffffff"
_FOREGROUND = "#000000"


# -- reading procedure parameters ----------------------------------------------------------------

def _number(value: Any) -> float | None:
    """Return ``value`` as a finite float, or None (for None, "auto", NaN, non-numeric)."""
    if value is None or isinstance(value, bool):
        return None
    try:
        number = float(value)
    except (TypeError, ValueError):
        return None
    return number if math.isfinite(number) else None


def procedure_number(procedure: Procedure, names: Iterable[str],
                     default: float | None = None) -> float | None:
    """Return the first of the attributes ``names`` of ``procedure`` that holds a finite number."""
    for name in names:
        number = _number(getattr(procedure, name, None))
        if number is not None:
            return number
    return default


def procedure_sigma_um(procedure: Procedure) -> np.ndarray:
    """Return the (3,) PSF sigma in µm the procedure was configured with (paper's by default)."""
    vector = getattr(procedure, "sigma_um", None)
    if vector is not None and not isinstance(vector, str):
        try:
            values = np.asarray(vector, dtype=float).reshape(3)
            if np.all(np.isfinite(values)) and np.all(values > 0):
                return values
        except (TypeError, ValueError):
            pass
    return np.array([procedure_number(procedure, (f"sigma_{axis}_um", f"sigma_{axis}"), default)
                     for axis, default in zip(col.AXES, PAPER_SIGMA_UM, strict=True)], dtype=float)


def procedure_eps(procedure: Procedure) -> float:
    """Return the procedure's intensity tolerance eps (0.1 if it has none)."""
    eps = procedure_number(procedure, ("eps", "epsilon"), 0.1)
    return eps if 0.0 < eps < 1.0 else 0.1


def find_parameters(procedure: Procedure) -> tuple[float, float, float, bool]:
    """Return (learning_rate, delta, snr, is_auto) the procedure runs with (normalised units).

    A FiND procedure resolves its own "auto" values (``find_parameters()``, the theory's optimum
    for its SNR); for any other procedure missing or non-positive values fall back to
    :func:`find_plugin.core.theory.optimal_parameters` (SNR 26, the paper's, if it has none).
    """
    resolve = getattr(procedure, "find_parameters", None)
    if callable(resolve):
        try:
            delta, lam, snr = resolve()
            auto = not (procedure_number(procedure, ("delta",), 0.0) > 0
                        and procedure_number(procedure, ("learning_rate",), 0.0) > 0)
            return float(lam), float(delta), float(snr), auto
        except (TypeError, ValueError):
            pass
    snr = procedure_number(procedure, ("snr",), 0.0)
    snr = snr if snr > 0 else 26.0
    lam = procedure_number(procedure, ("learning_rate",), 0.0)
    delta = procedure_number(procedure, ("delta",), 0.0)
    if lam > 0 and delta > 0:
        return lam, delta, snr, False
    best = optimal_parameters(snr, eps=procedure_eps(procedure))
    return (lam if lam > 0 else best.learning_rate, delta if delta > 0 else best.delta, snr,
            True)


def ellipse_xy(center: Sequence[float], radii: Sequence[float], n: int = 97
               ) -> tuple[np.ndarray, np.ndarray]:
    """Return the (x, y) outline of an axis-aligned ellipse (closed polyline of ``n`` points)."""
    t = np.linspace(0.0, 2.0 * np.pi, n)
    return center[0] + radii[0] * np.cos(t), center[1] + radii[1] * np.sin(t)


def rolling_decimate(n_rows: int, window_rows: int, max_points: int) -> np.ndarray:
    """Return the row indices to draw: the last ``window_rows`` rows, every k-th, <= max_points.

    The stride is aligned to absolute row numbers (so points do not shimmer as rows arrive) and
    the newest row is always included.
    """
    if window_rows < 1 or max_points < 2:
        raise ValueError("window_rows must be >= 1 and max_points >= 2")
    if n_rows <= 0:
        return np.zeros(0, dtype=int)
    start = max(0, n_rows - window_rows)
    stride = max(1, math.ceil((n_rows - start) / (max_points - 1)))
    start = start + (-start) % stride
    rows = np.arange(start, n_rows, stride)
    if rows.size == 0 or rows[-1] != n_rows - 1:
        rows = np.append(rows, n_rows - 1)
    return rows


def _column(data, name: str) -> np.ndarray:
    """Return a data column as a float array (NaN for missing columns or non-numeric cells)."""
    if name not in data:
        return np.full(len(data), np.nan)
    values = data[name]
    try:
        return values.to_numpy(dtype=float)
    except (TypeError, ValueError):
        import pandas as pd

        return pd.to_numeric(values, errors="coerce").to_numpy(dtype=float)


def _finite(*arrays: np.ndarray) -> tuple[np.ndarray, ...]:
    """Drop the entries where any of the arrays is not finite."""
    mask = np.ones(len(arrays[0]), dtype=bool)
    for array in arrays:
        mask &= np.isfinite(array)
    return tuple(array[mask] for array in arrays)


# -- the per-run "curve" and the tab base ---------------------------------------------------------

@dataclass(eq=False)
class RunView:
    """The pyqtgraph items that show one run in one tab (what PyMeasure calls a curve).

    ``items`` maps a role (e.g. ``"intensity"``) to its item; ``placements`` says which plot each
    item lives in. ``update_data()`` re-reads ``results.data`` and redraws the items.
    """

    results: Any
    wdg: ResultsTab
    color: QtGui.QColor
    items: dict[str, Any] = field(default_factory=dict)
    placements: list[tuple[Any, Any]] = field(default_factory=list)
    state: dict[str, Any] = field(default_factory=dict)
    last_status: int | None = None

    def add(self, role: str, plot: Any, item: Any) -> Any:
        """Register ``item`` under ``role`` to be shown in ``plot``; returns the item."""
        self.items[role] = item
        self.placements.append((plot, item))
        return item

    def update_data(self) -> None:
        """Re-read the run's CSV and redraw its items."""
        self.wdg.refresh(self)

    def set_color(self, color) -> None:
        """Set the run's colour and restyle its items."""
        self.color = QtGui.QColor(color)
        self.wdg.restyle(self)


class ResultsTab(TabWidget, QtWidgets.QWidget):
    """Base of the FiND tabs: a ``pg.GraphicsLayoutWidget`` of plots fed by :class:`RunView` s.

    Subclasses create their plots in ``_build_plots()``, the per-run items in ``_build_view(view)``,
    and draw a data frame in ``_draw(view, data)``; colours are applied in ``restyle(view)``.
    """

    def __init__(self, name: str, refresh_time: float = 0.5, parent=None):
        super().__init__(name, parent)
        if refresh_time <= 0:
            raise ValueError(f"refresh_time must be > 0 s, got {refresh_time!r}")
        self.refresh_time = float(refresh_time)
        self.views: list[RunView] = []
        self.graphics = pg.GraphicsLayoutWidget(self)
        self.graphics.setBackground(_BACKGROUND)
        layout = QtWidgets.QVBoxLayout(self)
        layout.setContentsMargins(0, 0, 0, 0)
        layout.addWidget(self.graphics)
        self._build_plots()
        self.timer = QtCore.QTimer(self)
        self.timer.timeout.connect(self.refresh_running)
        self.timer.start(int(self.refresh_time * 1e3))

    # -- helpers for subclasses ---------------------------------------------------------------
    def _plot(self, row: int, column: int, title: str, x_label: str, y_label: str,
              **kwargs) -> pg.PlotItem:
        plot = self.graphics.addPlot(row=row, col=column, title=title, **kwargs)
        plot.setLabel("bottom", x_label, color=_FOREGROUND)
        plot.setLabel("left", y_label, color=_FOREGROUND)
        plot.showGrid(x=True, y=True, alpha=0.2)
        for axis in ("bottom", "left"):
            plot.getAxis(axis).enableAutoSIPrefix(False)
            plot.getAxis(axis).setPen(_FOREGROUND)
            plot.getAxis(axis).setTextPen(_FOREGROUND)
        plot.titleLabel.setText(title, color=_FOREGROUND)
        return plot

    def _pen(self, view: RunView, width: float = 1.5, style=None) -> QtGui.QPen:
        pen = pg.mkPen(color=view.color, width=width)
        if style is not None:
            pen.setStyle(style)
        return pen

    # -- TabWidget hooks ------------------------------------------------------------------------
    def new_curve(self, results, color=None, **kwargs) -> RunView:
        """Return the view of one run (called by ``ManagedWindowBase.new_experiment``)."""
        view = RunView(results, self, QtGui.QColor(color if color is not None else pg.intColor(0)))
        self._build_view(view)
        self.restyle(view)
        return view

    def load(self, curve: RunView) -> None:
        """Show a run's items and draw its current data."""
        if curve in self.views:
            return
        for plot, item in curve.placements:
            plot.addItem(item)
        self.views.append(curve)
        self._on_load(curve)
        curve.update_data()

    def remove(self, curve: RunView) -> None:
        """Hide a run's items."""
        if curve not in self.views:
            return
        for plot, item in curve.placements:
            plot.removeItem(item)
        self.views.remove(curve)
        self._on_remove(curve)

    def set_color(self, curve: RunView, color) -> None:
        """Change a run's colour."""
        curve.set_color(color)

    def clear_widget(self) -> None:
        """Remove every run."""
        for view in list(self.views):
            self.remove(view)

    # -- refresh --------------------------------------------------------------------------------
    def refresh_running(self) -> None:
        """Redraw runs that are RUNNING, and once more each run whose status just changed."""
        for view in list(self.views):
            status = view.results.procedure.status
            if status == Procedure.RUNNING or status != view.last_status:
                view.update_data()
            view.last_status = status

    def refresh(self, view: RunView) -> None:
        """Re-read ``view.results.data`` and draw it."""
        data = view.results.data
        self._draw(view, data)

    # -- subclass hooks -------------------------------------------------------------------------
    def _build_plots(self) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def _build_view(self, view: RunView) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def _draw(self, view: RunView, data) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def restyle(self, view: RunView) -> None:
        """Apply ``view.color`` to the run's items (default: the pen of every curve)."""
        for item in view.items.values():
            if isinstance(item, pg.PlotDataItem):
                item.setPen(self._pen(view))

    def _on_load(self, view: RunView) -> None:
        pass

    def _on_remove(self, view: RunView) -> None:
        pass


# -- Focus ------------------------------------------------------------------------------------

class FocusTab(ResultsTab):
    """Focus run: intensity, XY / XZ trajectory with the target zone, and the force map.

    The target zone is drawn around the latest position (FiND's estimate of the focus) with the
    run's sigma (µm) and eps; the force map is computed for the SNR and eps of the most recently
    loaded run, with each run's operating point (lambda, delta) marked by a star in its colour and
    the theory's optimum by a cross.
    """

    #: Grid of the force map, normalised units.
    LEARNING_RATES = np.linspace(0.02, 3.0, 150)
    DELTAS = np.linspace(0.05, 3.0, 150)

    def __init__(self, name: str = "FiND focus", refresh_time: float = 0.3, parent=None):
        super().__init__(name, refresh_time=refresh_time, parent=parent)

    def _build_plots(self) -> None:
        self.intensity_plot = self._plot(0, 0, "Intensity", "Iteration", "Normalised intensity")
        self.force_plot = self._plot(0, 1, "Force map -F_res(r_eps)", "learning rate lambda",
                                     "step size delta")
        self.xy_plot = self._plot(1, 0, "Trajectory XY", "x (µm)", "y (µm)")
        self.xz_plot = self._plot(1, 1, "Trajectory XZ", "x (µm)", "z (µm)")
        for plot in (self.xy_plot, self.xz_plot):
            plot.setAspectLocked(True)
        self.force_image = pg.ImageItem()
        self.force_plot.addItem(self.force_image)
        self.force_zero = pg.IsocurveItem(level=0.0, pen=pg.mkPen("#444444", width=1,
                                                                   style=QtCore.Qt.DashLine))
        self.force_zero.setParentItem(self.force_image)
        self.force_bar = pg.ColorBarItem(values=(0.0, 1.0), colorMap=pg.colormap.get("viridis"),
                                         interactive=False, label="-F_res (attraction)")
        self.graphics.addItem(self.force_bar, row=0, col=2)
        self.force_legend = self.force_plot.addLegend(
            offset=(-5, 5), labelTextColor=_FOREGROUND, brush=pg.mkBrush(255, 255, 255, 210),
            pen=pg.mkPen("#999999"))
        self.optimum = pg.ScatterPlotItem(symbol="+", size=14, pen=pg.mkPen("#000000", width=2),
                                          brush=pg.mkBrush("#000000"), name="theory optimum")
        self.optimum.setZValue(10)
        self.force_plot.addItem(self.optimum)
        self.force_plot.setXRange(self.LEARNING_RATES[0], self.LEARNING_RATES[-1], padding=0)
        self.force_plot.setYRange(self.DELTAS[0], self.DELTAS[-1], padding=0)
        self.force_snr: float | None = None

    def _build_view(self, view: RunView) -> None:
        procedure = view.results.procedure
        eps = procedure_eps(procedure)
        lam, delta, snr, auto = find_parameters(procedure)
        view.state.update(eps=eps, snr=snr, sigma_um=procedure_sigma_um(procedure),
                          radius=TargetZone(eps).radius, learning_rate=lam, delta=delta)
        view.add("intensity", self.intensity_plot,
                 pg.PlotDataItem(symbol="o", symbolSize=5))
        view.add("eps_line", self.intensity_plot,
                 pg.InfiniteLine(pos=1.0 - eps, angle=0, movable=False,
                                 label=f"1 - eps = {1 - eps:g}",
                                 labelOpts={"position": 0.55, "color": _FOREGROUND,
                                            "anchors": [(0.5, 1.0), (0.5, 1.0)]}))
        view.add("xy_path", self.xy_plot, pg.PlotDataItem(symbol="o", symbolSize=4))
        view.add("xz_path", self.xz_plot, pg.PlotDataItem(symbol="o", symbolSize=4))
        view.add("xy_zone", self.xy_plot, pg.PlotDataItem())
        view.add("xz_zone", self.xz_plot, pg.PlotDataItem())
        view.add("operating_point", self.force_plot,
                 pg.ScatterPlotItem([lam], [delta], symbol="star", size=20,
                                    name="operating point" + (" (auto)" if auto else "")))

    def restyle(self, view: RunView) -> None:
        pen = self._pen(view)
        for role in ("intensity", "xy_path", "xz_path"):
            item = view.items[role]
            item.setPen(pen)
            item.setSymbolPen(pen)
            item.setSymbolBrush(view.color)
        for role in ("xy_zone", "xz_zone"):
            view.items[role].setPen(self._pen(view, 1.5, QtCore.Qt.DashLine))
        view.items["eps_line"].setPen(pg.mkPen("#555555", width=1, style=QtCore.Qt.DashLine))
        view.items["operating_point"].setPen(pg.mkPen("#000000", width=1))
        view.items["operating_point"].setBrush(view.color)

    def _on_load(self, view: RunView) -> None:
        self.set_force_map(view.state["snr"], view.state["eps"])

    def set_force_map(self, snr: float, eps: float) -> None:
        """Draw -F_res(lambda, delta) at r_eps for ``snr``; transparent where repulsive."""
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
        self.force_plot.titleLabel.setText(
            f"Force map -F_res(r_eps), SNR {snr:.3g} (blank: repulsive)",
            color=_FOREGROUND)

    def _draw(self, view: RunView, data) -> None:
        # A FocusProcedure ends with a summary row (t_focus filled, X/Y/Z = where the stage was
        # left): it is the zone centre and the trajectory's last point, not an intensity sample.
        summary = np.isfinite(_column(data, col.T_FOCUS))
        intensity = np.where(summary, np.nan, _column(data, col.INTENSITY))
        iteration = _column(data, col.ITERATION)
        x, y, z = (_column(data, c) for c in (col.X, col.Y, col.Z))
        view.items["intensity"].setData(*_finite(iteration, intensity))
        if summary.any() and col.STATUS in data:
            k = int(np.flatnonzero(summary)[-1])
            view.state["outcome"] = str(data[col.STATUS].iloc[k])
            view.state["t_focus"] = int(_column(data, col.T_FOCUS)[k])
            self.intensity_plot.titleLabel.setText(
                f"Intensity: {view.state['outcome']}, t_focus {view.state['t_focus']}",
                color=_FOREGROUND)
        view.items["xy_path"].setData(*_finite(x, y))
        view.items["xz_path"].setData(*_finite(x, z))
        xs, ys, zs = _finite(x, y, z)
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


# -- Survey -----------------------------------------------------------------------------------

class SurveyTab(ResultsTab):
    """Survey run: SNR vs I_max (kcps) coloured by outcome, and the histogram of t_focus."""

    def __init__(self, name: str = "FiND survey", refresh_time: float = 1.0, parent=None):
        super().__init__(name, refresh_time=refresh_time, parent=parent)

    def _build_plots(self) -> None:
        self.scatter_plot = self._plot(0, 0, "SNR vs I_max by outcome", "I_max (kcps)", "SNR")
        self.histogram_plot = self._plot(0, 1, "t_focus of focused emitters",
                                         "t_focus (iterations)", "Emitters")
        legend = self.scatter_plot.addLegend(offset=(10, 10), labelTextColor=_FOREGROUND,
                                             brush=pg.mkBrush(255, 255, 255, 210),
                                             pen=pg.mkPen("#999999"))
        for outcome, color in OUTCOME_COLORS.items():
            legend.addItem(pg.ScatterPlotItem(symbol="o", size=8, brush=color, pen=None), outcome)
        self.legend = legend

    def _build_view(self, view: RunView) -> None:
        view.add("scatter", self.scatter_plot, pg.ScatterPlotItem(size=9, symbol="o"))
        view.add("histogram", self.histogram_plot,
                 pg.PlotDataItem(stepMode="center", fillLevel=0))

    def restyle(self, view: RunView) -> None:
        fill = QtGui.QColor(view.color)
        fill.setAlpha(110)
        histogram = view.items["histogram"]
        histogram.setPen(self._pen(view))
        histogram.setBrush(fill)
        view.items["scatter"].setPen(pg.mkPen("#333333", width=0.8))

    def _draw(self, view: RunView, data) -> None:
        i_max_kcps = _column(data, col.I_MAX) / 1e3
        snr = _column(data, col.SNR)
        if col.OUTCOME in data:
            outcomes = [str(o).strip() for o in data[col.OUTCOME].tolist()]
        else:
            outcomes = [""] * len(data)
        keep = np.isfinite(i_max_kcps) & np.isfinite(snr)
        brushes = [pg.mkBrush(OUTCOME_COLORS.get(o, OTHER_OUTCOME_COLOR))
                   for o, k in zip(outcomes, keep, strict=True) if k]
        view.items["scatter"].setData(i_max_kcps[keep], snr[keep], brush=brushes)
        view.state["outcomes"] = outcomes
        t_focus = _column(data, col.T_FOCUS)
        focused = np.array([o == "focused" for o in outcomes], dtype=bool)
        values = t_focus[focused & np.isfinite(t_focus) & (t_focus >= 0)]
        if len(values):
            edges = np.arange(-0.5, values.max() + 1.5, 1.0)
            counts, edges = np.histogram(values, bins=edges)
            view.items["histogram"].setData(edges, counts)
        else:
            view.items["histogram"].clear()
        view.state["t_focus"] = values
