"""``find-plugin bench paper``: reproduce the paper's figures with the batched core.

Tables (each also a JSON key):

- ``force`` (Fig. 2): the exact optimum (delta*, lambda*) of -F_res(r_eps) next to the paper's
  closed form 0.64/(0.4 + 8 nbar^2) and Eq. S6, and a Monte-Carlo check of Eq. 1 at |r| = r_eps
  (one iteration from random directions, mean change of r^2 with its standard error).
- ``snr`` (Fig. 3e): t_focus median / 90th percentile and success within 60 and 200 iterations
  from r0 = 1.01 (60 % of I_max) at delta_opt, lambda_opt(SNR), next to the analytic t_focus.
- ``r0`` (Fig. 3f): t_focus vs r0 at SNR 26 with delta = 1, lambda = 1.6.
- ``survey`` (Fig. 4): heterogeneous emitters (SNR 5-50, I_max 25-250 kcps, uniform), fixed
  delta = 1 and lambda designed for SNR 10 and 200 kcps (an emitter of brightness I sees the
  effective lambda * I / 200 kcps), isotropic PSF and the measured anisotropic PSF with one
  physical delta for all axes as the paper did; starts at r0 uniform in [0.5, 2] (normalised).
- ``track`` (Fig. 5): steady-state tracking at SNR 25 with the emitter drifting as a random
  walk (per-axis step std per iteration) or at constant velocity (per iteration, random
  direction): mean normalised intensity and RMS position error (normalised and in nm for the
  paper's PSF, per axis).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from ..core import (
    PAPER_SIGMA_UM,
    Calibration,
    Focuser,
    TargetZone,
    closed_form_learning_rate,
    eq_s6_learning_rate,
    optimal_parameters,
    predicted_t_focus,
    resultant_force,
)
from .montecarlo import random_directions, random_starts, run_focus
from .noise import GaussianNoise
from .report import add_output_arguments, add_seed_argument, markdown_table, publish

EPS = 0.1
R_EPS = TargetZone(EPS).radius
R0_60_PERCENT = float(np.sqrt(-2 * np.log(0.6)))  # 1.01: start at 60 % of I_max


def force_table(n: int, rng: np.random.Generator) -> list[dict]:
    """Fig. 2: optimum parameters per SNR and a Monte-Carlo check of Eq. 1 at r_eps."""
    rows: list[dict] = []
    for snr in (1, 5, 20, 26, 100):
        opt = optimal_parameters(snr, EPS)
        closed = float(closed_form_learning_rate(snr))
        rows.append({
            "table": "optimum", "SNR": snr, "delta*": opt.delta, "lambda*": opt.learning_rate,
            "lambda closed form": closed, "lambda Eq. S6": float(eq_s6_learning_rate(snr)),
            "lambda*/closed": opt.learning_rate / closed, "-F_res*": opt.attraction,
        })
    for snr, lam, delta in ((1, 0.075, 1.03), (1, 0.3, 1.0), (1, 0.05, 0.5), (20, 1.72, 1.03),
                            (20, 1.0, 0.5), (20, 2.5, 1.5), (20, 1.0, 0.2)):
        start = random_directions(n, rng) * R_EPS
        focuser = Focuser(start, delta=delta, learning_rate=lam, keep_trajectory=False)
        runs = run_focus(focuser, GaussianNoise(snr), 1, rng)
        change = np.sum(runs.offsets[1] ** 2, axis=1) - R_EPS**2
        mc, se = float(change.mean()), float(change.std(ddof=1) / np.sqrt(n))
        analytic = float(resultant_force(R_EPS, lam, delta, snr))
        rows.append({
            "table": "monte-carlo", "SNR": snr, "lambda": lam, "delta": delta,
            "F_res Eq. 1": analytic, "F_res MC": mc, "MC s.e.": se,
            "deviation / (3 s.e. + 2 %)": abs(mc - analytic) / (3 * se + 0.02 * abs(analytic)),
        })
    return rows


def _t_stats(runs, budgets=(60, 200)) -> dict:
    t = runs.t_focus.astype(float)
    t[t < 0] = np.inf
    out = {"t_focus median": float(np.median(t)), "t_focus p90": float(np.percentile(t, 90))}
    for b in budgets:
        out[f"entered <= {b}"] = float(runs.entered_within(b).mean())
        out[f"success within {b}"] = float(runs.success(b).mean())
    return out


def snr_table(n: int, rng: np.random.Generator) -> list[dict]:
    """Fig. 3e: t_focus vs SNR from 60 % intensity at the optimum parameters."""
    rows = []
    for snr in (0.5, 1, 2, 3, 5, 10, 20, 50, 100):
        opt = optimal_parameters(snr, EPS)
        focuser = Focuser(random_starts(n, R0_60_PERCENT, rng), delta=opt.delta,
                          learning_rate=opt.learning_rate)
        runs = run_focus(focuser, GaussianNoise(snr), 200, rng)
        rows.append({"SNR": snr, "delta": opt.delta, "lambda": opt.learning_rate,
                     **_t_stats(runs),
                     "analytic t_focus": predicted_t_focus(R0_60_PERCENT, opt.learning_rate,
                                                           opt.delta, snr, EPS)})
    return rows


def r0_table(n: int, rng: np.random.Generator) -> list[dict]:
    """Fig. 3f: t_focus vs starting distance at SNR 26, delta = 1, lambda = 1.6."""
    rows = []
    for r0 in (0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5):
        focuser = Focuser(random_starts(n, r0, rng), delta=1.0, learning_rate=1.6)
        runs = run_focus(focuser, GaussianNoise(26), 200, rng)
        rows.append({"r0": r0, "start intensity": float(np.exp(-r0**2 / 2)), **_t_stats(runs),
                     "analytic t_focus": predicted_t_focus(r0, 1.6, 1.0, 26, EPS)})
    return rows


def survey_table(n: int, rng: np.random.Generator) -> list[dict]:
    """Fig. 4: a heterogeneous survey with one fixed (delta, lambda)."""
    design = optimal_parameters(10, EPS).learning_rate  # SNR 10, 200 kcps: 1.48
    rows = []
    psfs = (("isotropic", (0.1, 0.1, 0.1)), ("anisotropic, one delta", PAPER_SIGMA_UM))
    for label, sigma in psfs:
        snr = rng.uniform(5, 50, n)
        peak = rng.uniform(25e3, 250e3, n)
        lam = design * peak / 200e3  # the effective learning rate scales with brightness
        delta_axes, lam_axes = Calibration(sigma_um=sigma).isotropic_parameters(1.0, 1.0)
        starts = random_starts(n, rng.uniform(0.5, 2.0, n), rng)
        focuser = Focuser(starts, delta=delta_axes[None, :] * np.ones((n, 1)),
                          learning_rate=lam[:, None] * lam_axes[None, :])
        runs = run_focus(focuser, GaussianNoise(snr), 60, rng)
        row = {"PSF": label, "sigma (um)": "/".join(f"{s:g}" for s in sigma),
               "lambda design": design}
        for b in (26, 40, 60):
            row[f"focused <= {b}"] = float(runs.entered_within(b).mean())
        row["success within 60"] = float(runs.success(60).mean())
        rows.append(row)
    return rows


def track_table(n: int, rng: np.random.Generator, iterations: int = 400) -> list[dict]:
    """Fig. 5: steady-state tracking at SNR 25 under drift."""
    snr = 25
    opt = optimal_parameters(snr, EPS)
    paper_psf = Calibration(sigma_um=PAPER_SIGMA_UM)
    rows = []
    cases = [("none", 0.0)] + [(kind, s) for kind in ("random walk", "constant velocity")
                               for s in (0.01, 0.03, 0.05)]
    for kind, size in cases:
        velocity = random_directions(n, rng) * size

        def drift(i, g, kind=kind, size=size, velocity=velocity):
            if kind == "random walk":
                return size * g.standard_normal((n, 3))
            return velocity if kind == "constant velocity" else np.zeros((n, 3))

        focuser = Focuser(np.zeros((n, 3)), delta=opt.delta, learning_rate=opt.learning_rate,
                          keep_trajectory=False)
        runs = run_focus(focuser, GaussianNoise(snr), iterations, rng, drift=drift)
        steady = runs.offsets[50:]
        rms_nm = paper_psf.to_um(np.sqrt(np.mean(steady**2, axis=(0, 1)))) * 1e3
        rows.append({
            "drift": kind, "size (sigma/iteration)": size,
            "mean intensity": float(runs.intensity[50:].mean()),
            "RMS error (sigma)": float(np.sqrt(np.mean(np.sum(steady**2, axis=2)))),
            "RMS x (nm)": float(rms_nm[0]),
            "RMS y (nm)": float(rms_nm[1]),
            "RMS z (nm)": float(rms_nm[2]),
        })
    return rows


def time_ask_tell(n: int = 10_000, repeats: int = 200) -> float:
    """Return the mean wall time (s) of one batched ask + tell for ``n`` runs."""
    focuser = Focuser(np.zeros((n, 3)), delta=1.03, learning_rate=1.5, keep_trajectory=False)
    values = np.random.default_rng(0).random((n, 6))
    focuser.ask()
    focuser.tell(values)
    t0 = time.perf_counter()
    for _ in range(repeats):
        focuser.ask()
        focuser.tell(values)
    return (time.perf_counter() - t0) / repeats


TITLES = {
    "force": "Fig. 2 — optimum parameters and Monte-Carlo check of Eq. 1 at r_eps = 0.447",
    "snr": "Fig. 3e — t_focus vs SNR from 60 % intensity (r0 = 1.01), delta_opt, lambda_opt",
    "r0": "Fig. 3f — t_focus vs r0 at SNR 26, delta = 1, lambda = 1.6",
    "survey": "Fig. 4 — heterogeneous survey, SNR 5-50, I_max 25-250 kcps, fixed parameters",
    "track": "Fig. 5 — steady-state tracking at SNR 25 (400 iterations, first 50 dropped)",
}


def run_paper(seed: int, quick: bool = False) -> dict:
    """Run every table; return the JSON-ready payload."""
    scale = 10 if quick else 1
    sizes = {"force": 100_000 // scale, "snr": 10_000 // scale, "r0": 10_000 // scale,
             "survey": 10_000 // scale, "track": 2_000 // scale}
    rng = np.random.default_rng(seed)
    t0 = time.perf_counter()
    payload: dict = {"seed": seed, "quick": quick, "N": sizes}
    payload["force"] = force_table(sizes["force"], rng)
    payload["snr"] = snr_table(sizes["snr"], rng)
    payload["r0"] = r0_table(sizes["r0"], rng)
    payload["survey"] = survey_table(sizes["survey"], rng)
    payload["track"] = track_table(sizes["track"], rng)
    payload["ask_tell_ms_N10000"] = time_ask_tell() * 1e3
    payload["wall_time_s"] = time.perf_counter() - t0
    return payload


def render(payload: dict) -> str:
    """Return the payload as markdown."""
    out = ["# `find-plugin bench paper`", "",
           f"seed {payload['seed']}, quick={payload['quick']}, N per table: "
           + ", ".join(f"{k} {v}" for k, v in payload["N"].items()), ""]
    for key, title in TITLES.items():
        out += [f"## {title}", ""]
        groups: dict[str, list[dict]] = {}
        for row in payload[key]:
            groups.setdefault(row.get("table", ""), []).append(row)
        for rows in groups.values():
            columns = [c for c in rows[0] if c != "table"]
            out += [markdown_table(rows, columns)]
    out += ["## Speed", "",
            f"- one batched ask + tell for N = 10,000 runs: {payload['ask_tell_ms_N10000']:.3f} ms",
            f"- whole benchmark wall time: {payload['wall_time_s']:.1f} s", ""]
    return "\n".join(out)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``bench paper`` options."""
    add_output_arguments(parser, "tables")
    add_seed_argument(parser, None, "random seed")
    parser.add_argument("--quick", action="store_true", help="divide every N by ten")


def run(args: argparse.Namespace) -> int:
    """Run ``bench paper`` from parsed arguments."""
    seed = args.seed if args.seed is not None else int(np.random.SeedSequence().entropy % 2**31)
    payload = run_paper(seed, quick=args.quick)
    publish(render(payload), payload, args.json, args.markdown)
    return 0
