"""The shared parts of the pyqtgraph result tabs: reading a run's parameters, one run's items.

PyMeasure drives every tab the same way: ``ManagedWindowBase.new_experiment`` calls
``new_curve(results, color=...)`` on each tab, the Manager calls ``curve.wdg.load(curve)`` when
the run is queued and ``curve.update_data()`` when it finishes, and unchecking a run in the
browser calls ``remove(curve)``. The "curve" a tab returns here is a :class:`RunView`: the
handful of pyqtgraph items that show ONE run in that tab.

The plots are file-driven, like PyMeasure's own: a ``QTimer`` (``refresh_time``, s) re-reads
``Results.data`` (the CSV the Worker writes) for every run that is RUNNING, plus once more when a
run changes status (so the last rows of an aborted run are drawn too). Nothing is passed from
the procedure to the window besides the CSV rows and the procedure's parameters.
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
from ..core.parameters import resolve_parameters
from ..loops import columns as col

#: Colours of the survey outcomes (column ``Outcome``); anything else is drawn grey.
OUTCOME_COLORS: dict[str, str] = {
    "focused": "#2ca02c",
    "not focused": "#d62728",
    "bleached": "#9467bd",
    "lost": "#ff7f0e",
    "not found": "#8c564b",
    "error": "#000000",
    "pair (unresolved)": "#e377c2",
    "neighbour": "#17becf",
    "moved off": "#bcbd22",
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
    """Return the (3,) PSF sigma in µm the procedure runs with: its calibration (an
    auto-calibration's, or the scenario's where the parameters say "auto"), else its sigma
    parameters (the paper's by default)."""
    calibration = getattr(procedure, "calibration", None)
    if callable(calibration):
        try:
            return np.asarray(calibration().sigma_um, dtype=float)
        except (TypeError, ValueError, AttributeError):
            pass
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


def procedure_rate_scale(procedure: Procedure) -> tuple[float, float]:
    """Return (I_max, background) in counts/s the procedure normalises rates with: its
    calibration (an auto-calibration when it ran one), else its peak_rate and background."""
    calibration = getattr(procedure, "calibration", None)
    if callable(calibration):
        try:
            cal = calibration()
            return float(cal.peak_rate_cps), float(cal.background_cps)
        except (TypeError, ValueError, AttributeError):
            pass
    return (procedure_number(procedure, ("peak_rate",), 200e3) or 200e3,
            procedure_number(procedure, ("background",), 0.0) or 0.0)


def procedure_eps(procedure: Procedure) -> float:
    """Return the procedure's intensity tolerance eps (0.1 if it has none)."""
    eps = procedure_number(procedure, ("eps", "epsilon"), 0.1)
    return eps if 0.0 < eps < 1.0 else 0.1


def find_parameters(procedure: Procedure) -> tuple[float | None, float, float, bool]:
    """Return (learning_rate, delta, snr, is_auto) the procedure runs with (normalised units).

    Resolved by the one resolver: a FiND procedure's ``run_parameters()``, else
    :func:`~find_plugin.core.parameters.resolve_parameters` with the procedure's own values.
    ``learning_rate`` is None for a method without one.
    """
    resolve = getattr(procedure, "run_parameters", None)
    if callable(resolve):
        params = resolve()
    else:
        cal = Calibration(sigma_um=tuple(procedure_sigma_um(procedure)))
        params = resolve_parameters(cal, snr=procedure_number(procedure, ("snr",), 0.0),
                                    delta=procedure_number(procedure, ("delta",), 0.0),
                                    learning_rate=procedure_number(procedure,
                                                                   ("learning_rate",), 0.0),
                                    eps=procedure_eps(procedure))
    auto = not (procedure_number(procedure, ("delta",), 0.0) > 0
                and procedure_number(procedure, ("learning_rate",), 0.0) > 0)
    return params.learning_rate, params.delta, params.snr, auto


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

