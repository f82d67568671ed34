"""An emitter a scan's list missed, found beside a focused one, queued as a target of its own.

A coarse scan merges two emitters into one candidate when their peaks lie close in the map (two
lateral sigmas apart and one of them an axial sigma or more out of the scan's plane: the map sees
one blurred spot). The survey focuses the candidate on one of the two; its shape test
(:mod:`.survey_pair`) then locates the focused emitter *beside* a second one (verdict "beside"),
whose position the fit estimates (or, held at the fit's bound, a start towards it). When no
listed target and no earlier row's peak lies there, that second emitter is nobody's:
:func:`beside_target` makes it a target, named ``<candidate>.n``, listed where the fit put it
in the candidate's frame (the candidate's listed time, its drift correction taken off). The
survey focuses it after the list like any other: its own focus, check, shape test and naming,
so that a focus which climbs back to the candidate's peak ends as the candidate's neighbour or
"same peak as" its row, never a second claim.

Only for a list from a scan (:attr:`~.options.SurveyOptions.queue_beside`): a user's list names
what the user wants measured. Positions in µm, times in s.
"""

from __future__ import annotations

import logging

import numpy as np

from .emitters import EmitterTarget
from .row_names import QUEUED_SUFFIX
from .survey_listing import SurveyListing

log = logging.getLogger(__name__)

#: A fitted neighbour within this many lateral sigmas of a listed target is that target.
LISTED_REACH = 1.5
#: The neighbour's fitted amplitude must be at least this share of the focused emitter's: a
#: dimmer "neighbour" is more likely the PSF's own non-Gaussian tail than an emitter.
MIN_SHARE = 0.25
#: The suffix of a queued target's name (after the candidate's).
SUFFIX = QUEUED_SUFFIX


def beside_target(name: str, shape, listed_time_s: float | None, correction_um,
                  listing: SurveyListing, sigma_um, stage=None) -> list[EmitterTarget]:
    """The target to queue (none or one) for the neighbour of a "beside" ``shape`` verdict of
    emitter ``name``.

    ``shape``: the :class:`~.survey_pair.ShapeVerdict` (or None); ``listed_time_s``: when
    ``name``'s position was listed (s; None: at the survey's reference time) and
    ``correction_um`` its start's drift correction (the listing's positions plus it are where
    the emitters are now): the queued target is listed in the same frame, at the same time
    (its start, peaks and neighbours then compare with theirs);
    ``sigma_um``: the calibration's sigmas; ``stage``: a
    :class:`~.safety.SafeStage` whose allowed region (:meth:`~.safety.SafeStage.limits_um`)
    the target must lie in (None: no limits). A
    queued target's own neighbours are not queued (one generation)."""
    if shape is None or shape.kind != "beside" or shape.members_um is None or SUFFIX in name:
        return []
    other = 1 - int(shape.near_member)
    amplitudes = np.asarray(shape.amplitudes_cps, dtype=float)
    if not amplitudes[other] >= MIN_SHARE * amplitudes[shape.near_member]:
        return []
    at = np.asarray(shape.members_um[other], dtype=float)
    lower, upper = stage.limits_um() if stage is not None else (-np.inf, np.inf)
    if not (np.all(np.isfinite(at)) and np.all(at >= lower) and np.all(at <= upper)):
        return []
    as_listed = at - np.asarray(correction_um, dtype=float)
    reach = LISTED_REACH * float(np.max(np.asarray(sigma_um, dtype=float)[:2]))
    if any(listed != name for listed, _ in listing.near(as_listed, reach)):
        return []  # listed already: that target's own row
    if listing.peaks.same_peak(at, correction_um, sigma_um):
        return []  # an earlier row ended on it
    found = EmitterTarget(_free_name(name, listing), tuple(float(v) for v in as_listed),
                          listed_time_s=listed_time_s)
    log.info("survey: %s: an unlisted emitter located beside it, queued as %s at %s µm", name,
             found.name, np.round(at, 3).tolist())
    return [found]


def queued_from(name: str) -> str:
    """The candidate a queued target ``<candidate>.n`` (``.n2``, ...) was found beside ("" for
    any other name). That candidate's row has ended on its own peak, which explains its listed
    position: a queued focus is judged against that peak, not the listing (which a merged
    candidate has between the two emitters)."""
    head, dot, tail = name.rpartition(SUFFIX)
    return head if dot and head and (tail == "" or tail.isdigit()) else ""


def _free_name(name: str, listing: SurveyListing) -> str:
    """``<name>.n``, or ``<name>.n2``, ... when listed already."""
    k = 1
    while f"{name}{SUFFIX}{k if k > 1 else ''}" in listing:
        k += 1
    return f"{name}{SUFFIX}{k if k > 1 else ''}"
