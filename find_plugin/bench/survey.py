"""``find-plugin bench survey``: unattended surveys on the simulator.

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

from ..core import Calibration
from ..core.methods import is_model_based
from ..loops import columns as C
from ..loops.discover import discover
from ..loops.options import DiscoverOptions
from ..loops.survey import DEFAULT_METHOD
from .report import add_output_arguments, add_seed_argument, markdown_table, publish
from .survey_pairs import run_pairs
from .survey_rig import (
    FOCUS,
    SCAN_MARGIN_UM,
    listed_targets,
    open_field,
    run_listed_survey,
    user_calibration,
)
from .survey_score import (
    MATCH_UM,
    claims,
    drift_coverage,
    final_um,
    in_zone,
    isolated,
    over_claim,
    pct,
    scanned_emitters,
    zones_of,
)

DRIFT_REGION_UM = ((2.5, 75.5), (2.5, 75.5))
DRIFT_DIRECTION = (1.0, 1.0, 1.0)
#: trace periods (10 ms) per emitter in the drift run: ~14.5 s per emitter, 500 in ~2 h
DRIFT_TRACE_PERIODS = 700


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
    hw = open_field(scenario, seed)
    wall = time.monotonic()
    try:
        scope = hw.microscope
        calibration = user_calibration(seed)
        found = discover(hw.stage, hw.counter, calibration, DiscoverOptions(
            region_um=region, z_um=50.0, pixel_um=pixel_um, dwell_s=dwell_s, clock=hw.clock,
            map_path=out_dir / "discovery_map.npz",
            candidates_path=out_dir / "discovery_candidates.csv"))
        scan = found.scan
        done, t0 = run_listed_survey(hw, found.targets, out_dir / "discovery_survey.csv",
                                     {"scan_time_s": scan.scan_time_s, "method": method,
                                      "seed": seed}, calibration, method=method,
                                     listed_times_s=found.listed_times_s, trace_periods=100,
                                     queue_beside=True)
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
        visible = scanned_emitters(scope, scan, n)
        focused = np.zeros(n, dtype=bool)
        on_some = _mark_focused(scope, rows, t0, focused, {t.name for t in found.targets})
        pairs = {k for pair in scenario.close_pairs for k in pair}
        alone = isolated(scenario)
        claimed, correct = claims(scope, rows, t0, None)
        listed_at = {t.name: found.listed_times_s[t.name] for t in found.targets}
        coverage = drift_coverage(scenario, rows, t0, lambda name: listed_at[name])
        report = write_survey_report(out_dir / "discovery_survey.csv", map_path=found.map_path,
                                     candidates_path=found.candidates_path)
        survey_time = max((r[C.TIME] for r in rows), default=0.0)
        n_disc = int(discovered.sum())
        return {
            "seed": seed, "method": method, "emitters": n,
            "region_um": list(region), "pixel_um": list(pixel_um), "dwell_ms": dwell_s * 1e3,
            "candidates": len(found.targets),
            "discovered %": pct(n_disc, n),
            "visible emitters": int(visible.sum()),
            "discovered % of visible": pct(int((discovered & visible).sum()), visible.sum()),
            "false candidates": false, "false %": pct(false, len(found.targets)),
            "focused % of discovered": pct(int((focused & discovered).sum()), n_disc),
            "isolated discovered": int((discovered & alone).sum()),
            "focused % of isolated discovered": pct(int((focused & discovered & alone).sum()),
                                                     int((discovered & alone).sum())),
            "candidates focused on an emitter %": pct(on_some, len(found.targets) - false),
            **over_claim(rows, claimed, correct),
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


def _mark_focused(scope, rows, t0: float, focused: np.ndarray, candidates: set[str]) -> int:
    """Mark in ``focused`` every emitter in whose target zone a row ended; return how many of
    the candidates' own rows ended in some zone (a pair partner's row is no candidate's)."""
    on_some = 0
    for row in rows:
        hit = zones_of(scope, row[C.FOCUSED_AT] + t0, final_um(row))
        focused[hit] = True
        on_some += bool(hit) and row[C.NAME] in candidates
    return on_some


# -- drift -----------------------------------------------------------------------------------
def run_drift(seed: int, out_dir: Path, *, follow: bool, quick: bool = False,
              method: str = DEFAULT_METHOD, reference_s: float | None = None) -> dict:
    """Survey a listed 500-emitter field for ~2 h with or without drift following (and with a
    reference emitter re-focused every ``reference_s`` s)."""
    from ..sim.scenarios import field_scenario

    n, region = (60, ((20.0, 45.3), (20.0, 45.3))) if quick else (500, DRIFT_REGION_UM)
    scenario = field_scenario(seed, n_emitters=n, region_um=region,
                              drift_direction=DRIFT_DIRECTION)
    hw = open_field(scenario, seed)
    wall = time.monotonic()
    try:
        scope = hw.microscope
        index = {e.name: k for k, e in enumerate(scenario.emitters)}
        done, t0 = _drift_survey(hw, scenario, out_dir, seed, follow, method, reference_s)
        rows = done.rows
        rows = [r for r in rows if r[C.NAME] in index]  # a pair partner's row has its own name
        focused = np.array([in_zone(scope, index[r[C.NAME]], r[C.FOCUSED_AT] + t0, final_um(r))
                            for r in rows])
        alone = isolated(scenario)[[index[r[C.NAME]] for r in rows]]
        other = sum(1 for r, ok in zip(rows, focused, strict=True)
                    if not ok and zones_of(scope, r[C.FOCUSED_AT] + t0, final_um(r)))
        claimed, correct = claims(scope, done.rows, t0, index)
        coverage = drift_coverage(scenario, rows, t0, lambda name: t0)
        duration = max((r[C.TIME] for r in rows), default=0.0)
        return {
            "seed": seed, "method": method, "follow drift": follow,
            "reference every (s)": reference_s if reference_s else "-", "emitters": len(rows),
            "focused %": pct(int(focused.sum()), len(rows)),
            "isolated": int(alone.sum()),
            "focused % of isolated": pct(int((focused & alone).sum()), int(alone.sum())),
            "ended on another emitter": other,
            **over_claim(done.rows, claimed, correct),
            "drift within 3 sd %": coverage,
            "searches": sum(r[C.SEARCH_MEASUREMENTS] > 0 for r in rows),
            "reference checks": len(done.reference_checks),
            "duration (h)": duration / 3600.0,
            "true drift at end (um)": np.round(scenario.sample.drift.offset_um(
                t0 + duration), 2).tolist(),
            "start error RMS x/y/z (sigma)": _start_error_rms(scenario, rows, t0),
            "wall (s)": time.monotonic() - wall,
        }
    finally:
        hw.close()


def _drift_survey(hw, scenario, out_dir: Path, seed: int, follow: bool, method: str,
                  reference_s: float | None):
    """Survey the drift field's coarse list into drift_<on|off>[_reference_<s>s].csv."""
    label = ("on" if follow else "off") + (f"_reference_{reference_s:g}s" if reference_s
                                           else "")
    meta = {"method": method, "seed": seed, "follow drift": follow,
            "reference interval s": reference_s or "-"}
    return run_listed_survey(hw, listed_targets(scenario, scenario.coarse_positions_um),
                             out_dir / f"drift_{label}.csv", meta, user_calibration(seed),
                             method=method, follow_drift=follow,
                             trace_periods=DRIFT_TRACE_PERIODS,
                             reference_interval_s=reference_s)


def _start_error_rms(scenario, rows, t0: float) -> list[float]:
    """RMS per axis (sigma) of the drift correction applied at each emitter's start against
    the true drift then, after the first tenth of the rows (the tracker learning)."""
    sigma = np.asarray(scenario.emitters[0].sigma_um)
    err = np.array([(np.array([r[c] for c in C.DRIFT_COLUMNS])
                     - scenario.sample.drift.offset_um(r[C.TIME] - r[C.DURATION] + t0)) / sigma
                    for r in rows]).reshape(-1, 3)
    tail = err[len(err) // 10:]
    return np.round(np.sqrt(np.mean(tail**2, axis=0)), 3).tolist()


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
    hw = open_field(scenario, seed)
    wall = time.monotonic()
    try:
        scope = hw.microscope
        targets = listed_targets(scenario, np.array(starts))
        index = {e.name: k for k, e in enumerate(scenario.emitters)}
        done, t0 = run_listed_survey(hw, targets,
                                     out_dir / f"recovery_{'search' if search else 'none'}.csv",
                                     {"method": method, "seed": seed, "search": search},
                                     user_calibration(seed), method=method, follow_drift=False,
                                     search=search)
        claimed, correct = claims(scope, done.rows, t0, index)
        rows = [r for r in done.rows if r[C.NAME] in index]
        ok = np.array([in_zone(scope, index[r[C.NAME]], r[C.FOCUSED_AT] + t0, final_um(r))
                       for r in rows])
        neighbour = np.array([not k and bool(zones_of(scope, r[C.FOCUSED_AT] + t0, final_um(r)))
                              for r, k in zip(rows, ok, strict=True)])
        cost = np.array([r[C.SEARCH_MEASUREMENTS] for r in rows])
        alone = isolated(scenario)[[index[r[C.NAME]] for r in rows]]
        searched = cost > 0
        return {
            "seed": seed, "method": method, "search": search, "emitters": len(rows),
            "focused %": pct(int(ok.sum()), len(rows)),
            **over_claim(done.rows, claimed, correct),
            "searches": int(searched.sum()),
            "recovered by the search %": pct(int((ok & searched).sum()), searched.sum()),
            "recovered % of isolated searched": pct(int((ok & searched & alone).sum()),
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


# -- command line ----------------------------------------------------------------------------
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``bench survey`` options."""
    add_output_arguments(parser)
    add_seed_argument(parser, 0, "scenario seed")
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


PARTS = ("discovery", "drift", "recovery", "pairs")


def run(args: argparse.Namespace) -> int:
    """Run ``bench survey`` from parsed arguments."""
    parts = [p.strip() for p in str(args.parts).split(",") if p.strip()]
    if set(parts) - set(PARTS) or not parts:
        raise ValueError(f"--parts must name discovery, drift, recovery and/or pairs, got "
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
    text = _header(seed, quick, method, cal, out, args.output is not None)
    for part in PARTS:
        if part in parts:
            result, lines = _PART_RUNS[part](seed, out, quick, method)
            payload[part] = result
            text += lines
    publish("\n".join(text) + "\n", payload, args.json, args.markdown)
    return 0


def _header(seed: int, quick: bool, method: str, cal: Calibration, out: Path,
            kept: bool) -> list[str]:
    return ["# `find-plugin bench survey`", "",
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
            + (f"Files in `{out}`." if kept else
               "CSVs, map, candidates and report in a temporary directory (--output DIR keeps "
               "them)."), ""]


def _discovery_part(seed: int, out: Path, quick: bool, method: str) -> tuple[dict, list[str]]:
    d = run_discovery(seed, out, quick=quick, method=method)
    hidden = ("report", "discovered, not focused")
    return d, ["## Discovery (no list given)", "",
               markdown_table([{k: v for k, v in d.items() if k not in hidden}]), "",
               "Discovered but not focused: " + (", ".join(d["discovered, not focused"])
                                                 or "none") + ".", ""]


def _drift_part(seed: int, out: Path, quick: bool, method: str) -> tuple[list, list[str]]:
    rows = [run_drift(seed, out, follow=f, quick=quick, method=method, reference_s=r)
            for f, r in ((True, None), (False, None), (True, 60.0 if quick else 300.0))]
    return rows, ["## Drift (a given list, ~2 simulated hours)", "", markdown_table(rows), ""]


def _recovery_part(seed: int, out: Path, quick: bool, method: str) -> tuple[list, list[str]]:
    rows = [run_recovery(seed, out, search=s, quick=quick, method=method)
            for s in (True, False)]
    return rows, ["## Recovery (starts 3-5 sigma off)", "", markdown_table(rows), ""]


def _pairs_part(seed: int, out: Path, quick: bool, method: str) -> tuple[dict, list[str]]:
    p = run_pairs(seed, out, quick=quick, method=method)
    return p, ["## Close pairs (40 % of the emitters, 0.3-2 lateral sigmas apart)", "",
               markdown_table([p]), ""]


#: each part's run: (seed, directory, quick, method) -> (its results, its markdown lines)
_PART_RUNS = {"discovery": _discovery_part, "drift": _drift_part,
              "recovery": _recovery_part, "pairs": _pairs_part}


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``python -m find_plugin.bench.survey``."""
    parser = argparse.ArgumentParser(prog="python -m find_plugin.bench.survey",
                                     description="Unattended surveys on the simulator.")
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
