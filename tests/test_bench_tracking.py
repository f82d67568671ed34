"""bench tracking: its metric separates a method that follows drift from one that does not, on
the real drivers and emulators; the interpolation and the SNR-25 dwell are what they say."""

from __future__ import annotations

import math

import pytest

from find_plugin.bench import tracking
from find_plugin.sim.sample import PAPER_SIGMA_UM


def test_the_dwell_gives_the_paper_snr_of_25():
    t = tracking.dwell_for_snr()
    n = tracking.PEAK_CPS * t
    b = (tracking.BACKGROUND_CPS + tracking.DARK_CPS) * t
    assert n / math.sqrt(n + b) == pytest.approx(25.0)


def test_speed_at_limit_interpolates_in_log_speed():
    assert tracking.speed_at_limit([1, 10, 100], [0.99, 0.95, 0.5]) == pytest.approx(
        10 * 10 ** ((0.95 - 0.9) / (0.95 - 0.5)))
    assert math.isinf(tracking.speed_at_limit([1, 10], [0.99, 0.95]))
    assert tracking.speed_at_limit([1, 10], [0.5, 0.4]) == 1.0


def test_kalman_follows_100_nm_per_s_where_the_annealed_lock_in_falls_behind():
    """Ten simulated seconds at 100 nm/s (1 µm, ~10 lateral sigmas): the Kalman tracker stays
    on the emitter (RMS error a fraction of sigma, mean intensity >= 0.95), the lock-in
    variant, whose learning rate anneals towards zero, does not (mean intensity < 0.9)."""
    kalman = tracking.track_run("kalman", 100.0, 3, 10.0)
    assert kalman["status"] == "finished"
    assert kalman["mean_intensity"] >= 0.95
    for rms, sigma in zip(kalman["rms_nm"], PAPER_SIGMA_UM, strict=True):
        assert rms <= 0.3 * sigma * 1e3
    lock_in = tracking.track_run("lock-in", 100.0, 3, 10.0)
    assert lock_in["mean_intensity"] < 0.9
