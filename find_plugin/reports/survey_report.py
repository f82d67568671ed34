"""A self-contained HTML report of a survey: one file, figures embedded as PNG data URIs.

Contents: the paper's Fig. 4 scatter (SNR vs I_max by outcome), the t_focus histogram (in
measurements, with seconds: units that mean the same for every method) with its 90 % quantile,
the coarse map with the candidates coloured by outcome (when a map is given), the drift
estimate against time (when the CSV has drift columns), and tables of outcomes and time spent.
A column an older CSV lacks skips its figure or table line with a note. The numbers come from
:mod:`.summary`.

Command line: ``find-plugin report CSV [--map M] [--candidates C] [--output HTML] [--title T]``
or ``python -m find_plugin.reports CSV ...`` (:mod:`.report_cli`; exit 2 with a one-line error
on bad input).
"""

from __future__ import annotations

import html
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..loops.outcome import describe_t_focus, format_figure
from . import columns as C
from .reader import Candidates, CoarseMap, SurveyTable, read_candidates, read_map, read_survey_csv
from .summary import SurveySummary, outcome_labels, survey_summary


def _fmt_s(value: float) -> str:
    """Format seconds as "1234.5 s (0:20:34)"."""
    if not math.isfinite(value):
        return "n/a"
    total = int(round(value))
    h, rest = divmod(total, 3600)
    m, s = divmod(rest, 60)
    return f"{value:.1f} s ({h}:{m:02d}:{s:02d})"


# -- figures ---------------------------------------------------------------------------------
@dataclass
class ReportFigure:
    """One embedded figure: an element id, a caption and its PNG data URI."""

    ident: str
    caption: str
    uri: str


def _scatter(table: SurveyTable, labels: list[str], notes: list[str]) -> ReportFigure | None:
    from . import figures  # matplotlib, only when a figure is drawn

    missing = table.missing(C.I_MAX, C.SNR)
    if missing:
        notes.append(f"no {' / '.join(map(repr, missing))} column: Fig. 4 scatter skipped")
        return None
    i_max, snr = table.numbers[C.I_MAX] / 1e3, table.numbers[C.SNR]
    ok = np.isfinite(i_max) & np.isfinite(snr)
    if (~ok).any():
        notes.append(f"{int((~ok).sum())} row(s) without I_max or SNR left out of the scatter")
    if not ok.any():
        notes.append("no row with both I_max and SNR: Fig. 4 scatter skipped")
        return None
    fig = figures.snr_scatter(i_max[ok], snr[ok], [lab for lab, k in zip(labels, ok,
                                                                          strict=True) if k])
    return ReportFigure("fig-scatter", f"SNR against I_max for {int(ok.sum())} emitters, "
                        "coloured by outcome (as the paper's Fig. 4).", figures.png_data_uri(fig))


def _histogram(summary: SurveySummary, notes: list[str]) -> ReportFigure | None:
    from . import figures  # matplotlib, only when a figure is drawn

    if not summary.has_t_focus:
        return None  # noted by survey_summary
    if summary.t_focus_q90_focused is None:
        notes.append("no focused emitter with a t_focus: histogram skipped")
        return None
    fig = figures.t_focus_histogram(summary.focused_t_focus, summary.t_focus_q90_focused,
                                    summary.focused_t_focus_s, summary.t_focus_q90_focused_s)
    within = describe_t_focus(summary.t_focus_q90_focused, summary.t_focus_q90_focused_s)
    return ReportFigure("fig-tfocus", f"t_focus of the {summary.focused_t_focus.size} focused "
                        f"emitters in measurements (dwells of the focus run until it was first "
                        f"in the target zone); dashed: 90 % of them within {within}.",
                        figures.png_data_uri(fig))


def _map(table: SurveyTable, labels: list[str], cmap: CoarseMap | None,
         candidates: Candidates | None, notes: list[str]) -> ReportFigure | None:
    from . import figures  # matplotlib, only when a figure is drawn

    if cmap is None:
        if candidates is not None:
            notes.append("candidates given without a map: map figure skipped")
        return None
    outcome_of: dict[str, str] = {}
    if table.has(C.NAME):
        outcome_of = dict(zip(table.text[C.NAME], labels, strict=True))
    elif candidates is not None:
        notes.append(f"no {C.NAME!r} column: candidates cannot be matched to outcomes")
    caption = "Coarse map (count rate)"
    if candidates is not None:
        listed = set(candidates.names)
        unmatched = sum(1 for name in outcome_of if name not in listed)
        not_surveyed = sum(1 for name in candidates.names if name not in outcome_of)
        caption += (f" with {len(candidates.names)} candidates coloured by outcome; "
                    f"{not_surveyed} not surveyed")
        if unmatched:
            notes.append(f"{unmatched} survey row(s) have no candidate of the same name")
    else:
        notes.append("no candidate list given: the map shows no outcomes")
    fig = figures.coarse_map(cmap, candidates, outcome_of)
    return ReportFigure("fig-map", caption + ".", figures.png_data_uri(fig))


def _drift(table: SurveyTable, notes: list[str]) -> ReportFigure | None:
    from . import figures  # matplotlib, only when a figure is drawn

    present = [c for c in C.DRIFT_COLUMNS if table.has(c)]
    if not present:
        notes.append("no drift columns (Drift x/y/z (um)): drift figure skipped")
        return None
    n = len(table)
    drift = np.column_stack([table.numbers[c] if table.has(c) else np.full(n, np.nan)
                             for c in C.DRIFT_COLUMNS]) if n else np.zeros((0, 3))
    if not np.isfinite(drift).any():
        notes.append("drift columns hold no number: drift figure skipped")
        return None
    if table.has(C.TIME):
        t, label = table.numbers[C.TIME], "survey time (s)"
    elif table.has(C.DURATION):
        t = np.nancumsum(table.numbers[C.DURATION])
        label = "survey time (s, cumulative Duration)"
        notes.append(f"no {C.TIME!r} column: drift plotted against the cumulative duration")
    else:
        t, label = np.arange(n, dtype=float), "emitter number (no time column)"
        notes.append(f"no {C.TIME!r} or {C.DURATION!r} column: drift plotted against the "
                     "emitter order")
    sd = np.column_stack([table.numbers[c] if table.has(c) else np.full(n, np.nan)
                          for c in C.DRIFT_SD_COLUMNS]) if n else np.zeros((0, 3))
    fig = figures.drift_vs_time(t, drift, label, sd)
    caption = ("Estimated drift since each emitter was listed, at its start, with +-1 standard "
               "deviation" if np.isfinite(sd).any() else
               "Estimated drift applied to each emitter's start (no uncertainty recorded)")
    return ReportFigure("fig-drift", caption + ".", figures.png_data_uri(fig))


# -- HTML ------------------------------------------------------------------------------------
_CSS = """
body { font-family: sans-serif; margin: 2em auto; max-width: 60em; color: #222; }
h1 { font-size: 1.5em; } h2 { font-size: 1.2em; margin-top: 1.5em; }
table { border-collapse: collapse; margin: 0.5em 0; }
th, td { border: 1px solid #bbb; padding: 0.25em 0.7em; text-align: left; }
td.num { text-align: right; font-variant-numeric: tabular-nums; }
figure { margin: 1em 0; } img { max-width: 100%; height: auto; }
figcaption { font-size: 0.9em; color: #555; }
.swatch { display: inline-block; width: 0.8em; height: 0.8em; margin-right: 0.4em;
          border: 1px solid #555; border-radius: 50%; }
.note { color: #8a5a00; } pre { background: #f4f4f4; padding: 0.5em; overflow-x: auto; }
"""


def _e(text: object) -> str:
    return html.escape(str(text), quote=True)


def _outcome_table(summary: SurveySummary) -> str:
    n = summary.n_rows
    rows = []
    for outcome, count in summary.outcome_counts.items():
        pct = 100.0 * count / n if n else 0.0
        swatch = (f'<span class="swatch" style="background:{C.outcome_colour(outcome)}">'
                  '</span>')
        rows.append(f'<tr><td>{swatch}{_e(outcome)}</td><td class="num" data-value="{count}">'
                    f'{count}</td><td class="num" data-value="{pct:.6g}">{pct:.1f} %</td></tr>')
    rows.append(f'<tr><th>total</th><td class="num" data-value="{n}">{n}</td>'
                f'<td class="num" data-value="100">100.0 %</td></tr>' if n else
                '<tr><th>total</th><td class="num" data-value="0">0</td><td></td></tr>')
    return ('<table id="outcomes"><tr><th>outcome</th><th>count</th><th>%</th></tr>'
            + "".join(rows) + "</table>")


def _focus_table(summary: SurveySummary) -> str:
    """t_focus in measurements and, where the file has them, in s (every method alike)."""
    seconds = summary.focused_t_focus_s[np.isfinite(summary.focused_t_focus_s)]
    lines: list[tuple[str, float | None]] = []
    if summary.t_focus_q90_focused is not None:
        lines += [("90 % of the focused emitters within (measurements)",
                   summary.t_focus_q90_focused),
                  ("90 % of the focused emitters within (s)", summary.t_focus_q90_focused_s),
                  ("median t_focus of the focused emitters (measurements)",
                   float(np.median(summary.focused_t_focus))),
                  ("median t_focus of the focused emitters (s)",
                   float(np.median(seconds)) if seconds.size else None)]
    if summary.has_t_focus and summary.n_rows:
        lines += [("90 % of all emitters focused within (measurements)", summary.t_focus_q90_all),
                  ("90 % of all emitters focused within (s)", summary.t_focus_q90_all_s)]
    if not seconds.size:  # no seconds recorded: no (s) lines rather than "not reached"
        lines = [line for line in lines if not line[0].endswith("(s)")]
    if not lines:
        return ""
    def shown(label: str, v: float | None) -> str:  # seconds to their precision (3 digits)
        if v is None:
            return "not reached"
        return format_figure(v) if label.endswith("(s)") else f"{v:g}"

    body = "".join(
        f'<tr><td>{_e(label)}</td><td class="num" data-value="{"" if v is None else f"{v:g}"}">'
        f'{shown(label, v)}</td></tr>' for label, v in lines)
    return f'<table id="focus">{body}</table>'


def _time_table(summary: SurveySummary) -> str:
    rows = []
    for line in summary.times:
        value = "" if line.value_s is None else f"{line.value_s:.6g}"
        shown = "unknown" if line.value_s is None else _fmt_s(line.value_s)
        rows.append(f'<tr><td>{_e(line.label)}</td><td class="num" data-value="{value}">'
                    f'{_e(shown)}</td><td>{_e(line.how)}</td></tr>')
    for label, value in summary.search:
        rows.append(f'<tr><td>{_e(label)}</td><td class="num">{_e(value)}</td><td></td></tr>')
    return ('<table id="times"><tr><th>time</th><th>value</th><th>from</th></tr>'
            + "".join(rows) + "</table>")


def _method_table(summary: SurveySummary) -> str:
    if not summary.methods and summary.fallbacks is None:
        return ""
    rows = [f'<tr><td>method {_e(k)}</td><td class="num" data-value="{v}">{v}</td></tr>'
            for k, v in sorted(summary.methods.items())]
    if summary.fallbacks is not None:
        rows.append(f'<tr><td>fallback used</td><td class="num" data-value="{summary.fallbacks}">'
                    f"{summary.fallbacks}</td></tr>")
    return '<h2>Methods</h2><table id="methods">' + "".join(rows) + "</table>"


def build_report_html(table: SurveyTable, cmap: CoarseMap | None = None,
                      candidates: Candidates | None = None, title: str | None = None) -> str:
    """Return the report as one HTML document (figures embedded as data URIs)."""
    summary = survey_summary(table, cmap)
    labels = outcome_labels(table)
    notes = list(table.notes) + list(summary.notes)
    figs = [f for f in (_scatter(table, labels, notes), _histogram(summary, notes),
                        _map(table, labels, cmap, candidates, notes), _drift(table, notes))
            if f is not None]
    title = title or f"Survey report: {table.path.name}"
    sources = [f"survey CSV: {table.path}"]
    if cmap is not None:
        sources.append(f"coarse map: {cmap.path} ({cmap.image_cps.shape[1]} x "
                       f"{cmap.image_cps.shape[0]} pixels)")
    if candidates is not None:
        sources.append(f"candidates: {candidates.path} ({len(candidates.names)})")
    parts = [
        "<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">',
        f"<title>{_e(title)}</title><style>{_CSS}</style></head><body>",
        f"<h1>{_e(title)}</h1>",
        "<ul>" + "".join(f"<li>{_e(s)}</li>" for s in sources) + "</ul>",
        "<h2>Outcomes</h2>", _outcome_table(summary), _focus_table(summary),
        "<h2>Time spent</h2>", _time_table(summary), _method_table(summary),
    ]
    for fig in figs:
        parts.append(f'<figure id="{fig.ident}"><img alt="{_e(fig.caption)}" src="{fig.uri}">'
                     f"<figcaption>{_e(fig.caption)}</figcaption></figure>")
    if notes:
        parts.append('<h2>Notes</h2><ul id="notes">'
                     + "".join(f'<li class="note">{_e(n)}</li>' for n in notes) + "</ul>")
    if table.metadata:
        parts.append("<details><summary>CSV header</summary><pre>"
                     + _e("\n".join(table.metadata)) + "</pre></details>")
    parts.append("</body></html>")
    return "\n".join(parts) + "\n"


def default_report_path(csv_path: str | Path) -> Path:
    """Return ``<csv stem>_report.html`` next to the CSV."""
    csv_path = Path(csv_path)
    return csv_path.with_name(f"{csv_path.stem}_report.html")


def write_survey_report(csv_path: str | Path, *, map_path: str | Path | None = None,
                        candidates_path: str | Path | None = None,
                        out_path: str | Path | None = None, title: str | None = None) -> Path:
    """Write the survey's HTML report and return its path.

    ``csv_path``: the survey CSV; ``map_path``: the coarse map ``.npz`` (``image_cps`` (ny, nx)
    counts/s, ``x_um`` (nx,), ``y_um`` (ny,) µm); ``candidates_path``: the emitter list CSV
    (``name,x_um,y_um,z_um[,rate_cps,edge,close_pair]``) drawn on the map; ``out_path``: the
    HTML file (default ``<csv stem>_report.html`` next to the CSV; a directory: that name in
    it). Raises ValueError naming the file (and line) for malformed input.
    """
    table = read_survey_csv(csv_path)
    cmap = read_map(map_path) if map_path is not None else None
    candidates = read_candidates(candidates_path) if candidates_path is not None else None
    out = Path(out_path) if out_path is not None else default_report_path(csv_path)
    if out.is_dir():
        out = out / default_report_path(csv_path).name
    text = build_report_html(table, cmap, candidates, title)
    try:
        out.write_text(text, encoding="utf-8")
    except OSError as exc:
        raise ValueError(f"{out}: cannot write the report ({exc.strerror or exc})") from None
    return out
