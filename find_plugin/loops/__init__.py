"""The hardware loops: focus, track, survey and auto-calibrate on any Stage and Counter.

Each loop is a small driver of a registered method's core :class:`~find_plugin.core.Focuser`
behind the motion and detector safety layer (:mod:`.safety`) and the device-free recovery layer
(:mod:`.recovery`); :mod:`.rig` holds their shared setup, iteration and fault ladder,
:mod:`.outcome` the statuses and outcomes, :mod:`.columns` the CSV record format and
:mod:`.emitters` the emitter-list format. Nothing here imports PyMeasure's experiment machinery,
Qt or the simulator; scripts call these functions directly.
"""

from .autocalibrate import AutoCalibrationError, autocalibrate, autocalibrate_detailed
from .focus import focus
from .outcome import Ending, FocusOutcome, Status, TrackOutcome
from .rig import FocusError
from .safety import DetectorOverload, MotionRefused, SafeCounter, SafeStage
from .survey import SurveyOutcome, survey
from .track import track

__all__ = [
    "AutoCalibrationError",
    "DetectorOverload",
    "Ending",
    "FocusError",
    "FocusOutcome",
    "MotionRefused",
    "SafeCounter",
    "SafeStage",
    "Status",
    "SurveyOutcome",
    "TrackOutcome",
    "autocalibrate",
    "autocalibrate_detailed",
    "focus",
    "survey",
    "track",
]
