"""A survey's rows: the SURVEY_COLUMNS row of one emitter's result, its resolved pair
partner's row and name, and the text of a row for people and for CSV cells.

Positions in µm, rates in counts/s, times in s from the survey's start.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Container, Mapping, Sequence

import numpy as np

from . import columns as C
from .emitters import EmitterTarget
from .outcome import (
    Status,
    count_measurements,
    describe_t_focus,
    format_figure,
    format_rate,
    format_seconds,
)
from .row_names import PARTNER_SUFFIXES
from .survey_emitter import EmitterResult

#: the survey's own logger: a row's line is the survey's
log = logging.getLogger("find_plugin.loops.survey")


def log_row(name: str, row: Mapping) -> None:
    """Log emitter ``name``'s row in one line for people."""
    log.info("survey: emitter %s: %s, t_focus %s%s; the emitter took %s (probe, search, "
             "focus) and %s%s", name, row[C.OUTCOME],
             describe_t_focus(row[C.T_FOCUS_MEASUREMENTS], row[C.T_FOCUS_S]),
             describe_signal(row), count_measurements(row[C.MEASUREMENTS]
                                                      + row[C.SEARCH_MEASUREMENTS]),
             format_seconds(row[C.DURATION]),
             "" if row[C.REASON] == "-" else f"; {row[C.REASON]}")


def clean_text(text: str, limit: int = 200) -> str:
    """Return ``text`` safe for a PyMeasure CSV cell (no commas or newlines, bounded length)."""
    return " ".join(str(text).replace(",", ";").split())[:limit]


def describe_signal(row: Mapping) -> str:
    """Return a survey row's signal for people, each figure rounded to its precision and the
    intensity normalised to the emitter's own I_max (the trace's), not the nominal one:
    "; I_max 242 kcps, SNR 27.9, intensity at focus 0.98 of its own I_max" ("" without an
    I_max)."""
    i_max = row.get(C.I_MAX, math.nan)
    if format_figure(i_max) == "-":
        return ""
    text = f"; I_max {format_rate(i_max)}, SNR {format_figure(row.get(C.SNR))}"
    own = format_figure(row.get(C.INTENSITY_OWN), 2)
    return text + (f", intensity at focus {own} of its own I_max" if own != "-" else "")


def make_row(target: EmitterTarget, res: EmitterResult, *, time_s: float, duration_s: float,
             focused_at_s: float, drift_um, drift_sd_um, method: str, neighbour: str = "",
             pair: str = "", offset_um=(0.0, 0.0, 0.0)) -> dict:
    """The SURVEY_COLUMNS row of ``target``'s result: positions, drift and list offset in µm,
    times in s from the survey's start, I_max in counts/s."""
    focused = res.status == Status.FOCUSED
    return {C.NAME: target.name,
            **_xyz_cells((C.START_X, C.START_Y, C.START_Z), target.position),
            **_xyz_cells((C.FINAL_X, C.FINAL_Y, C.FINAL_Z), res.final_um),
            C.T_FOCUS_MEASUREMENTS: int(res.t_focus_measurements) if focused else -1,
            C.T_FOCUS_S: float(res.t_focus_s) if focused else math.nan,
            C.OUTCOME: str(res.status), C.I_MAX: float(res.i_max),
            C.SNR: float(res.snr), C.INTENSITY_OWN: float(res.intensity_own),
            C.REASON: clean_text(res.reason) or "-",
            C.TIME: float(time_s), C.DURATION: float(duration_s),
            C.FOCUS_DURATION: float(res.focus_s), C.FOCUSED_AT: float(focused_at_s),
            **_xyz_cells((C.DRIFT_X, C.DRIFT_Y, C.DRIFT_Z), drift_um),
            **_xyz_cells((C.DRIFT_SD_X, C.DRIFT_SD_Y, C.DRIFT_SD_Z), drift_sd_um),
            **_xyz_cells(C.LIST_OFFSET_COLUMNS, offset_um),
            **_shape_cells(res, pair),
            C.NEIGHBOUR: clean_text(neighbour) or "-",
            C.SEARCH_MEASUREMENTS: int(res.search_measurements),
            C.SEARCH: clean_text(res.search) or "-", C.MEASUREMENTS: int(res.measurements),
            C.METHOD: clean_text(method) or "-", C.FALLBACK: clean_text(res.fallback) or "-"}


def _xyz_cells(names: Sequence[str], values) -> dict[str, float]:
    """The three cells ``names`` of the (3,) ``values`` (µm), as floats."""
    return {c: float(v) for c, v in zip(names, np.asarray(values, dtype=float), strict=True)}


def _shape_cells(res: EmitterResult, pair: str) -> dict:
    """The pair columns of a row: the shape test's evidence ratio, the partner's name and a
    pair's or blend's separation (normalised sigmas; NaN when not tested or not a pair)."""
    shape = res.shape
    fit = shape.fit if shape is not None else None
    paired = shape is not None and shape.kind in ("pair", "blend", "beside")
    return {C.PAIR_EVIDENCE: float(fit.ratio) if fit is not None else math.nan,
            C.PAIR: clean_text(pair) or "-",
            C.PAIR_SEPARATION: float(fit.separation) if paired and fit is not None
            else math.nan}


def resolved_pair(res: EmitterResult) -> bool:
    return res.focused and res.shape is not None and res.shape.kind == "pair"


def partner_name(name: str, names: Container[str]) -> str:
    """The row name of ``name``'s pair partner: ``name.b`` (``.c``, ... if listed already)."""
    for suffix in PARTNER_SUFFIXES[:-1]:
        if f"{name}.{suffix}" not in names:
            return f"{name}.{suffix}"
    return f"{name}.{PARTNER_SUFFIXES[-1]}"


def partner_row(row: dict, res: EmitterResult, name: str, partner: str) -> dict:
    """The resolved pair partner's row: its fitted position and amplitude (no trace of its own),
    the same times, drift and costs as the own member's row."""
    shape = res.shape
    assert shape is not None and shape.members_um is not None
    other = 1 - res.own_member
    pos = shape.members_um[other]
    out = dict(row)
    out.update({C.NAME: partner, C.FINAL_X: float(pos[0]), C.FINAL_Y: float(pos[1]),
                C.FINAL_Z: float(pos[2]), C.I_MAX: float(shape.amplitudes_cps[other]),
                C.SNR: math.nan, C.INTENSITY_OWN: math.nan, C.PAIR: name,
                C.REASON: clean_text(f"pair partner of {name} (P in zone "
                                     f"{shape.p_in_zone[other]:.3f}); I_max is its fitted "
                                     "amplitude"), C.NEIGHBOUR: "-"})
    return out
