"""The survey tab of the FiND survey window (a PyMeasure ``TabWidget``, see :mod:`.results_tab`).

Four plots, redrawn from each run's CSV while it runs:

- SNR vs I_max (kcps), one point per emitter coloured by outcome (the paper's Fig. 4);
- the histogram of t_focus of the focused emitters, in measurements (the title gives the median
  in measurements and in seconds);
- the drift the survey measured and applied to each start (µm, x solid, y dashed, z dotted)
  against the survey clock (s);
- the coarse map of a region survey (counts/s, µm axes, colour bar) read from the
  ``<stem>_map.npz`` beside the run's CSV once the scan has written it, the candidates as open
  circles and each emitter's final position coloured by its outcome.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyqtgraph as pg
from pymeasure.display.Qt import QtCore, QtGui

from ..loops import columns as col
from ..loops.outcome import describe_t_focus
from ..reports.reader import read_candidates, read_map, sibling_files
from .results_tab import (
    _FOREGROUND,
    OTHER_OUTCOME_COLOR,
    OUTCOME_COLORS,
    ResultsTab,
    RunView,
    _column,
    _finite,
)

_DRIFT_STYLES = ((col.DRIFT_X, QtCore.Qt.PenStyle.SolidLine),
                 (col.DRIFT_Y, QtCore.Qt.PenStyle.DashLine),
                 (col.DRIFT_Z, QtCore.Qt.PenStyle.DotLine))


class SurveyTab(ResultsTab):
    """Survey run: outcomes (SNR vs I_max), t_focus histogram, drift vs time, coarse map."""

    HISTOGRAM_TITLE = "t_focus of focused emitters"

    def __init__(self, name: str = "FiND survey", refresh_time: float = 1.0, parent=None):
        super().__init__(name, refresh_time=refresh_time, parent=parent)

    def _build_plots(self) -> None:
        self.scatter_plot = self._plot(0, 0, "SNR vs I_max by outcome", "I_max (kcps)", "SNR")
        self.histogram_plot = self._plot(0, 1, self.HISTOGRAM_TITLE,
                                         "t_focus (measurements)", "Emitters")
        self.drift_plot = self._plot(1, 0, "Estimated drift (bars: +-1 sd)", "Time (s)",
                                     "Drift (µm)")
        self.map_plot = self._plot(1, 1, "Coarse map", "x (µm)", "y (µm)")
        self.map_plot.setAspectLocked(True)
        self.legend = self._shared_legend()
        # the coarse map is the sample's, shared by the runs: the latest one found is shown
        self.map_image = pg.ImageItem(axisOrder="row-major")
        self.map_plot.addItem(self.map_image)
        self.colorbar = pg.ColorBarItem(values=(0.0, 1.0), colorMap=pg.colormap.get("viridis"),
                                        label="counts/s", interactive=False)
        self.colorbar.setImageItem(self.map_image, insert_in=self.map_plot)
        self.candidates = pg.ScatterPlotItem(symbol="o", size=11, brush=None,
                                             pen=pg.mkPen("#ffffff", width=1.2))
        self.map_plot.addItem(self.candidates)
        self.map_source: tuple[Path, float] | None = None  # (file, mtime) drawn

    def _shared_legend(self) -> pg.LegendItem:
        """One legend for the plots, in a row of its own under them (it covers no data): the
        outcomes' colours (the scatter and the map) and the drift axes' line styles."""
        legend = pg.LegendItem(colCount=6, labelTextColor=_FOREGROUND, horSpacing=20,
                               brush=pg.mkBrush(255, 255, 255, 0), pen=None)
        self.graphics.addItem(legend, row=2, col=0, colspan=2)
        for outcome, color in OUTCOME_COLORS.items():
            legend.addItem(pg.ScatterPlotItem(symbol="o", size=8, brush=color, pen=None), outcome)
        for (_, style), axis in zip(_DRIFT_STYLES, "xyz", strict=True):
            pen = pg.mkPen(_FOREGROUND, width=1.5)
            pen.setStyle(style)
            legend.addItem(pg.PlotDataItem(pen=pen), f"drift {axis}")
        return legend

    def _build_view(self, view: RunView) -> None:
        view.add("scatter", self.scatter_plot, pg.ScatterPlotItem(size=9, symbol="o"))
        view.add("histogram", self.histogram_plot,
                 pg.PlotDataItem(stepMode="center", fillLevel=0))
        for name, _ in _DRIFT_STYLES:
            view.add(name, self.drift_plot, pg.PlotDataItem(symbol="o", symbolSize=4))
            view.add(name + " sd", self.drift_plot, pg.ErrorBarItem(beam=0.0))
        view.add("final", self.map_plot, pg.ScatterPlotItem(size=7, symbol="x"))

    def restyle(self, view: RunView) -> None:
        fill = QtGui.QColor(view.color)
        fill.setAlpha(110)
        histogram = view.items["histogram"]
        histogram.setPen(self._pen(view))
        histogram.setBrush(fill)
        view.items["scatter"].setPen(pg.mkPen("#333333", width=0.8))
        for name, style in _DRIFT_STYLES:
            item = view.items[name]
            item.setPen(self._pen(view, style=style))
            item.setSymbolBrush(view.color)
            item.setSymbolPen(None)
            view.items[name + " sd"].setData(pen=self._pen(view))

    def _draw(self, view: RunView, data) -> None:
        i_max_kcps = _column(data, col.I_MAX) / 1e3
        snr = _column(data, col.SNR)
        if col.OUTCOME in data:
            outcomes = [str(o).strip() for o in data[col.OUTCOME].tolist()]
        else:
            outcomes = [""] * len(data)
        colors = [OUTCOME_COLORS.get(o, OTHER_OUTCOME_COLOR) for o in outcomes]
        keep = np.isfinite(i_max_kcps) & np.isfinite(snr)
        brushes = [pg.mkBrush(c) for c, k in zip(colors, keep, strict=True) if k]
        view.items["scatter"].setData(i_max_kcps[keep], snr[keep], brush=brushes)
        view.state["outcomes"] = outcomes
        self._draw_histogram(view, data, outcomes)
        time_s = _column(data, col.TIME)
        for (name, _), sd_name in zip(_DRIFT_STYLES, col.DRIFT_SD_COLUMNS, strict=True):
            view.items[name].setData(*_finite(time_s, _column(data, name)))
            drift, sd = _column(data, name), _column(data, sd_name)
            ok = np.isfinite(time_s) & np.isfinite(drift) & np.isfinite(sd)
            view.items[name + " sd"].setData(x=time_s[ok], y=drift[ok], height=2 * sd[ok])
        x, y = _column(data, col.FINAL_X), _column(data, col.FINAL_Y)
        shown = np.isfinite(x) & np.isfinite(y)
        view.items["final"].setData(x[shown], y[shown], pen=[
            pg.mkPen(c, width=2) for c, k in zip(colors, shown, strict=True) if k])
        self._draw_map(view)

    def _draw_histogram(self, view: RunView, data, outcomes: list[str]) -> None:
        """The t_focus (measurements) of the focused emitters; the title gives the median in
        measurements and seconds (of the latest run drawn)."""
        t_focus = _column(data, col.T_FOCUS_MEASUREMENTS)
        seconds = _column(data, col.T_FOCUS_S)
        focused = np.array([o == "focused" for o in outcomes], dtype=bool)
        keep = focused & np.isfinite(t_focus) & (t_focus >= 0)
        values = t_focus[keep]
        if len(values):
            width = max(1.0, float(np.ceil((values.max() + 1) / 40)))  # <= ~40 integer bins
            edges = np.arange(-0.5, values.max() + width + 0.5, width)
            counts, edges = np.histogram(values, bins=edges)
            view.items["histogram"].setData(edges, counts)
            finite_s = seconds[keep][np.isfinite(seconds[keep])]
            median_s = float(np.median(finite_s)) if finite_s.size else np.nan
            title = (f"{self.HISTOGRAM_TITLE}: median "
                     f"{describe_t_focus(np.median(values), median_s)}")
        else:
            view.items["histogram"].clear()
            title = self.HISTOGRAM_TITLE
        self.histogram_plot.titleLabel.setText(title, color=_FOREGROUND)
        view.state["t_focus"] = values
        view.state["t_focus_s"] = seconds[keep]

    def _draw_map(self, view: RunView) -> None:
        """Show the coarse map beside the run's CSV (re-read only when the file changed)."""
        filename = getattr(view.results, "data_filename", None)
        if not filename:
            return
        map_path, candidates_path = sibling_files(filename)
        try:
            stamp = map_path.stat().st_mtime
        except OSError:
            return
        if self.map_source == (map_path, stamp):
            return
        try:
            cmap = read_map(map_path)
        except ValueError:
            return
        image = np.asarray(cmap.image_cps, dtype=float)
        dx = float(np.diff(cmap.x_um).mean()) if cmap.x_um.size > 1 else 1.0
        dy = float(np.diff(cmap.y_um).mean()) if cmap.y_um.size > 1 else 1.0
        self.map_image.setImage(np.nan_to_num(image, nan=0.0), autoLevels=False)
        self.map_image.setRect(QtCore.QRectF(cmap.x_um[0] - dx / 2, cmap.y_um[0] - dy / 2,
                                             dx * cmap.x_um.size, dy * cmap.y_um.size))
        finite = image[np.isfinite(image)]
        if finite.size:
            low, high = float(np.percentile(finite, 1)), float(np.percentile(finite, 99.5))
            self.colorbar.setLevels((low, max(high, low + 1.0)))
        try:
            found = read_candidates(candidates_path)
        except ValueError:  # not written yet (the scan writes the map first): read it again
            self.candidates.clear()
            return
        self.candidates.setData(found.x_um, found.y_um)
        self.map_source = (map_path, stamp)
