"""``bench survey``'s close-pair part: a drift-free field where 40 % of the emitters sit in
close pairs 0.3-2 lateral sigmas apart, discovered and surveyed; per separation, how often both
members are focused and named, and how often a row says "pair", each with its Wilson 95 %
interval (see :mod:`.survey`). The full field is large enough that the pairs at least one
lateral sigma apart number about 50 (a rate of 90 % is then told from 70 %)."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from ..loops import columns as C
from ..loops.discover import discover
from ..loops.options import DiscoverOptions
from ..loops.survey import DEFAULT_METHOD
from .metrics import wilson
from .survey_rig import SCAN_MARGIN_UM, open_field, run_listed_survey, user_calibration
from .survey_score import claims, final_um, near, over_claim, zones_of

#: the pair field's separation bins (lateral PSF sigmas)
PAIR_BINS = ((0.3, 0.6), (0.6, 1.0), (1.0, 1.5), (1.5, 2.0))
#: the pairs the goal is about: at least this many lateral sigmas apart
RESOLVABLE_SIGMAS = 1.0
#: the field: emitters and the side of its square (µm), full and quick; the full one keeps the
#: quick one's density (~0.1 emitters per µm²) on 66 x 66 µm: 88 pairs, ~52 of them >= 1 sigma
FULL_FIELD, QUICK_FIELD = (440, 66.0), (30, 20.0)
#: the field's lower corner (µm, x and y): inside the stage's 0-100 µm travel with the margin
FIELD_CORNER_UM = 17.0


def run_pairs(seed: int, out_dir: Path, *, quick: bool = False, method: str = DEFAULT_METHOD,
              pixel_um=(0.30, 0.25), dwell_s: float = 3e-3) -> dict:
    """Discover and survey a drift-free field rich in close pairs (0.3-2 sigma apart); score
    each pair by whether both members were focused and named (two rows claiming focused, one
    in each member's zone), and the survey's claims."""
    from ..sim.scenarios import field_scenario

    n, side = QUICK_FIELD if quick else FULL_FIELD
    c = FIELD_CORNER_UM
    region_xy = ((c, c + side), (c, c + side))
    scenario = field_scenario(seed + 500, n_emitters=n, region_um=region_xy,
                              close_pair_fraction=0.4, close_pair_sigmas=(0.3, 2.0),
                              drift_nm_per_s=0.0, random_walk_nm_per_sqrt_s=0.0)
    m = SCAN_MARGIN_UM
    region = (region_xy[0][0] - m, region_xy[1][0] - m, region_xy[0][1] + m,
              region_xy[1][1] + m)
    hw = open_field(scenario, seed)
    wall = time.monotonic()
    try:
        scope = hw.microscope
        found = discover(hw.stage, hw.counter, user_calibration(seed), DiscoverOptions(
            region_um=region, z_um=50.0, pixel_um=pixel_um, dwell_s=dwell_s, clock=hw.clock))
        done, t0 = run_listed_survey(hw, found.targets, out_dir / "pairs_survey.csv",
                                     {"method": method, "seed": seed}, user_calibration(seed),
                                     method=method, listed_times_s=found.listed_times_s,
                                     follow_drift=False, trace_periods=100,
                                     queue_beside=True)
        rows = done.rows
        claimed, correct = claims(scope, rows, t0, None)
        zones = [(r, zones_of(scope, r[C.FOCUSED_AT] + t0, final_um(r))) for r in rows]
        by_sep = _pair_scores(scope, scenario, zones, t0)
        return {"seed": seed, "method": method, "emitters": n,
                "pairs": len(scenario.close_pairs), "candidates": len(found.targets),
                **by_sep, **over_claim(rows, claimed, correct),
                "pair rows": sum(r[C.OUTCOME] == "pair (unresolved)" for r in rows),
                "resolved pairs": resolved_pairs(rows),
                "wall (s)": time.monotonic() - wall}
    finally:
        hw.close()


def _pair_scores(scope, scenario, zones: list, t0: float) -> dict[str, str]:
    """Per separation bin and for all pairs >= RESOLVABLE_SIGMAS apart: the pairs whose both
    members were focused and named (two rows claiming focused, one in each member's zone), and
    those a row flagged as a pair, as "k/n (Wilson 95 % interval in %)"."""
    sigma = np.asarray(scenario.emitters[0].sigma_um)
    resolvable = f">= {RESOLVABLE_SIGMAS:g} sigma"
    bins: dict = {b: [0, 0, 0] for b in (*PAIR_BINS, resolvable)}  # pairs, named, flagged
    for a, b in scenario.close_pairs:
        d = (scenario.emitters[a].position_um - scenario.emitters[b].position_um) / sigma
        sep = float(np.hypot(d[0], d[1]))
        keys = [k for k in PAIR_BINS if k[0] <= sep < k[1] + 1e-9]
        keys += [resolvable] if sep >= RESOLVABLE_SIGMAS and keys else []
        named, flagged = _both_named(zones, a, b), _flagged(scope, zones, t0, (a, b), sigma)
        for key in keys:
            bins[key][0] += 1
            bins[key][1] += named
            bins[key][2] += flagged
    label = {k: k if isinstance(k, str) else f"{k[0]:g}-{k[1]:g} sigma" for k in bins}
    by_sep = {f"{label[k]}: both focused and named": rate(v[1], v[0]) for k, v in bins.items()}
    by_sep.update({f"{label[k]}: flagged a pair": rate(v[2], v[0]) for k, v in bins.items()})
    return by_sep


def rate(k: int, n: int) -> str:
    """``k`` of ``n`` with the Wilson 95 % interval of the proportion, in %: "9/10 (60-98 %)"."""
    if n == 0:
        return "0/0"
    lo, hi = wilson(k, n)
    return f"{k}/{n} ({100 * lo:.0f}-{100 * hi:.0f} %)"


def resolved_pairs(rows) -> int:
    """The pairs a focused row names a partner of (its row, or an earlier row on the partner's
    peak), each counted once."""
    return len({frozenset((r[C.NAME], r[C.PAIR])) for r in rows
                if r[C.OUTCOME] == "focused" and r[C.PAIR] != "-"})


def _both_named(zones: list, a: int, b: int) -> bool:
    """Two different rows claim "focused", one in member a's zone, one in member b's."""
    on_a = {r[C.NAME] for r, z in zones if a in z and r[C.OUTCOME] == "focused"}
    on_b = {r[C.NAME] for r, z in zones if b in z and r[C.OUTCOME] == "focused"}
    return bool(on_a and on_b and on_a != on_b)


def _flagged(scope, zones: list, t0: float, members: tuple[int, int], sigma) -> bool:
    """A row on either member (or within 1.5 sigma of one) says "pair" (unresolved, or a
    partner named)."""
    return any((members[0] in z or members[1] in z or near(scope, r, t0, members, sigma))
               and (r[C.OUTCOME] == "pair (unresolved)" or r[C.PAIR] != "-")
               for r, z in zones)
