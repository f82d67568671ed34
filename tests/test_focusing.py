"""focus() and track() on the simulated microscope through the real drivers and emulators
(in-process PyMeasure adapters); the simulator's truth is used only to grade the runs."""

from __future__ import annotations

import numpy as np
import pytest

from find_plugin.core import Calibration, TargetZone
from find_plugin.hardware import open_hardware
from find_plugin.loops import columns as C
from find_plugin.loops import focus
from find_plugin.loops.options import FocusOptions, TrackOptions
from find_plugin.loops.track import track


def calibration_for(hw, dwell_s=None) -> Calibration:
    """The calibration a user would measure for the scenario's emitter 0."""
    sample = hw.microscope.sample
    return Calibration(sigma_um=tuple(sample.emitters[0].sigma_um),
                       peak_rate_cps=sample.emitters[0].peak_rate_cps,
                       background_cps=sample.background_cps + sample.detector.dark_cps,
                       dwell_s=dwell_s or hw.microscope.scenario.dwell_s)


def test_focus_acceptance_60_seeds():
    """Default scenario (paper PSF, SNR ~20, start one sigma off in a random
    direction): focused in <= 10 iterations for >= 95 % of 60 seeds (all 60 are run; 200/200
    were measured; at a true rate of 99 % more than 3 failures in 60 has P < 0.3 %). The long
    statistics are bench hardware's."""
    zone = TargetZone(0.1)
    reported, true_entry, ended_inside = [], [], []
    for seed in range(60):
        hw = open_hardware(seed=seed)
        try:
            cal = calibration_for(hw)
            assert 19 < hw.microscope.scenario.target_snr < 21
            out = focus(hw.stage, hw.counter, cal, options=FocusOptions(
                snr=20, max_iterations=60, clock=hw.clock))
            emitter = hw.microscope.true_emitter_position_um(0)
            offsets = cal.to_normalised(out.trajectory_um - emitter)[:, None, :]
            reported.append(out.t_focus if out.focused else 10**6)
            true_entry.append(int(zone.t_focus(offsets)[0]))
            ended_inside.append(bool(zone.contains(cal.to_normalised(out.final_um - emitter))))
        finally:
            hw.close()
    reported, true_entry = np.array(reported), np.array(true_entry)
    assert np.mean(reported <= 10) >= 0.95  # measured: 200/200, t_focus 2-4 (window of 3)
    assert np.mean((true_entry >= 0) & (true_entry <= 10)) >= 0.95  # measured: 200/200
    assert np.mean(ended_inside) >= 0.95


def test_focus_rows_are_floats_and_match_the_outcome():
    hw = open_hardware(seed=7)
    rows = []
    try:
        out = focus(hw.stage, hw.counter, calibration_for(hw), options=FocusOptions(
            on_row=rows.append, clock=hw.clock))
    finally:
        hw.close()
    assert out.focused and rows[0][C.STATUS] == "start"
    assert len(rows) == out.iterations + 1
    assert set(C.FOCUS_COLUMNS) == set(rows[-1])
    assert all(type(v) in (float, int) for k, v in rows[-1].items()
               if k not in (C.STATUS, C.FALLBACK))
    assert rows[-1][C.FALLBACK] == "-"
    assert rows[-1][C.IN_ZONE] == 1.0 and out.t_focus == rows[-1][C.ITERATION]
    np.testing.assert_allclose([rows[-1][C.X], rows[-1][C.Y], rows[-1][C.Z]], out.final_um)


def test_should_stop_ends_the_run_within_one_sample_point():
    hw = open_hardware(seed=1)
    log = hw.microscope.stage_emulator.moves_log

    def stop() -> bool:
        return len(log) >= 4  # centre + 3 sample points sent

    try:
        start = hw.stage.target_um()
        out = focus(hw.stage, hw.counter, calibration_for(hw), "paper", FocusOptions(
            should_stop=stop, clock=hw.clock))
    finally:
        hw.close()
    assert out.status == "not focused" and out.reason == "stopped" and out.iterations == 0
    # no 5th sample point: after the stop only the return to the best (= start) position
    assert len(log) <= 5
    np.testing.assert_allclose(out.final_um, start, atol=1e-9)


def test_a_peak_beyond_the_box_is_not_reported_as_no_emitter():
    """The emitter 1 µm above the start (2.7 axial sigmas), a box of +-0.5 µm: the samples see
    its light, so when the model's estimate leaves the box the run says the peak may lie
    beyond it, and what to try, not "no emitter there" (a dark start, below, still does)."""
    hw = open_hardware(seed=2, stage_start_um=(50.0, 50.0, 49.0))
    try:
        out = focus(hw.stage, hw.counter, calibration_for(hw), options=FocusOptions(
            clock=hw.clock, bounding_box_um=0.5))
    finally:
        hw.close()
    assert out.status == "not found", out.reason
    assert "no emitter there" not in out.reason and "beyond the box" in out.reason, out.reason
    assert "widen the bounding box" in out.reason


def test_dark_position_reports_not_found_and_returns_to_the_best_position():
    hw = open_hardware(seed=2, stage_start_um=(47.0, 47.0, 50.0))  # 3 µm away: no signal
    try:
        out = focus(hw.stage, hw.counter, calibration_for(hw), options=FocusOptions(
            clock=hw.clock, bounding_box_um=1.0))
    finally:
        hw.close()
    assert out.status == "not found" and ("never reached" in out.reason
                                          or "no emitter there" in out.reason)
    np.testing.assert_allclose(out.final_um, out.best_um)


def test_bleaching_emitter_is_reported():
    hw = open_hardware(scenario="bleaching", seed=4)
    try:
        cal = calibration_for(hw)
        out = focus(hw.stage, hw.counter, cal, options=FocusOptions(
            clock=hw.clock, stop_when_focused=False, max_iterations=2000))
        bleach_t = hw.microscope.sample.bleach_time_s(0)
    finally:
        hw.close()
    assert out.status == "bleached", out
    assert out.times_s[-1] > bleach_t - 1.0


@pytest.mark.parametrize("seed", [1])
def test_tracking_acceptance_30_s(seed):
    """The default tracker (the Kalman tracker), SNR 25 (3 ms dwell: measured SNR 24.4), 5 nm/s
    drift, 30 simulated s (bench tracking's run length; ten minutes of FiND-6 took ~100 s of
    wall time, and the Kalman tracker's error settles within ~5 s): the issue's goals, RMS
    error vs the true emitter position <= 6 nm in x, y and <= 8 nm in z (paper: ~9, 8, 9 nm),
    the true intensity at the focus >= 0.99 on average (the rows' intensity is the tracker's
    on-state model), and the drift found."""
    hw = open_hardware(scenario="drift", seed=seed)
    rows, truth = [], []

    def record(row):
        rows.append(row)
        truth.append(hw.microscope.true_emitter_position_um(0))

    try:
        cal = calibration_for(hw, dwell_s=3e-3)
        snr = hw.microscope.sample.in_focus_snr(3e-3)
        assert 24 < snr < 26
        out = track(hw.stage, hw.counter, cal, options=TrackOptions(
            duration_s=30.0, snr=snr, on_row=record, clock=hw.clock))
    finally:
        hw.close()
    assert out.status == "finished" and out.duration_s >= 30.0 and out.refocus_count == 0
    positions = np.array([[r[C.X], r[C.Y], r[C.Z]] for r in rows])
    err = (positions - np.array(truth))[len(rows) // 10:]  # after the first 10 %
    rms = np.sqrt(np.mean(err**2, axis=0)) * 1e3
    intensity = np.exp(-0.5 * np.sum((err / np.array(cal.sigma_um)) ** 2, axis=1))
    print(f"tracking: {len(rows)} iterations, true intensity {intensity.mean():.4f}, "
          f"RMS x {rms[0]:.1f} nm y {rms[1]:.1f} nm z {rms[2]:.1f} nm")
    assert intensity.mean() >= 0.99
    assert rms[0] <= 6 and rms[1] <= 6 and rms[2] <= 8
    v = np.array([rows[-1][C.VX], rows[-1][C.VY]])
    np.testing.assert_allclose(v, [0.003, 0.004], atol=1e-3)  # drift (3, 4) nm/s found


def test_tracking_a_bleached_emitter_gives_up_after_max_refocus():
    hw = open_hardware(scenario="bleaching", seed=4)
    rows = []
    try:
        out = track(hw.stage, hw.counter, calibration_for(hw), options=TrackOptions(
            duration_s=120.0, max_refocus=2, max_iterations=20, on_row=rows.append, clock=hw.clock))
    finally:
        hw.close()
    # a bleached emitter is reported as such (intensity at background), not "lost"
    assert out.status == "bleached" and out.refocus_count == 2
    assert "after 2 re-focus" in out.reason and "background" in out.reason
    assert [r[C.STATUS] for r in rows].count("refocusing") == 2
    assert rows[-1][C.STATUS] == "bleached"
    assert out.duration_s < 120.0
