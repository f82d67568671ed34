"""Where did a survey emitter's focus end: at its own emitter, at a neighbour, or moved off?

A focus climbs whatever peak is nearest; a row may only say "focused" under the emitter's name
when the focus ended where that emitter can be. :class:`ListedPositions` holds every listed
position of the survey (a list's other entries, a scan's other candidates) on a lateral grid,
and :func:`judge_place` compares the final position with

- the emitter's own corrected start, in units of the start's expected error (the listing error
  and the drift prediction's, per axis): beyond :data:`MOVED_OFF_CHI2` (or, after a lost-start
  search, beyond the search's radius) it is "moved off";
- after a lost-start search, the survey's searches so far (a
  :class:`~find_plugin.core.survey.identity.SearchLedger`, kept by :func:`record_search`): a hit
  that other emitters at the list's density explain as well as the own emitter (P(own) below
  :data:`MIN_P_OWN_AFTER_SEARCH`) is "moved off" too, however near the start;
- the other listed positions (corrected by the same drift): ending nearer one of them than the
  own start (in the same units) is "neighbour: <name>", and ending about as near (the
  likelihood ratio of the two below 49) leaves it unknown which of the two it is;
- the peaks earlier rows ended on (:class:`PeakRegistry`): ending on the same peak as an earlier
  row (target zones overlapping, allowing for the drift since) means two listed names under one
  peak, an unresolved pair ("same peak as <name>").

Positions in µm.
"""

from __future__ import annotations

import math
import re
from collections.abc import Collection, Iterable
from dataclasses import dataclass

import numpy as np

from ..core.survey.identity import SearchLedger

#: The chi-square (3 degrees of freedom) of the final position's offset from the own start,
#: over the start's expected error, beyond which a focus is "moved off": P = 1e-6 for a start
#: error as stated (about 5.5 standard deviations).
MOVED_OFF_CHI2 = 30.7
#: After a lost-start search, the focus may end up to the search radius plus this (normalised
#: calibrated sigmas) from the start.
SEARCH_MARGIN = 1.5
#: The focus is this emitter's, not a listed neighbour's, only when the neighbour's chi-square
#: exceeds its own by this: a likelihood ratio of 49 (P(own) >= 0.98 between the two);
#: closer, the row is an unresolved pair of the two names.
AMBIGUOUS_CHI2 = 7.8
#: After a lost-start search, the focus is the emitter's own only when the survey's searches
#: give it at least this probability (:meth:`SearchLedger.p_own`): more than four in five of
#: their hits within that distance are not explained by other emitters at the list's density.
MIN_P_OWN_AFTER_SEARCH = 0.8
#: Lateral grid cell of the listed positions (µm).
CELL_UM = 2.0


#: Two final positions closer than this (normalised, calibrated sigmas) are one peak: the
#: target zones (radius 0.46 for eps = 0.1) of two emitters there overlap.
SAME_PEAK = 0.9


@dataclass(frozen=True)
class Place:
    """The verdict: ``kind`` "own", "neighbour" (``neighbour``: its name), "ambiguous" (as near
    the listed ``neighbour``) or "moved off"; ``reason`` for people; ``margin_chi2``: for a
    neighbour, how much nearer it is than the own start (chi-square in start errors; above
    :data:`AMBIGUOUS_CHI2` the focus is the neighbour's with a likelihood ratio > 49)."""

    kind: str
    neighbour: str = ""
    reason: str = ""
    margin_chi2: float = math.inf

    @property
    def decisive_neighbour(self) -> bool:
        """Whether the focus ended at the listed neighbour beyond doubt (likelihood ratio > 49
        against the own start), not merely nearer it."""
        return self.kind == "neighbour" and self.margin_chi2 > AMBIGUOUS_CHI2


class ListedPositions:
    """Every listed position of a survey (name -> (3,) µm), indexed on a lateral grid."""

    def __init__(self, listed: Iterable[tuple[str, np.ndarray]]) -> None:
        self._cells: dict[tuple[int, int], list[tuple[str, np.ndarray]]] = {}
        for name, pos in listed:
            self.add(name, pos)

    def add(self, name: str, position_um) -> None:
        """Add one named position (µm)."""
        p = np.asarray(position_um, dtype=float)
        self._cells.setdefault(self._cell(p), []).append((name, p))

    @staticmethod
    def _cell(p: np.ndarray) -> tuple[int, int]:
        return int(math.floor(p[0] / CELL_UM)), int(math.floor(p[1] / CELL_UM))

    def near(self, p: np.ndarray, radius_um: float) -> list[tuple[str, np.ndarray]]:
        """Return the listed positions within ``radius_um`` laterally of ``p`` (µm)."""
        cx, cy = self._cell(p)
        k = int(math.ceil(radius_um / CELL_UM))
        out = []
        for ix in range(cx - k, cx + k + 1):
            for iy in range(cy - k, cy + k + 1):
                for name, q in self._cells.get((ix, iy), ()):
                    if math.hypot(q[0] - p[0], q[1] - p[1]) <= radius_um:
                        out.append((name, q))
        return out


def judge_place(name: str, final_um, start_um, correction_um, start_sd_um,
                listed: ListedPositions | None, *, sigma_um, searched_radius: float | None,
                searches: SearchLedger | None = None,
                explained: str | Collection[str] = "") -> Place:
    """Judge where the focus of ``name`` ended.

    ``final_um``: the final position; ``start_um``: its corrected start; ``correction_um``: the
    drift correction applied (added to the other listed positions too); ``start_sd_um`` (3,):
    the start's expected error per axis; ``sigma_um``: the calibration's PSF sigmas;
    ``searched_radius``: the normalised radius of the lost-start search that ran (None: none);
    ``searches``: the survey's earlier searches (None: a hit within the radius is the own
    emitter); ``explained``: a listed name, or names, that are no rivals (their rows have
    ended on their own peaks, which the caller checks as earlier rows'; "" for none).
    """
    final = np.asarray(final_um, dtype=float)
    start = np.asarray(start_um, dtype=float)
    explained = {explained} if isinstance(explained, str) else set(explained)
    sd = np.maximum(np.asarray(start_sd_um, dtype=float), np.asarray(sigma_um, dtype=float))
    own = float(np.sum(((final - start) / sd) ** 2))
    if listed is not None:
        corr = np.asarray(correction_um, dtype=float)
        # nearer in start errors is nearer laterally within the x/y sigma ratio: search wide
        reach = 2.0 * float(np.linalg.norm(final[:2] - start[:2])) + 3.0 * float(np.max(sd[:2]))
        best = None
        for other, q in listed.near(final - corr, reach):
            if other == name or other in explained:
                continue
            d = float(np.sum(((final - q - corr) / sd) ** 2))
            if d < own + AMBIGUOUS_CHI2 and (best is None or d < best[1]):
                best = (other, d)
        if best is not None and best[1] < own:
            return Place("neighbour", best[0],
                         f"ended nearer {best[0]}'s listed position ({math.sqrt(best[1]):.2g} "
                         f"start errors) than its own ({math.sqrt(own):.2g})", own - best[1])
        if best is not None:
            return Place("ambiguous", best[0],
                         f"ended almost as near {best[0]}'s listed position "
                         f"({math.sqrt(best[1]):.2g} start errors) as its own "
                         f"({math.sqrt(own):.2g}): which of the two is not known")
    if searched_radius is not None:
        return _judge_searched(final, start, sigma_um, float(searched_radius), searches)
    if own > MOVED_OFF_CHI2:
        return Place("moved off", reason=f"ended {math.sqrt(own):.2g} start errors from its "
                                         "start: more than drift and listing error explain")
    return Place("own")


def start_chi2(a_um, b_um, sd_um) -> float:
    """Return the chi-square of the offset between two positions (µm) in start errors
    ``sd_um`` (per axis)."""
    return float(np.sum(((np.asarray(a_um, dtype=float) - np.asarray(b_um, dtype=float))
                         / np.asarray(sd_um, dtype=float)) ** 2))


def pair_explains_neighbour(members_um, own_member: int, start_um, neighbour_um,
                            start_sd_um, sigma_um=None, margin: float = 0.0) -> bool:
    """Whether a resolved pair's two members (``members_um`` (2, 3) µm, ``own_member`` the one
    the row is for) explain an "ambiguous" verdict's two listed positions: the own member
    belongs to the own start ``start_um`` and the other to the neighbour's ``neighbour_um``
    (their summed chi-squares in start errors ``start_sd_um``, at least ``sigma_um`` when
    given, lower than the swapped assignment's by ``margin``). Then each listed name has its
    own emitter, and the row is its own member's, not an unknown one of the two."""
    members = np.asarray(members_um, dtype=float)
    sd = np.asarray(start_sd_um, dtype=float)
    if sigma_um is not None:
        sd = np.maximum(sd, np.asarray(sigma_um, dtype=float))
    own, other = members[own_member], members[1 - own_member]
    return start_chi2(own, start_um, sd) + start_chi2(other, neighbour_um, sd) + float(margin) \
        < start_chi2(own, neighbour_um, sd) + start_chi2(other, start_um, sd)


def _judge_searched(final: np.ndarray, start: np.ndarray, sigma_um, searched_radius: float,
                    searches: SearchLedger | None) -> Place:
    """Judge a focus found by a lost-start search: beyond the search's radius it moved off;
    within it, it is the own emitter unless the survey's searches say another is as likely."""
    norm = float(np.linalg.norm((final - start) / np.asarray(sigma_um, dtype=float)))
    if norm > searched_radius + SEARCH_MARGIN:
        return Place("moved off", reason=f"ended {norm:.2g} sigma from its start, beyond the "
                                         f"search's {searched_radius:g} sigma")
    if searches is None:
        return Place("own")
    p_own = searches.p_own(norm)
    if p_own >= MIN_P_OWN_AFTER_SEARCH:
        return Place("own")
    return Place("moved off", reason=f"found by the search {norm:.2g} sigma from its start, "
                                     f"where other emitters of the list's density explain the "
                                     f"survey's hits ({searches.describe()} so far): P(own) "
                                     f"{p_own:.2f}")


#: What a lost-start search's text (the row's Search column) says when it found nothing:
#: "... nothing within 6.0 sigma in 120 measurements" (``SearchResult.describe``).
_NOTHING_WITHIN = re.compile(r"nothing within ([0-9.]+) sigma")


def record_search(searches: SearchLedger, search_text: str, search_measurements: int,
                  final_um, start_um, sigma_um, search_radius: float) -> None:
    """Record one emitter's lost-start search (if one ran: ``search_measurements`` > 0) in
    ``searches``: a hit at the distance (normalised) from the corrected start ``start_um`` to
    where the emitter's focus ended ``final_um`` (µm), or nothing found out to the searched
    radius its ``search_text`` (the row's Search column) states, else ``search_radius``."""
    if int(search_measurements) <= 0:
        return
    nothing = _NOTHING_WITHIN.search(str(search_text))
    if nothing is not None:
        searches.record(False, float(nothing.group(1)))
        return
    offset = (np.asarray(final_um, dtype=float) - np.asarray(start_um, dtype=float)) \
        / np.asarray(sigma_um, dtype=float)
    distance = float(np.linalg.norm(offset))
    searches.record(True, distance if math.isfinite(distance) else float(search_radius))


class PeakRegistry:
    """The peaks earlier rows of a survey ended on: (name, final position µm, drift then µm)."""

    def __init__(self) -> None:
        self._peaks = ListedPositions(())

    def add(self, name: str, final_um, drift_um) -> None:
        """Record that ``name``'s row ended at ``final_um`` with the drift ``drift_um`` (µm)."""
        self._peaks.add(name, np.asarray(final_um, dtype=float) - np.asarray(drift_um, dtype=float))

    def near(self, p, radius_um: float) -> list[tuple[str, np.ndarray]]:
        """The (name, position without its drift, µm) of the peaks within ``radius_um``
        laterally of ``p`` (µm, without its drift)."""
        return self._peaks.near(p, radius_um)

    def same_peak(self, final_um, drift_um, sigma_um) -> str:
        """Return the name of an earlier row that ended on the same peak ("" if none)."""
        return same_peak_in(self._peaks, final_um, drift_um, sigma_um)


#: A row claimed focused within this many lateral sigmas of a focus, on another peak, names an
#: emitter that is not that focus's (:func:`claimed_elsewhere`).
CLAIM_REACH = 4.0


def claimed_elsewhere(claims, final_um, drift_um, sigma_um) -> set[str]:
    """The names of earlier rows claimed focused (``claims``: anything with ``near(p,
    radius_um)``, positions without their drift, µm) within :data:`CLAIM_REACH` lateral
    sigmas of ``final_um`` (with the drift ``drift_um``) but not on its peak (farther than
    :data:`SAME_PEAK` calibrated sigmas): those names' emitters are where their rows say, so
    their listed positions are no rivals of a focus that ended here. (Listed 0.8-1.5 sigma
    apart, the second of two emitters' rows is otherwise "pair (unresolved)" after the first
    has focused on its own emitter: bench survey's drift run, seed 7788, E228 beside E375.)"""
    sigma = np.asarray(sigma_um, dtype=float)
    p = np.asarray(final_um, dtype=float) - np.asarray(drift_um, dtype=float)
    return {name for name, q in claims.near(p, CLAIM_REACH * float(sigma[:2].max()))
            if float(np.linalg.norm((p - q) / sigma)) > SAME_PEAK}


def same_peak_in(peaks, final_um, drift_um, sigma_um) -> str:
    """The name of the peak of ``peaks`` (anything with ``near(p, radius_um)``: positions
    without their drift, µm) that a row ending at ``final_um`` with the drift ``drift_um`` is
    on: the nearest within :data:`SAME_PEAK` calibrated sigmas ("" if none)."""
    sigma = np.asarray(sigma_um, dtype=float)
    p = np.asarray(final_um, dtype=float) - np.asarray(drift_um, dtype=float)
    best = ("", SAME_PEAK)
    for name, q in peaks.near(p, SAME_PEAK * float(sigma[:2].max())):
        d = float(np.linalg.norm((p - q) / sigma))
        if d < best[1]:
            best = (name, d)
    return best[0]
