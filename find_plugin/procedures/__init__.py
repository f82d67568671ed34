"""The PyMeasure Procedures: thin experiment wrappers around the hardware loops.

:class:`~.base.FindProcedure` (shared parameters, validation and lifecycle),
:class:`~.focus.FocusProcedure`, :class:`~.track.TrackProcedure` and
:class:`~.survey.SurveyProcedure`; each opens its hardware in ``startup()``, calls one loop of
:mod:`find_plugin.loops` in ``execute()`` and always leaves the stage safe in ``shutdown()``.
Each is imported from its module when first asked for (PEP 562): a focus run does not import
the survey's or the track's procedure (nor what they import).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from .._lazy import lazy_attributes

_WHERE = {"FindProcedure": "base", "FocusProcedure": "focus", "SurveyProcedure": "survey",
          "TrackProcedure": "track"}

__getattr__, __dir__ = lazy_attributes(__name__, _WHERE)

__all__ = ["FindProcedure", "FocusProcedure", "SurveyProcedure", "TrackProcedure"]

if TYPE_CHECKING:
    from .base import FindProcedure
    from .focus import FocusProcedure
    from .survey import SurveyProcedure
    from .track import TrackProcedure
