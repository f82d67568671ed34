"""A survey's reference emitter, re-focused every ``reference_interval_s``: its position feeds
the drift tracker (:mod:`.survey_state`), and one no longer focused is dropped. Positions in
µm, times in s.
"""

from __future__ import annotations

import logging

import numpy as np

from ..core import Calibration
from .recovery import InstrumentFault
from .safety import SafeCounter, SafeStage, ServoOff, halt_quietly
from .survey_emitter import EmitterSettings, survey_emitter
from .survey_outcome import ReferenceCheck, SurveyOutcome
from .survey_state import DriftFollower

log = logging.getLogger(__name__)

#: Exceptions that stop a survey (hardware state), as opposed to an emitter's failure.
HARDWARE_FAULTS = (InstrumentFault, ServoOff)


def check_reference(transit: SafeStage, counter: SafeCounter, calibration: Calibration,
                     settings: EmitterSettings, follower: DriftFollower,
                     result: SurveyOutcome, should_stop, t0: float) -> bool:
    """Re-focus the reference emitter and feed its position to the drift tracker; False when
    stopped. A reference that is no longer focused is dropped (the next focused emitter
    becomes the reference)."""
    ref = follower.reference
    assert ref is not None
    quick = EmitterSettings(**{**settings.__dict__, "trace_periods": 20, "search": False})
    try:
        res = survey_emitter(transit, counter, calibration,
                             follower.reference_start_um(settings.now()), quick, should_stop)
    except HARDWARE_FAULTS:
        raise
    except Exception:  # noqa: BLE001 - a failed reference check is no emitter's failure
        log.exception("survey: re-focusing the reference %s failed; dropped", ref.name)
        halt_quietly(transit)
        follower.reference = None
        return True
    if res is None:
        return False
    if res.focused:
        update = follower.observe_reference(res.focus_time_s, res.final_um)
        verdict = update.status if update is not None else "-"
    else:
        follower.reference, verdict = None, "reference dropped"
    t_check = res.focus_time_s if np.isfinite(res.focus_time_s) else settings.now()
    check = ReferenceCheck(t_check - t0, ref.name, res.final_um, str(res.status), verdict)
    result.reference_checks.append(check)
    log.info("survey: reference %s re-focused (%s, %s)", ref.name, check.outcome, verdict)
    return True
