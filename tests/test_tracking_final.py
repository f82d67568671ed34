"""The end of a track run: the summary and the final position are the tracker's estimate (the
last row's centre), not the last sample point delta sigma away from it, and the stage is left
there (``track --method kalman`` once reported the last sample)."""

from __future__ import annotations

import numpy as np
import pytest

from find_plugin.core import Calibration
from find_plugin.hardware import open_hardware
from find_plugin.loops import columns as C
from find_plugin.loops.options import TrackOptions
from find_plugin.loops.track import track


def _calibration(hw) -> Calibration:
    sample = hw.microscope.sample
    return Calibration(sigma_um=tuple(sample.emitters[0].sigma_um),
                       peak_rate_cps=sample.emitters[0].peak_rate_cps,
                       background_cps=sample.background_cps + sample.detector.dark_cps,
                       dwell_s=2e-3)


@pytest.mark.parametrize("method", ["kalman", "paper"])
def test_the_final_position_is_the_estimate_and_the_stage_is_left_there(method):
    hw = open_hardware(seed=5)
    rows = []
    try:
        out = track(hw.stage, hw.counter, _calibration(hw), method, TrackOptions(
            duration_s=2.0, on_row=rows.append, clock=hw.clock))
        target = np.asarray(hw.stage.target_um(), dtype=float)
        emitter = hw.microscope.true_emitter_position_um(0)
    finally:
        hw.close()
    assert out.status == "finished"
    last = np.array([rows[-1][C.X], rows[-1][C.Y], rows[-1][C.Z]])
    np.testing.assert_allclose(out.final_um, last, atol=1e-9)
    np.testing.assert_allclose(target, last, atol=1e-6)
    # the estimate is on the emitter, well within one sigma (0.12, 0.10, 0.37 µm)
    assert np.all(np.abs(out.final_um - emitter) < [0.04, 0.04, 0.12])
    x, y, z = out.final_um
    assert f"final ({x:.4f}, {y:.4f}, {z:.4f}) µm" in out.summary()


def test_a_stopped_kalman_run_also_ends_at_its_estimate():
    hw = open_hardware(seed=6)
    rows = []
    try:
        out = track(hw.stage, hw.counter, _calibration(hw), "kalman", TrackOptions(
            duration_s=30.0, on_row=rows.append, should_stop=lambda: len(rows) >= 300,
            clock=hw.clock))
        target = np.asarray(hw.stage.target_um(), dtype=float)
    finally:
        hw.close()
    assert out.status == "stopped"
    last = np.array([rows[-1][C.X], rows[-1][C.Y], rows[-1][C.Z]])
    np.testing.assert_allclose(out.final_um, last, atol=1e-9)
    np.testing.assert_allclose(target, last, atol=1e-6)
