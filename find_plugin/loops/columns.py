"""CSV column names of the loop records (shared by loops, procedures, windows and readers).

Units sit in parentheses so that PyMeasure (Pint) validates them. Values in unit columns must be
Python float/int (cast numpy scalars with float()).
"""

from __future__ import annotations

AXES = ("x", "y", "z")

# -- FocusProcedure: one row per iteration ------------------------------------------------
ITERATION = "Iteration"
ELAPSED = "Elapsed (s)"
X, Y, Z = "X (um)", "Y (um)", "Z (um)"
RATE = "Rate (cps)"  # count rate at the centre position (counts/s)
INTENSITY = "Intensity"  # normalised, (rate - background) / I_max
SAMPLE_RATES = tuple(f"Rate {sign}{axis} (cps)" for axis in AXES for sign in "+-")
STEP = "Step (um)"
IN_ZONE = "In zone"
STATUS = "Status"
MEASUREMENTS = "Measurements"  # dwells so far (samples and centre measurements)
# a model-based method's emitter estimate, its 1-sigma uncertainty per axis, and the posterior
# probability that the estimate is within the target zone (NaN for methods without one)
EST_X, EST_Y, EST_Z = "Estimate x (um)", "Estimate y (um)", "Estimate z (um)"
EST_SD_X, EST_SD_Y, EST_SD_Z = "Estimate sd x (um)", "Estimate sd y (um)", "Estimate sd z (um)"
P_ZONE = "P in zone"
ESTIMATE_COLUMNS = [EST_X, EST_Y, EST_Z, EST_SD_X, EST_SD_Y, EST_SD_Z, P_ZONE]
# a method that places one sample per iteration (no centre, no ±delta stencil): where that
# sample was measured and its rate (NaN for the six-point methods, whose samples are the
# Rate ±x/y/z columns around X, Y, Z)
SAMPLE_X, SAMPLE_Y, SAMPLE_Z = "Sample x (um)", "Sample y (um)", "Sample z (um)"
SAMPLE_RATE = "Sample rate (cps)"
SAMPLE_COLUMNS = [SAMPLE_X, SAMPLE_Y, SAMPLE_Z, SAMPLE_RATE]

FALLBACK = "Fallback"  # why a model-based method fell back to the six-point step ("-": it did not)

FOCUS_COLUMNS = [ITERATION, ELAPSED, X, Y, Z, RATE, INTENSITY, *SAMPLE_RATES, STEP, IN_ZONE,
                 STATUS, MEASUREMENTS, *ESTIMATE_COLUMNS, *SAMPLE_COLUMNS, FALLBACK]

# -- TrackProcedure: one row per iteration ------------------------------------------------
VX, VY, VZ = "Drift x (um/s)", "Drift y (um/s)", "Drift z (um/s)"
REFOCUS = "Refocus count"
TRACK_COLUMNS = [ITERATION, ELAPSED, X, Y, Z, RATE, INTENSITY, VX, VY, VZ, REFOCUS, STATUS]

# -- SurveyProcedure: one summary row per emitter ------------------------------------------
NAME = "Name"
START_X, START_Y, START_Z = "Start x (um)", "Start y (um)", "Start z (um)"  # as listed
FINAL_X, FINAL_Y, FINAL_Z = "Final x (um)", "Final y (um)", "Final z (um)"
# t_focus, the cost of reaching the target zone, in the units a user can compare across
# methods (an iteration is one measurement for ml-placed, seven for FiND-6): the dwells counted
# up to and including the iteration first in zone (-1: never), and the seconds from the start
# of the focus run to then (NaN: never). A survey counts from the start of the emitter's
# (last) focus run: its probe, search, transit and trace are in Measurements / Duration.
T_FOCUS_MEASUREMENTS = "t_focus measurements"  # no "(unit)": Pint has no unit "measurements"
T_FOCUS_S = "t_focus (s)"
#: the column files written before these two had: t_focus in ITERATIONS (never written now;
#: readers take a file that has only this one as one without t_focus)
LEGACY_T_FOCUS_ITERATIONS = "t_focus"
OUTCOME = "Outcome"  # focused / not focused / bleached / lost / not found / error
I_MAX = "I_max (cps)"
SNR = "SNR"
REASON = "Reason"
# time, drift following and lost-start search (older CSVs lack them)
TIME = "Time (s)"  # survey clock when the emitter's row was complete (s from the survey start)
DURATION = "Duration (s)"  # time spent on the emitter: transit, search, focus, trace (s)
# how long the focusing took, and when (older files have only "Focus time (s)", and it held
# the moment, not the duration: readers take it as FOCUSED_AT)
#: seconds the emitter's focus runs took (their start to their final check; a second run after a
#: search adds its own), not its probe, search, transit or trace
FOCUS_DURATION = "Focus time (s)"
#: survey clock (s from the survey start) the final position refers to: the mean time of the
#: centre positions averaged into it, or a model-based method's last measurement; the drift is
#: measured then
FOCUSED_AT = "Focused at (s)"
#: in a file without FOCUSED_AT, the column of this name is the moment (FOCUSED_AT)
LEGACY_FOCUS_TIME = "Focus time (s)"
#: the intensity at focus (the focus run's last rate above background) as a fraction of the
#: emitter's own I_max (the trace's), not of the calibration's nominal one; no "(unit)"
INTENSITY_OWN = "Intensity of own I_max"
# the estimated drift since the position was listed (µm): start = listed + drift + list offset
DRIFT_X, DRIFT_Y, DRIFT_Z = "Drift x (um)", "Drift y (um)", "Drift z (um)"
DRIFT_COLUMNS = (DRIFT_X, DRIFT_Y, DRIFT_Z)
SEARCH_MEASUREMENTS = "Search measurements"  # dwells of the lost-start search (0: no search)
SEARCH = "Search"  # why a search ran and how it ended ("-": none)
# MEASUREMENTS ("Measurements", above): dwells at the emitter outside the search and the trace
METHOD = "Method"  # the focusing method's registered name
# FALLBACK ("Fallback", above): why the method fell back to the six-point step
#: the listed positions' common offset the start was corrected by (µm; for a scan, the
#: emitters' mean depth off the scan plane): start = listed + drift + list offset
LIST_OFFSET_X, LIST_OFFSET_Y, LIST_OFFSET_Z = ("List offset x (um)", "List offset y (um)",
                                               "List offset z (um)")
LIST_OFFSET_COLUMNS = (LIST_OFFSET_X, LIST_OFFSET_Y, LIST_OFFSET_Z)
#: the estimated drift's standard deviation at the emitter's start (µm)
DRIFT_SD_X, DRIFT_SD_Y, DRIFT_SD_Z = "Drift sd x (um)", "Drift sd y (um)", "Drift sd z (um)"
DRIFT_SD_COLUMNS = (DRIFT_SD_X, DRIFT_SD_Y, DRIFT_SD_Z)
#: the shape test's evidence for two emitters (2 ln likelihood ratio; NaN: not tested)
PAIR_EVIDENCE = "Pair evidence"
#: the other member's row name of a close pair ("-": none found)
PAIR = "Pair"
#: a close pair's fitted lateral separation (PSF sigmas; NaN: no pair)
PAIR_SEPARATION = "Pair separation (sigma)"
#: the other listed emitter the focus ended at ("-": none)
NEIGHBOUR = "Neighbour"
SURVEY_COLUMNS = [NAME, START_X, START_Y, START_Z, FINAL_X, FINAL_Y, FINAL_Z,
                  T_FOCUS_MEASUREMENTS, T_FOCUS_S, OUTCOME, I_MAX, SNR, INTENSITY_OWN, REASON,
                  TIME, DURATION, FOCUS_DURATION, FOCUSED_AT, DRIFT_X, DRIFT_Y, DRIFT_Z,
                  DRIFT_SD_X, DRIFT_SD_Y, DRIFT_SD_Z, LIST_OFFSET_X, LIST_OFFSET_Y,
                  LIST_OFFSET_Z, PAIR_EVIDENCE, PAIR, PAIR_SEPARATION,
                  NEIGHBOUR, SEARCH_MEASUREMENTS, SEARCH, MEASUREMENTS, METHOD, FALLBACK]
#: the survey columns of older files (no INTENSITY_OWN, no FOCUSED_AT; "Focus time (s)" held
#: the moment): a file with exactly these is still read, resumed and appended to in its layout
PREVIOUS_SURVEY_COLUMNS = (
    "Name", "Start x (um)", "Start y (um)", "Start z (um)", "Final x (um)", "Final y (um)",
    "Final z (um)", "t_focus measurements", "t_focus (s)", "Outcome", "I_max (cps)", "SNR",
    "Reason", "Time (s)", "Duration (s)", "Focus time (s)", "Drift x (um)", "Drift y (um)",
    "Drift z (um)", "Search measurements", "Search", "Measurements", "Method", "Fallback")
#: survey columns holding text (the others are numbers)
SURVEY_TEXT_COLUMNS = frozenset({NAME, OUTCOME, REASON, SEARCH, METHOD, FALLBACK, PAIR,
                                 NEIGHBOUR})
#: survey columns holding integers
SURVEY_INT_COLUMNS = frozenset({T_FOCUS_MEASUREMENTS, SEARCH_MEASUREMENTS, MEASUREMENTS})

# -- discovery: the candidate list (an emitter list with extra columns) and the coarse map --
CAND_NAME, CAND_X, CAND_Y, CAND_Z = "name", "x_um", "y_um", "z_um"
CAND_RATE = "rate_cps"  # fitted peak rate above background at the scan plane (counts/s)
CAND_EDGE, CAND_CLOSE_PAIR = "edge", "close_pair"  # 0/1 flags
CAND_SIGNIFICANCE = "significance"  # matched-filter signal in background standard deviations
CAND_X_ERR, CAND_Y_ERR = "x_err_um", "y_err_um"  # Cramér-Rao position errors (µm)
CAND_TIME = "t_s"  # when the scan passed the candidate's peak pixel (s from the scan start)
CANDIDATE_COLUMNS = [CAND_NAME, CAND_X, CAND_Y, CAND_Z, CAND_RATE, CAND_EDGE, CAND_CLOSE_PAIR,
                     CAND_SIGNIFICANCE, CAND_X_ERR, CAND_Y_ERR, CAND_TIME]
# the coarse map (.npz): image (ny, nx) counts/s on x (nx,) and y (ny,) µm
MAP_IMAGE, MAP_X, MAP_Y = "image_cps", "x_um", "y_um"
MAP_SCAN_TIME = "scan_time_s"  # scalar: the coarse scan's duration (s)
MAP_Z = "z_um"  # scalar: the scan plane (µm)
MAP_DWELL = "dwell_s"  # scalar: dwell per pixel (s)
MAP_TIMES = "times_s"  # (ny, nx): when each pixel was counted (s from the scan start)
#: a '#' header line of the survey CSV giving the coarse scan's duration, e.g.
#: "#\tCoarse scan time: 812.5 s" (the number is read, the unit must be s)
META_SCAN_TIME = "Coarse scan time"


def legacy_focus_time(header) -> bool:
    """Return whether the survey file with the column names ``header`` is an older one (no
    FOCUSED_AT column), whose "Focus time (s)" is the moment focused, not a duration."""
    return LEGACY_FOCUS_TIME in header and FOCUSED_AT not in header
