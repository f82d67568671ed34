"""A blinking emitter (dark 40 % of the time: on -> off 20 /s, off -> on 30 /s) tracked by the
blink-aware Kalman tracker through the real drivers and emulators (bench tracking's emitter at
SNR 25, 5 nm/s): kept for the whole run, no re-focus, the focus on the emitter (the Kalman
tracker without the on/off model lost it in 3 of 4 runs)."""

from __future__ import annotations

import pytest

from find_plugin.bench import tracking


@pytest.mark.parametrize("seed", [21, 22])
def test_a_blinking_emitter_stays_tracked_through_the_simulator(seed):
    res = tracking.track_run("kalman", 5.0, seed, 15.0, blinking=True)
    assert res["status"] == "finished" and res["refocus"] == 0
    assert res["mean_intensity"] >= 0.97
    assert max(res["rms_nm"][:2]) < 10.0 and res["rms_nm"][2] < 20.0, res["rms_nm"]
