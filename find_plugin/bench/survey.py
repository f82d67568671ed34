"""``find-plugin bench survey``: unattended surveys on the simulator (issue 12 acceptance).

Everything runs through the real drivers (E-727 GCS stage, SR400 counter) and the emulators on
the simulated clock, with the loops a user runs (:func:`~find_plugin.loops.discover.discover`,
:func:`~find_plugin.loops.survey.survey`); the loops only know what the instrument knows. The
simulator's truth is used afterwards, for scoring only:

- **discovery**: the "field" scenario (150 emitters on 40 x 40 µm, 5 nm/s drift), no list
  given: coarse scan, candidates, then a survey of the candidates with drift following. An
  emitter is *discovered* when a candidate lies within 0.3 µm (laterally) of its true position
  at the time the scan passed that candidate; a candidate is *false* when no emitter does; an
  emitter is *focused* when some row's final position lies in the target zone of its true
  position at that row's focus time. The scan covers the field plus 1 µm on every side (the drift
  during the scan is ~0.9 µm per axis); the share discovered is also given over the emitters
  inside the scanned region when the scan passed them.
- **drift**: 500 emitters listed (0.5-2 sigma off) on a 73 x 73 µm field, surveyed over about
  2 simulated hours (a 7 s intensity trace per emitter, the paper's Methods took 30 s) with and
  without drift following; the drift (5 nm/s along (1, 1, 1), 20.8 µm per axis in 2 h, plus a
  1 nm/sqrt(s) random walk) keeps the field (x, y 2.5-75.5 µm at t = 0) inside the 0-100 µm
  travel.
- **recovery**: drift-free field, every start displaced by 3-5 sigma (normalised, random
  direction): the share recovered by the lost-start search and its cost, against no search.
- **pairs**: a drift-free field where 40 % of the emitters sit in close pairs 0.3-2 lateral
  sigmas apart, discovered and surveyed: how often both members of a pair are focused and named
  (by separation), and what the survey claims about the rest.

Every part gives the survey's **over-claim**: the points by which the share of rows the survey
calls "focused" exceeds the share of rows truly focused on what they name (a listed emitter: in
its own target zone; a scan's candidate or a pair partner's row: in the zone of an emitter no
other correct row claims), and the **drift coverage**: the share of rows whose stated drift
(since the position was listed) lies within 3 of its stated standard deviations of the true drift
on every axis.

"Focused" is strict: within the target zone of the listed emitter itself. The fields hold close
pairs (5 % of the emitters, < 1 sigma apart, by design) and chance neighbours, on whose combined
maximum FiND ends; the scores are also given over the *isolated* emitters (no other within 2
normalised sigma), which a confocal focus can single out.
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..core import Calibration, TargetZone
from ..core.methods import is_model_based
from ..loops import columns as C
from ..loops.discover import discover, survey_order
from ..loops.emitters import EmitterTarget
from ..loops.options import DiscoverOptions
from ..loops.survey import DEFAULT_METHOD, survey
from ..loops.survey_csv import SurveyCsv
from .hardware_runs import Condition, user_knowledge
from .report import markdown_table, publish

MATCH_UM = 0.3  # a candidate within this lateral distance of an emitter discovers it
EPS = 0.1
#: The user's nominal emitter (I_max 200 kcps at a 10 ms dwell on the 1.1 kcps background)
#: from which each run draws the calibration a user would have (:func:`user_calibration`).
NOMINAL = Condition("survey nominal", 2000.0, 11.0, 10e-3, 0)


def user_calibration(seed: int) -> Calibration:
    """Return a user's calibration for the runs of ``seed``: each sigma off by up to +-10 %,
    I_max the nominal one +-10 % (every emitter's own is fitted), the background measured in
    100 dwells (:func:`~find_plugin.bench.hardware_runs.user_knowledge`)."""
    return user_knowledge(NOMINAL, np.random.default_rng([seed, 41])).calibration
DRIFT_REGION_UM = ((2.5, 75.5), (2.5, 75.5))
DRIFT_DIRECTION = (1.0, 1.0, 1.0)
#: the discovery scan covers the field plus this margin (µm) on every side: the sample drifts
#: ~0.9 µm per axis during a 40 x 40 µm scan, carrying emitters near the edges out of it
SCAN_MARGIN_UM = 1.0
#: focus settings of every survey here: the paper's fixed FiND parameters, run longer than its
#: 30 iterations (and averaged over the last 20) because with a nominal I_max of 200 kcps the
#: dimmest emitters (25 kcps) see an eight times weaker gradient and converge in ~40 iterations
FOCUS = {"max_iterations": 50, "n_average": 20}
#: trace periods (10 ms) per emitter in the drift run: ~14.5 s per emitter, 500 in ~2 h
DRIFT_TRACE_PERIODS = 700


def _open(scenario, seed: int):
    from ..hardware import open_hardware

    return open_hardware(scenario=scenario, seed=seed)


def _final(row: dict) -> np.ndarray:
    return np.array([row[C.FINAL_X], row[C.FINAL_Y], row[C.FINAL_Z]], dtype=float)


def _in_zone(scope, k: int, t_s: float, final_um: np.ndarray) -> bool:
    """Whether ``final_um`` is in the target zone of emitter ``k``'s true position at ``t_s``."""
    if not (math.isfinite(t_s) and np.all(np.isfinite(final_um))):
        return False
    e = scope.scenario.emitters[k]
    u = (final_um - scope.true_emitter_position_um(k, t_s)) / np.asarray(e.sigma_um)
    return bool(TargetZone(EPS).contains(u))


def _zones_of(scope, t_s: float, final_um: np.ndarray) -> list[int]:
    """Return the emitters in whose target zone ``final_um`` lies at ``t_s``."""
    if not (math.isfinite(t_s) and np.all(np.isfinite(final_um))):
        return []
    emitters = scope.scenario.emitters
    pos = np.array([scope.true_emitter_position_um(i, t_s) for i in range(len(emitters))])
    sigma = np.array([e.sigma_um for e in emitters])
    return [int(k) for k in np.flatnonzero(TargetZone(EPS).contains((final_um - pos) / sigma))]


def _run_survey(hw, targets, csv_path: Path, metadata: dict, calibration: Calibration, **kw):
    """Survey ``targets`` with ``calibration``; return the SurveyOutcome and the survey's start
    on the clock (s)."""
    csv_path.unlink(missing_ok=True)  # a fresh file: SurveyCsv appends to an existing one
    writer = SurveyCsv(csv_path, metadata=metadata)
    t0 = hw.clock.now()  # the survey's own t0: the simulated clock moves only with I/O
    out = survey(hw.stage, hw.counter, calibration, targets, clock=hw.clock,
                 on_emitter=writer.write, **{**FOCUS, **kw})
    return out, t0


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


def _pct(k: float, n: float) -> float:
    return 100.0 * k / n if n else math.nan


def _claims(scope, rows, t0: float, index: dict[str, int] | None) -> tuple[int, int]:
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
        zones = _zones_of(scope, r[C.FOCUSED_AT] + t0, _final(r))
        k = index.get(r[C.NAME]) if index is not None else None
        hit = [k] if k is not None and k in zones else [] if k is not None else [
            z for z in zones if z not in taken]
        if hit:
            correct += 1
            taken.add(hit[0])
    return claimed, correct


def _drift_coverage(scenario, rows, t0: float, listed_at) -> float:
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
    return _pct(inside, n)


def _over_claim(rows, claimed: int, correct: int) -> dict:
    return {"survey's own focused %": _pct(claimed, len(rows)),
            "truly focused %": _pct(correct, len(rows)),
            "over-claim (points)": _pct(claimed - correct, len(rows)),
            "false claims": claimed - correct}


# -- discovery -------------------------------------------------------------------------------
def run_discovery(seed: int, out_dir: Path, *, quick: bool = False, method: str = DEFAULT_METHOD,
                  pixel_um=(0.30, 0.25), dwell_s: float = 3e-3) -> dict:
    """Discover and survey the field; return the scores (see the module docstring)."""
    from ..reports.survey_report import write_survey_report
    from ..sim.scenarios import field_scenario

    if quick:
        scenario = field_scenario(seed, n_emitters=38, region_um=((40.0, 60.0), (40.0, 60.0)))
    else:
        scenario = field_scenario(seed)
    (x0, x1), (y0, y1) = scenario.region_um[0], scenario.region_um[1]
    m = SCAN_MARGIN_UM
    region = (float(x0) - m, float(y0) - m, float(x1) + m, float(y1) + m)
    hw = _open(scenario, seed)
    wall = time.monotonic()
    try:
        scope = hw.microscope
        calibration = user_calibration(seed)
        found = discover(hw.stage, hw.counter, calibration, DiscoverOptions(
            region_um=region, z_um=50.0, pixel_um=pixel_um, dwell_s=dwell_s, clock=hw.clock,
            map_path=out_dir / "discovery_map.npz",
            candidates_path=out_dir / "discovery_candidates.csv"))
        scan = found.scan
        done, t0 = _run_survey(hw, found.targets, out_dir / "discovery_survey.csv",
                               {"scan_time_s": scan.scan_time_s, "method": method,
                                "seed": seed}, calibration, method=method,
                               listed_times_s=found.listed_times_s, trace_periods=100)
        rows = done.rows
        n = len(scenario.emitters)
        listed = [(t.position[:2], found.listed_times_s[t.name]) for t in found.targets]
        truth_at = {}

        def true_xy(t_s: float) -> np.ndarray:
            if t_s not in truth_at:
                truth_at[t_s] = np.array([scope.true_emitter_position_um(i, t_s)[:2]
                                          for i in range(n)])
            return truth_at[t_s]

        discovered = np.zeros(n, dtype=bool)
        false = 0
        nearest_of: dict[str, int] = {}
        for target, (xy, t_l) in zip(found.targets, listed, strict=True):
            d = np.linalg.norm(true_xy(t_l) - xy, axis=1)
            discovered |= d <= MATCH_UM
            false += not bool(np.any(d <= MATCH_UM))
            nearest_of[target.name] = int(np.argmin(d))
        visible = _visible(scope, scan, n)
        focused = np.zeros(n, dtype=bool)
        on_some = 0
        for row in rows:
            hit = _zones_of(scope, row[C.FOCUSED_AT] + t0, _final(row))
            focused[hit] = True
            on_some += bool(hit)
        pairs = {k for pair in scenario.close_pairs for k in pair}
        alone = isolated(scenario)
        claimed, correct = _claims(scope, rows, t0, None)
        listed_at = {t.name: found.listed_times_s[t.name] for t in found.targets}
        coverage = _drift_coverage(scenario, rows, t0, lambda name: listed_at[name])
        report = write_survey_report(out_dir / "discovery_survey.csv", map_path=found.map_path,
                                     candidates_path=found.candidates_path)
        survey_time = max((r[C.TIME] for r in rows), default=0.0)
        n_disc = int(discovered.sum())
        return {
            "seed": seed, "method": method, "emitters": n,
            "region_um": list(region), "pixel_um": list(pixel_um), "dwell_ms": dwell_s * 1e3,
            "candidates": len(found.targets),
            "discovered %": _pct(n_disc, n),
            "visible emitters": int(visible.sum()),
            "discovered % of visible": _pct(int((discovered & visible).sum()), visible.sum()),
            "false candidates": false, "false %": _pct(false, len(found.targets)),
            "focused % of discovered": _pct(int((focused & discovered).sum()), n_disc),
            "isolated discovered": int((discovered & alone).sum()),
            "focused % of isolated discovered": _pct(int((focused & discovered & alone).sum()),
                                                     int((discovered & alone).sum())),
            "candidates focused on an emitter %": _pct(on_some, len(found.targets) - false),
            **_over_claim(rows, claimed, correct),
            "pair / neighbour rows": sum(r[C.OUTCOME] in ("pair (unresolved)", "neighbour",
                                                          "moved off") for r in rows),
            "drift within 3 sd %": coverage,
            "searches": sum(r[C.SEARCH_MEASUREMENTS] > 0 for r in rows),
            "discovered, not focused": [
                f"{scenario.emitters[k].name}"
                f"{' (close pair)' if k in pairs else '' if alone[k] else ' (neighbour)'}"
                for k in np.flatnonzero(discovered & ~focused)],
            "coarse scan (s)": scan.scan_time_s, "focusing (s)": survey_time,
            "total (s)": scan.scan_time_s + survey_time,
            "wall (s)": time.monotonic() - wall, "report": str(report),
        }
    finally:
        hw.close()


def _visible(scope, scan, n: int) -> np.ndarray:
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


# -- drift -----------------------------------------------------------------------------------
def _listed_targets(scenario, positions_um: np.ndarray) -> list[EmitterTarget]:
    """Targets in a snake route through ``positions_um`` (listed at one time)."""
    order = survey_order(positions_um[:, :2], np.zeros(len(positions_um)))
    return [EmitterTarget(scenario.emitters[k].name, tuple(positions_um[k]), int(k))
            for k in order]


def run_drift(seed: int, out_dir: Path, *, follow: bool, quick: bool = False,
              method: str = DEFAULT_METHOD, reference_s: float | None = None) -> dict:
    """Survey a listed 500-emitter field for ~2 h with or without drift following (and with a
    reference emitter re-focused every ``reference_s`` s)."""
    from ..sim.scenarios import field_scenario

    n, region = (60, ((20.0, 45.3), (20.0, 45.3))) if quick else (500, DRIFT_REGION_UM)
    scenario = field_scenario(seed, n_emitters=n, region_um=region,
                              drift_direction=DRIFT_DIRECTION)
    hw = _open(scenario, seed)
    wall = time.monotonic()
    try:
        scope = hw.microscope
        targets = _listed_targets(scenario, scenario.coarse_positions_um)
        index = {e.name: k for k, e in enumerate(scenario.emitters)}
        label = ("on" if follow else "off") + (f"_reference_{reference_s:g}s" if reference_s
                                               else "")
        writer_meta = {"method": method, "seed": seed, "follow drift": follow,
                       "reference interval s": reference_s or "-"}
        done, t0 = _run_survey(hw, targets, out_dir / f"drift_{label}.csv", writer_meta,
                               user_calibration(seed), method=method, follow_drift=follow,
                               trace_periods=DRIFT_TRACE_PERIODS,
                               reference_interval_s=reference_s)
        rows = done.rows
        rows = [r for r in rows if r[C.NAME] in index]  # a pair partner's row has its own name
        focused = np.array([_in_zone(scope, index[r[C.NAME]], r[C.FOCUSED_AT] + t0, _final(r))
                            for r in rows])
        alone = isolated(scenario)[[index[r[C.NAME]] for r in rows]]
        other = sum(1 for r, ok in zip(rows, focused, strict=True) if not ok and _zones_of(
            scope, r[C.FOCUSED_AT] + t0, _final(r)))
        claimed, correct = _claims(scope, done.rows, t0, index)
        coverage = _drift_coverage(scenario, rows, t0, lambda name: t0)
        sigma = np.asarray(scenario.emitters[0].sigma_um)
        err = []
        for r in rows:  # correction applied vs the true drift at the emitter's start
            t_s = r[C.TIME] - r[C.DURATION] + t0
            applied = np.array([r[c] for c in C.DRIFT_COLUMNS])
            err.append((applied - scenario.sample.drift.offset_um(t_s)) / sigma)
        err = np.array(err)
        tail = err[len(err) // 10:]  # after the first tenth (the tracker learning)
        duration = max((r[C.TIME] for r in rows), default=0.0)
        return {
            "seed": seed, "method": method, "follow drift": follow,
            "reference every (s)": reference_s if reference_s else "-", "emitters": len(rows),
            "focused %": _pct(int(focused.sum()), len(rows)),
            "isolated": int(alone.sum()),
            "focused % of isolated": _pct(int((focused & alone).sum()), int(alone.sum())),
            "ended on another emitter": other,
            **_over_claim(done.rows, claimed, correct),
            "drift within 3 sd %": coverage,
            "searches": sum(r[C.SEARCH_MEASUREMENTS] > 0 for r in rows),
            "reference checks": len(done.reference_checks),
            "duration (h)": duration / 3600.0,
            "true drift at end (um)": np.round(scenario.sample.drift.offset_um(
                t0 + duration), 2).tolist(),
            "start error RMS x/y/z (sigma)": np.round(np.sqrt(np.mean(tail**2, axis=0)),
                                                      3).tolist(),
            "wall (s)": time.monotonic() - wall,
        }
    finally:
        hw.close()


# -- recovery --------------------------------------------------------------------------------
def run_recovery(seed: int, out_dir: Path, *, search: bool, quick: bool = False,
                 method: str = DEFAULT_METHOD) -> dict:
    """Survey a drift-free field from starts displaced by 3-5 sigma."""
    from ..sim.scenarios import field_scenario

    kw = {"n_emitters": 40, "region_um": ((40.0, 60.0), (40.0, 60.0))} if quick else {}
    scenario = field_scenario(seed, drift_nm_per_s=0.0, random_walk_nm_per_sqrt_s=0.0, **kw)
    rng = np.random.default_rng(seed + 1000)
    starts = []
    for e in scenario.emitters:
        u = rng.standard_normal(3)
        starts.append(e.position_um + np.asarray(e.sigma_um) * u / np.linalg.norm(u)
                      * rng.uniform(3.0, 5.0))
    hw = _open(scenario, seed)
    wall = time.monotonic()
    try:
        scope = hw.microscope
        targets = _listed_targets(scenario, np.array(starts))
        index = {e.name: k for k, e in enumerate(scenario.emitters)}
        done, t0 = _run_survey(hw, targets,
                               out_dir / f"recovery_{'search' if search else 'none'}.csv",
                               {"method": method, "seed": seed, "search": search},
                               user_calibration(seed), method=method, follow_drift=False,
                               search=search)
        claimed, correct = _claims(scope, done.rows, t0, index)
        rows = [r for r in done.rows if r[C.NAME] in index]
        ok = np.array([_in_zone(scope, index[r[C.NAME]], r[C.FOCUSED_AT] + t0, _final(r))
                       for r in rows])
        neighbour = np.array([not k and bool(_zones_of(scope, r[C.FOCUSED_AT] + t0, _final(r)))
                              for r, k in zip(rows, ok, strict=True)])
        cost = np.array([r[C.SEARCH_MEASUREMENTS] for r in rows])
        alone = isolated(scenario)[[index[r[C.NAME]] for r in rows]]
        searched = cost > 0
        return {
            "seed": seed, "method": method, "search": search, "emitters": len(rows),
            "focused %": _pct(int(ok.sum()), len(rows)),
            **_over_claim(done.rows, claimed, correct),
            "searches": int(searched.sum()),
            "recovered by the search %": _pct(int((ok & searched).sum()), searched.sum()),
            "recovered % of isolated searched": _pct(int((ok & searched & alone).sum()),
                                                     int((searched & alone).sum())),
            "ended on a neighbour": int(neighbour.sum()),
            "median search cost (measurements)": float(np.median(cost[searched]))
            if searched.any() else math.nan,
            "90 % search cost (measurements)": float(np.quantile(cost[searched], 0.9))
            if searched.any() else math.nan,
            "wall (s)": time.monotonic() - wall,
        }
    finally:
        hw.close()


# -- pairs -----------------------------------------------------------------------------------
#: the pair field's separation bins (lateral PSF sigmas)
PAIR_BINS = ((0.3, 0.6), (0.6, 1.0), (1.0, 1.5), (1.5, 2.0))


def run_pairs(seed: int, out_dir: Path, *, quick: bool = False, method: str = DEFAULT_METHOD,
              pixel_um=(0.30, 0.25), dwell_s: float = 3e-3) -> dict:
    """Discover and survey a drift-free field rich in close pairs (0.3-2 sigma apart); score
    each pair by whether both members were focused and named (two rows claiming focused, one
    in each member's zone), and the survey's claims."""
    from ..sim.scenarios import field_scenario

    n, side = (30, 20.0) if quick else (80, 30.0)
    region_xy = ((35.0, 35.0 + side), (35.0, 35.0 + side))
    scenario = field_scenario(seed + 500, n_emitters=n, region_um=region_xy,
                              close_pair_fraction=0.4, close_pair_sigmas=(0.3, 2.0),
                              drift_nm_per_s=0.0, random_walk_nm_per_sqrt_s=0.0)
    m = SCAN_MARGIN_UM
    region = (region_xy[0][0] - m, region_xy[1][0] - m, region_xy[0][1] + m,
              region_xy[1][1] + m)
    hw = _open(scenario, seed)
    wall = time.monotonic()
    try:
        scope = hw.microscope
        found = discover(hw.stage, hw.counter, user_calibration(seed), DiscoverOptions(
            region_um=region, z_um=50.0, pixel_um=pixel_um, dwell_s=dwell_s, clock=hw.clock))
        done, t0 = _run_survey(hw, found.targets, out_dir / "pairs_survey.csv",
                               {"method": method, "seed": seed}, user_calibration(seed),
                               method=method, listed_times_s=found.listed_times_s,
                               follow_drift=False, trace_periods=100)
        rows = done.rows
        claimed, correct = _claims(scope, rows, t0, None)
        sigma = np.asarray(scenario.emitters[0].sigma_um)
        zones = [(r, _zones_of(scope, r[C.FOCUSED_AT] + t0, _final(r))) for r in rows]
        bins = {b: [0, 0, 0] for b in PAIR_BINS}  # pairs, both named and focused, flagged
        for a, b in scenario.close_pairs:
            d = (scenario.emitters[a].position_um - scenario.emitters[b].position_um) / sigma
            sep = float(np.hypot(d[0], d[1]))
            key = next((k for k in PAIR_BINS if k[0] <= sep < k[1] + 1e-9), None)
            if key is None:
                continue
            on_a = [r[C.NAME] for r, z in zones if a in z and r[C.OUTCOME] == "focused"]
            on_b = [r[C.NAME] for r, z in zones if b in z and r[C.OUTCOME] == "focused"]
            both = bool(on_a and on_b and set(on_a) != set(on_b))
            flagged = any((a in z or b in z or _near(scope, r, t0, (a, b), sigma))
                          and (r[C.OUTCOME] == "pair (unresolved)" or r[C.PAIR] != "-")
                          for r, z in zones)
            bins[key][0] += 1
            bins[key][1] += both
            bins[key][2] += flagged
        by_sep = {f"{lo:g}-{hi:g} sigma: both focused and named": f"{v[1]}/{v[0]}"
                  for (lo, hi), v in bins.items()}
        by_sep.update({f"{lo:g}-{hi:g} sigma: flagged a pair": f"{v[2]}/{v[0]}"
                       for (lo, hi), v in bins.items()})
        return {"seed": seed, "method": method, "emitters": n,
                "pairs": len(scenario.close_pairs), "candidates": len(found.targets),
                **by_sep, **_over_claim(rows, claimed, correct),
                "pair rows": sum(r[C.OUTCOME] == "pair (unresolved)" for r in rows),
                "resolved pairs": sum(1 for r in rows if r[C.PAIR] != "-"
                                      and r[C.OUTCOME] == "focused") // 2,
                "wall (s)": time.monotonic() - wall}
    finally:
        hw.close()


def _near(scope, row, t0: float, members, sigma) -> bool:
    """Whether ``row`` ended within 1.5 sigma of either member (its peak is theirs)."""
    t = row[C.FOCUSED_AT] + t0
    if not math.isfinite(t):
        return False
    return any(float(np.linalg.norm((_final(row) - scope.true_emitter_position_um(k, t))
                                    / sigma)) < 1.5 for k in members)


# -- command line ----------------------------------------------------------------------------
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``bench survey`` options."""
    parser.add_argument("--json", type=Path,
                        help="also write the results as JSON to this path (default: not written)")
    parser.add_argument("--markdown", type=Path,
                        help="also write the markdown to this path (default: not written)")
    parser.add_argument("--seed", type=int, default=0, help="scenario seed (default 0)")
    parser.add_argument("--quick", action="store_true",
                        help="small fields and a short drift run (about a minute)")
    parser.add_argument("--method", default=DEFAULT_METHOD,
                        help=f"focusing method (default {DEFAULT_METHOD})")
    parser.add_argument("--output", type=Path, default=None,
                        help="directory for the survey CSVs, map, candidates and report "
                             "(default: a new temporary directory)")
    parser.add_argument("--parts", default="discovery,drift,recovery,pairs",
                        help="comma-separated parts to run (default "
                             "discovery,drift,recovery,pairs: all)")


def run(args: argparse.Namespace) -> int:
    """Run ``bench survey`` from parsed arguments."""
    parts = [p.strip() for p in str(args.parts).split(",") if p.strip()]
    unknown = set(parts) - {"discovery", "drift", "recovery", "pairs"}
    if unknown or not parts:
        raise SystemExit(f"--parts must name discovery, drift, recovery and/or pairs, got "
                         f"{args.parts!r}")
    out = args.output or Path(tempfile.mkdtemp(prefix="find_bench_survey_"))
    out.mkdir(parents=True, exist_ok=True)
    seed, quick, method = int(args.seed), bool(args.quick), str(args.method)
    cal = user_calibration(seed)
    payload: dict = {"seed": seed, "quick": quick, "method": method, "output": str(out),
                     "focus": dict(FOCUS), "drift trace periods": DRIFT_TRACE_PERIODS,
                     "calibration": {"sigma_um": list(cal.sigma_um),
                                     "peak_rate_cps": cal.peak_rate_cps,
                                     "background_cps": cal.background_cps,
                                     "dwell_s": cal.dwell_s}}
    text = ["# `find-plugin bench survey`", "",
            f"Seed {seed}{' (quick)' if quick else ''}, method {method} "
            f"(budget {FOCUS['max_iterations']} of the paper's iterations; position: "
            + ("its estimate" if is_model_based(method)
               else f"the mean of the last {FOCUS['n_average']} centres")
            + f"), a user's calibration: sigma {', '.join(f'{v:.4g}' for v in cal.sigma_um)} "
            f"µm (the truth 0.12/0.10/0.37; up to +-10 % off), I_max "
            f"{cal.peak_rate_cps / 1e3:.4g} kcps (nominal; each emitter's is fitted), background "
            f"{cal.background_cps:.4g} cps (measured in 100 dwells), dwell "
            f"{cal.dwell_s * 1e3:g} ms; real drivers and emulators on the "
            "simulated clock; scored against the simulator's truth (definitions in "
            "`find_plugin/bench/survey.py`). "
            + (f"Files in `{out}`." if args.output is not None else
               "CSVs, map, candidates and report in a temporary directory (--output DIR keeps "
               "them)."), ""]
    if "discovery" in parts:
        d = run_discovery(seed, out, quick=quick, method=method)
        payload["discovery"] = d
        hidden = ("report", "discovered, not focused")
        text += ["## Discovery (no list given)", "",
                 markdown_table([{k: v for k, v in d.items() if k not in hidden}]), "",
                 "Discovered but not focused: " + (", ".join(d["discovered, not focused"])
                                                   or "none") + ".", ""]
    if "drift" in parts:
        rows = [run_drift(seed, out, follow=f, quick=quick, method=method, reference_s=r)
                for f, r in ((True, None), (False, None), (True, 60.0 if quick else 300.0))]
        payload["drift"] = rows
        text += ["## Drift (a given list, ~2 simulated hours)", "", markdown_table(rows), ""]
    if "recovery" in parts:
        rows = [run_recovery(seed, out, search=s, quick=quick, method=method)
                for s in (True, False)]
        payload["recovery"] = rows
        text += ["## Recovery (starts 3-5 sigma off)", "", markdown_table(rows), ""]
    if "pairs" in parts:
        p = run_pairs(seed, out, quick=quick, method=method)
        payload["pairs"] = p
        text += ["## Close pairs (40 % of the emitters, 0.3-2 lateral sigmas apart)", "",
                 markdown_table([p]), ""]
    publish("\n".join(text) + "\n", payload, args.json, args.markdown)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``python -m find_plugin.bench.survey``."""
    parser = argparse.ArgumentParser(prog="python -m find_plugin.bench.survey",
                                     description="Unattended surveys on the simulator.")
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
