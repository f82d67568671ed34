"""The retry of a survey emitter whose first focus climbed to a listed neighbour: where it
starts, when it is worth the time, and when its focus is new evidence. Pure geometry on the
calibration's sigmas; :mod:`.survey` runs the focus and judges it. Positions in µm.
"""

from __future__ import annotations

import math

import numpy as np

from ..core import Calibration
from .shape_verdict import ShapeVerdict
from .survey_place import SAME_PEAK, Place

#: The retry starts from the own start moved this many lateral sigmas away from the peak the
#: first focus ended on (the climb's basin boundary lies between the two emitters).
RETRY_STEP_SIGMAS = 1.0
#: A focus merely nearer a neighbour (not beyond doubt) is retried only while the start's
#: expected error is at most this many lateral sigmas: the drift known, the listing error all
#: of it. (While the drift is still unknown such a focus is mostly the own emitter drifted, and
#: a retry back on its peak only spends the time the drift grows in: a 30-emitter drift field's
#: isolated emitters, 100 % -> 39 % focused with every such retry.)
RETRY_START_SIGMAS = 1.2


def worth_retrying(place: Place, start_sd_um, calibration: Calibration) -> bool:
    """Whether a "neighbour" verdict is retried: beyond doubt
    (:attr:`~.survey_place.Place.decisive_neighbour`) always, merely nearer only within
    :data:`RETRY_START_SIGMAS` of lateral start error ``start_sd_um`` (3,)."""
    sd = calibration.to_normalised(np.asarray(start_sd_um, dtype=float))
    return place.decisive_neighbour or bool(np.all(sd[:2] <= RETRY_START_SIGMAS))


def retry_start_um(begin_um, first_final_um, calibration: Calibration) -> np.ndarray | None:
    """The retry's start: ``begin_um`` moved :data:`RETRY_STEP_SIGMAS` lateral sigmas away
    from where the first focus ended (None when it ended at the start itself)."""
    begin = np.asarray(begin_um, dtype=float)
    away = calibration.to_normalised(begin - np.asarray(first_final_um, dtype=float))[:2]
    norm = float(np.hypot(*away))
    if not norm > 0:
        return None
    return begin + calibration.to_um(np.append(RETRY_STEP_SIGMAS * away / norm, 0.0))


def on_another_peak(final_um, first_final_um, calibration: Calibration) -> bool:
    """Whether the retry ended on another peak than the first focus (farther than
    :data:`~.survey_place.SAME_PEAK` calibrated sigmas): only then is a retry after a
    verdict merely nearer a neighbour new evidence."""
    offset = calibration.to_normalised(np.asarray(final_um, dtype=float)
                                       - np.asarray(first_final_um, dtype=float))
    return bool(np.linalg.norm(offset) > SAME_PEAK)


def refused_peak_again(first: ShapeVerdict | None, retry: ShapeVerdict | None,
                       calibration: Calibration) -> bool:
    """Whether the retry's shape test measured again the peak where the first focus's counts
    showed a third emitter under two (a "blend" refused for a third emitter), its ring
    centred within :data:`~.survey_place.SAME_PEAK` calibrated sigmas of the first's. Such a
    retry is no new evidence: the crowd is the same, and testing it again until a test passes
    is multiple testing (bench survey's pairs part, seed 5531: a dim pair beside a bright
    emitter refused at the first focus, then claimed as one emitter at the pair's blend by the
    retry). A peak refused for anything else may be retried: a dim emitter beside a bright one
    whose members' check missed by a little at the first focus was located, right, by the
    retry (discovery, seed 5821, E137)."""
    if first is None or retry is None or first.kind != "blend":
        return False
    if not math.isfinite(first.third_evidence):
        return False
    if first.focus_um is None or retry.focus_um is None:
        return False
    return not on_another_peak(retry.focus_um, first.focus_um, calibration)


def new_evidence(first_final_um, first_shape: ShapeVerdict | None, final_um,
                 shape: ShapeVerdict | None, decisive: bool, calibration: Calibration) -> bool:
    """Whether a retry (ended at ``final_um`` µm, its shape test ``shape``) is new evidence
    after the first focus: not measured on the peak where the first's counts showed a third
    emitter (:func:`refused_peak_again`) and, unless the first ended at the neighbour beyond
    doubt (``decisive``), on another peak than the first (:func:`on_another_peak`: a first
    focus merely nearer may have been the own emitter, drifted)."""
    if refused_peak_again(first_shape, shape, calibration):
        return False
    return decisive or on_another_peak(final_um, first_final_um, calibration)
