"""Column names, outcome labels and outcome colours of the survey report.

The names are those the loops write (:mod:`find_plugin.loops.columns`, the one set of names;
importing it loads no PyMeasure). Columns added over time (time, drift, search, method)
may be absent from a CSV: older files lack them. Units sit in parentheses as in the
loops' columns.
"""

from __future__ import annotations

from collections.abc import Sequence

from ..loops import columns as _L
from ..loops.outcome import Status as _Status

# -- survey columns ------------------------------------------------------------------------
NAME = _L.NAME
START_X, START_Y, START_Z = _L.START_X, _L.START_Y, _L.START_Z
FINAL_X, FINAL_Y, FINAL_Z = _L.FINAL_X, _L.FINAL_Y, _L.FINAL_Z
# t_focus: the focus run's measurements up to and including the iteration first in the target
# zone (-1: never) and the seconds from its start to then (absent from files written before)
T_FOCUS_MEASUREMENTS = _L.T_FOCUS_MEASUREMENTS
T_FOCUS_S = _L.T_FOCUS_S
#: what older files have instead: t_focus in iterations (not comparable across methods: one
#: measurement for ml-placed, seven for FiND-6), read as text and not shown
LEGACY_T_FOCUS_ITERATIONS = _L.LEGACY_T_FOCUS_ITERATIONS
OUTCOME = _L.OUTCOME
I_MAX = _L.I_MAX  # counts/s
SNR = _L.SNR
REASON = _L.REASON

# -- columns added later, each possibly absent ----------------------------------------------
TIME = _L.TIME  # survey clock when the emitter finished (s)
DURATION = _L.DURATION  # time spent on the emitter (s)
FOCUSED_AT = _L.FOCUSED_AT  # survey clock when the emitter was focused (s; newer files)
FOCUS_DURATION = _L.FOCUS_DURATION  # "Focus time (s)": how long the focusing took (s)
LEGACY_FOCUS_TIME = _L.LEGACY_FOCUS_TIME  # in older files: the moment focused
INTENSITY_OWN = _L.INTENSITY_OWN  # intensity at focus over the emitter's own I_max
legacy_focus_time = _L.legacy_focus_time  # header -> its "Focus time (s)" is the moment
DRIFT_X, DRIFT_Y, DRIFT_Z = _L.DRIFT_X, _L.DRIFT_Y, _L.DRIFT_Z  # the drift since listing (µm)
SEARCH_MEASUREMENTS = _L.SEARCH_MEASUREMENTS  # 0: no search needed
SEARCH = _L.SEARCH  # why a search ran and how it ended
MEASUREMENTS = _L.MEASUREMENTS  # focus measurements
METHOD = _L.METHOD
FALLBACK = _L.FALLBACK

DRIFT_COLUMNS = _L.DRIFT_COLUMNS
DRIFT_SD_COLUMNS = _L.DRIFT_SD_COLUMNS  # the drift estimate's standard deviation (µm)

#: columns read as numbers (empty cells and "nan" read as NaN); every other column is text
NUMERIC_COLUMNS = frozenset(set(_L.SURVEY_COLUMNS) - _L.SURVEY_TEXT_COLUMNS)
TEXT_COLUMNS = _L.SURVEY_TEXT_COLUMNS

# -- outcomes ----------------------------------------------------------------------------
FOCUSED = _Status.FOCUSED.value
NOT_FOCUSED = _Status.NOT_FOCUSED.value
BLEACHED = _Status.BLEACHED.value
LOST = _Status.LOST.value
NOT_FOUND = _Status.NOT_FOUND.value
ERROR = _Status.ERROR.value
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
CAND_NAME, CAND_X, CAND_Y, CAND_Z = _L.CAND_NAME, _L.CAND_X, _L.CAND_Y, _L.CAND_Z
CAND_RATE, CAND_EDGE, CAND_CLOSE_PAIR = _L.CAND_RATE, _L.CAND_EDGE, _L.CAND_CLOSE_PAIR

# -- coarse map (.npz) ---------------------------------------------------------------------------
MAP_IMAGE, MAP_X, MAP_Y = _L.MAP_IMAGE, _L.MAP_X, _L.MAP_Y  # (ny, nx) counts/s, (nx,), (ny,) µm
MAP_SCAN_TIME = _L.MAP_SCAN_TIME  # optional scalar: the coarse scan's duration (s)
#: a '#' header line of the survey CSV giving the coarse scan's duration, e.g.
#: "#	Coarse scan time: 812.5 s" (the number is read, the unit must be s)
META_SCAN_TIME = _L.META_SCAN_TIME
