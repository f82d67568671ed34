"""``find-plugin bench psf``: is "focused" right on real, non-Gaussian confocal PSFs?

Every registered focusing method runs through the product's own path — the focus loop with its
final check, the real drivers, the E-727 and SR400 emulators on the simulated clock (settle
time constant 5 ms) — until it says "focused" or its budget ends, on one emitter seen through
the Gaussian PSF and through vectorial confocal PSFs (:mod:`find_plugin.sim.optics`):
aberration-free air objectives, oil objectives imaging into water at depths of 0-20 µm, air
objectives used through cover glass 40 µm off their design. Qudi's default refocus (16 x 16 XY
+ 16 Z raster with Gaussian fits) is the baseline row.

What each method is told (a user's knowledge, never the truth):

- ``user``: sigma per axis = the sigma of a Gaussian fitted to the real PSF, times a factor in
  [0.9, 1.1]; I_max = the real peak rate times a factor in [0.9, 1.1]; the background measured
  in 100 dwells; no SNR (the methods that need one, FiND-6 and its variants, get it +-30 %); no
  start distance;
- ``auto``: the product's own auto-calibration (:func:`~find_plugin.loops.autocalibrate.
  autocalibrate`, run on the same microscope first, its measurements not counted).

The start is r0 ~ U[0.5, 2] fitted sigmas from the PSF's real maximum. Judged against the truth:
the real (noiseless) intensity at the position the run leaves the stage, over the PSF's real
peak:

- ``success``: claimed "focused" and truly >= 0.9 of the peak;
- ``false focused``: claimed "focused" but truly < 0.9 (of all runs; goal <= 1 %);
- ``fix95`` / ``s95``: the measurements (simulated seconds) after which 95 % of the runs have
  succeeded (``>budget`` when fewer than 95 % do);
- ``fallback``: runs in which a model-based method fell back to FiND-6;
- ``calibration failed``: runs the product refused before focusing, claiming nothing: the
  auto-calibration failed, or the SNR a method that needs one was told is above what the
  calibration's I_max and background allow (an auto-calibration that found a peak far
  dimmer than the real one: the command line exits 2 there with that message).
"""

from __future__ import annotations

import argparse
import math
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass

import numpy as np

from ..core import Calibration
from ..core.methods import method_info, registered_methods
from ..core.parameters import resolve_parameters
from ..hardware import open_hardware
from ..loops.autocalibrate import AutoCalibrationError, autocalibrate
from ..loops.focus import focus
from ..loops.options import AutoCalibrationOptions, FocusOptions
from ..loops.outcome import Status
from ..loops.safety import SafeStage
from ..sim.microscope import SimulatedMicroscope
from ..sim.optics import make_psf
from ..sim.sample import Detector, Emitter, Sample
from ..sim.scenarios import Scenario
from .hardware_runs import (
    BOX_UM,
    CENTRE_UM,
    DARK_CPS,
    MAX_STEP_UM,
    Condition,
    photon_condition,
    snr_condition,
)
from .metrics import wilson
from .raster import QUDI_DEFAULTS, raster_refocus
from .report import (
    add_jobs_argument,
    add_output_arguments,
    add_seed_argument,
    markdown_table,
    publish,
)

#: The PSF cases of the table (names of :data:`find_plugin.sim.optics.PSF_PRESETS`).
CASES = ("gaussian", "air-0.8", "air-0.95", "oil-1.4-water-0um", "oil-1.4-water-10um",
         "oil-1.45-water-20um", "air-0.95-cover+40um", "air-0.95-cover-40um")
SNRS = (2.0, 5.0, 20.0, 50.0)
BUDGETS = {2.0: 420, 5.0: 180, 20.0: 84, 50.0: 84}
QUDI = "Qudi defaults"
SUCCESS_LEVEL = 0.9


def focusing_methods() -> list[str]:
    """Return the registered methods that focus (not the trackers)."""
    return [info.name for info in registered_methods() if not info.tracks]


@dataclass(frozen=True)
class Task:
    """One cell's runs: ``method`` (or :data:`QUDI`) on ``case`` at ``snr`` with ``how`` the
    calibration is obtained (user / auto), for ``seeds``."""

    case: str
    snr: float
    method: str
    how: str
    seeds: tuple[int, ...]


def _scenario(case: str, condition: Condition, seed: int):
    """Return (scenario, psf model, true peak position µm) for one run."""
    psf = make_psf(case)
    rng = np.random.default_rng([seed, 41])
    sigma = np.asarray(psf.fitted_sigma_um, dtype=float)
    emitter = Emitter(CENTRE_UM.copy(), condition.peak_rate_cps, tuple(sigma), name="E")
    background = max(condition.background_rate_cps - DARK_CPS, 0.0)
    sample = Sample([emitter], background,
                    Detector(dark_cps=min(DARK_CPS, condition.background_rate_cps)), None,
                    seed=seed, psf=None if case == "gaussian" else psf)
    peak = CENTRE_UM + np.asarray(psf.peak_offset_um, dtype=float)
    u = rng.standard_normal(3)
    start = peak + sigma * u / np.linalg.norm(u) * rng.uniform(0.5, 2.0)
    sc = Scenario("bench-psf", seed, sample, [emitter], start, condition.dwell_s,
                  condition.label, target_snr=condition.snr,
                  coarse_positions_um=start[None, :].copy())
    return sc, psf, peak


def _user_calibration(condition: Condition, sigma_um, rng: np.random.Generator) -> Calibration:
    sigma = np.asarray(sigma_um, dtype=float) * rng.uniform(0.9, 1.1, 3)
    bg = rng.poisson(condition.background * 100) / 100 / condition.dwell_s
    return Calibration(sigma_um=tuple(sigma),
                       peak_rate_cps=condition.peak_rate_cps * rng.uniform(0.9, 1.1),
                       background_cps=bg, dwell_s=condition.dwell_s)


#: Above this SNR the background cannot be 4x the signal (the background-dominated conditions
#: of ``bench hardware``): at SNR 50 that would be 5 Mcps, the detector's limit.
MAX_BACKGROUND_DOMINATED_SNR = 20.0


def condition_for(snr: float) -> Condition:
    """Return the emitter of in-focus SNR ``snr`` per 10 ms dwell: background-dominated (B = 4 N,
    as in ``bench hardware``) up to SNR 20; above, a bright emitter on the typical 1.1 kcps
    background (SNR 50: 251 kcps)."""
    if snr <= MAX_BACKGROUND_DOMINATED_SNR:
        return snr_condition(snr, BUDGETS[snr])
    b = 1100.0 * 10e-3
    photons = 0.5 * (snr**2 + math.sqrt(snr**4 + 4.0 * snr**2 * b))  # N / sqrt(N + B) = snr
    c = photon_condition(photons, BUDGETS[snr], 10e-3)
    return Condition(f"SNR {snr:g}", c.photons, c.background, c.dwell_s, c.budget)


def _parameters(cal: Calibration, method: str, snr_told: float):
    """Resolve ``method``'s parameters: a method that needs an SNR for its learning rate is
    told one (+-30 %); the others (model-based, or modelling the counts) are not."""
    if method_info(method).needs_snr:
        return resolve_parameters(cal, method, snr=snr_told, max_step_um=MAX_STEP_UM)
    return resolve_parameters(cal, method, max_step_um=MAX_STEP_UM)


def one_run(case: str, snr: float, method: str, how: str, seed: int) -> dict:
    """Run one focus; return its claim, true final intensity, measurements and seconds."""
    condition = condition_for(snr)
    sc, psf, _ = _scenario(case, condition, seed)
    hw = open_hardware(microscope=SimulatedMicroscope(sc, seed=seed, stage_settle_tau_s=5e-3))
    rng = np.random.default_rng([seed, 43])
    try:
        start = np.asarray(hw.stage.target_um(), dtype=float)
        if how == "auto":
            try:
                cal = autocalibrate(hw.stage, hw.counter, AutoCalibrationOptions(
                    dwell_s=condition.dwell_s, sigma_guess_um=psf.fitted_sigma_um))
            except AutoCalibrationError:  # the product refuses to go on: nothing claimed
                return dict(claimed=False, intensity=float("nan"), measurements=0,
                            seconds=float(hw.clock.now()), fallback=False,
                            calibration_failed=True)
            hw.stage.move_to_um(start)
            hw.stage.wait_on_target(1.0)  # back at the start
        else:
            cal = _user_calibration(condition, psf.fitted_sigma_um, rng)
        t0 = hw.clock.now()
        if method == QUDI:
            safe = SafeStage.around(hw.stage, start, BOX_UM, MAX_STEP_UM)
            final = raster_refocus(safe, hw.counter, cal, QUDI_DEFAULTS)
            claimed, measurements, fallback = True, QUDI_DEFAULTS.measurements, False
        else:
            try:
                params = _parameters(cal, method, condition.snr * rng.uniform(0.7, 1.3))
            except ValueError:  # the SNR told contradicts the calibration: the product refuses
                return dict(claimed=False, intensity=float("nan"), measurements=0,
                            seconds=float(hw.clock.now() - t0), fallback=False,
                            calibration_failed=True)
            out = focus(hw.stage, hw.counter, cal, params, FocusOptions(
                max_measurements=condition.budget, bounding_box_um=BOX_UM, lost_threshold=None,
                clock=hw.clock))
            final = out.final_um
            claimed, measurements = out.status == Status.FOCUSED, out.measurements
            fallback = bool(out.fallback)
        seconds = hw.clock.now() - t0
    finally:
        hw.close()
    true_i = float(psf.weights((np.asarray(final, dtype=float) - CENTRE_UM)[None])[0])
    return dict(claimed=bool(claimed), intensity=true_i, measurements=int(measurements),
                seconds=float(seconds), fallback=fallback, calibration_failed=False)


def _run_task(task: Task) -> list[dict]:
    return [one_run(task.case, task.snr, task.method, task.how, s) for s in task.seeds]


def plan(runs: int, seed: int, cases=CASES, methods=None) -> list[Task]:
    """Return the tasks: every focusing method with a user's calibration, the default and
    FiND-6 also with the auto-calibration, and Qudi's defaults, per case and SNR."""
    methods = list(methods or focusing_methods())
    tasks = []
    for ci, case in enumerate(cases):
        for si, snr in enumerate(SNRS):
            seeds = [seed * 1000003 + ci * 10007 + si * 101 + j for j in range(runs)]
            cells = [(m, "user") for m in methods] + [(QUDI, "user")]
            cells += [(m, "auto") for m in ("ml-placed", "paper") if m in methods]
            for method, how in cells:
                for k in range(0, runs, 5):
                    tasks.append(Task(case, snr, method, how, tuple(seeds[k:k + 5])))
    return tasks


def summarise(results: list[dict], budget: int) -> dict:
    """Return the row figures of one cell's runs."""
    n = len(results)
    ok = np.array([r["claimed"] and r["intensity"] >= SUCCESS_LEVEL for r in results])
    false = np.array([r["claimed"] and r["intensity"] < SUCCESS_LEVEL for r in results])
    fix95 = _q95_of_successes(results, ok, "measurements")
    s95 = _q95_of_successes(results, ok, "seconds")
    lo, hi = wilson(int(false.sum()), n)
    return {"n": n, "success": round(float(ok.mean()), 3),
            "false focused": round(float(false.mean()), 3),
            "false 95 % CI": f"[{lo:.3f}, {hi:.3f}]",
            "fix95": int(fix95) if np.isfinite(fix95) else ">budget",
            "s95": round(float(s95), 3) if np.isfinite(s95) else "-",
            "median measurements": int(np.median([r["measurements"] for r in results])),
            "fallback": round(float(np.mean([r["fallback"] for r in results])), 3),
            "calibration failed": int(sum(r["calibration_failed"] for r in results))}


def _q95_of_successes(results: list[dict], ok: np.ndarray, key: str) -> float:
    """The 95 % quantile over all runs of ``key`` (inf for a run that did not succeed)."""
    if not results:
        return math.inf
    values = np.sort([r[key] if s else math.inf for r, s in zip(results, ok, strict=True)])
    return values[int(math.ceil(0.95 * len(results))) - 1]


def run_benchmark(runs: int = 40, seed: int = 1, jobs: int = 2, cases=CASES,
                  methods=None) -> dict:
    """Run the table; return {"rows": [...], ...}."""
    tasks = plan(runs, seed, cases, methods)
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        results = list(pool.map(_run_task, tasks))
    cells: dict[tuple, list] = {}
    for task, res in zip(tasks, results, strict=True):
        cells.setdefault((task.case, task.snr, task.method, task.how), []).extend(res)
    rows = []
    for (case, snr, method, how), res in cells.items():
        rows.append({"PSF": case, "SNR": snr, "method": method, "calibration": how,
                     **summarise(res, BUDGETS[snr])})
    pooled: dict[tuple, list] = {}  # every case: the false rate with a useful interval
    for (_case, snr, method, how), res in cells.items():
        pooled.setdefault((method, how, "all SNR"), []).extend(res)
        if snr >= 5:
            pooled.setdefault((method, how, "SNR >= 5"), []).extend(res)
    summary = [{"method": m, "calibration": how, "SNR": which,
                **{k: v for k, v in summarise(res, 0).items()
                   if k in ("n", "success", "false focused", "false 95 % CI", "fallback",
                            "calibration failed")}}
               for (m, how, which), res in pooled.items()]
    return {"seed": seed, "runs": runs, "rows": rows, "summary": summary,
            "wall_s": round(time.perf_counter() - t0, 1)}


def to_markdown(out: dict, command: str) -> str:
    """Return the tables as markdown, one per PSF case."""
    lines = ["# `find-plugin bench psf`", "", f"Command: `{command}` ({out['wall_s']} s wall). "
             "Success: claimed \"focused\" and the real intensity >= 0.9 of the real peak; "
             "false focused: claimed but < 0.9 (share of all runs, Wilson 95 % interval); "
             "fix95: measurements after which 95 % of runs succeeded. See "
             "`find_plugin/bench/psf.py` for what each method is told.", ""]
    columns = ["SNR", "method", "calibration", "n", "success", "false focused",
               "false 95 % CI", "fix95", "s95", "median measurements", "fallback",
               "calibration failed"]
    lines += ["## Every PSF case together", "", markdown_table(out["summary"], [
        "method", "calibration", "SNR", "n", "success", "false focused", "false 95 % CI",
        "fallback", "calibration failed"])]
    for case in dict.fromkeys(r["PSF"] for r in out["rows"]):
        lines += [f"## {case}", "", markdown_table(
            [r for r in out["rows"] if r["PSF"] == case], columns)]
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the benchmark's options."""
    add_output_arguments(parser)
    add_seed_argument(parser, 1)
    parser.add_argument("--runs", type=int, default=40, help="runs per cell (default 40)")
    parser.add_argument("--quick", action="store_true", help="10 runs per cell (smoke run)")
    add_jobs_argument(parser)
    parser.add_argument("--cases", default=",".join(CASES),
                        help=f"comma-separated PSF cases (default {','.join(CASES)})")
    parser.add_argument("--methods", default=None,
                        help="comma-separated methods (default: every focusing method)")


def run(args: argparse.Namespace) -> int:
    """Run from parsed arguments; return the exit code."""
    runs = 10 if args.quick else int(args.runs)
    if runs < 1:
        raise ValueError(f"--runs must be >= 1, got {runs}")
    cases = tuple(c for c in args.cases.split(",") if c)
    for c in cases:
        make_psf(c)  # ValueError listing the names for an unknown one
    methods = None if args.methods is None else [m for m in args.methods.split(",") if m]
    out = run_benchmark(runs, args.seed, args.jobs, cases, methods)
    command = (f"find-plugin bench psf --seed {args.seed} --runs {runs}"
               + ("" if args.cases == ",".join(CASES) else f" --cases {args.cases}")
               + ("" if methods is None else f" --methods {args.methods}"))
    publish(to_markdown(out, command), out, args.json, args.markdown)
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``python -m find_plugin.bench.psf``."""
    parser = argparse.ArgumentParser(prog="find-plugin bench psf")
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
