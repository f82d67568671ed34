"""A fast drift through the real drivers and emulators (bench tracking's emitter at SNR 25,
700 nm/s along a random direction: ~1 lateral sigma per seven measurements): the Kalman
tracker keeps the emitter, because it starts tracking as soon as the focusing method's
posterior is in the zone; through the full focus and its final check (whose rounds the drift
outruns) the 4 s of this run went by in the check, and not one row was tracked."""

from __future__ import annotations

from find_plugin.bench import tracking


def test_the_kalman_tracker_keeps_an_emitter_drifting_at_700_nm_per_s():
    res = tracking.track_run("kalman", 700.0, 1, 4.0)
    assert res["status"] == "finished" and res["refocus"] == 0
    assert res["mean_intensity"] >= 0.95, res
