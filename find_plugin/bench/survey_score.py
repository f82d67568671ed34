"""``bench survey``'s scoring against the simulator's truth (see :mod:`.survey` for the
definitions): the target zone of an emitter where it truly is at a moment, the isolated
emitters, the survey's claims and over-claim, the drift coverage, the emitters a scan could see.
Positions in µm, times in s (the simulated clock).
"""

from __future__ import annotations

import math

import numpy as np

from ..core import TargetZone
from ..loops import columns as C

MATCH_UM = 0.3  # a candidate within this lateral distance of an emitter discovers it
EPS = 0.1


def final_um(row: dict) -> np.ndarray:
    """Where a survey row left the stage (µm)."""
    return np.array([row[C.FINAL_X], row[C.FINAL_Y], row[C.FINAL_Z]], dtype=float)


def in_zone(scope, k: int, t_s: float, position_um: np.ndarray) -> bool:
    """Whether ``position_um`` is in the target zone of emitter ``k``'s true position at ``t_s``."""
    if not (math.isfinite(t_s) and np.all(np.isfinite(position_um))):
        return False
    e = scope.scenario.emitters[k]
    u = (position_um - scope.true_emitter_position_um(k, t_s)) / np.asarray(e.sigma_um)
    return bool(TargetZone(EPS).contains(u))


def zones_of(scope, t_s: float, position_um: np.ndarray) -> list[int]:
    """Return the emitters in whose target zone ``position_um`` lies at ``t_s``."""
    if not (math.isfinite(t_s) and np.all(np.isfinite(position_um))):
        return []
    emitters = scope.scenario.emitters
    pos = np.array([scope.true_emitter_position_um(i, t_s) for i in range(len(emitters))])
    sigma = np.array([e.sigma_um for e in emitters])
    return [int(k) for k in np.flatnonzero(TargetZone(EPS).contains((position_um - pos) / sigma))]


def isolated(scenario, min_sigmas: float = 2.0) -> np.ndarray:
    """Emitters with no other within ``min_sigmas`` (normalised 3D distance): those a confocal
    focus can single out. The field's close pairs (< 1 sigma, the aggregates drop-casting
    leaves) and chance neighbours are not: FiND ends on their combined maximum, which can lie
    outside either member's target zone."""
    pos = np.array([e.position_um for e in scenario.emitters])
    sigma = np.array([e.sigma_um for e in scenario.emitters])
    out = np.ones(len(pos), dtype=bool)
    for k in range(len(pos)):
        d = np.linalg.norm((pos - pos[k]) / sigma[k], axis=1)
        d[k] = np.inf
        out[k] = bool(d.min() >= min_sigmas)
    return out


def pct(k: float, n: float) -> float:
    return 100.0 * k / n if n else math.nan


def claims(scope, rows, t0: float, index: dict[str, int] | None) -> tuple[int, int]:
    """Return (rows the survey calls focused, those truly focused on what they name).

    ``index``: listed name -> emitter (a list survey: a named row must be in its own emitter's
    zone); None or a name not in it (a scan's candidates, a pair partner's row): the row must be
    in the zone of an emitter that no other correct row claims already."""
    claimed = correct = 0
    taken: set[int] = set()
    for r in rows:
        if r[C.OUTCOME] != "focused":
            continue
        claimed += 1
        zones = zones_of(scope, r[C.FOCUSED_AT] + t0, final_um(r))
        k = index.get(r[C.NAME]) if index is not None else None
        hit = [k] if k is not None and k in zones else [] if k is not None else [
            z for z in zones if z not in taken]
        if hit:
            correct += 1
            taken.add(hit[0])
    return claimed, correct


def drift_coverage(scenario, rows, t0: float, listed_at) -> float:
    """% of rows with a stated drift whose truth (``listed_at(name)``: the clock time the
    position was listed) lies within 3 stated sd of it on every axis."""
    inside = n = 0
    for r in rows:
        sd = np.array([r.get(c, math.nan) for c in C.DRIFT_SD_COLUMNS], dtype=float)
        if not np.all(np.isfinite(sd)) or "." in r[C.NAME]:
            continue
        t_start = r[C.TIME] - r[C.DURATION] + t0
        drift = scenario.sample.drift
        truth = drift.offset_um(t_start) - drift.offset_um(listed_at(r[C.NAME]))
        est = np.array([r[c] for c in C.DRIFT_COLUMNS], dtype=float)
        n += 1
        inside += bool(np.all(np.abs(est - truth) <= 3.0 * sd + 1e-9))
    return pct(inside, n)


def over_claim(rows, claimed: int, correct: int) -> dict:
    return {"survey's own focused %": pct(claimed, len(rows)),
            "truly focused %": pct(correct, len(rows)),
            "over-claim (points)": pct(claimed - correct, len(rows)),
            "false claims": claimed - correct}


def scanned_emitters(scope, scan, n: int) -> np.ndarray:
    """Emitters inside the scanned cells when the scan passed them (true positions)."""
    px, py = scan.pixel_um
    lo = np.array([scan.x_um[0] - px / 2, scan.y_um[0] - py / 2])
    hi = np.array([scan.x_um[-1] + px / 2, scan.y_um[-1] + py / 2])
    out = np.zeros(n, dtype=bool)
    for i in range(n):
        t = scan.start_time_s
        for _ in range(3):  # the time the scan passed the emitter's row, iterated
            xy = scope.true_emitter_position_um(i, t)[:2]
            j = int(np.clip(np.rint((xy[1] - scan.y_um[0]) / py), 0, scan.y_um.size - 1))
            col = int(np.clip(np.rint((xy[0] - scan.x_um[0]) / px), 0, scan.x_um.size - 1))
            t = scan.start_time_s + float(scan.times_s[j, col])
        out[i] = bool(np.all(xy >= lo) and np.all(xy <= hi))
    return out


def near(scope, row, t0: float, members, sigma) -> bool:
    """Whether ``row`` ended within 1.5 sigma of either member (its peak is theirs)."""
    t = row[C.FOCUSED_AT] + t0
    if not math.isfinite(t):
        return False
    return any(float(np.linalg.norm((final_um(row) - scope.true_emitter_position_um(k, t))
                                    / sigma)) < 1.5 for k in members)
