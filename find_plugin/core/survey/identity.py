"""Whose light did a lost-start search find: the emitter's own, or another emitter's?

A lost-start search (:mod:`.search`) looks for light in shells around an emitter's start and
hands the first confirmed hit to FiND. When the emitter is near its start (a listing error of a
few sigma) that hit is usually its own; when the start is far off (an unfollowed drift of tens of
sigma) the emitter is out of reach and any hit is another emitter that happens to lie within the
searched radius. The position of the hit alone cannot tell the two apart; how often the survey's
searches find anything can. :class:`SearchLedger` keeps the outcome of every search of a survey
and gives an empirical-Bayes probability that a new hit is the own emitter:

- other emitters lie in a thin layer (the sample plane) at the list's lateral density
  ``others_per_sigma2`` (per normalised lateral area: emitters per µm² times sigma_x sigma_y),
  as a Poisson field; a search that reached normalised radius r without a hit before had the
  chance ``p_other(r) = 1 - exp(-density * pi * r**2)`` of meeting one (an upper bound: every
  such emitter is taken as seen, and a normalised ball of radius r as its full lateral disc);
- of the survey's searches, ``K(r)`` found a hit within r (this one included), and other
  emitters explain ``E(r) = sum_i p_other(min(r, reach_i))`` of them (``reach_i``: where search
  i stopped, its hit or its full radius);
- so P(own | a hit within r) = 1 - E(r) / K(r), clipped to [0, 1].

A survey whose searches mostly find something (starts a few sigma off: ``K`` far above ``E``)
gets a probability near 1; one whose searches mostly find nothing (the emitters are out of
reach), one near 0 for every hit, however close, because chance alone gives as many.

Everything in normalised units (offsets over the calibration's per-axis PSF sigma).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

#: Fewest listed positions from which the list's density is estimated; below it the density
#: is taken as unknown (0: every hit is the own emitter, as without the ledger).
MIN_LISTED_FOR_DENSITY = 10


def lateral_density(positions, minimum: int = MIN_LISTED_FOR_DENSITY) -> float:
    """Return the lateral density of a list (per normalised lateral area) from its ``(n, 3)``
    normalised ``positions``: ``(n - 1)`` over the area of their lateral bounding box (the
    unbiased Poisson estimate), or 0 with fewer than ``minimum`` positions or no area."""
    p = np.asarray(positions, dtype=float).reshape(-1, 3)
    p = p[np.all(np.isfinite(p), axis=1)]
    if len(p) < max(int(minimum), 2):
        return 0.0
    span = p[:, :2].max(axis=0) - p[:, :2].min(axis=0)
    area = float(span[0] * span[1])
    return (len(p) - 1) / area if area > 0 else 0.0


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
    def for_list(cls, positions) -> SearchLedger:
        """Return an empty ledger for a survey of the ``(n, 3)`` normalised ``positions``."""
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

    def chance_hits(self, radius: float) -> float:
        """Return how many of the recorded searches other emitters would have ended with a hit
        within normalised ``radius``."""
        d = self.others_per_sigma2
        return float(sum(p_other(min(radius, r), d) for r in self.reaches))

    def p_own(self, distance: float) -> float:
        """Return P(own emitter) for a new hit at normalised ``distance`` from its start (this
        hit counted with the recorded ones): 1 - E(r) / K(r) at r = ``distance``."""
        r = float(distance)
        if not math.isfinite(r):
            return 0.0
        if self.others_per_sigma2 <= 0:
            return 1.0
        hits = 1 + sum(1 for r_i, f in zip(self.reaches, self.found, strict=True)
                       if f and r_i <= r)
        expected = self.chance_hits(r) + p_other(r, self.others_per_sigma2)
        return float(min(1.0, max(0.0, 1.0 - expected / hits)))

    def describe(self) -> str:
        """Return the searches so far for people: "12 of 40 searches found light"."""
        return f"{self.hits} of {self.searches} searches found light"
