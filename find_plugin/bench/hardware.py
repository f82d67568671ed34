"""``find-plugin bench hardware``: focusing methods through the real drivers and emulators.

Every run goes through the product's own path (:mod:`~find_plugin.bench.hardware_runs`): the
focus loop (or the raster baseline) on the E-727 and SR400 emulators over the in-process
adapter, on the simulated clock, with a closed-loop settle time constant of 5 ms (typical for a
P-561 on an E-727, see below; 1 and 10 ms in the settle table). Each method gets only what a user
has: I_max and each sigma off by up to +-10 %, a background measured in 100 dwells, no start
distance; the SNR not given (the default method models the counts: shot noise on the measured
background) or, for FiND-6, which needs it for its learning rate, off by up to +-30 %.

Conditions: background-dominated emitters of in-focus SNR 1, 2, 5, 10, 20 per 10 ms dwell
(B = 4 N, the noise nearly independent of the intensity, as in the paper's model) and
shot-noise-limited ones with N = 10 and 100 photons at the peak per 1 ms dwell on a 1.1 kcps
background. Starts: the paper's 60 % start (r0 = 1.01 sigma, random direction) and
r0 ~ U[0.5, 2] sigma. Judged against the simulator's truth (the target zone of the true sigma
around the true emitter):

- ``fix95``: measurements (every dwell: samples, centre measurements, pixels) after which 95 %
  of the runs stay in the zone for the rest of the budget, with a distribution-free 95 %
  interval; ``s``: the 95 % quantile of the simulated time at which each run starts to stay;
- ``final``: runs whose focus is in the zone at the end of the budget;
- ``decided`` / ``right``: runs whose loop declared "focused" (its final check confirmed the
  focus) within the budget, and of those the share truly in the zone where it left the stage.

Every focus run ends at its own "focused" (the product's behaviour: the stage then holds the
confirmed focus) or at its budget; fix95 counts the final check's measurements.

Reference lines: the Cramér-Rao figure K_CR (asymptotic, prior-free) and the prior-free oracle
ML figure (Monte-Carlo: samples at the true position +- sigma, known amplitude; the
measurements after which its estimate is in the zone 95 % of the time), which a method that uses
priors may beat.

Settle time: the reference facts give a P-561 step "read back within ~2 nm after 50 ms" for a
1 µm step (an exponential settle of time constant 50 ms / ln(500) ~ 8 ms) and "a few ms" for
sub-µm steps; with the 10 nm on-target window, tau = 5 ms settles a 0.1-0.4 µm FiND step in
12-19 ms. 5 ms is the typical value; 1 ms is a lightly loaded stage, 10 ms a heavy objective.
"""

from __future__ import annotations

import argparse
import math
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from ..core import TargetZone
from ..core.cramer_rao import crb_measurements
from ..core.methods import DEFAULT_METHOD, method_info
from . import baselines
from .hardware_runs import Condition, Run, focus_run, photon_condition, raster_run, snr_condition
from .metrics import quantile_ci, stay_index, wilson
from .raster import QUDI_DEFAULTS, RasterConfig
from .report import (
    add_jobs_argument,
    add_output_arguments,
    add_seed_argument,
    markdown_table,
    publish,
)

TYPICAL_TAU_S = 5e-3
SETTLE_TAUS_S = (1e-3, 5e-3, 10e-3)
START_SETS = {"60 %": None, "U[0.5, 2]": (0.5, 2.0)}


#: The default method's own settings for the refocus that is compared with Qudi's (which is
#: right ~100 % of the time at SNR 20): decide only after a full cycle of samples and three
#: sure fits in a row (``careful``), so that >= 99 % of refocuses end in the zone.
REFOCUS_SETTINGS = {"careful": True}


def conditions() -> list[Condition]:
    """Return the benchmark's conditions (budgets in measurements)."""
    return [snr_condition(1, 600), snr_condition(2, 240), snr_condition(5, 72),
            snr_condition(10, 60), snr_condition(20, 60), photon_condition(10, 120),
            photon_condition(100, 60)]


def _r0(start_set: str, seed: int) -> float:
    span = START_SETS[start_set]
    if span is None:
        return 1.01
    return float(np.random.default_rng([seed, 13]).uniform(*span))


def tuned_raster(condition: Condition, seed: int, n_tune: int) -> RasterConfig:
    """Return the cheapest raster (grid, repeats) with >= 95 % final in-zone on a Monte-Carlo
    tuning batch of the condition's noise (Poisson N, B; independent of the benchmark's runs)."""
    from .compare import tune_raster

    c = dict(kind="poisson", photons=condition.photons, background=condition.background,
             snr=condition.snr)
    best = tune_raster(baselines.raster_fit, c, n_tune, seed)
    span = 4.0 * float(np.mean([0.12, 0.10]))  # +-2 sigma as in the tuning
    return RasterConfig(best["n_xy"], span, best["n_z"], 4.0 * 0.37, best["repeats"],
                        back_scan=False, settle_pixels=True)


def _task(job: tuple) -> tuple:
    kind, key, args = job
    if kind == "focus":
        method, condition, start_set, seeds, tau, stop, method_kw = args
        return key, [focus_run(method, condition, _r0(start_set, s), s, settle_tau_s=tau,
                               stop_when_focused=stop,
                               knowledge_kw=dict(give_snr=method_info(method).needs_snr),
                               method_kw=method_kw)
                     for s in seeds]
    config, condition, start_set, seeds, tau = args
    return key, [raster_run(config, condition, _r0(start_set, s), s, settle_tau_s=tau)
                 for s in seeds]


def summarise(runs: list[Run], budget: int) -> dict:
    """Return fix95 (measurements, interval, seconds), final and decision figures of runs."""
    zone = TargetZone()
    grid = np.arange(budget + 1)
    both = [r.at(grid) for r in runs]
    offsets = np.stack([b[0] for b in both], axis=1)  # (budget+1, N, 3)
    times = np.stack([b[1] for b in both], axis=1)
    stay = stay_index(offsets, zone)
    fix, lo, hi = quantile_ci(np.sort(stay), 0.95, grid)
    t_stay = np.where(stay <= budget, times[np.minimum(stay, budget), np.arange(len(runs))],
                      np.inf)
    seconds = float(np.quantile(t_stay, 0.95, method="higher"))
    final = np.array([bool(zone.contains(r.final_offset)) for r in runs])
    decided = [r for r in runs if r.decided_at >= 0]
    right = [bool(zone.contains(r.at(np.array([r.decided_at]))[0][0])) for r in decided]
    n = len(runs)
    return dict(n=n, fix95=fix, fix95_ci=(lo, hi),
                seconds=None if not math.isfinite(seconds) else round(seconds, 4),
                final=float(final.mean()), final_ci=tuple(round(v, 4) for v in
                                                          wilson(int(final.sum()), n)),
                decided=len(decided) / n, right=(float(np.mean(right)) if right else None),
                decided_median=(float(np.median([r.decided_at for r in decided]))
                                if decided else None),
                elapsed_median_s=round(float(np.median([r.elapsed_s for r in runs])), 4))


def oracle_ml(condition: Condition, seed: int, n: int = 2000) -> int | None:
    """Return the measurements after which a prior-free oracle ML estimate (samples at the true
    position +- sigma along the axes, known amplitude and sigma) is in the zone 95 % of the
    time, for the condition's Poisson noise (Monte-Carlo, normalised units)."""
    from ..core.likelihood import MaximumLikelihoodStep
    from .noise import PoissonNoise

    rng = np.random.default_rng([seed, 21])
    rule = MaximumLikelihoodStep(photons=condition.photons, background=condition.background,
                                 fit_amplitude=False, prior_sigma=1e3, iterations=6,
                                 refine_iterations=3)
    rule.reset(n)
    axes = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [-1, 0, 0], [0, -1, 0], [0, 0, -1.0]])
    noise = PoissonNoise(condition.photons, condition.background)
    zone = TargetZone()
    position = rng.standard_normal((n, 3)) * 0.01  # the fit starts near the truth
    for k in range(condition.budget):
        x = np.repeat(axes[k % 6][None, None, :], n, axis=0)
        values = noise.measure(np.exp(-0.5 * np.sum(x**2, axis=2)), rng)
        rule.step(position, x, values, None, np.ones((n, 3)))
        if k >= 2 and zone.contains(rule.estimate).mean() >= 0.95:
            return k + 1
    return None


# -- the survey through the same path --------------------------------------------------------
def survey_runs(n: int, seed: int, method: str, tau_s: float = TYPICAL_TAU_S) -> dict:
    """Focus on ``n`` emitters of the paper's survey (SNR 5-50, I_max 25-250 kcps, 10 ms
    dwell, starts U[0.5, 2] sigma from the listed position), each told only the nominal
    calibration (200 kcps, the paper's sigma +-10 %): the fractions focused (declared focused
    and truly in the zone) within 26 iterations and within 156 measurements, and simulated
    seconds per emitter."""
    from .hardware_runs import survey_emitter_run

    rows = [survey_emitter_run(method, seed, k, tau_s) for k in range(n)]
    it = np.array([r["iterations_to_focus"] for r in rows], dtype=float)
    meas = np.array([r["measurements_to_focus"] for r in rows], dtype=float)
    ok = np.array([r["focused"] for r in rows])
    return {"method": method, "n": n,
            "within 26 iterations (of 7 measurements)": float(np.mean(ok & (it <= 26))),
            "within 156 measurements": float(np.mean(ok & (meas <= 156))),
            "s per emitter": round(float(np.mean([r["seconds"] for r in rows])), 4)}


# -- the run ---------------------------------------------------------------------------------
def _chunks(seeds: list[int], k: int) -> list[list[int]]:
    return [seeds[i::k] for i in range(k) if seeds[i::k]]


def plan(quick: bool, seed: int) -> tuple[list, dict]:
    """Return the tasks and the layout of the tables (what each task key means)."""
    div = 10 if quick else 1
    jobs, layout = _main_jobs(div, seed, 40 if quick else 300)
    return jobs + _settle_jobs(div, seed) + _refocus_jobs(div, seed), layout


def _main_jobs(div: int, seed: int, n_tune: int) -> tuple[list, dict]:
    """The main table: every condition and start set, the default and FiND-6 (each run ends
    at its own checked claim), the tuned raster and Qudi's defaults."""
    jobs, layout = [], {}
    for ci, c in enumerate(conditions()):
        n_runs = (200 if c.budget <= 120 else 100) // div
        raster = tuned_raster(c, seed + ci, n_tune)
        layout[("tuned", ci)] = raster
        for start_set in START_SETS:
            seeds = [seed * 100003 + ci * 10007 + 97 * j + (1 if start_set != "60 %" else 0)
                     for j in range(n_runs)]
            for method in (DEFAULT_METHOD, "paper"):
                key = ("main", ci, start_set, method)
                for chunk in _chunks(seeds, 2):
                    jobs.append(("focus", key, (method, c, start_set, chunk, TYPICAL_TAU_S,
                                                True, None)))
            for name, cfg in (("raster + fit (tuned)", raster),
                              ("raster + fit (Qudi defaults)", QUDI_DEFAULTS)):
                key = ("main", ci, start_set, name)
                jobs.append(("raster", key, (cfg, c, start_set, seeds, TYPICAL_TAU_S)))
    return jobs, layout


def _settle_jobs(div: int, seed: int) -> list:
    """The settle table: SNR 5 and 20 at each settle time constant."""
    jobs = []
    for ci, c in enumerate(conditions()):
        if c.label not in ("SNR 5", "SNR 20"):
            continue
        seeds = [seed * 7919 + ci * 31 + j for j in range(100 // div)]
        for tau in SETTLE_TAUS_S:
            for method in (DEFAULT_METHOD, "paper"):
                jobs.append(("focus", ("settle", ci, tau, method),
                             (method, c, "60 %", seeds, tau, True, None)))
    return jobs


def _refocus_jobs(div: int, seed: int) -> list:
    """One refocus of a 100 kcps emitter: the default (careful) at three dwells, Qudi's
    raster at its 20 ms."""
    jobs = []
    for dwell in (0.5e-3, 1e-3, 2e-3):
        c = photon_condition(100e3 * dwell, 200, dwell)
        seeds = [seed * 6151 + j for j in range(300 // div)]
        for chunk in _chunks(seeds, 2):
            # a refocus that must be right: the method's careful decision (REFOCUS_SETTINGS)
            jobs.append(("focus", ("qudi", dwell, DEFAULT_METHOD),
                         (DEFAULT_METHOD, c, "U[0.5, 2]", chunk, TYPICAL_TAU_S, True,
                          REFOCUS_SETTINGS)))
    c = photon_condition(100e3 * 20e-3, 272, 20e-3)
    jobs.append(("raster", ("qudi", 20e-3, "Qudi defaults"),
                 (QUDI_DEFAULTS, c, "U[0.5, 2]", [seed * 6151 + j for j in range(100 // div)],
                  TYPICAL_TAU_S)))
    return jobs


def run_benchmark(quick: bool = False, seed: int = 1, jobs: int = 2,
                  survey_n: int | None = None) -> dict:
    """Run every table; return the results (see the module docstring)."""
    t0 = time.perf_counter()
    tasks, layout = plan(quick, seed)
    tasks.sort(key=lambda t: -_cost(t))
    results: dict = {}
    with ProcessPoolExecutor(max_workers=max(1, jobs)) as pool:
        futures = [pool.submit(_task, t) for t in tasks]
        survey_n = survey_n if survey_n is not None else (100 if quick else 1000)
        surveys = [pool.submit(survey_runs, survey_n, seed, m) for m in (DEFAULT_METHOD,
                                                                          "paper")]
        for f in futures:
            key, runs = f.result()
            results.setdefault(key, []).extend(runs)
        survey = [s.result() for s in surveys]
    out = _tables(results, layout, seed, quick)
    out["survey"] = survey
    out["wall_s"] = round(time.perf_counter() - t0, 1)
    return out


def _cost(task: tuple) -> float:
    kind, _, args = task
    condition, seeds = args[1], args[3]
    return condition.budget * len(seeds) * (1.0 if kind == "focus" else 0.2)


def _tables(results: dict, layout: dict, seed: int, quick: bool) -> dict:
    return dict(seed=seed, quick=quick, default_method=DEFAULT_METHOD,
                settle_tau_s=TYPICAL_TAU_S, conditions=_main_table(results, layout, seed, quick),
                settle=_settle_table(results), qudi=_refocus_table(results))


def _main_table(results: dict, layout: dict, seed: int, quick: bool) -> list[dict]:
    main = []
    for ci, c in enumerate(conditions()):
        k_cr = crb_measurements(photons=c.photons, background=c.background)
        entry = dict(condition=c.label, snr=round(c.snr, 3), photons=c.photons,
                     background=c.background, dwell_s=c.dwell_s, budget=c.budget,
                     k_cr=round(k_cr, 1), oracle_ml=oracle_ml(c, seed, 500 if quick else 2000),
                     tuned_raster=layout[("tuned", ci)].__dict__, rows=[])
        for start_set in START_SETS:
            for method in (DEFAULT_METHOD, "paper", "raster + fit (tuned)",
                           "raster + fit (Qudi defaults)"):
                runs = results.get(("main", ci, start_set, method), [])
                budget = max(c.budget, 272) if "Qudi" in method else c.budget
                row = summarise(runs, budget) if runs else {}
                entry["rows"].append(dict(start=start_set, method=method, **row))
        main.append(entry)
    return main


def _settle_table(results: dict) -> list[dict]:
    settle = []
    for ci, c in enumerate(conditions()):
        for tau in SETTLE_TAUS_S:
            for method in (DEFAULT_METHOD, "paper"):
                runs = results.get(("settle", ci, tau, method))
                if runs:
                    settle.append(dict(condition=c.label, tau_ms=tau * 1e3, method=method,
                                       **summarise(runs, c.budget)))
    return settle


def _refocus_table(results: dict) -> list[dict]:
    qudi = []
    for key, runs in sorted((k, v) for k, v in results.items() if k[0] == "qudi"):
        _, dwell, method = key
        final = np.array([bool(TargetZone().contains(r.final_offset)) for r in runs])
        secs = np.array([r.elapsed_s for r in runs])
        qudi.append(dict(method=method, dwell_ms=dwell * 1e3, n=len(runs),
                         success=float(final.mean()),
                         success_ci=tuple(round(v, 4) for v in wilson(int(final.sum()),
                                                                        len(runs))),
                         median_s=round(float(np.median(secs)), 4),
                         p95_s=round(float(np.quantile(secs, 0.95)), 4)))
    return qudi


# -- report ----------------------------------------------------------------------------------
def _fmt(v, digits: int = 3) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.{digits}g}"
    return str(v)


def _fix(row: dict) -> str:
    if not row:
        return "-"
    lo, hi = row["fix95_ci"]
    fix = ">budget" if row["fix95"] is None else str(row["fix95"])
    return f"{fix} [{_fmt(lo)}, {_fmt(hi)}]"


def report_markdown(out: dict, command: str) -> str:
    """Return the benchmark's tables as markdown."""
    lines = ["# `find-plugin bench hardware`", "",
             f"Command: `{command}`. Every run goes through the focus loop (or the raster "
             "baseline), the real drivers and the E-727 / SR400 emulators on the simulated "
             f"clock, settle time constant {out['settle_tau_s'] * 1e3:g} ms; each method gets "
             "only a user's knowledge (see `find_plugin/bench/hardware.py`). Default method: "
             f"`{out['default_method']}`.", ""]
    for e in out["conditions"]:
        lines += [f"## {e['condition']} (N = {e['photons']:g}, B = {e['background']:g} per "
                  f"{e['dwell_s'] * 1e3:g} ms dwell, SNR {e['snr']:g}; budget {e['budget']}; "
                  f"K_CR = {e['k_cr']}; prior-free oracle ML = {_fmt(e['oracle_ml'])})", ""]
        rows = [{"start": r["start"], "method": r["method"], "n": r.get("n", "-"),
                 "fix95 [95 % CI]": _fix(r), "s to fix95": _fmt(r.get("seconds")),
                 "final in zone": _fmt(r.get("final")), "decided": _fmt(r.get("decided")),
                 "right when decided": _fmt(r.get("right")),
                 "median run s": _fmt(r.get("elapsed_median_s"))} for r in e["rows"]]
        lines += [markdown_table(rows)]
    lines += ["## Settle time constant (60 % start)", "",
              markdown_table([{"condition": r["condition"], "tau (ms)": r["tau_ms"],
                               "method": r["method"], "fix95 [95 % CI]": _fix(r),
                               "s to fix95": _fmt(r["seconds"])} for r in out["settle"]])]
    lines += ["## One refocus of the same emitter (I_max 100 kcps, 1.1 kcps background, start "
              "U[0.5, 2] sigma): each method at its own dwell; the default with its careful "
              "decision (`careful=True`: after a full cycle of samples and three sure fits in a "
              "row)", "",
              markdown_table([{"method": r["method"], "dwell (ms)": r["dwell_ms"], "n": r["n"],
                               "success [95 % CI]": f"{r['success']:.3f} [{r['success_ci'][0]}, "
                                                    f"{r['success_ci'][1]}]",
                               "median s": r["median_s"], "p95 s": r["p95_s"]}
                              for r in out["qudi"]])]
    lines += ["## Survey of the paper's emitters through the same path", "",
              markdown_table(out["survey"]), f"wall time {out['wall_s']} s", ""]
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``bench hardware`` options."""
    add_output_arguments(parser)
    add_seed_argument(parser, 1)
    parser.add_argument("--quick", action="store_true", help="about N / 10 runs (smoke run)")
    add_jobs_argument(parser)
    parser.add_argument("--survey", type=int, default=None,
                        help="emitters in the survey table (default 1000, quick 100)")


def run(args: argparse.Namespace) -> int:
    """Run ``bench hardware`` from parsed arguments."""
    out = run_benchmark(args.quick, args.seed, args.jobs, args.survey)
    command = f"find-plugin bench hardware --seed {args.seed}" + (" --quick" if args.quick
                                                                   else "")
    publish(report_markdown(out, command), out, args.json, args.markdown)
    return 0


def main(argv: list[str] | None = None) -> int:
    """Run ``bench hardware`` standalone (``python -m find_plugin.bench.hardware``)."""
    parser = argparse.ArgumentParser(prog="find-plugin bench hardware")
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
