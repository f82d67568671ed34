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

FOCUS_COLUMNS = [ITERATION, ELAPSED, X, Y, Z, RATE, INTENSITY, *SAMPLE_RATES, STEP, IN_ZONE,
                 STATUS, MEASUREMENTS, *ESTIMATE_COLUMNS]

# -- TrackProcedure: one row per iteration ------------------------------------------------
VX, VY, VZ = "Drift x (um/s)", "Drift y (um/s)", "Drift z (um/s)"
REFOCUS = "Refocus count"
TRACK_COLUMNS = [ITERATION, ELAPSED, X, Y, Z, RATE, INTENSITY, VX, VY, VZ, REFOCUS, STATUS]

# -- SurveyProcedure: one summary row per emitter ------------------------------------------
NAME = "Name"
START_X, START_Y, START_Z = "Start x (um)", "Start y (um)", "Start z (um)"
FINAL_X, FINAL_Y, FINAL_Z = "Final x (um)", "Final y (um)", "Final z (um)"
T_FOCUS = "t_focus"  # iterations to first reach the zone (-1: never)
OUTCOME = "Outcome"  # focused / not focused / bleached / lost / not found / error
I_MAX = "I_max (cps)"
SNR = "SNR"
REASON = "Reason"
SURVEY_COLUMNS = [NAME, START_X, START_Y, START_Z, FINAL_X, FINAL_Y, FINAL_Z, T_FOCUS, OUTCOME,
                  I_MAX, SNR, REASON]
