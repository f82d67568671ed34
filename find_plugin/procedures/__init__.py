"""Procedures: FiND on hardware (focus, track, survey), their PyMeasure Procedures and safety.

Scripts call :func:`focus` (and :func:`~.tracking.track`, :func:`~.survey.survey`); the
PyMeasure Procedures in :mod:`.focus_procedure`, :mod:`.track_procedure` and
:mod:`.survey_procedure` call the same functions. Importing this package does not import
PyMeasure's experiment machinery.
"""

from .focusing import FocusError, FocusOutcome, focus
from .safety import DetectorOverload, MotionRefused, SafeCounter, SafeStage

__all__ = [
    "DetectorOverload",
    "FocusError",
    "FocusOutcome",
    "MotionRefused",
    "SafeCounter",
    "SafeStage",
    "focus",
]
