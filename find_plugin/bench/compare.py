"""``find-plugin bench compare``: FiND variants and baselines in one measurement accounting.

Setting (normalised units, emitter at the origin): every run starts at r0 = 1.01 (60 % of I_max)
in a random direction. Noise: the paper's additive Gaussian model at SNR 1, 2, 5, 10, 20, and
Poisson counts with N = 1, 3, 10, 30, 100 photons at the peak per sample, without background
and with B = 0.1 N background photons per sample. Every sample is one measurement (one dwell).
The budget per condition is B_max = clip(2.5 K_CR, 60, 800) measurements.

Metrics per method (N runs: 2000 at budget 60, 500 up to 216, 600 above):

- ``entry_med`` / ``entry_p95``: measurements at first entry into the target zone
  (|u| <= r_eps = sqrt(0.2)), median and 95th percentile (None: not reached in the budget);
- ``success``: the paper's criterion (entered, then mean intensity >= 0.9), with a Wilson 95 %
  interval;
- ``fix95``: the number of measurements after which at least 95 % of the runs stay inside the
  zone for the rest of the budget (the 95th percentile of the per-run "last exit + 1"
  checkpoint), with a distribution-free 95 % interval from binomial order statistics;
- ``K_CR``: the Cramér-Rao bound (find_plugin.core.cramer_rao): with J_max the largest Fisher
  information one sample can carry about the emitter position (Gaussian noise:
  SNR^2 / e at |u| = 1; Poisson: max over |u| of N^2 |u|^2 g^2 / (N g + B)), an efficient
  estimator from K optimally placed samples has covariance 3 / (K J_max) per axis, and its
  95 % error ball fits inside r_eps when K >= K_CR = 3 chi2_3(0.95) / (r_eps^2 J_max)
  (= 318.6 / SNR^2 for Gaussian noise, 159.3 / N for Poisson without background; >= 3);
- ``seconds``: simulated wall time to reach fix95: measurements x dwell + stage moves x settle
  (Gaussian conditions: dwell 10 ms; Poisson: dwell = N / 100 kcps; settle 5 ms per move;
  FiND variants, SPSA, NES and PSO move for every sample, a raster line is one continuous scan
  with one settle per line).

The survey (paper Fig. 4 with the anisotropic PSF sigma = 0.12/0.10/0.37 µm): 10,000 emitters,
SNR ~ U(5, 50), I_max ~ U(25, 250) kcps, starts at |u| ~ U(0.5, 2) in a random direction,
parameters designed for SNR 10 and 200 kcps (emitter amplitude I_max / 200 kcps): the fraction
focused (entered and the success criterion over the run) within 26, 40 and 60 iterations and
within 156 measurements (= 26 six-point iterations).

FiND variants all run through :func:`find_plugin.bench.montecarlo.run_focus` on a core
``Focuser``; the baselines are in :mod:`find_plugin.bench.baselines`, tuned per condition by a
grid search on an independent tuning batch (rasters: 1000 runs, the cheapest grid with >= 95 %
final in-zone; iterative optimisers: 200 runs, the smallest fix95).

The headline rows (:data:`REALISTIC`) give each method only what a user has
(:mod:`~find_plugin.bench.realistic`: I_max and sigma known to +-10 %, the SNR to +-30 %, the
background measured, no start distance). The default method
(:data:`find_plugin.core.methods.DEFAULT_METHOD`) is also run told the exact calibration, and
told what the single-emitter conditions give (:data:`DEFAULT_KNOWLEDGE`: the emitter's peak is
the calibrated I_max, the start is at 60 % intensity known to about +- 9 % of I_max): those
rows are labelled with what they are told and are not the headline.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from ..core import Calibration, GradientStep, SixPointStencil, TargetZone
from ..core.cramer_rao import crb_measurements
from ..core.methods import (
    DEFAULT_METHOD,
    Knowledge,
    Method,
    make_method,
    method_info,
    registered_methods,
)
from ..core.theory import optimal_parameters
from . import baselines
from .baselines import MethodTrace
from .metrics import metrics
from .montecarlo import random_directions, random_starts, run_focus
from .noise import GaussianNoise, PoissonNoise
from .realistic import realistic_trace
from .report import add_jobs_argument, add_output_arguments, add_seed_argument

R0 = 1.01
GAUSS_DWELL_S = 10e-3
POISSON_PEAK_CPS = 100e3
BACKGROUND_FRACTION = 0.1
#: What the default method is told in the single-emitter conditions: the emitter's peak is the
#: calibrated I_max (amplitude 1) and the start intensity is 60 % (r0 = 1.01), known to about
#: +- 9 % of I_max (start_distance_sd 0.15).
DEFAULT_KNOWLEDGE = dict(amplitude_known=True, start_distance=R0, start_distance_sd=0.15)


# -- conditions ------------------------------------------------------------------------------
def conditions() -> list[dict]:
    """Return the benchmark's noise conditions (label, noise, snr, photons, background, K_CR)."""
    out = []
    for snr in (1, 2, 5, 10, 20):
        out.append(dict(label=f"SNR {snr}", kind="gauss", snr=float(snr), photons=None,
                        background=0.0, k_cr=crb_measurements(snr=snr), dwell_s=GAUSS_DWELL_S))
    for frac in (0.0, BACKGROUND_FRACTION):
        for n in (1, 3, 10, 30, 100):
            b = frac * n
            out.append(dict(label=f"N {n}" + (f", B {b:g}" if b else ""), kind="poisson",
                            snr=float(n / math.sqrt(n + b)), photons=float(n), background=b,
                            k_cr=crb_measurements(photons=n, background=b),
                            dwell_s=n / POISSON_PEAK_CPS))
    for c in out:
        c["budget"] = int(12 * math.ceil(min(800.0, max(60.0, 2.5 * c["k_cr"])) / 12))
    return out


def make_noise(c: dict):
    """Return the noise model of condition ``c``."""
    if c["kind"] == "gauss":
        return GaussianNoise(c["snr"])
    return PoissonNoise(c["photons"], c["background"])


# -- FiND variants (all through run_focus) ---------------------------------------------------
def find_trace(method: Method, starts, noise, budget: int, rng, brightness=None
               ) -> MethodTrace:
    """Run ``method`` on a core Focuser via ``run_focus`` for ``budget`` measurements."""
    focuser = method.focuser(starts, keep_trajectory=True)
    k = focuser.measurements_per_iteration
    runs = run_focus(focuser, noise, budget // k, rng, brightness=brightness)
    m = np.arange(runs.offsets.shape[0]) * k
    return MethodTrace(method.label, runs.offsets, m, m + (m > 0))


def condition_knowledge(c: dict, **told) -> Knowledge:
    """Return the noise knowledge of condition ``c`` (plus what a method is ``told``)."""
    if c["kind"] == "gauss":
        return Knowledge(snr=c["snr"], **told)
    return Knowledge(photons=c["photons"], background=c["background"], **told)


#: The realistic rows (registry name -> label): every run told only what a user knows
#: (:mod:`~find_plugin.bench.realistic`).
REALISTIC = {DEFAULT_METHOD: "default, realistic (I_max, sigma +-10 %, SNR +-30 %, no start)",
             "paper": "FiND-6 (paper), realistic (same knowledge)"}


def variants(kind: str) -> dict[str, str]:
    """Return the registered methods that run as they are in a condition of noise ``kind``
    ("gauss", "poisson"): label -> registry name. Not the default (its own rows), not the
    trackers, and a method that needs photon counts only in Poisson conditions."""
    return {info.label: info.name for info in registered_methods()
            if info.name != DEFAULT_METHOD and not info.tracks
            and (kind == "poisson" or not info.needs_photons)}


def find_methods(c: dict) -> dict[str, Callable[[], Method]]:
    """Return the FiND variants for condition ``c`` (factories: rules keep per-run memory)."""
    plain = condition_knowledge(c)
    told = condition_knowledge(c, **DEFAULT_KNOWLEDGE)
    chosen = variants(c["kind"])
    photons = {label: name for label, name in chosen.items()
               if method_info(name).needs_photons}  # listed after the default's rows
    methods: dict[str, Callable[[], Method]] = {
        label: (lambda name=name: make_method(name, plain))
        for label, name in chosen.items() if label not in photons}
    methods["default, exact calibration"] = lambda: _renamed(
        make_method(DEFAULT_METHOD, plain), "default, told the exact I_max, sigma and SNR")
    methods["default"] = lambda: _renamed(
        make_method(DEFAULT_METHOD, told), "default, told the exact I_max and the 60 % start "
        "shell (informed)")
    methods.update({label: (lambda name=name: make_method(name, plain))
                    for label, name in photons.items()})
    return methods


def _renamed(method: Method, label: str) -> Method:
    method.label = label
    return method


# -- baseline tuning -----------------------------------------------------------------------
RASTER_N = (5, 7, 9, 11, 15)
REPEATS = (1, 2, 4, 8, 16, 32, 64)


def tune_raster(fn, c: dict, n_tune: int, seed: int) -> dict:
    """Return the cheapest (n_xy = n_z, repeats) with >= 95 % final in-zone on a tuning batch."""
    zone = TargetZone()
    rng = np.random.default_rng([seed, 7001])
    starts = random_starts(n_tune, R0, rng)
    best = None
    for n_grid in RASTER_N:
        for rep in REPEATS:
            cost = (n_grid * n_grid + n_grid) * rep
            if best is not None and cost >= best["cost"]:
                break
            tr = fn(starts, make_noise(c), rng, n_xy=n_grid, n_z=n_grid, repeats=rep)
            if zone.contains(tr.offsets[-1]).mean() >= 0.95:
                best = dict(n_xy=n_grid, n_z=n_grid, repeats=rep, cost=cost)
                break
    return best or dict(n_xy=15, n_z=15, repeats=REPEATS[-1], cost=None)


def _score(trace: MethodTrace) -> float:
    row = metrics(trace, 1.0)
    if row["fix95"] is not None:
        return float(row["fix95"])
    inside = TargetZone().contains(trace.offsets[-1]).mean()
    return float(trace.measurements[-1] * (2.0 - inside))


OPTIMISER_GRIDS = {
    "SPSA": (baselines.spsa, [dict(a=a, c=cc) for a in (0.5, 1.5, 4.0) for cc in (0.6, 1.0)]),
    "NES": (baselines.nes, [dict(population=p, learning_rate=lr, sigma=s)
                            for p in (6, 12) for lr in (0.5, 1.5) for s in (0.7, 1.0)]),
    "PSO": (baselines.pso, [dict(particles=p, inertia=w) for p in (6, 12) for w in (0.4, 0.7)]),
}


def tune_optimiser(name: str, c: dict, n_tune: int, seed: int) -> dict:
    """Return the grid point with the smallest fix95 (or best final in-zone) on a tuning batch."""
    fn, grid = OPTIMISER_GRIDS[name]
    scores = []
    for i, kw in enumerate(grid):
        rng = np.random.default_rng([seed, 7002, i])
        starts = random_starts(n_tune, R0, rng)
        scores.append(_score(fn(starts, make_noise(c), rng, budget=c["budget"], **kw)))
    return grid[int(np.argmin(scores))]


# -- survey ---------------------------------------------------------------------------------
def survey(n: int, seed: int) -> list[dict]:
    """Return the anisotropic-PSF survey rows (fractions focused) for every method."""
    rng = np.random.default_rng([seed, 9001])
    snr = rng.uniform(5, 50, n)
    amp = rng.uniform(25e3, 250e3, n) / 200e3
    starts = random_directions(n, rng) * rng.uniform(0.5, 2.0, n)[:, None]
    noise = GaussianNoise(snr / amp)  # noise std amp / SNR in units of the designed I_max

    def bright(i, r):
        return amp

    design = optimal_parameters(10.0)
    cal = Calibration()  # the paper's sigma 0.12/0.10/0.37 µm
    d_iso, l_iso = cal.isotropic_parameters(1.0, design.learning_rate)
    zone = TargetZone()
    methods = {
        "FiND-6 paper-style single step": Method("FiND-6 paper-style single step",
                                                 SixPointStencil(), GradientStep(l_iso), d_iso),
        "FiND-6 per-axis scaled": Method("FiND-6 per-axis scaled", SixPointStencil(),
                                         GradientStep(design.learning_rate), 1.0),
        # the survey: emitters of unknown brightness (amplitude prior N(1, 1)), no start distance
        "default": make_method(DEFAULT_METHOD, Knowledge(snr=10.0, amplitude_sd=1.0)),
    }
    rows = []
    for i, method in enumerate(methods.values()):
        k = method.stencil.n_points
        tr = find_trace(method, starts, noise, 60 * k, np.random.default_rng([seed, 9002, i]),
                        brightness=bright)
        rows.append(_survey_row(tr, k, zone))
    cfg = tune_raster(baselines.raster_fit, dict(kind="gauss", snr=10.0, photons=None,
                                                 background=0.0), 200, seed)
    tr = baselines.raster_fit(starts * 1.0, _Scaled(noise, amp), np.random.default_rng(
        [seed, 9003]), n_xy=cfg["n_xy"], n_z=cfg["n_z"], repeats=cfg["repeats"])
    rows.append(_survey_row(tr, None, zone))
    return rows


class _Scaled:
    """Noise wrapper applying a per-run brightness before the noise (for baselines)."""

    def __init__(self, noise, amp) -> None:
        self.noise, self.amp = noise, amp

    def measure(self, g, rng):
        return self.noise.measure(g * self.amp[:, None], rng)


def _survey_row(tr: MethodTrace, k: int | None, zone: TargetZone) -> dict:
    t_in = zone.t_focus(tr.offsets)
    ok = zone.success(tr.offsets)
    m_in = np.where(t_in >= 0, tr.measurements[np.maximum(t_in, 0)], np.inf)
    row = dict(method=tr.name, n=int(t_in.size))
    for it in (26, 40, 60):
        row[f"within_{it}_it"] = (None if k is None else
                                  float(np.mean(ok & (t_in >= 0) & (t_in <= it))))
    row["within_156_meas"] = float(np.mean(ok & (m_in <= 156)))
    return row


# -- main -----------------------------------------------------------------------------------
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``bench compare`` options to ``parser``."""
    add_output_arguments(parser, "tables")
    add_seed_argument(parser, 1)
    parser.add_argument("--quick", action="store_true", help="N / 10 everywhere (smoke run)")
    add_jobs_argument(parser)


def _fmt(v, ci=None) -> str:
    if v is None:
        return ">budget"
    s = f"{v:g}" if isinstance(v, float) else str(v)
    if ci is not None:
        lo, hi = ("-" if x is None else str(x) for x in ci)
        s += f" [{lo}, {hi}]"
    return s


def _condition_runs(c: dict, n_runs: int) -> int:
    """Return the runs per method of condition ``c`` (the ML fits cost O(budget^2) per run)."""
    if c["budget"] <= 60:
        return 2 * n_runs  # cheap; fix95 is resolved to one measurement here
    return n_runs // 2 if c["budget"] <= 216 else n_runs * 6 // 10


def run_condition(ci: int, c: dict, seed: int, n_runs: int, n_tune: int) -> dict:
    """Return the metric rows of every method in condition number ``ci``."""
    noise = make_noise(c)
    n_c = _condition_runs(c, n_runs)
    starts = random_starts(n_c, R0, np.random.default_rng([seed, ci, 999]))
    rows = []
    # the headline: what a user has (I_max and sigma +-10 %, SNR +-30 %, no start distance)
    for mi, (name, label) in enumerate(REALISTIC.items(), start=40):
        tr = realistic_trace(name, c, starts, c["budget"], np.random.default_rng([seed, ci, mi]),
                             label)
        rows.append(metrics(tr, c["dwell_s"]))
    for mi, factory in enumerate(find_methods(c).values()):
        tr = find_trace(factory(), starts, noise, c["budget"],
                        np.random.default_rng([seed, ci, mi]))
        rows.append(metrics(tr, c["dwell_s"]))
    for mi, fn in enumerate((baselines.raster_fit, baselines.raster_argmax), start=50):
        cfg = tune_raster(fn, c, 5 * n_tune, seed + 1000 * ci)  # cheap: a larger tuning batch
        tr = fn(starts, noise, np.random.default_rng([seed, ci, mi]), n_xy=cfg["n_xy"],
                n_z=cfg["n_z"], repeats=cfg["repeats"])
        row = metrics(tr, c["dwell_s"])
        row["method"] += f" ({cfg['n_xy']}x{cfg['n_xy']}+{cfg['n_z']}, x{cfg['repeats']})"
        rows.append(row)
    for mi, name in enumerate(OPTIMISER_GRIDS, start=60):
        kw = tune_optimiser(name, c, n_tune, seed + 1000 * ci)
        fn = OPTIMISER_GRIDS[name][0]
        tr = fn(starts, noise, np.random.default_rng([seed, ci, mi]), budget=c["budget"], **kw)
        row = metrics(tr, c["dwell_s"])
        row["method"] += " (" + ", ".join(f"{k}={v:g}" for k, v in kw.items()) + ")"
        rows.append(row)
    return dict(label=c["label"], snr=c["snr"], photons=c["photons"],
                background=c["background"], k_cr=round(c["k_cr"], 2), budget=c["budget"],
                n=n_c, rows=rows)


def _condition_lines(entry: dict) -> list[str]:
    lines = [f"## {entry['label']} (SNR at peak {entry['snr']:.3g}; K_CR = {entry['k_cr']:.1f} "
             f"measurements; budget {entry['budget']}; {entry['n']} runs)", "",
             "| method | entry median | entry p95 | success [95 % CI] | fix95 [95 % CI] "
             "| s to fix95 |", "|---|---|---|---|---|---|"]
    for r in entry["rows"]:
        sec = "-" if r["seconds"] is None else f"{r['seconds']:.3g}"
        lines.append(f"| {r['method']} | {_fmt(r['entry_med'])} | {_fmt(r['entry_p95'])} | "
                     f"{r['success']:.3f} [{r['success_ci'][0]:.3f}, "
                     f"{r['success_ci'][1]:.3f}] | {_fmt(r['fix95'], r['fix95_ci'])} "
                     f"| {sec} |")
    return lines + [""]


def _task(job: tuple) -> tuple:
    kind, args = job
    if kind == "survey":
        return kind, survey(*args)
    return kind, run_condition(*args)


def run(args: argparse.Namespace) -> dict:
    """Run the benchmark, print markdown tables and optionally write JSON; return the result."""
    t_start = time.perf_counter()
    div = 10 if args.quick else 1
    n_runs, n_tune, n_survey = 1000 // div, 200 // div * (2 if div > 1 else 1), 10000 // div
    seed = int(args.seed)
    jobs = max(1, int(getattr(args, "jobs", 2)))
    out = dict(N=n_runs, N_tune=n_tune, N_survey=n_survey, seed=seed, conditions=[])
    lines = [f"# find-plugin bench compare (N = {2 * n_runs} runs per method at budget 60, "
             f"fewer at longer budgets; seed {seed})", ""]
    conds = conditions()
    # the longest tasks first, so that the two workers finish together
    tasks = [("survey", (n_survey, seed))] + [
        ("condition", (ci, c, seed, n_runs, n_tune)) for ci, c in
        sorted(enumerate(conds), key=lambda t: -t[1]["budget"])]
    if jobs == 1:
        results = [_task(t) for t in tasks]
    else:
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            results = list(pool.map(_task, tasks))
    by_label = {r["label"]: r for kind, r in results if kind == "condition"}
    for c in conds:
        entry = by_label[c["label"]]
        out["conditions"].append(entry)
        lines += _condition_lines(entry)
    print("\n".join(lines), flush=True)
    srows = next(r for kind, r in results if kind == "survey")
    out["survey"] = srows
    sl = ["## Survey, anisotropic PSF (sigma 0.12/0.10/0.37 µm)", "",
          "| method | within 26 it | within 40 it | within 60 it | within 156 meas |",
          "|---|---|---|---|---|"]
    for r in srows:
        sl.append(f"| {r['method']} | {_fmt(r['within_26_it'])} | {_fmt(r['within_40_it'])} | "
                  f"{_fmt(r['within_60_it'])} | {r['within_156_meas']:.4f} |")
    print("\n".join(sl), flush=True)
    lines += sl
    out["wall_s"] = round(time.perf_counter() - t_start, 1)
    lines += ["", f"wall time {out['wall_s']} s ({jobs} worker processes)"]
    print(f"\nwall time {out['wall_s']} s")
    out["markdown"] = "\n".join(lines)
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(out, fh, indent=1)
    if getattr(args, "markdown", None):
        with open(args.markdown, "w", encoding="utf-8") as fh:
            fh.write(out["markdown"] + "\n")
    return out


def main(argv: list[str] | None = None) -> None:
    """Run ``bench compare`` standalone (``python -m find_plugin.bench.compare``)."""
    parser = argparse.ArgumentParser(prog="find-plugin bench compare")
    add_arguments(parser)
    run(parser.parse_args(argv))


if __name__ == "__main__":
    main()
