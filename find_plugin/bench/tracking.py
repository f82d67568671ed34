"""``find-plugin bench tracking``: following a drifting emitter through the real drivers.

Every run is the product's own :func:`~find_plugin.loops.track.track` loop on the E-727 and
SR400 emulators (in-process adapter, simulated clock, closed-loop settle time constant 5 ms):
one photostable emitter of I_max 200 kcps on a 1.1 kcps background, the dwell chosen for an
in-focus SNR of 25 (the paper's Fig. 5), the sample drifting at a constant speed v along a
random 3D direction (per run) plus a 1 nm/sqrt(s) random walk per axis. Tracking starts at the
emitter (a tracking method first acquires it with the default focusing method) and lasts
``duration`` simulated seconds (shorter at high speeds: at most 8 µm of drift, inside the
10 µm bounding box). Each method is told a user's calibration: I_max and each
sigma off by up to +-10 %, the background measured in 100 dwells, no SNR (the gradient methods
that need one for their learning rate: the SNR off by up to +-30 %). By default the methods
that follow a moving emitter run (:data:`TRACKERS`; ``--methods all``: every registered one;
the model-based focusing methods ``ml-*`` assume a static emitter and the lock-in variant
anneals its learning rate: both fall behind a drift early). Extended cells at the headline
5 nm/s: blinking at several duty cycles and on-times, bleaching mid-run, a 5 nm/sqrt(s) random
walk, a 50 nm creep jump mid-run. The reference line is the posterior Cramér–Rao bound
(:mod:`find_plugin.core.tracking_bound`) for the measured time per measurement.

Per row the stage's centre is compared with the emitter's true position at that moment:

- ``RMS x/y/z``: root-mean-square tracking error per axis (nm) after the first 10 % of the run;
- ``mean intensity``: the mean true normalised intensity at the centre, exp(-|u|^2 / 2) with u
  the error in TRUE sigmas (what the user's signal loses to the tracking error);
- per method, the drift speed at which the mean intensity falls below 0.9 (linear
  interpolation on the speed grid in log v; "> v_max" if it never does);
- per extended cell: how many runs keep the emitter, the RMS and the mean intensity.
"""

from __future__ import annotations

import argparse
import math
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from ..core import Calibration
from ..core.methods import Knowledge, information_radius, method_info, method_names
from ..core.tracking_bound import tracking_bound_nm
from ..hardware import open_hardware
from ..loops import columns as C
from ..loops.options import TrackOptions
from ..loops.track import track
from ..sim.drift import Drift
from ..sim.microscope import SimulatedMicroscope
from ..sim.sample import PAPER_SIGMA_UM, Detector, Emitter, Sample
from ..sim.scenarios import CENTRE_UM, Scenario
from .hardware_runs import Condition, user_knowledge
from .report import (
    add_jobs_argument,
    add_output_arguments,
    add_seed_argument,
    markdown_table,
    publish,
)

#: Every registered method runs in the track loop (the focusing-only ones show how soon a method
#: that assumes a static emitter, or anneals its step, falls behind).
METHODS = tuple(method_names())
#: The methods that follow a moving emitter (the default of ``bench tracking``).
TRACKERS = ("paper", "shot-noise", "tetrahedral", "kalman")
SPEEDS_NM_PER_S = (2.0, 5.0, 20.0, 100.0, 200.0, 500.0, 700.0, 1000.0, 1500.0, 2000.0)
#: The drift a run may cover (µm): it stays inside the 10 µm bounding box around the start.
QUICK_SPEEDS_NM_PER_S = (5.0, 200.0, 700.0, 1500.0)
MAX_TRAVEL_UM = 8.0
HEADLINE_NM_PER_S = 5.0
PEAK_CPS, BACKGROUND_CPS, DARK_CPS = 200e3, 1000.0, 100.0
TARGET_SNR = 25.0
SETTLE_TAU_S = 5e-3
WALK_NM_PER_SQRT_S = 1.0
INTENSITY_LIMIT = 0.9
#: The blinking emitter of the simulator's "blinking" scenario: on -> off 20 /s, off -> on 30 /s
#: (dark 40 % of the time, mean dark period 33 ms).
BLINK_OFF_PER_S, BLINK_ON_PER_S = 20.0, 30.0


def dwell_for_snr(snr: float = TARGET_SNR) -> float:
    """Return the dwell (s) at which the in-focus shot-noise SNR N / sqrt(N + B) is ``snr``."""
    b_rate = BACKGROUND_CPS + DARK_CPS
    # N = I t, B = b t: SNR^2 (I + b) t = I^2 t^2  ->  t = SNR^2 (I + b) / I^2
    return snr**2 * (PEAK_CPS + b_rate) / PEAK_CPS**2


def _scenario(speed_nm_per_s: float, seed: int, blinking=False,
              walk_nm: float = WALK_NM_PER_SQRT_S) -> Scenario:
    """``blinking``: False, True (the "blinking" scenario's rates) or (on -> off, off -> on)
    rates in 1/s."""
    rng = np.random.default_rng([seed, 71])
    direction = rng.standard_normal(3)
    direction /= np.linalg.norm(direction)
    drift = Drift(velocity_um_per_s=tuple(direction * speed_nm_per_s * 1e-3),
                  diffusion_um_per_sqrt_s=(walk_nm * 1e-3,) * 3, seed=seed)
    rates = (BLINK_OFF_PER_S, BLINK_ON_PER_S) if blinking is True else blinking
    blinks = ({"blink_off_rate_per_s": rates[0], "blink_on_rate_per_s": rates[1]} if rates
              else {})
    emitter = Emitter(np.array(CENTRE_UM), PEAK_CPS, PAPER_SIGMA_UM, name="E", **blinks)
    sample = Sample([emitter], BACKGROUND_CPS, Detector(dark_cps=DARK_CPS), drift, seed=seed)
    dwell = dwell_for_snr()
    start = np.array(CENTRE_UM, dtype=float)
    return Scenario("bench-tracking", seed, sample, [emitter], start, dwell,
                    f"tracking at {speed_nm_per_s:g} nm/s", target_snr=TARGET_SNR,
                    coarse_positions_um=start[None, :].copy())


def _calibration(seed: int) -> tuple[Calibration, float]:
    """A user's calibration and SNR (:func:`~find_plugin.bench.hardware_runs.user_knowledge`:
    I_max and each sigma +-10 %, background from 100 dwells, SNR +-30 %)."""
    dwell = dwell_for_snr()
    condition = Condition("tracking", PEAK_CPS * dwell, (BACKGROUND_CPS + DARK_CPS) * dwell,
                          dwell, 0)
    know = user_knowledge(condition, np.random.default_rng([seed, 72]), give_snr=True)
    return know.calibration, float(know.snr)


def track_run(method: str, speed_nm_per_s: float, seed: int, duration_s: float,
              blinking=False, walk_nm: float = WALK_NM_PER_SQRT_S, step_nm: float = 0.0,
              bleach_at_s: float | None = None) -> dict:
    """Track for ``duration_s`` simulated seconds; return the errors (nm) and the mean true
    intensity at the focus (blinks aside). ``blinking`` as for :func:`_scenario`; a creep jump
    of ``step_nm`` along a random direction at mid-run; the emitter bleaching ``bleach_at_s``
    after the start (the errors then up to the bleaching)."""
    sc = _scenario(speed_nm_per_s, seed, blinking, walk_nm)
    cal, snr = _calibration(seed)
    microscope = SimulatedMicroscope(sc, seed=seed, stage_settle_tau_s=SETTLE_TAU_S)
    hw = open_hardware(microscope=microscope)
    errors: list[np.ndarray] = []
    times: list[float] = []
    t0 = hw.clock.now()
    step = np.random.default_rng([seed, 73]).standard_normal(3)
    step *= step_nm * 1e-3 / np.linalg.norm(step)
    pending = {"step": step_nm > 0}
    if bleach_at_s is not None:
        microscope.bleach_emitter(0, t0 + bleach_at_s)

    def on_row(row: dict) -> None:
        centre = np.array([row[C.X], row[C.Y], row[C.Z]], dtype=float)
        if bleach_at_s is not None and row[C.ELAPSED] >= bleach_at_s:
            return
        if np.all(np.isfinite(centre)):
            errors.append(centre - microscope.true_emitter_position_um(0))
            times.append(float(row[C.ELAPSED]))
        if pending["step"] and row[C.ELAPSED] >= duration_s / 2:
            microscope.displace_emitter(0, step)
            pending["step"] = False

    try:
        out = track(hw.stage, hw.counter, cal, method, TrackOptions(
            duration_s=duration_s, snr=snr if method_info(method).needs_snr else None,
            on_row=on_row, clock=hw.clock, bounding_box_um=10.0))
    finally:
        hw.close()
    err = np.array(errors) if errors else np.full((1, 3), np.nan)
    steady = err[len(err) // 10:]
    u = steady / np.array(PAPER_SIGMA_UM)
    dt = float(np.diff(times).mean()) if len(times) > 2 else float("nan")
    return {"rms_nm": (np.sqrt(np.mean(steady**2, axis=0)) * 1e3).tolist(),
            "mean_intensity": float(np.mean(np.exp(-0.5 * np.sum(u**2, axis=1)))),
            "rows": len(err), "status": str(out.status), "refocus": int(out.refocus_count),
            "row_dt_s": dt, "duration_s": float(out.duration_s)}


def _task(args: tuple) -> tuple:
    key, method, speed, seed, duration, kw = args
    return key, track_run(method, speed, seed, duration, **kw)


def speed_at_limit(speeds: Sequence[float], intensities: Sequence[float],
                   limit: float = INTENSITY_LIMIT) -> float:
    """Return the drift speed where the mean intensity first falls below ``limit``
    (interpolated in log speed); inf if it never does, the first speed if it starts below."""
    v, i = np.asarray(speeds, float), np.asarray(intensities, float)
    below = np.flatnonzero(i < limit)
    if below.size == 0:
        return math.inf
    k = int(below[0])
    if k == 0:
        return float(v[0])
    lv = np.log(v[k - 1]) + (np.log(v[k]) - np.log(v[k - 1])) * (i[k - 1] - limit) / (
        i[k - 1] - i[k])
    return float(np.exp(lv))


def _summary(runs: list[dict]) -> dict:
    rms = np.sqrt(np.nanmean(np.array([r["rms_nm"] for r in runs]) ** 2, axis=0))
    return {"runs": len(runs),
            "kept": sum(r["status"] == "finished" for r in runs),
            "RMS x (nm)": round(float(rms[0]), 1), "RMS y (nm)": round(float(rms[1]), 1),
            "RMS z (nm)": round(float(rms[2]), 1),
            "mean intensity": round(float(np.mean([r["mean_intensity"] for r in runs])), 3),
            "worst run intensity": round(float(np.min([r["mean_intensity"] for r in runs])), 3),
            "re-focus": sum(r["refocus"] for r in runs),
            "ended": ", ".join(sorted({r["status"] for r in runs}))}


def _cells(duration: float) -> dict[str, dict]:
    """The extended conditions at the headline drift (name -> track_run keywords)."""
    return {
        f"blinking 40 % dark, on 50 ms ({BLINK_OFF_PER_S:g}/{BLINK_ON_PER_S:g} /s)":
            {"blinking": (BLINK_OFF_PER_S, BLINK_ON_PER_S)},
        "blinking 40 % dark, on 200 ms (5/7.5 /s)": {"blinking": (5.0, 7.5)},
        "blinking 20 % dark, on 20 ms (50/200 /s)": {"blinking": (50.0, 200.0)},
        "blinking 67 % dark, on 50 ms (20/10 /s)": {"blinking": (20.0, 10.0)},
        f"bleaches at {duration / 2:g} s (errors before)": {"bleach_at_s": duration / 2},
        "walk 5 nm/sqrt(s)": {"walk_nm": 5.0},
        f"50 nm creep jump at {duration / 2:g} s": {"step_nm": 50.0},
    }


def run_benchmark(quick: bool = False, seed: int = 1, jobs: int = 2,
                  methods: Sequence[str] | None = None, runs: int | None = None,
                  duration: float | None = None) -> dict:
    """Run the speed sweep and the extended cells for ``methods`` (default
    :data:`TRACKERS`); return the tables as a dict."""
    t0 = time.perf_counter()
    methods = tuple(methods or TRACKERS)
    n_seeds = runs or (2 if quick else 8)
    duration = duration or (10.0 if quick else 30.0)
    speeds = QUICK_SPEEDS_NM_PER_S if quick else SPEEDS_NM_PER_S
    cells = _cells(duration)
    results = _run_tasks(_tasks(methods, speeds, cells, seed, n_seeds, duration), jobs)
    rows, limits = _speed_rows(results, methods, speeds)
    extended = [{"condition": name, "method": method,
                 **_summary(results[(method, name, HEADLINE_NM_PER_S)])}
                for name in cells for method in methods]
    dts = [r["row_dt_s"] for r in results[("kalman", "speed", HEADLINE_NM_PER_S)]] if (
        "kalman" in methods) else [0.026]
    dt = float(np.nanmean(dts))
    know_delta, bound, long_run, bound_blink = _bounds(dt, duration)
    return {"seed": seed, "quick": quick, "duration_s": duration, "seeds": n_seeds,
            "methods": list(methods), "dwell_s": round(dwell_for_snr(), 6), "snr": TARGET_SNR,
            "speeds": list(speeds), "rows": rows, "limits": limits, "extended": extended,
            "measurement_dt_s": round(dt, 5), "delta": round(know_delta, 3),
            "bound_nm": [round(float(b), 2) for b in bound],
            "bound_long_run_nm": [round(float(b), 2) for b in long_run],
            "bound_blinking_nm": [round(float(b), 2) for b in bound_blink],
            "vs_bound": _vs_bound(rows, methods, bound, long_run),
            "wall_s": round(time.perf_counter() - t0, 1)}


def _tasks(methods, speeds, cells: dict, seed: int, n_seeds: int, duration: float) -> list:
    """The speed sweep's runs (each at most MAX_TRAVEL_UM of drift), then the extended
    cells' at the headline speed."""
    tasks = [((m, "speed", v), m, v, seed * 1009 + k, min(duration, MAX_TRAVEL_UM / (v * 1e-3)),
              {}) for m in methods for v in speeds for k in range(n_seeds)]
    tasks += [((m, name, HEADLINE_NM_PER_S), m, HEADLINE_NM_PER_S, seed * 1013 + k, duration, kw)
              for name, kw in cells.items() for m in methods for k in range(n_seeds)]
    return tasks


def _run_tasks(tasks: list, jobs: int) -> dict[tuple, list[dict]]:
    results: dict[tuple, list[dict]] = {}
    with ProcessPoolExecutor(max_workers=max(1, int(jobs))) as pool:
        for key, res in pool.map(_task, tasks):
            results.setdefault(key, []).append(res)
    return results


def _speed_rows(results: dict, methods, speeds) -> tuple[list[dict], list[dict]]:
    """The sweep's rows, and per method the drift speed at which the mean intensity falls
    below INTENSITY_LIMIT."""
    rows, limits = [], []
    for method in methods:
        means = []
        for v in speeds:
            summary = _summary(results[(method, "speed", v)])
            means.append(summary["mean intensity"])
            rows.append({"method": method, "drift (nm/s)": v, **summary})
        limit = speed_at_limit(speeds, means)
        text = (f"> {speeds[-1]:g}" if math.isinf(limit) else
                f"< {speeds[0]:g}" if means[0] < INTENSITY_LIMIT else round(limit, 1))
        limits.append({"method": method, "drift at mean intensity 0.9 (nm/s)": text})
    return rows, limits


def _bounds(dt: float, duration: float):
    """The sample radius and the tracking bounds (nm per axis): runs of this length (the
    velocity learnt as they go), the long run's, and runs of this length blinking 40 % dark."""
    photons = PEAK_CPS * dwell_for_snr()
    background = (BACKGROUND_CPS + DARK_CPS) * dwell_for_snr()
    know_delta = float(information_radius(Knowledge(photons=photons, background=background)))
    kw = {"photons": photons, "background": background}
    bound = tracking_bound_nm(PAPER_SIGMA_UM, WALK_NM_PER_SQRT_S, dt, know_delta,
                              duration_s=duration, **kw)
    long_run = tracking_bound_nm(PAPER_SIGMA_UM, WALK_NM_PER_SQRT_S, dt, know_delta, **kw)
    bound_blink = tracking_bound_nm(PAPER_SIGMA_UM, WALK_NM_PER_SQRT_S, dt, know_delta,
                                    on_fraction=0.6, duration_s=duration, **kw)
    return know_delta, bound, long_run, bound_blink


def _vs_bound(rows: list[dict], methods, bound, long_run) -> list[dict]:
    """Each method's RMS at the headline speed over the bounds."""
    out = []
    for method in methods:
        r = next(x for x in rows if x["method"] == method
                 and x["drift (nm/s)"] == HEADLINE_NM_PER_S)
        rms = [r["RMS x (nm)"], r["RMS y (nm)"], r["RMS z (nm)"]]
        out.append({"method": method, **{f"RMS {a} / bound": round(v / b, 2)
                                         for a, v, b in zip("xyz", rms, bound, strict=True)},
                    **{f"RMS {a} / long-run bound": round(v / b, 2)
                       for a, v, b in zip("xyz", rms, long_run, strict=True)}})
    return out


def report_markdown(out: dict, command: str) -> str:
    """Return the markdown report of :func:`run_benchmark`'s result."""
    b, bb, lr = out["bound_nm"], out["bound_blinking_nm"], out["bound_long_run_nm"]
    head = ["# `find-plugin bench tracking`", "",
            f"Command: `{command}` (seed {out['seed']}). The track loop through the real drivers "
            "and the E-727 / SR400 emulators on the simulated clock (settle 5 ms); one emitter "
            f"at SNR {out['snr']:g} (dwell {out['dwell_s'] * 1e3:.2f} ms), drifting at the "
            "given speed along a random direction plus a 1 nm/sqrt(s) walk; "
            f"{out['seeds']} runs of {out['duration_s']:g} simulated s per cell (at most 8 µm "
            "of drift); each method told a user's calibration (see "
            "`find_plugin/bench/tracking.py`). Errors against the true emitter position, after "
            f"the first 10 % of each run. Methods: {', '.join(out['methods'])} (the "
            "focusing-only methods, which assume a static emitter, are left out: `--methods`).",
            "",
            f"**Tracking bound** (posterior Cramér–Rao, `core/tracking_bound.py`: the "
            f"{HEADLINE_NM_PER_S:g} nm/s drift (its velocity unknown) and the 1 nm/sqrt(s) walk, "
            f"one sample per {out['measurement_dt_s'] * 1e3:.1f} ms measurement at "
            f"+-{out['delta']:g} sigma cycling over the axes, Poisson counts; runs of "
            f"{out['duration_s']:g} s from the tracker's prior, averaged after their first "
            f"10 % as the RMS is): x {b[0]:g}, y {b[1]:g}, z {b[2]:g} nm RMS; blinking 40 % dark "
            f"(state known): {bb[0]:g}, {bb[1]:g}, {bb[2]:g} nm. The long-run bound (the "
            f"velocity known, the steady state): x {lr[0]:g}, y {lr[1]:g}, z {lr[2]:g} nm; a "
            "run of finite length is above it because it learns the drift velocity as it goes "
            "(the axial position is averaged over ~5 s).", "",
            f"## RMS at {HEADLINE_NM_PER_S:g} nm/s over the bound", "",
            markdown_table(out["vs_bound"]), "",
            "## Tracking error and signal by drift speed", "", markdown_table(out["rows"]), "",
            "## Drift speed at which the mean normalised intensity falls below 0.9", "",
            markdown_table(out["limits"]), "",
            f"## Blinking, bleaching, random walk and a creep jump at {HEADLINE_NM_PER_S:g} nm/s",
            "", "Mean intensity: of the PSF at the focus error (the blinks themselves aside); "
            "'kept': the run kept the emitter for its whole duration (a bleaching emitter "
            "should end 'bleached').", "",
            markdown_table(out["extended"]), "", f"wall time {out['wall_s']} s", ""]
    return "\n".join(head)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``bench tracking`` options."""
    add_output_arguments(parser)
    add_seed_argument(parser, 1)
    parser.add_argument("--quick", action="store_true",
                        help="2 runs of 10 s at every other speed (smoke run)")
    add_jobs_argument(parser)
    parser.add_argument("--runs", type=int, help="runs per cell (default 8)")
    parser.add_argument("--duration", type=float, help="simulated s per run (default 30)")
    parser.add_argument("--methods", help="comma-separated methods (default: "
                        f"{','.join(TRACKERS)}; 'all': every registered one)")


def run(args: argparse.Namespace) -> int:
    """Run ``bench tracking`` from parsed arguments."""
    methods = (None if not getattr(args, "methods", None) else
               METHODS if args.methods == "all" else tuple(args.methods.split(",")))
    out = run_benchmark(args.quick, args.seed, args.jobs, methods,
                        getattr(args, "runs", None), getattr(args, "duration", None))
    command = "find-plugin bench tracking" + "".join(
        f" --{name} {value}" for name, value in (
            ("seed", args.seed), ("runs", getattr(args, "runs", None)),
            ("duration", getattr(args, "duration", None)),
            ("methods", getattr(args, "methods", None))) if value is not None) + (
        " --quick" if args.quick else "")
    publish(report_markdown(out, command), out, args.json, args.markdown)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``python -m find_plugin.bench.tracking``."""
    parser = argparse.ArgumentParser(prog="find-plugin bench tracking")
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
