"""The PyMeasure Procedures: thin experiment wrappers around the hardware loops.

:class:`~.base.FindProcedure` (shared parameters, validation and lifecycle),
:class:`~.focus.FocusProcedure`, :class:`~.track.TrackProcedure` and
:class:`~.survey.SurveyProcedure`; each opens its hardware in ``startup()``, calls one loop of
:mod:`find_plugin.loops` in ``execute()`` and always leaves the stage safe in ``shutdown()``.
"""

from .base import FindProcedure
from .focus import FocusProcedure
from .survey import SurveyProcedure
from .track import TrackProcedure

__all__ = ["FindProcedure", "FocusProcedure", "SurveyProcedure", "TrackProcedure"]
