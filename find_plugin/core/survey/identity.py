"""Whose light did a lost-start search find: the emitter's own, or another emitter's?

A lost-start search (:mod:`.lost_start`) looks for light in shells around an emitter's start and
hands the first confirmed hit to FiND. When the emitter is near its start (a listing error of a
few sigma) that hit is usually its own; when the start is far off (an unfollowed drift of tens of
sigma) the emitter is out of reach and any hit is another emitter that happens to lie within the
searched radius. The position of the hit alone cannot tell the two apart; how often the survey's
searches find anything can. :class:`SearchLedger` keeps the outcome of every search of a survey
and gives an empirical-Bayes probability that a new hit is the own emitter:

- other emitters lie in a thin layer (the sample plane) at the list's lateral density
  ``others_per_sigma2`` (per normalised lateral area: emitters per µm² times sigma_x sigma_y),
  as a Poisson field; a search that reached normalised radius r had the chance
  ``p_other(r + DETECTION_MARGIN)`` of meeting one before its end, where
  ``p_other(r) = 1 - exp(-density * pi * r**2)`` (its last shell sees emitters up to
  :data:`DETECTION_MARGIN` beyond it; every such emitter is taken as seen, and a normalised ball
  as its full lateral disc: an upper bound);
- of the survey's latest :data:`WINDOW` searches (this one included), ``K`` found light, and
  other emitters explain ``E = sum_i p_other(reach_i + DETECTION_MARGIN)`` of those hits
  (``reach_i``: where search i stopped, its hit or its full radius); only the latest, because
  how far the starts are off changes during a survey (an unfollowed drift carries the
  emitters out of reach);
- so P(own | a hit) = 1 - E / K, clipped to [0, 1]: the share of the survey's hits that chance
  does not explain.

A survey whose searches mostly find something (starts a few sigma off: ``K`` far above ``E``)
gets a probability near 1; one whose searches mostly find nothing (the emitters are out of
reach), one near 0 for every hit, however close, because chance alone gives as many. The hit's
distance enters only through its reach: the distances of a survey's own emitters are whatever
its starts' errors make them (a shell 3-5 sigma out, for starts displaced by that much), so
no distribution of them is assumed.

Everything in normalised units (offsets over the calibration's per-axis PSF sigma).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

#: The searches that count: the survey's latest this many (ten: a regime change, such as the
#: emitters drifting out of the searches' reach, shows within ten searches; ten searches that
#: all found light 4 sigma out give a hit P(own) = 0.87 at the survey field's density, 0.0012
#: emitters per normalised area).
WINDOW = 10
#: How far (normalised) beyond a search's last shell its dwells still see an emitter: at 2
#: sigma a point gets exp(-2) = 14 % of the peak, for the dimmest emitters of a survey (25
#: kcps) three times the 1 kcps background in one 10 ms dwell.
DETECTION_MARGIN = 2.0
#: Fewest listed positions from which the list's density is estimated; below it the density
#: is taken as unknown (0: every hit is the own emitter, as without the ledger).
MIN_LISTED_FOR_DENSITY = 10


def lateral_density(positions: Iterable, minimum: int = MIN_LISTED_FOR_DENSITY) -> float:
    """Return the lateral density of a list (per normalised lateral area) from its normalised
    (3,) ``positions`` (any iterable, read once in bounded memory; rows with a non-finite value
    are skipped): ``(n - 1)`` over the area of their lateral bounding box (one point fewer: the
    box's edges sit on the outermost points), or 0 with fewer than ``minimum`` positions or no
    area."""
    n, lo, hi = 0, np.full(2, np.inf), np.full(2, -np.inf)
    for position in positions:
        xy = np.asarray(position, dtype=float).reshape(3)[:2]
        if np.all(np.isfinite(xy)):
            n, lo, hi = n + 1, np.minimum(lo, xy), np.maximum(hi, xy)
    if n < max(int(minimum), 2):
        return 0.0
    area = float(np.prod(hi - lo))
    return (n - 1) / area if area > 0 else 0.0


def p_other(radius: float, density: float) -> float:
    """Return the chance that another emitter (lateral ``density`` per normalised area, a
    Poisson field) lies within normalised ``radius`` of a point."""
    r = max(float(radius), 0.0)
    return 1.0 - math.exp(-max(float(density), 0.0) * math.pi * r * r)


@dataclass
class SearchLedger:
    """The lost-start searches of one survey: where each stopped and whether it found light.

    ``others_per_sigma2``: the lateral density of other emitters (per normalised area, see
    :func:`lateral_density`); 0 means unknown, and every hit is then the own emitter.
    """

    others_per_sigma2: float = 0.0
    reaches: list[float] = field(default_factory=list)
    found: list[bool] = field(default_factory=list)

    @classmethod
    def for_list(cls, positions: Iterable) -> SearchLedger:
        """Return an empty ledger for a survey of the normalised (3,) ``positions`` (any
        iterable, read once)."""
        return cls(lateral_density(positions))

    def record(self, found: bool, reach: float) -> None:
        """Record one search: ``found`` light at normalised distance ``reach`` from the start,
        or (not found) nothing out to ``reach``, its searched radius."""
        r = float(reach)
        if not math.isfinite(r) or r < 0:
            raise ValueError(f"reach must be a finite distance >= 0, got {reach!r}")
        self.reaches.append(r)
        self.found.append(bool(found))

    @property
    def searches(self) -> int:
        """Get the number of searches recorded."""
        return len(self.reaches)

    @property
    def hits(self) -> int:
        """Get the number of recorded searches that found light."""
        return int(sum(self.found))

    def chance_hits(self) -> float:
        """Return how many hits of the latest :data:`WINDOW` searches other emitters explain
        (E)."""
        d = self.others_per_sigma2
        return float(sum(p_other(r + DETECTION_MARGIN, d) for r in self.reaches[-WINDOW:]))

    @property
    def recent_hits(self) -> int:
        """Get the number of the latest :data:`WINDOW` searches that found light (K)."""
        return int(sum(self.found[-WINDOW:]))

    def p_own(self, distance: float) -> float:
        """Return P(own emitter) for a new hit at normalised ``distance`` from its start: 1 - E / K
        over this hit and the latest :data:`WINDOW` - 1 recorded searches."""
        r = float(distance)
        if not math.isfinite(r):
            return 0.0
        if self.others_per_sigma2 <= 0:
            return 1.0
        first = max(0, self.searches - (WINDOW - 1))
        latest = SearchLedger(self.others_per_sigma2, self.reaches[first:], self.found[first:])
        expected = latest.chance_hits() + p_other(r + DETECTION_MARGIN, self.others_per_sigma2)
        return float(min(1.0, max(0.0, 1.0 - expected / (latest.recent_hits + 1))))

    def describe(self) -> str:
        """Return the latest searches for people: "2 of the latest 10 searches found light"."""
        n = min(self.searches, WINDOW)
        return f"{self.recent_hits} of the latest {n} searches found light"
