"""Column names, outcome labels and outcome colours of the survey report.

The survey columns mirror :data:`find_plugin.procedures.columns.SURVEY_COLUMNS` (spelled out
here so that the report does not import the procedures, and PyMeasure with them); the planned
columns (issue 12) may be absent from a CSV, older files lack them all. Units sit in
parentheses as in the procedures' columns.
"""

from __future__ import annotations

from collections.abc import Sequence

# -- survey columns (SURVEY_COLUMNS today) ------------------------------------------------
NAME = "Name"
START_X, START_Y, START_Z = "Start x (um)", "Start y (um)", "Start z (um)"
FINAL_X, FINAL_Y, FINAL_Z = "Final x (um)", "Final y (um)", "Final z (um)"
T_FOCUS = "t_focus"  # iterations to first reach the target zone (-1: never)
OUTCOME = "Outcome"
I_MAX = "I_max (cps)"  # counts/s
SNR = "SNR"
REASON = "Reason"

# -- planned columns (issue 12), each possibly absent ------------------------------------------
TIME = "Time (s)"  # survey clock when the emitter finished (s)
DURATION = "Duration (s)"  # time spent on the emitter (s)
DRIFT_X, DRIFT_Y, DRIFT_Z = "Drift x (um)", "Drift y (um)", "Drift z (um)"  # estimate applied
SEARCH_MEASUREMENTS = "Search measurements"  # 0: no search needed
MEASUREMENTS = "Measurements"  # focus measurements
METHOD = "Method"
FALLBACK = "Fallback"

DRIFT_COLUMNS = (DRIFT_X, DRIFT_Y, DRIFT_Z)

#: columns read as numbers (empty cells and "nan" read as NaN); every other column is text
NUMERIC_COLUMNS = frozenset({
    START_X, START_Y, START_Z, FINAL_X, FINAL_Y, FINAL_Z, T_FOCUS, I_MAX, SNR, TIME, DURATION,
    DRIFT_X, DRIFT_Y, DRIFT_Z, SEARCH_MEASUREMENTS, MEASUREMENTS,
})

# -- outcomes ----------------------------------------------------------------------------
FOCUSED = "focused"
NOT_FOCUSED = "not focused"
BLEACHED = "bleached"
LOST = "lost"
NOT_FOUND = "not found"
ERROR = "error"
OUTCOMES = (FOCUSED, NOT_FOCUSED, BLEACHED, LOST, NOT_FOUND, ERROR)
NOT_SURVEYED = "not surveyed"  # a candidate of the map without a survey row

#: outcome -> colour (ColorBrewer Set1, readable on white and on the grey-scale map)
OUTCOME_COLOURS = {
    FOCUSED: "#4daf4a",
    NOT_FOCUSED: "#ff7f00",
    BLEACHED: "#984ea3",
    LOST: "#f781bf",
    NOT_FOUND: "#377eb8",
    ERROR: "#e41a1c",
    NOT_SURVEYED: "#ffff33",
}
OTHER_COLOUR = "#a65628"  # any other outcome label


def outcome_colour(outcome: str) -> str:
    """Return the colour of an outcome label (a fixed one for labels not in OUTCOMES)."""
    return OUTCOME_COLOURS.get(outcome, OTHER_COLOUR)


def ordered_outcomes(labels: Sequence[str]) -> list[str]:
    """Return the distinct labels, the known outcomes first in their canonical order."""
    present = set(labels)
    known = [o for o in (*OUTCOMES, NOT_SURVEYED) if o in present]
    return known + sorted(present.difference(known))

# -- candidates (coarse-scan emitter list) ------------------------------------------------------
CAND_NAME, CAND_X, CAND_Y, CAND_Z = "name", "x_um", "y_um", "z_um"
CAND_RATE, CAND_EDGE, CAND_CLOSE_PAIR = "rate_cps", "edge", "close_pair"

# -- coarse map (.npz) ---------------------------------------------------------------------------
MAP_IMAGE, MAP_X, MAP_Y = "image_cps", "x_um", "y_um"  # (ny, nx) counts/s, (nx,) µm, (ny,) µm
MAP_SCAN_TIME = "scan_time_s"  # optional scalar: the coarse scan's duration (s)
#: a '#' header line of the survey CSV giving the coarse scan's duration, e.g.
#: "#	Coarse scan time: 812.5 s" (the number is read, the unit must be s)
META_SCAN_TIME = "Coarse scan time"
