"""Focusing with what a user knows: the default method on the real drivers
and emulators, given the calibration the auto-calibration measured, or one wrong by the
amounts a user's would be (I_max and sigma +-10 %, the SNR +-30 %), and the fallback to the
six-point step when the calibration is far off. The simulator's truth only grades the runs.

Tolerances: with n runs and a true success rate p >= 0.99, P(more than 2 failures in 20) <=
0.1 %, so ">= 18 of 20" fails only for a real regression."""

from __future__ import annotations

import numpy as np
import pytest

from find_plugin.core import Calibration, TargetZone
from find_plugin.core.likelihood import CONFLICT_MIN_SAMPLES
from find_plugin.core.methods import DEFAULT_METHOD
from find_plugin.hardware import open_hardware
from find_plugin.loops import columns as C
from find_plugin.loops import focus
from find_plugin.loops.autocalibrate import autocalibrate
from find_plugin.loops.options import AutoCalibrationOptions, FocusOptions
from find_plugin.loops.outcome import Ending, Status

ZONE = TargetZone(0.1)


def truth(hw) -> tuple[np.ndarray, np.ndarray, float, float]:
    """(emitter position µm, sigma µm, I_max cps, background cps) of the scenario's emitter 0."""
    sample = hw.microscope.sample
    e = sample.emitters[0]
    return (hw.microscope.true_emitter_position_um(0), np.asarray(e.sigma_um, float),
            float(e.peak_rate_cps), float(sample.background_cps + sample.detector.dark_cps))


def move_to_start(hw, sigma_um, rng, r0: float = 1.01) -> None:
    """Put the stage r0 sigma (per axis) from the emitter in a random direction."""
    position, _, _, _ = truth(hw)
    d = rng.normal(size=3)
    hw.stage.move_to_um(position + r0 * sigma_um * d / np.linalg.norm(d))
    assert hw.stage.wait_on_target(1.0)


def in_true_zone(hw, final_um, sigma_um) -> bool:
    position, _, _, _ = truth(hw)
    return bool(ZONE.contains((np.asarray(final_um) - position) / sigma_um))


def test_the_default_focuses_with_the_calibration_the_auto_calibration_measured():
    """Auto-calibrate on the emulators (from a deliberately wrong sigma guess), start 1 sigma
    off, focus with the default method and that calibration; graded by the truth."""
    rng = np.random.default_rng(11)
    inside, used_fallback = [], []
    for seed in range(20):
        hw = open_hardware(seed=seed)
        try:
            _, sigma, _, _ = truth(hw)
            hw.stage.move_to_um(truth(hw)[0])
            assert hw.stage.wait_on_target(1.0)
            cal = autocalibrate(hw.stage, hw.counter, AutoCalibrationOptions(
                dwell_s=hw.microscope.scenario.dwell_s, sigma_guess_um=(0.15, 0.15, 0.45)))
            move_to_start(hw, sigma, rng)
            out = focus(hw.stage, hw.counter, cal, options=FocusOptions(clock=hw.clock))
            assert out.method == DEFAULT_METHOD
            inside.append(out.focused and in_true_zone(hw, out.final_um, sigma))
            used_fallback.append(bool(out.fallback))
        finally:
            hw.close()
    assert sum(inside) >= 18, inside
    assert not any(used_fallback)  # a calibration this good never needs the fallback


@pytest.mark.parametrize("f_i, f_sigma, f_snr", [
    (0.9, (1.1, 0.9, 1.1), 0.7),
    (1.1, (0.9, 1.1, 0.9), 1.3),
    (1.1, (1.1, 1.1, 1.1), 0.7),
    (0.9, (0.9, 0.9, 0.9), 1.3),
])
def test_the_default_focuses_with_a_calibration_wrong_by_a_users_errors(f_i, f_sigma, f_snr):
    """I_max and sigma wrong by 10 % (each axis its own sign), the SNR given 30 % off: the
    run still ends in the true zone (>= 18 of 20 seeds), without the fallback."""
    rng = np.random.default_rng(5)
    inside, used_fallback = [], []
    for seed in range(20):
        hw = open_hardware(seed=100 + seed)
        try:
            _, sigma, peak, background = truth(hw)
            cal = Calibration(sigma_um=tuple(sigma * np.asarray(f_sigma)),
                              peak_rate_cps=peak * f_i, background_cps=background,
                              dwell_s=hw.microscope.scenario.dwell_s)
            move_to_start(hw, sigma, rng)
            out = focus(hw.stage, hw.counter, cal, options=FocusOptions(
                snr=hw.microscope.scenario.target_snr * f_snr, clock=hw.clock))
            inside.append(out.focused and in_true_zone(hw, out.final_um, sigma))
            used_fallback.append(bool(out.fallback))
        finally:
            hw.close()
    assert sum(inside) >= 18, inside
    assert sum(used_fallback) <= 1


def test_a_far_wrong_sigma_falls_back_to_the_six_point_step_and_records_it():
    """A sigma 2.5x too large on every axis: the placed ML step's samples land where there is
    no signal and its fit contradicts the calibration; the run falls back to FiND-6, says why
    in every later row and in the outcome, and still ends in the true zone; its final check
    sees a peak far sharper than the calibrated sigma and refuses to call it focused."""
    rng = np.random.default_rng(3)
    inside, fell_back, contradicted = [], [], []
    for seed in range(10):
        hw = open_hardware(seed=200 + seed)
        rows: list[dict] = []
        try:
            _, sigma, peak, background = truth(hw)
            cal = Calibration(sigma_um=tuple(2.5 * sigma), peak_rate_cps=peak,
                              background_cps=background, dwell_s=hw.microscope.scenario.dwell_s)
            move_to_start(hw, sigma, rng)
            out = focus(hw.stage, hw.counter, cal, options=FocusOptions(
                on_row=rows.append, clock=hw.clock, bounding_box_um=3.0))
        finally:
            hw.close()
        fell_back.append(bool(out.fallback))
        if out.fallback:
            marks = [r[C.FALLBACK] for r in rows]
            first = marks.index(out.fallback)
            assert set(marks[:first]) == {"-"} and set(marks[first:]) == {out.fallback}
            assert rows[first][C.MEASUREMENTS] >= CONFLICT_MIN_SAMPLES
            # after the fallback: FiND-6 rows (six +-delta rates around a measured centre)
            assert all(np.isfinite(r[C.RATE]) for r in rows[first + 1:])
            assert "fell back to FiND-6" in out.summary()
        # graded against the true sigma: the final position must be in the true zone
        inside.append(in_true_zone(hw, out.final_um, sigma))
        contradicted.append(out.ending is Ending.CALIBRATION)
        assert out.status != Status.FOCUSED, out.summary()
    assert sum(fell_back) >= 9, fell_back
    assert sum(contradicted) >= 8, contradicted
    assert sum(inside) >= 8, inside
