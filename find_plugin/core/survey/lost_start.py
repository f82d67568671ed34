"""Recover a lost start: search outward in expanding shells until an emitter's light shows.

Everything here is in normalised coordinates (offsets divided by the per-axis PSF sigma), so a
shell is automatically longer along z (sigma_z ~ 3.7 sigma_xy) in µm. Convert an offset ``u``
to µm with ``u * sigma_um`` and add it to the start.

Samples. :func:`shell_offsets` lists the points of a body-centred cubic (BCC) lattice, the
thinnest covering of space by equal balls, sorted by distance from the start: every point within
``max_radius`` lies within ``covering_radius(spacing) = spacing * sqrt(5/12)`` of a sample. The
default spacing makes that 1 normalised unit, where a point sees exp(-1/2) = 61 % of the peak.

Detection. With ``b = background_cps * dwell_s`` expected background counts, a sample "shows
signal" when its counts ``n`` satisfy ``P(Poisson(b) >= n) <= alpha`` (exact Poisson tail).
With confirmation (default) a hit is measured again at the same place and must pass a second test
at ``alpha_2``. For a search of at most ``budget`` measurements the chance that background alone
ends it as "found" is at most ``budget * alpha_1 * alpha_2``; the defaults choose
``alpha_1 = 1 / budget`` (about one wasted confirmation per fruitless search) and
``alpha_2 = false_alarm`` so that this bound is ``false_alarm`` (1e-3). Without confirmation
``alpha_1 = false_alarm / budget``.

Hand-over. A confirmed hit may be on the far flank of a bright emitter (up to ~3 units away,
where FiND barely pulls). With ``refine=True`` the search then climbs the lattice: it measures the
hit's 14 neighbours (its Voronoi cell's faces) and moves to the brightest while that is brighter,
so ``best_offset`` ends on a lattice point next to the emitter, well inside FiND's capture range.
Neighbours are measured outward first and the climb moves at once to one that is brighter by
more than two standard deviations of the difference (first improvement), which keeps it short.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from .. import _validate

#: BCC nearest-neighbour spacing whose covering radius is exactly 1 normalised unit.
DEFAULT_SPACING = math.sqrt(12.0 / 5.0)


def covering_radius(spacing: float) -> float:
    """Return the covering radius of the BCC lattice with nearest-neighbour ``spacing``."""
    return float(_validate.positive("spacing", spacing)) * math.sqrt(5.0 / 12.0)


def _cell(spacing: float) -> float:
    """Cubic cell edge of the BCC lattice with nearest-neighbour distance ``spacing``."""
    return spacing * 2.0 / math.sqrt(3.0)


def shell_offsets(max_radius: float = 6.0, spacing: float = DEFAULT_SPACING, *,
                  include_origin: bool = False) -> np.ndarray:
    """Return BCC lattice offsets (n, 3) covering the ball of ``max_radius``, nearest first.

    Every point u with ``|u| <= max_radius`` is within :func:`covering_radius` of a returned
    offset or of the origin (lattice points out to ``max_radius + covering_radius`` are
    included for that). The
    order is by distance from the origin, then by azimuth and height within a shell. The origin
    (the start itself, already measured) is left out unless ``include_origin``.
    """
    r_max = float(_validate.positive("max_radius", max_radius))
    sp = float(_validate.positive("spacing", spacing))
    a = _cell(sp)
    reach = r_max + covering_radius(sp)
    m = int(math.ceil(reach / a)) + 1
    k = np.arange(-m, m + 1, dtype=float)
    grid = np.stack(np.meshgrid(k, k, k, indexing="ij"), axis=-1).reshape(-1, 3)
    pts = np.vstack([grid, grid + 0.5]) * a
    r = np.linalg.norm(pts, axis=1)
    keep = r <= reach + 1e-9
    if not include_origin:
        keep &= r > 1e-9
    pts, r = pts[keep], r[keep]
    order = np.lexsort((pts[:, 2], np.arctan2(pts[:, 1], pts[:, 0]), np.round(r, 9)))
    return pts[order]


def neighbour_offsets(spacing: float = DEFAULT_SPACING) -> np.ndarray:
    """Return the 14 (8 nearest + 6 second-nearest) BCC neighbour displacements (14, 3)."""
    a = _cell(float(_validate.positive("spacing", spacing)))
    corners = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)]) * a / 2
    faces = np.vstack([np.eye(3), -np.eye(3)]) * a
    return np.vstack([corners, faces])


@lru_cache(maxsize=4096)
def count_threshold(background_counts: float, alpha: float) -> int:
    """Return the least count n with ``P(Poisson(background_counts) >= n) <= alpha``."""
    from scipy import stats
    b = float(background_counts)
    if not np.isfinite(b) or b < 0:
        raise ValueError(f"background_counts must be finite and >= 0, got {background_counts!r}")
    al = float(alpha)
    if not np.isfinite(al) or not 0.0 < al < 1.0:
        raise ValueError(f"alpha must be in (0, 1), got {alpha!r}")
    if b == 0.0:
        return 1
    # isf gives the least k with P(X > k) <= alpha, i.e. P(X >= k + 1) <= alpha
    n = int(stats.poisson.isf(al, b)) + 1
    while n > 1 and stats.poisson.sf(n - 2, b) <= al:  # guard the edge of isf's rounding
        n -= 1
    while stats.poisson.sf(n - 1, b) > al:
        n += 1
    return n


def _scalar(name: str, value, strict: bool) -> float:
    """One finite float, > 0 if ``strict`` else >= 0 (a fast check for the ask/tell loop)."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(v) or v < 0 or (strict and v == 0):
        raise ValueError(f"{name} must be finite and {'>' if strict else '>='} 0, got {value!r}")
    return v


@dataclass(frozen=True)
class Measurement:
    """One measurement of a search: where (normalised), what, and why (``stage``).

    ``stage`` is ``"search"``, ``"confirm"`` or ``"refine"``; ``hit`` whether it passed its
    test (``refine`` measurements are not tested: False).
    """

    offset: np.ndarray
    counts: int
    dwell_s: float
    background_cps: float
    stage: str
    hit: bool

    @property
    def excess_cps(self) -> float:
        """Get the rate above background (counts/s)."""
        return self.counts / self.dwell_s - self.background_cps


class ShellSearch:
    """Ask/tell search for a lost emitter around its start (normalised offsets).

    Parameters
    ----------
    max_radius
        Normalised radius to cover (default 6: starts up to 5 sigma off, with margin).
    spacing
        BCC nearest-neighbour spacing; the default covers within 1 normalised unit.
    budget
        Maximum number of measurements (default: the number of shell samples plus 45, enough for
        a few confirmations and a climb). A smaller budget covers a smaller ball
        (:attr:`searched_radius`).
    false_alarm
        Bound on the chance that background alone ends a search as found (default 1e-3).
    confirm
        Re-measure a hit before believing it (default True).
    refine
        Climb the lattice to the brightest point after a confirmed hit (default True).
    max_climb
        Most climbing moves (each costs at most 14 measurements).

    Use: ``u = s.ask()`` (None when done); measure at ``start + u * sigma_um``; then
    ``s.tell(counts, dwell_s, background_cps)``; repeat. Then :attr:`found` and
    :attr:`best_offset`.
    """

    def __init__(self, max_radius: float = 6.0, spacing: float = DEFAULT_SPACING, *,
                 budget: int | None = None, false_alarm: float = 1e-3, confirm: bool = True,
                 refine: bool = True, max_climb: int = 6) -> None:
        self._offsets = shell_offsets(max_radius, spacing)
        self._spacing = float(spacing)
        self._neighbours = neighbour_offsets(spacing)
        if budget is None:
            budget = len(self._offsets) + 45
        if int(budget) != budget or budget < 1:
            raise ValueError(f"budget must be an integer >= 1, got {budget!r}")
        fa = float(false_alarm)
        if not np.isfinite(fa) or not 0.0 < fa < 1.0:
            raise ValueError(f"false_alarm must be in (0, 1), got {false_alarm!r}")
        if int(max_climb) != max_climb or max_climb < 0:
            raise ValueError(f"max_climb must be an integer >= 0, got {max_climb!r}")
        self.budget = int(budget)
        self.false_alarm = fa
        self.confirm = bool(confirm)
        self.refine = bool(refine)
        self.max_climb = int(max_climb)
        if self.confirm:
            self.alpha_1 = min(0.5, 1.0 / self.budget)
            self.alpha_2 = min(0.5, fa / (self.budget * self.alpha_1))
        else:
            self.alpha_1 = fa / self.budget
            self.alpha_2 = 1.0
        self._next = 0  # next shell sample
        self._pending: tuple[np.ndarray, str] | None = None
        self._queue: list[np.ndarray] = []  # refine points still to measure
        self._status = "searching"
        self._found = False
        self._best: int | None = None  # index into measurements
        self._climbs = 0
        self._covered = 0  # shell samples measured
        self.measurements: list[Measurement] = []

    # -- state -----------------------------------------------------------------------------
    @property
    def status(self) -> str:
        """Get ``searching``, ``confirming``, ``refining``, ``found`` or ``not_found``."""
        return self._status

    @property
    def done(self) -> bool:
        """Return True when the search asks for nothing more."""
        return self._status in ("found", "not_found")

    @property
    def found(self) -> bool:
        """Return True once a hit has been confirmed (or, without confirmation, seen)."""
        return self._found

    @property
    def best_offset(self) -> np.ndarray | None:
        """Get the normalised offset to hand to FiND (None unless found)."""
        if not self._found or self._best is None:
            return None
        return self.measurements[self._best].offset.copy()

    @property
    def n_measurements(self) -> int:
        """Get the number of measurements told so far."""
        return len(self.measurements)

    @property
    def offsets(self) -> np.ndarray:
        """Get the shell samples (n, 3) in the order they are asked."""
        return self._offsets.copy()

    @property
    def searched_radius(self) -> float:
        """Get the radius of the ball fully covered by the shell samples measured so far."""
        if self._covered >= len(self._offsets):
            return float(np.linalg.norm(self._offsets[-1]) - covering_radius(self._spacing))
        r_next = float(np.linalg.norm(self._offsets[self._covered]))
        return max(0.0, r_next - covering_radius(self._spacing))

    # -- ask / tell ------------------------------------------------------------------------
    def ask(self) -> np.ndarray | None:
        """Return the next normalised offset (3,) to measure, or None when done."""
        if self.done:
            return None
        if self._pending is not None:
            return self._pending[0].copy()
        if len(self.measurements) >= self.budget:
            self._finish()
            return None
        if self._status == "searching":
            if self._next >= len(self._offsets):
                self._finish()
                return None
            self._pending = (self._offsets[self._next], "search")
            self._next += 1
        elif self._status == "confirming":
            self._pending = (self.measurements[-1].offset, "confirm")
        elif self._status == "refining":
            if not self._queue:
                self._finish()
                return None
            self._pending = (self._queue.pop(0), "refine")
        return self._pending[0].copy()

    def tell_rate(self, rate_cps: float, dwell_s: float, background_cps: float) -> None:
        """Tell a measured rate (counts/s); it is turned back into counts over ``dwell_s``."""
        rate = _scalar("rate_cps", rate_cps, strict=False)
        dwell = _scalar("dwell_s", dwell_s, strict=True)
        self.tell(int(round(rate * dwell)), dwell, background_cps)

    def tell(self, counts: int, dwell_s: float, background_cps: float) -> None:
        """Tell the counts measured at the offset last asked, over ``dwell_s`` seconds.

        ``background_cps`` is the background + dark rate there (counts/s), known from a longer
        measurement away from emitters.
        """
        n = _counts(counts)
        dwell = _scalar("dwell_s", dwell_s, strict=True)
        bg = _scalar("background_cps", background_cps, strict=False)
        if self._pending is None:
            raise RuntimeError("tell() without a pending ask()")
        offset, stage = self._pending
        self._pending = None
        if stage == "search":
            self._covered += 1
        hit = self._hit(stage, n, bg * dwell)
        self.measurements.append(Measurement(np.array(offset, dtype=float), n, dwell, bg,
                                             stage, hit))
        self._advance(stage, hit, len(self.measurements) - 1)

    # -- internals -------------------------------------------------------------------------
    def _hit(self, stage: str, n: int, b: float) -> bool:
        """Whether ``n`` counts over a background of ``b`` counts are light at this ``stage``."""
        if stage == "search":
            return n >= count_threshold(b, self.alpha_1)
        if stage == "confirm":
            return self.alpha_2 >= 1.0 or n >= count_threshold(b, self.alpha_2)
        return False

    def _advance(self, stage: str, hit: bool, k: int) -> None:
        """The next status after measurement ``k`` of ``stage``."""
        if stage == "search" and hit:
            if self.confirm and self.alpha_2 < 1.0:
                self._status = "confirming"
            else:
                self._confirmed(k)
        elif stage == "confirm":
            if hit:
                self._confirmed(k)
            else:
                self._status = "searching"
        elif stage == "refine":
            self._refine_step(k)

    def _confirmed(self, k: int) -> None:
        self._found = True
        self._best = k
        if self.refine and self.max_climb > 0:
            self._status = "refining"
            self._queue_neighbours(self.measurements[k].offset)
        else:
            self._status = "found"

    def _measured_near(self, u: np.ndarray) -> bool:
        return any(np.linalg.norm(m.offset - u) < 1e-6 for m in self.measurements)

    def _queue_neighbours(self, centre: np.ndarray) -> None:
        """Queue the unmeasured neighbours of ``centre``, outward (away from the start) first."""
        cand = [centre + d for d in self._neighbours if not self._measured_near(centre + d)]
        norm = float(np.linalg.norm(centre))
        outward = centre / norm if norm > 0 else np.zeros(3)
        cand.sort(key=lambda u: -float(np.dot(u - centre, outward)))
        self._queue = cand
        self._round_best = self._best

    def _refine_step(self, k: int) -> None:
        """Climb: move at once to a clearly brighter neighbour, else to the brightest seen."""
        m = self.measurements
        best = m[self._best]
        new = m[k]
        rate_new = new.excess_cps
        rate_best = best.excess_cps
        var = new.counts / new.dwell_s**2 + best.counts / best.dwell_s**2
        clearly = rate_new - rate_best > 2.0 * math.sqrt(max(var, 1e-300))
        if rate_new > rate_best:
            self._best = k
        if clearly and self._climbs < self.max_climb:
            self._climbs += 1
            self._queue_neighbours(new.offset)
            if self._queue:
                return
        if self._queue:
            return
        if self._best != self._round_best and self._climbs < self.max_climb:
            self._climbs += 1
            self._queue_neighbours(m[self._best].offset)
            if self._queue:
                return
        self._finish()

    def _finish(self) -> None:
        self._pending = None
        self._status = "found" if self._found else "not_found"


def _counts(counts) -> int:
    """``counts`` as an int; ValueError unless it is one integer >= 0."""
    try:
        n_f = float(counts)
    except (TypeError, ValueError):
        raise ValueError(f"counts must be one integer >= 0, got {counts!r}") from None
    if not math.isfinite(n_f) or n_f < 0 or n_f != int(n_f):
        raise ValueError(f"counts must be one integer >= 0, got {counts!r}")
    return int(n_f)
