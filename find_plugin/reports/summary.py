"""The numbers of a survey's report: outcome counts, t_focus and its quantiles, the time spent
(total, coarse scan, focusing, per emitter, the lost-start search's share), methods and
fallbacks, from a :class:`~.reader.SurveyTable` (times in s, t_focus in measurements and in s).
A column an older CSV lacks leaves its line out with a note."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from . import columns as C
from .reader import CoarseMap, SurveyTable

QUANTILE = 0.9  # the paper's "90 % of the emitters are focused within 26 iterations"


@dataclass
class TimeLine:
    """One line of the time table: ``value_s`` (s) or None when unknown, with how it was got."""

    label: str
    value_s: float | None
    how: str = ""


@dataclass
class SurveySummary:
    """What the report's tables show (times in s, t_focus in measurements and in s).

    ``focused_t_focus`` (measurements) and ``focused_t_focus_s`` (s, NaN where unknown) are
    those of the same focused emitters; the quantiles are in measurements and, ``..._s``, in s
    (each over its own values)."""

    n_rows: int
    outcome_counts: dict[str, int]
    has_t_focus: bool  # the file has the t_focus measurements column
    focused_t_focus: np.ndarray
    t_focus_q90_focused: float | None  # 90 % quantile over the focused emitters
    t_focus_q90_all: float | None  # measurements within which 90 % of ALL rows were focused
    times: list[TimeLine] = field(default_factory=list)
    search: list[tuple[str, str]] = field(default_factory=list)  # (label, value) lines
    methods: dict[str, int] = field(default_factory=dict)
    fallbacks: int | None = None
    notes: list[str] = field(default_factory=list)
    focused_t_focus_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    t_focus_q90_focused_s: float | None = None
    t_focus_q90_all_s: float | None = None


def outcome_labels(table: SurveyTable) -> list[str]:
    """Return each row's outcome ("unknown" for every row when the column is absent)."""
    if table.has(C.OUTCOME):
        return [o.strip() or "unknown" for o in table.text[C.OUTCOME]]
    return ["unknown"] * len(table)


def inverted_cdf_quantile(values: np.ndarray, q: float) -> float | None:
    """Return the smallest value v such that a fraction >= ``q`` of ``values`` is <= v."""
    if values.size == 0:
        return None
    return float(np.quantile(values, q, method="inverted_cdf"))


def _durations(table: SurveyTable) -> tuple[np.ndarray, str] | None:
    """Return the time per emitter (s) and where it came from, or None."""
    if table.has(C.DURATION):
        d = table.numbers[C.DURATION]
        return d[np.isfinite(d)], C.DURATION
    if table.has(C.TIME):
        t = np.sort(table.numbers[C.TIME][np.isfinite(table.numbers[C.TIME])])
        if t.size:
            return np.diff(t, prepend=0.0), f"differences of {C.TIME} (clock from 0)"
    return None


def survey_summary(table: SurveyTable, cmap: CoarseMap | None = None) -> SurveySummary:
    """Return the outcome counts, t_focus statistics and time budget of a survey table."""
    labels = outcome_labels(table)
    notes: list[str] = []
    if not table.has(C.OUTCOME):
        notes.append(f"no {C.OUTCOME!r} column: every row counts as 'unknown'")
    counts = {o: labels.count(o) for o in C.ordered_outcomes(labels)}
    focus = _t_focus(table, labels, notes)
    times = _time_lines(table, cmap)
    search = _search_lines(table, times, notes)
    return SurveySummary(len(table), counts, table.has(C.T_FOCUS_MEASUREMENTS),
                         focus.measurements, focus.q90_focused, focus.q90_all, times, search,
                         _methods(table), _fallbacks(table), notes, focus.seconds,
                         focus.q90_focused_s, focus.q90_all_s)


@dataclass
class _TFocus:
    """The focused emitters' t_focus (measurements, and s with NaN where unknown) and its
    quantiles: over the focused emitters, and within which 90 % of ALL rows were focused."""

    measurements: np.ndarray = field(default_factory=lambda: np.zeros(0))
    seconds: np.ndarray = field(default_factory=lambda: np.zeros(0))
    q90_focused: float | None = None
    q90_all: float | None = None
    q90_focused_s: float | None = None
    q90_all_s: float | None = None


def _t_focus(table: SurveyTable, labels: list[str], notes: list[str]) -> _TFocus:
    if not table.has(C.T_FOCUS_MEASUREMENTS):
        notes.append(_no_t_focus_note(table))
        return _TFocus()
    t = table.numbers[C.T_FOCUS_MEASUREMENTS]
    ok = np.isfinite(t) & (t >= 0)
    if table.has(C.OUTCOME):
        ok &= np.asarray(labels, dtype=object) == C.FOCUSED
    focused_t = t[ok]
    focused_s = (table.numbers[C.T_FOCUS_S][ok] if table.has(C.T_FOCUS_S)
                 else np.full(focused_t.size, np.nan))
    known_s = focused_s[np.isfinite(focused_s)]
    return _TFocus(focused_t, focused_s, inverted_cdf_quantile(focused_t, QUANTILE),
                   _quantile_of_all(focused_t, len(table)),
                   inverted_cdf_quantile(known_s, QUANTILE), _quantile_of_all(known_s, len(table)))


def _quantile_of_all(values: np.ndarray, n: int) -> float | None:
    """The value within which 90 % of all ``n`` rows are (None when fewer than that have one)."""
    need = math.ceil(QUANTILE * n - 1e-9)
    if not n or values.size < need:
        return None
    return float(np.sort(values)[need - 1]) if need > 0 else 0.0


def _no_t_focus_note(table: SurveyTable) -> str:
    if table.has(C.LEGACY_T_FOCUS_ITERATIONS):
        return (f"no {C.T_FOCUS_MEASUREMENTS!r} column (a file written before t_focus "
                f"was counted in measurements; its {C.LEGACY_T_FOCUS_ITERATIONS!r} column "
                "counts iterations, seven measurements of FiND-6 but one of ml-placed): "
                "t_focus histogram and quantiles skipped")
    return f"no {C.T_FOCUS_MEASUREMENTS!r} column: t_focus histogram and quantiles skipped"


def _finite(table: SurveyTable, column: str) -> bool:
    """The table has ``column`` with at least one number in it."""
    return table.has(column) and bool(np.isfinite(table.numbers[column]).any())


def _time_lines(table: SurveyTable, cmap: CoarseMap | None) -> list[TimeLine]:
    """The survey's total, the coarse scan's, focusing time and the time per emitter."""
    total = _total_time(table)
    times = [total]
    scan = _scan_time(table, cmap)
    times.append(scan)
    if total.value_s is not None and scan.value_s is not None:
        times.append(TimeLine("coarse scan + survey", scan.value_s + total.value_s, "sum"))
    if _finite(table, C.FOCUS_DURATION):
        times.append(TimeLine("focusing time", float(np.nansum(
            table.numbers[C.FOCUS_DURATION])), f"sum of {C.FOCUS_DURATION}"))
    per = _durations(table)
    if per is not None and per[0].size:
        times.append(TimeLine("mean time per emitter", float(per[0].mean()), per[1]))
        times.append(TimeLine("median time per emitter", float(np.median(per[0])), per[1]))
    else:
        times.append(TimeLine("time per emitter", None, f"no {C.DURATION!r} or {C.TIME!r}"))
    return times


def _total_time(table: SurveyTable) -> TimeLine:
    if _finite(table, C.TIME):
        return TimeLine("total survey time", float(np.nanmax(table.numbers[C.TIME])),
                        f"last {C.TIME}")
    if _finite(table, C.DURATION):
        return TimeLine("total survey time", float(np.nansum(table.numbers[C.DURATION])),
                        f"sum of {C.DURATION}")
    return TimeLine("total survey time", None, f"no {C.TIME!r} or {C.DURATION!r} column")


def _scan_time(table: SurveyTable, cmap: CoarseMap | None) -> TimeLine:
    if cmap is not None and cmap.scan_time_s is not None:
        return TimeLine("coarse scan time", cmap.scan_time_s, f"map's {C.MAP_SCAN_TIME}")
    scan = table.scan_time_s()
    how = f"'{C.META_SCAN_TIME}' header line" if scan is not None else "not recorded"
    return TimeLine("coarse scan time", scan, how)


def _search_lines(table: SurveyTable, times: list[TimeLine],
                  notes: list[str]) -> list[tuple[str, str]]:
    """The lost-start search's share: (label, value) lines; its time estimate joins ``times``."""
    if not table.has(C.SEARCH_MEASUREMENTS):
        notes.append(f"no {C.SEARCH_MEASUREMENTS!r} column: search statistics skipped")
        return []
    s = table.numbers[C.SEARCH_MEASUREMENTS]
    ok = np.isfinite(s)
    searched = int((s[ok] > 0).sum())
    pct = 100.0 * searched / ok.sum() if ok.sum() else 0.0
    search = [("emitters that needed a search", f"{searched} ({pct:.1f} %)"),
              ("search measurements", f"{int(s[ok].sum())}")]
    if not table.has(C.MEASUREMENTS):
        notes.append(f"no {C.MEASUREMENTS!r} column: search time not estimated")
        return search
    m = table.numbers[C.MEASUREMENTS]
    both = ok & np.isfinite(m)
    search.append(("focus measurements", f"{int(m[both].sum())}"))
    if table.has(C.DURATION):
        d = table.numbers[C.DURATION]
        use = both & np.isfinite(d) & ((s + m) > 0)
        est = float(np.sum(d[use] * s[use] / (s[use] + m[use])))
        times.append(TimeLine("search time (estimate)", est,
                              f"{C.DURATION} split by the share of search measurements"))
    return search


def _methods(table: SurveyTable) -> dict[str, int]:
    methods: dict[str, int] = {}
    if table.has(C.METHOD):
        for m in table.text[C.METHOD]:
            key = m or "(empty)"
            methods[key] = methods.get(key, 0) + 1
    return methods


def _fallbacks(table: SurveyTable) -> int | None:
    """How many rows used the fallback method (None without the column)."""
    if not table.has(C.FALLBACK):
        return None
    return sum(1 for f in table.text[C.FALLBACK]
               if f.strip().lower() not in ("", "0", "false", "no", "-", "none", "nan"))
