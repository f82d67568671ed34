"""Emitter faults on the simulated microscope through the real drivers:
bleaching, blinking and loss give a clear outcome instead of wandering, and the memoryless FiND
update still focuses on a blinking emitter (paper Supplementary Note 4). The simulator's truth
only grades the runs."""

from __future__ import annotations

import math

import numpy as np
import pytest

from find_plugin.core import Calibration, TargetZone
from find_plugin.hardware import open_hardware
from find_plugin.loops import columns as C
from find_plugin.loops import focus
from find_plugin.loops.loss import BACKGROUND_LEVEL, classify_loss
from find_plugin.loops.options import FocusOptions, TrackOptions
from find_plugin.loops.track import track
from find_plugin.sim.microscope import at_command

ZONE = TargetZone(0.1)


def calibration_for(hw, dwell_s: float = 2e-3) -> Calibration:
    sample = hw.microscope.sample
    return Calibration(sigma_um=tuple(sample.emitters[0].sigma_um),
                       peak_rate_cps=sample.emitters[0].peak_rate_cps,
                       background_cps=sample.background_cps + sample.detector.dark_cps,
                       dwell_s=dwell_s)


def min_successes(n: int, p: float, z: float = 3.0) -> int:
    """Fewest successes of n Bernoulli(p) trials a correct implementation may show: n p minus
    z binomial standard deviations (z = 3: a false failure about once in 700 runs)."""
    return math.floor(n * p - z * math.sqrt(n * p * (1 - p)))


def test_blinking_emitter_is_focused_by_the_memoryless_update():
    """Blinking scenario (on 60 % of the time, mean on period 50 ms, an iteration ~70 ms): the
    true trajectory enters the target zone within 10 iterations in >= 90 % of runs (30 fixed
    seeds, 3 sigma binomial tolerance), and blinking is never reported as bleached / lost /
    not found. Measured on seeds 0-59: 60/60 entered (t_focus 1-8), 0 false losses, the mean
    of the last 10 centres inside the zone in 57/60."""
    n, entered, false_loss, settled = 30, 0, 0, 0
    for seed in range(n):
        hw = open_hardware(scenario="blinking", seed=seed)
        try:
            cal = calibration_for(hw)
            out = focus(hw.stage, hw.counter, cal, "paper", FocusOptions(
                snr=20, max_iterations=30, stop_when_focused=False, clock=hw.clock))
            emitter = hw.microscope.true_emitter_position_um(0)
        finally:
            hw.close()
        offsets = cal.to_normalised(out.trajectory_um - emitter)[:, None, :]
        t_focus = int(ZONE.t_focus(offsets)[0])
        entered += 0 <= t_focus <= 10
        false_loss += out.status in ("bleached", "lost", "not found")
        settled += bool(ZONE.contains(cal.to_normalised(out.trajectory_um[-10:].mean(axis=0)
                                                        - emitter)))
    assert entered >= min_successes(n, 0.9)
    assert false_loss <= n - min_successes(n, 0.97)  # a false-loss rate of 3 % would pass
    assert settled >= min_successes(n, 0.8)


@pytest.mark.parametrize("method", ["paper", "kalman"])
def test_tracking_a_blinking_emitter_does_not_take_blinking_for_a_loss(method):
    hw = open_hardware(scenario="blinking", seed=2)
    rows = []
    try:
        out = track(hw.stage, hw.counter, calibration_for(hw), method, TrackOptions(
            duration_s=10.0, snr=20, on_row=rows.append, clock=hw.clock))
        emitter = hw.microscope.true_emitter_position_um(0)
    finally:
        hw.close()
    assert out.status == "finished" and out.refocus_count == 0
    if method == "paper":  # the centre's measured rate: ~ duty cycle 0.6 x in-focus intensity
        assert 0.4 < out.mean_intensity < 0.8
    else:  # the tracker's on-state model at its focus (the blinks are modelled, not averaged)
        assert out.mean_intensity > 0.9
    pos = np.array([[r[C.X], r[C.Y], r[C.Z]] for r in rows])[20:]
    rms_nm = np.sqrt(((pos - emitter) ** 2).mean(axis=0)) * 1e3
    assert np.all(rms_nm < [60, 60, 200])  # measured 22, 23, 91 nm (sigma 120, 100, 370)


def _bleach_at(hw, k: int) -> None:
    at_command(hw.microscope.stage_emulator, k, lambda: hw.microscope.bleach_emitter(0))


def test_bleaching_mid_focus_is_reported_and_the_run_stops():
    hw = open_hardware(seed=3)
    rows = []
    try:
        _bleach_at(hw, 300)  # after a few iterations, once the emitter has been seen
        t0 = hw.clock.now()
        out = focus(hw.stage, hw.counter, calibration_for(hw), options=FocusOptions(
            max_iterations=300, stop_when_focused=False, on_row=rows.append, clock=hw.clock))
        t_bleach = hw.microscope.sample.bleach_time_s(0)
        emitter = hw.microscope.true_emitter_position_um(0)
    finally:
        hw.close()
    assert out.status == "bleached" and "background" in out.reason
    after = [r[C.MEASUREMENTS] for r in rows if r[C.ELAPSED] >= t_bleach - t0]
    # stopped once lost_iterations (5) x 7 measurements in a row saw only background
    assert after and 35 <= after[-1] - after[0] + 1 <= 35 + 7
    assert rows[-1][C.STATUS] == "bleached"
    # it went back to the best position seen, which is at the (bleached) emitter
    cal = calibration_for(hw)
    assert np.linalg.norm(cal.to_normalised(out.final_um - emitter)) < 1.0


def test_an_emitter_gone_mid_track_ends_bleached_after_the_refocus_attempts():
    hw = open_hardware(seed=3)
    rows = []
    try:
        at_command(hw.microscope.stage_emulator, 400,
                   lambda: hw.microscope.displace_emitter(0, (3.0, 0.0, 0.0)))
        out = track(hw.stage, hw.counter, calibration_for(hw), options=TrackOptions(
            duration_s=60.0, max_refocus=2, max_iterations=15, bounding_box_um=2.0,
            on_row=rows.append, clock=hw.clock))
        start = hw.microscope.scenario.start_um
        moves = [np.array([t["1"], t["2"], t["3"]]) for _, t in
                 hw.microscope.stage_emulator.moves_log]
    finally:
        hw.close()
    assert out.status in ("bleached", "lost") and out.refocus_count == 2
    assert out.duration_s < 10.0  # gave up instead of wandering for the whole minute
    assert [r[C.STATUS] for r in rows].count("refocusing") == 2
    assert np.all(np.abs(np.array(moves) - start) <= 2.0 + 1e-6)  # never left the box


def test_tracking_from_a_dark_position_reports_not_found():
    hw = open_hardware(seed=2, stage_start_um=(47.0, 47.0, 50.0))
    try:
        out = track(hw.stage, hw.counter, calibration_for(hw), options=TrackOptions(
            duration_s=30.0, max_refocus=1, max_iterations=10, clock=hw.clock))
    finally:
        hw.close()
    assert out.status == "not found" and out.duration_s < 5.0


@pytest.mark.parametrize(("peak", "now", "status"), [
    (0.9, 0.02, "bleached"), (0.9, 0.2, "lost"), (0.5, 0.05, "lost"), (0.2, 0.01, "not found")])
def test_loss_classification(peak, now, status):
    got, reason = classify_loss(peak, now, 0.3)
    assert got == status and reason
    assert (now < BACKGROUND_LEVEL) or got != "bleached"
