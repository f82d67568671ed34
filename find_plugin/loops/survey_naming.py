"""Which listed name a survey row may carry when its start error is large or two emitters lie
close: the list's precision as the survey measures it, and a resolved pair's own member.

A list's stated start error (the drift tracker's listing error, one PSF sigma by default) can
be far from the truth: a list from another session may be several sigma off, a fine scan's
candidates a third of a sigma. :class:`StartErrors` keeps the offsets between the corrected
starts and the foci of the latest rows that ended at their own emitter and gives their RMS per
axis: the list's precision, measured.

- Whether another listed name could be a pair's other member (:func:`rival_name`) takes the
  larger of the stated and the measured error (:func:`rival_sd_um`): a list worse than stated
  puts a rival in reach sooner, never later. (Where a focus ended, own, neighbour or
  ambiguous, is judged in the stated error, :func:`~.survey_place.judge_place`: a Gaussian
  of the measured RMS has far heavier tails than starts displaced 3-5 sigma, and made 21 of
  150 right rows "ambiguous" in ``bench survey``'s recovery part, seed 4417, against 6.)
- Naming a resolved pair's members takes the measured one when there is one, else the stated
  one (:func:`naming_sd_um`): a pair 1.5 sigma apart is named from candidates a third of a
  sigma off, and not from starts 4 sigma off (nor, before ten rows measured the list, from a
  list stated one sigma precise). The own member (the one nearer the start) is the
  emitter's only when the other is farther by :data:`~.survey_place.AMBIGUOUS_CHI2` in those
  errors (a likelihood ratio of 49), or when no other listed name could be the other member
  (:func:`rival_name`): otherwise which of the two carries the name is not known.

Which member of a resolved pair a start is (:func:`own_member`) matches each member to a listed
position, the start or another listed emitter: a focus that climbed to a bright listed
neighbour and located the dim own emitter beside it is the dim one's.

Positions in µm; the errors' RMS in normalised units (calibrated PSF sigmas).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable

import numpy as np

from ..core._special import variance_upper_factor
from .survey_place import (
    AMBIGUOUS_CHI2,
    MOVED_OFF_CHI2,
    Place,
    pair_explains_neighbour,
    start_chi2,
)

#: The latest rows at their own emitter whose start offsets measure the list's precision, and
#: the fewest from which it is taken as measured (at its one-sigma upper bound for so few: a
#: pair met among a survey's first ten rows is named from three of them, not from the stated
#: error; ``bench survey`` recovery, seed 7788, its 8th row).
START_ERROR_WINDOW = 30
MIN_START_ERRORS = 3


class StartErrors:
    """The normalised (3,) offsets focus minus corrected start of a survey's latest rows that
    ended at their own emitter (at most :data:`START_ERROR_WINDOW`)."""

    def __init__(self) -> None:
        self._offsets: deque[np.ndarray] = deque(maxlen=START_ERROR_WINDOW)

    def record(self, offset: np.ndarray) -> None:
        """Record one row's normalised offset (non-finite ones are skipped)."""
        u = np.asarray(offset, dtype=float).reshape(3)
        if np.all(np.isfinite(u)):
            self._offsets.append(u)

    def __len__(self) -> int:
        return len(self._offsets)

    def rms(self) -> np.ndarray | None:
        """Return the (3,) RMS offset per axis (normalised) at its one-sigma upper bound for
        the n rows it rests on (the mean square over the chi-square's 16 % quantile over n,
        Wilson-Hilferty: x 1.56 at n = 4, 1.16 at 30), None below :data:`MIN_START_ERRORS`
        rows."""
        n = len(self._offsets)
        if n < MIN_START_ERRORS:
            return None
        mean_square = np.mean(np.square(np.array(self._offsets)), axis=0)
        return np.sqrt(mean_square * variance_upper_factor(n))


def rival_sd_um(start_sd_um, sigma_um, errors: StartErrors) -> np.ndarray:
    """The start error (µm, per axis) a rival listed name is looked for in: the stated one, at
    least one PSF sigma, or the measured one when larger."""
    sigma = np.asarray(sigma_um, dtype=float)
    sd = np.maximum(np.asarray(start_sd_um, dtype=float), sigma)
    rms = errors.rms()
    return sd if rms is None else np.maximum(sd, rms * sigma)


def naming_sd_um(start_sd_um, sigma_um, errors: StartErrors) -> np.ndarray:
    """The start error (µm, per axis) a pair's members are named in: the measured one, or
    without it the stated one (the drift tracker's listing error, one sigma unless a list's
    precision is given), at least a tenth of a PSF sigma."""
    sigma = np.asarray(sigma_um, dtype=float)
    rms = errors.rms()
    sd = np.asarray(start_sd_um, dtype=float) if rms is None else rms * sigma
    return np.maximum(sd, 0.1 * sigma)


def own_member_margin(members_um, own_member: int, start_um, sd_um) -> float:
    """Return how much farther (chi-square in start errors ``sd_um``) the other member of a
    resolved pair (``members_um`` (2, 3) µm) lies from the start than the own one."""
    members = np.asarray(members_um, dtype=float)
    sd = np.asarray(sd_um, dtype=float)
    far = start_chi2(members[1 - own_member], start_um, sd)
    return far - start_chi2(members[own_member], start_um, sd)


def rival_name(members_um, own_member: int, name: str,
               listed: Iterable[tuple[str, np.ndarray]], correction_um, sd_um) -> str:
    """Return the nearest other listed name (``listed``: (name, listed position µm), the
    correction ``correction_um`` added) whose position could be the pair's other member: within
    :data:`~.survey_place.MOVED_OFF_CHI2` of it in start errors ``sd_um`` ("" if none)."""
    other = np.asarray(members_um, dtype=float)[1 - own_member]
    corr = np.asarray(correction_um, dtype=float)
    sd = np.asarray(sd_um, dtype=float)
    best = ("", MOVED_OFF_CHI2)
    for listed_name, q in listed:
        d = start_chi2(other, np.asarray(q, dtype=float) + corr, sd)
        if listed_name != name and d < best[1]:
            best = (listed_name, d)
    return best[0]


def member_named(members_um, own_member: int, start_um, sd_um) -> bool:
    """Whether the own member is the start's beyond doubt: the other farther by
    :data:`~.survey_place.AMBIGUOUS_CHI2` (a likelihood ratio of 49)."""
    return own_member_margin(members_um, own_member, start_um, sd_um) >= AMBIGUOUS_CHI2


def member_place(name: str, start_um, shape, own_member: int, correction_um, start_sd_um,
                 listing, sigma_um, errors: StartErrors) -> Place | None:
    """An "ambiguous" verdict for ``name``'s resolved pair (``shape``: its ShapeVerdict, the
    row for member ``own_member``) whose own member is not the corrected start ``start_um``'s
    beyond doubt (:func:`member_named`, in :func:`naming_sd_um`) while another listed name of
    ``listing`` (``near(p, radius_um)``) could be the other member (:func:`rival_name`, in
    :func:`rival_sd_um`); None otherwise."""
    members = shape.members_um
    if member_named(members, own_member, start_um, naming_sd_um(start_sd_um, sigma_um, errors)):
        return None
    sd = rival_sd_um(start_sd_um, sigma_um, errors)
    corr = np.asarray(correction_um, dtype=float)
    reach = float(np.linalg.norm(members[0] - members[1])) + 6.0 * float(np.max(sd))
    rival = rival_name(members, own_member, name, listing.near(members[1 - own_member] - corr,
                                                               reach), corr, sd)
    if not rival:
        return None
    return Place("ambiguous", rival,
                 f"a pair of emitters {shape.fit.separation:.2g} sigma apart whose members "
                 f"its start does not tell apart, and {rival} is listed near the other: which "
                 f"of the two is {name} is not known")


def pair_names_both(start_um, shape, own_member: int, neighbour: str, correction_um,
                    start_sd_um, listing, sigma_um, errors: StartErrors) -> bool:
    """Whether a resolved pair's members (``shape``, the row for ``own_member``) are the own
    start's and the listed ``neighbour``'s emitters beyond doubt:
    :func:`~.survey_place.pair_explains_neighbour` with a margin of
    :data:`~.survey_place.AMBIGUOUS_CHI2` in the errors the members are named in
    (:func:`naming_sd_um`)."""
    members = shape.members_um
    corr = np.asarray(correction_um, dtype=float)
    sd = rival_sd_um(start_sd_um, sigma_um, errors)
    reach = float(np.linalg.norm(members[0] - members[1])) + 6.0 * float(np.max(sd))
    listed = [q for n, q in listing.near(members[1 - own_member] - corr, reach) if n == neighbour]
    return bool(listed) and pair_explains_neighbour(
        members, own_member, start_um, listed[0] + corr,
        naming_sd_um(start_sd_um, sigma_um, errors), margin=AMBIGUOUS_CHI2)


#: A listed neighbour farther than this from a pair's member (lateral, calibrated sigmas,
#: squared) is no listing of it: the member is unlisted, at this cost (a scan's candidate lies
#: within a third of a sigma of its emitter, a list's entry within about one and a half).
UNLISTED_CHI2 = 4.0


def own_member(members_um, start_um, neighbours_um, sigma_um) -> int:
    """Which member (0 or 1) of a resolved pair (``members_um`` (2, 3) µm) the start
    ``start_um`` is: the one matched to it when the other is matched to the nearest listed
    neighbour (``neighbours_um`` (k, 3) µm, or None) or left unlisted (:data:`UNLISTED_CHI2`),
    the summed squared distances (calibrated sigmas ``sigma_um``) least. Without a listed
    neighbour near either member: the nearer the start. (A focus that climbed to a bright
    listed neighbour and found the dim own emitter beside it is the dim one's.)"""
    sigma = np.asarray(sigma_um, dtype=float)
    members = np.asarray(members_um, dtype=float)
    to_start = np.sum(((members - np.asarray(start_um, dtype=float)) / sigma) ** 2, axis=1)
    listed = np.full(2, UNLISTED_CHI2)
    if neighbours_um is not None and len(neighbours_um):
        nb = np.asarray(neighbours_um, dtype=float).reshape(-1, 3)
        lateral = (members[:, None, :2] - nb[None, :, :2]) / sigma[:2]
        listed = np.minimum(np.sum(lateral**2, axis=2).min(axis=1), UNLISTED_CHI2)
    return int(np.argmin(to_start + listed[::-1]))
