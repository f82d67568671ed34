"""The hardware loops: focus, track, survey and auto-calibrate on any Stage and Counter.

Each loop is a small driver of a registered method's core :class:`~find_plugin.core.Focuser`
behind the motion and detector safety layer (:mod:`.safety`) and the device-free recovery layer
(:mod:`.recovery`); :mod:`.rig` holds their shared setup, iteration and fault ladder,
:mod:`.outcome` the statuses and outcomes, :mod:`.columns` the CSV record format and
:mod:`.emitters` the emitter-list format, :mod:`.options` the one frozen options object each
loop takes, validated when it is made: ``focus(stage, counter, calibration, method, options)``.
Nothing here imports PyMeasure's experiment machinery, Qt or the simulator; scripts call these
functions directly.
The names below are imported from their modules when first used (PEP 562), so a focus run
never imports what only a survey, a track or an auto-calibration needs (their scipy parts).
"""

from __future__ import annotations

import sys
import types
from typing import TYPE_CHECKING

from .._lazy import lazy_attributes

#: name -> the submodule that defines it
_WHERE = {
    "AutoCalibrationError": "autocalibrate",
    "autocalibrate": "autocalibrate",
    "autocalibrate_detailed": "autocalibrate",
    "discover": "discover",
    "focus": "focus",
    "Ending": "outcome",
    "FocusOutcome": "outcome",
    "Status": "outcome",
    "TrackOutcome": "outcome",
    "AutoCalibrationOptions": "options",
    "DiscoverOptions": "options",
    "FocusOptions": "options",
    "RunOptions": "options",
    "SurveyOptions": "options",
    "TrackOptions": "options",
    "FocusError": "rig",
    "DetectorOverload": "safety",
    "MotionRefused": "safety",
    "SafeCounter": "safety",
    "SafeStage": "safety",
    "SurveyOutcome": "survey",
    "survey": "survey",
    "track": "track",
}

__getattr__, __dir__ = lazy_attributes(__name__, _WHERE)

__all__ = [
    "AutoCalibrationError",
    "AutoCalibrationOptions",
    "DiscoverOptions",
    "FocusOptions",
    "RunOptions",
    "SurveyOptions",
    "TrackOptions",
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
    "discover",
    "focus",
    "survey",
    "track",
]

if TYPE_CHECKING:  # the names as static analysers and IDEs see them
    from .autocalibrate import AutoCalibrationError, autocalibrate, autocalibrate_detailed
    from .discover import discover
    from .focus import focus
    from .options import (
        AutoCalibrationOptions,
        DiscoverOptions,
        FocusOptions,
        RunOptions,
        SurveyOptions,
        TrackOptions,
    )
    from .outcome import Ending, FocusOutcome, Status, TrackOutcome
    from .rig import FocusError
    from .safety import DetectorOverload, MotionRefused, SafeCounter, SafeStage
    from .survey import SurveyOutcome, survey
    from .track import track


class _Package(types.ModuleType):
    """This package: ``discover``, ``focus``, ``survey`` and ``track`` stay the functions when their
    submodules are imported (the import system would bind the submodule to its name here), as
    they were when the package imported them eagerly."""

    def __setattr__(self, name: str, value) -> None:
        if _WHERE.get(name) == name and isinstance(value, types.ModuleType):
            return
        super().__setattr__(name, value)


sys.modules[__name__].__class__ = _Package
