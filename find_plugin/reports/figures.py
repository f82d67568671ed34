"""The survey report's figures, drawn on :class:`matplotlib.figure.Figure` objects with the Agg
canvas (no pyplot, so no global figure state and no GUI backend) and encoded as PNG data URIs.
"""

from __future__ import annotations

import base64
import io
import math
from collections.abc import Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.ticker import FixedLocator, FuncFormatter, NullFormatter

from ..loops.outcome import describe_t_focus
from . import columns as C
from .reader import Candidates, CoarseMap

FIGSIZE_IN = (6.4, 4.4)
DPI = 100

def new_figure(figsize: tuple[float, float] = FIGSIZE_IN) -> Figure:
    """Return a Figure attached to its own Agg canvas."""
    fig = Figure(figsize=figsize, dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def png_data_uri(fig: Figure) -> str:
    """Return the figure as a ``data:image/png;base64,...`` URI."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def _log_if_positive(ax, axis: str, values: np.ndarray) -> None:
    """Use a log scale with plain 1-2-3-5 tick labels when every value is > 0 and they span more
    than a factor 3."""
    if not (values.size and np.all(values > 0) and values.max() > 3 * values.min()):
        return
    target = ax.xaxis if axis == "x" else ax.yaxis
    (ax.set_xscale if axis == "x" else ax.set_yscale)("log")
    lo, hi = math.floor(math.log10(values.min())), math.ceil(math.log10(values.max()))
    ticks = [m * 10.0**e for e in range(lo, hi + 1) for m in (1, 2, 3, 5)]
    target.set_major_locator(FixedLocator(ticks))
    target.set_major_formatter(FuncFormatter(lambda v, _pos: f"{v:g}"))
    target.set_minor_formatter(NullFormatter())


def snr_scatter(i_max_kcps: np.ndarray, snr: np.ndarray, outcomes: Sequence[str]) -> Figure:
    """Return the paper's Fig. 4 scatter: SNR against I_max (kcps), one colour per outcome.

    Rows with a NaN I_max or SNR are left out by the caller.
    """
    fig = new_figure()
    ax = fig.add_subplot()
    labels = np.asarray(outcomes, dtype=object)
    for outcome in C.ordered_outcomes(list(labels)):
        sel = labels == outcome
        ax.scatter(i_max_kcps[sel], snr[sel], s=22, color=C.outcome_colour(outcome),
                   edgecolors="black", linewidths=0.3, alpha=0.85,
                   label=f"{outcome} ({int(sel.sum())})")
    _log_if_positive(ax, "x", i_max_kcps)
    _log_if_positive(ax, "y", snr)
    ax.set_xlabel("I_max (kcps)")
    ax.set_ylabel("SNR")
    ax.set_title("SNR vs I_max by outcome (paper Fig. 4)")
    ax.grid(True, which="both", alpha=0.25)
    ax.legend(title="outcome", fontsize=8, title_fontsize=8, loc="best")
    return fig


def t_focus_histogram(t_focus: np.ndarray, quantile_90: float,
                      t_focus_s: np.ndarray | None = None,
                      quantile_90_s: float | None = None) -> Figure:
    """Return the histogram of t_focus in measurements (focused emitters) with the 90 % quantile
    ``quantile_90`` (measurements) as a dashed line; ``t_focus_s`` (s, the same emitters) and
    ``quantile_90_s`` (s) give the seconds in the title and the legend."""
    fig = new_figure()
    ax = fig.add_subplot()
    top = int(np.ceil(t_focus.max())) if t_focus.size else 1
    bins = np.arange(-0.5, top + 1.5, max(1, int(np.ceil((top + 1) / 60))))
    ax.hist(t_focus, bins=bins, color=C.OUTCOME_COLOURS[C.FOCUSED], edgecolor="black",
            linewidth=0.4)
    ax.axvline(quantile_90, color="#1f4e9c", linestyle="--", linewidth=1.5,
               label="90 % within " + describe_t_focus(quantile_90, quantile_90_s))
    ax.set_xlabel("t_focus (measurements)")
    ax.set_ylabel("emitters")
    seconds = np.asarray(t_focus_s if t_focus_s is not None else [], dtype=float)
    seconds = seconds[np.isfinite(seconds)]
    median = describe_t_focus(float(np.median(t_focus)) if t_focus.size else -1,
                              float(np.median(seconds)) if seconds.size else float("nan"))
    ax.set_title(f"Measurements to focus ({t_focus.size} focused emitters; median {median})")
    ax.legend(fontsize=8)
    return fig


def coarse_map(cmap: CoarseMap, candidates: Candidates | None,
               outcome_of: dict[str, str]) -> Figure:
    """Return the coarse map (kcps, µm axes, colour bar) with the candidates drawn as open
    circles coloured by their survey outcome (``outcome_of``: name -> outcome; candidates not in
    it are "not surveyed"); edge candidates as squares, close pairs as diamonds."""
    fig = new_figure((6.4, 5.6))
    ax = fig.add_subplot()
    x, y = cmap.x_um, cmap.y_um
    dx = float(np.median(np.diff(x))) if x.size > 1 else 1.0
    dy = float(np.median(np.diff(y))) if y.size > 1 else 1.0
    extent = (x[0] - dx / 2, x[-1] + dx / 2, y[0] - dy / 2, y[-1] + dy / 2)
    image = ax.imshow(cmap.image_cps / 1e3, origin="lower", extent=extent, cmap="gray",
                      interpolation="nearest", aspect="equal")
    fig.colorbar(image, ax=ax, label="count rate (kcps)", shrink=0.85)
    handles: list[Line2D] = []
    if candidates is not None and candidates.names:
        labels = [outcome_of.get(n, C.NOT_SURVEYED) for n in candidates.names]
        arr = np.asarray(labels, dtype=object)
        marker = np.where(candidates.edge, "s", np.where(candidates.close_pair, "D", "o"))
        for outcome in C.ordered_outcomes(labels):
            colour = C.outcome_colour(outcome)
            for m in ("o", "s", "D"):
                sel = (arr == outcome) & (marker == m)
                if sel.any():
                    ax.scatter(candidates.x_um[sel], candidates.y_um[sel], s=36, marker=m,
                               facecolors="none", edgecolors=colour, linewidths=1.2)
            handles.append(Line2D([], [], marker="o", linestyle="", markerfacecolor="none",
                                  markeredgecolor=colour,
                                  label=f"{outcome} ({int((arr == outcome).sum())})"))
        for m, text, flags in (("s", "edge", candidates.edge),
                               ("D", "close pair", candidates.close_pair & ~candidates.edge)):
            if flags.any():
                handles.append(Line2D([], [], marker=m, linestyle="", markerfacecolor="none",
                                      markeredgecolor="black", label=text))
        fig.legend(handles=handles, fontsize=7, loc="outside lower center", ncol=4,
                   frameon=False)
    ax.set_xlim(extent[0], extent[1])
    ax.set_ylim(extent[2], extent[3])
    ax.set_xlabel("x (µm)")
    ax.set_ylabel("y (µm)")
    ax.set_title("Coarse map and survey outcomes")
    return fig


def drift_vs_time(time_s: np.ndarray, drift_um: np.ndarray, time_label: str,
                  drift_sd_um: np.ndarray | None = None) -> Figure:
    """Return the estimated drift x, y, z (µm, ``drift_um`` (n, 3), NaN gaps allowed) against
    ``time_s`` (s; labelled ``time_label``), with a band of +-1 standard deviation where
    ``drift_sd_um`` (n, 3) gives one."""
    fig = new_figure()
    ax = fig.add_subplot()
    order = np.argsort(time_s, kind="stable")
    styles = zip("xyz", ("#e41a1c", "#377eb8", "#4daf4a"), ("-", "--", ":"), strict=True)
    for k, (axis, colour, line) in enumerate(styles):
        values = drift_um[order, k]
        ok = np.isfinite(values) & np.isfinite(time_s[order])
        if ok.any():
            ax.plot(time_s[order][ok], values[ok], marker=".", markersize=4, linewidth=1.2,
                    linestyle=line, color=colour, label=f"drift {axis}")
            sd = drift_sd_um[order, k] if drift_sd_um is not None else None
            band = ok & np.isfinite(sd) if sd is not None else None
            if band is not None and band.any():
                ax.fill_between(time_s[order][band], values[band] - sd[band],
                                values[band] + sd[band], color=colour, alpha=0.15,
                                linewidth=0)
    ax.axhline(0.0, color="grey", linewidth=0.6)
    ax.set_xlabel(time_label)
    ax.set_ylabel("estimated drift (µm)")
    ax.set_title("Estimated drift at each emitter's start (band: +-1 sd)")
    ax.grid(True, alpha=0.25)
    ax.legend(fontsize=8)
    return fig
