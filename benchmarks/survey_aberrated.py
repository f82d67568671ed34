"""A listed survey of 80 emitters under a vectorial (aberrated) PSF: its outcomes and false claims
against the truth (the table in benchmarks/survey_pairs_shape.md).

Run: ``python benchmarks/survey_aberrated.py PSF_PRESET FIELD_SEED OUT.csv [--queue-beside]
[--sigma-scale SX,SY,SZ]`` (``--queue-beside``: queue unlisted neighbours as a region survey
does; ``--sigma-scale``: the calibration's sigmas over the PSF's fitted ones, 1.05,0.95,1.06 by
default, e.g. 0.8,0.8,0.8 for a calibration 20 % too narrow), for example
``python benchmarks/survey_aberrated.py air-0.95-cover+40um 32 /tmp/aberrated.csv`` (about
2 min). The calibration is the PSF's fitted sigmas scaled by 1.05 / 0.95 / 1.06 (a user's, off
by a few %; ``--sigma-scale`` sets it); the truth (each emitter's peak and the fitted sigma's
zone) is used for scoring only. Positions in µm.
"""

from __future__ import annotations

import argparse
import collections
import math
import sys
from pathlib import Path

import numpy as np

from find_plugin.bench.survey_rig import listed_targets, open_field, run_listed_survey
from find_plugin.core import Calibration, TargetZone
from find_plugin.loops import columns as C
from find_plugin.sim.scenarios import field_scenario, scenario_calibration, with_psf

#: The calibration's sigmas over the PSF's fitted ones (a user's calibration, a few % off).
SIGMA_SCALE = (1.05, 0.95, 1.06)


def main(psf: str, seed: int, out: Path, queue_beside: bool = False,
         sigma_scale=SIGMA_SCALE) -> str:
    """Survey the field of ``seed`` under ``psf`` into ``out``; return the summary line.
    ``queue_beside``: queue the unlisted neighbours the shape test locates (as a region
    survey does; the non-Gaussian tail of an aberrated PSF may pass for one); ``sigma_scale``
    (3,): the calibration's sigmas over the PSF's fitted ones."""
    scenario = field_scenario(seed, n_emitters=80, region_um=((30.0, 60.0), (30.0, 60.0)),
                              close_pair_fraction=0.0, drift_nm_per_s=0.0,
                              random_walk_nm_per_sqrt_s=0.0)
    scenario = with_psf(scenario, psf)
    base = scenario_calibration(scenario)
    cal = Calibration(sigma_um=tuple(np.asarray(base.sigma_um) * np.asarray(sigma_scale)),
                      peak_rate_cps=base.peak_rate_cps, background_cps=base.background_cps,
                      dwell_s=0.01)
    peaks = (np.array([e.position_um for e in scenario.emitters])
             + (0.0 if scenario.psf is None else np.asarray(scenario.psf.peak_offset_um)))
    sigma = np.array([e.sigma_um for e in scenario.emitters])
    starts = peaks + sigma * np.random.default_rng(seed + 7).normal(0.0, 0.7, peaks.shape)
    hw = open_field(scenario, seed)
    try:
        done, _ = run_listed_survey(hw, listed_targets(scenario, starts), out, {"psf": psf},
                                    cal, follow_drift=False, trace_periods=100,
                                    queue_beside=queue_beside)
    finally:
        hw.close()
    index = {e.name: k for k, e in enumerate(scenario.emitters)}
    zone = TargetZone(0.1)
    correct = false = 0
    taken: set[int] = set()
    for r in done.rows:
        if r[C.OUTCOME] != "focused":
            continue
        u = (np.array([r[C.FINAL_X], r[C.FINAL_Y], r[C.FINAL_Z]]) - peaks) / sigma
        k = index.get(r[C.NAME])  # a pair partner's or queued row: an emitter no row claims
        hit = ([k] if zone.contains(u[k]) else []) if k is not None else [
            j for j in np.flatnonzero(zone.contains(u)) if j not in taken]
        taken.update(hit[:1])
        correct += bool(hit)
        false += not hit
    outcomes = dict(collections.Counter(r[C.OUTCOME] for r in done.rows))
    queued = sum(".n" in r[C.NAME] for r in done.rows)
    return (f"{psf} seed {seed}: {outcomes}; focused correct {correct}, false claims {false}"
            + (f"; {queued} rows of queued neighbours" if queue_beside else ""))


def _scale(text: str) -> tuple[float, float, float]:
    """``--sigma-scale``'s value: three positive finite numbers."""
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 3 or not all(math.isfinite(v) and v > 0 for v in values):
        raise argparse.ArgumentTypeError(f"three positive numbers SX,SY,SZ, not {text!r}")
    return values  # type: ignore[return-value]


def _seed(text: str) -> int:
    if not text.isdigit():
        raise argparse.ArgumentTypeError(f"a whole number, not {text!r}")
    return int(text)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(prog="survey_aberrated.py", description=__doc__.split(
        "\n")[0])
    parser.add_argument("psf", metavar="PSF_PRESET")
    parser.add_argument("seed", metavar="FIELD_SEED", type=_seed)
    parser.add_argument("out", metavar="OUT.csv", type=Path)
    parser.add_argument("--queue-beside", action="store_true")
    parser.add_argument("--sigma-scale", type=_scale, default=SIGMA_SCALE, metavar="SX,SY,SZ")
    args = parser.parse_args()  # a bad argument: usage and one line, exit 2
    if not args.out.parent.is_dir():
        parser.error(f"OUT.csv: no directory {str(args.out.parent)!r} to write {args.out.name} in")
    try:
        print(main(args.psf, args.seed, args.out, args.queue_beside, args.sigma_scale))
    except ValueError as exc:  # an unknown PSF preset: one line, nothing written
        print(f"survey_aberrated.py: {exc}", file=sys.stderr)
        sys.exit(2)
    except OSError as exc:  # the output cannot be written
        print(f"survey_aberrated.py: cannot write {args.out}: {exc.strerror or exc}",
              file=sys.stderr)
        sys.exit(3)
