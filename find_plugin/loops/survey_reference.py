"""A survey's drift follower fed: each focused emitter's offset (:func:`feed_follower`), and the
reference emitter re-focused every ``reference_interval_s`` (:func:`check_reference`; one no
longer focused is dropped). Positions in µm, times in s.
"""

from __future__ import annotations

import logging

import numpy as np

from ..core import Calibration
from .emitters import EmitterTarget
from .recovery import InstrumentFault
from .safety import SafeCounter, SafeStage, ServoOff, halt_quietly
from .survey_emitter import EmitterResult, EmitterSettings, survey_emitter
from .survey_outcome import ReferenceCheck, SurveyOutcome
from .survey_state import DriftFollower

log = logging.getLogger(__name__)

#: Exceptions that stop a survey (hardware state), as opposed to an emitter's failure.
HARDWARE_FAULTS = (InstrumentFault, ServoOff)


def feed_follower(follower: DriftFollower, target: EmitterTarget, res: EmitterResult,
                  place: str, listed_time_s: float | None,
                  reference_interval_s: float | None) -> None:
    """Offer a focused (or moved-off: ``place``, the verdict's kind) position's offset to the
    drift follower; the first focused emitter becomes the reference when references are
    re-focused (every ``reference_interval_s``; None: never)."""
    if not (res.focused or place == "moved off"):
        return
    # a moved-off offset is offered too: the tracker's gate rejects it, or takes it with
    # others that agree as a jump of the sample
    update = follower.observe(res.focus_time_s, target.position, res.final_um, listed_time_s)
    if update is not None and not update.accepted:
        log.info("survey: %s offset %s µm not taken as drift (%s)", target.name,
                 np.round(res.final_um - target.position, 3).tolist(), update.status)
    if reference_interval_s is not None and follower.reference is None:
        follower.set_reference(target.name, res.focus_time_s, res.final_um)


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
