"""Drift following: the DriftFollower's listing-time algebra and anchor, and a
survey of a fast-drifting field through the real drivers and emulators with and without it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from find_plugin.core import PAPER_SIGMA_UM, Calibration, TargetZone
from find_plugin.core.survey.drift import DriftTracker
from find_plugin.hardware import open_hardware
from find_plugin.loops import columns as C
from find_plugin.loops.emitters import EmitterTarget
from find_plugin.loops.options import SurveyOptions
from find_plugin.loops.survey import survey
from find_plugin.loops.survey_state import DriftFollower
from find_plugin.sim.scenarios import field_scenario

SIGMA = np.array(PAPER_SIGMA_UM)
CAL = Calibration(peak_rate_cps=200e3, background_cps=1100.0, dwell_s=10e-3)


# -- the follower on synthetic offsets -----------------------------------------------------------
def test_offsets_of_positions_listed_at_different_times_give_the_velocity():
    """A coarse scan lists candidates at t_l in [0, 200] s; focusing them from t = 200 s on
    measures A(t) - A(t_l) plus a listing error. The correction predicted for a position listed
    at t_l must be v (t - t_l), within 3 standard deviations of what the tracker states."""
    rng = np.random.default_rng(12)
    v = np.array([3e-3, -2e-3, 1e-3])  # µm/s
    noise = SIGMA  # listing error of one sigma per axis
    tracker = DriftTracker(random_walk_um_per_sqrt_s=1e-4)
    follower = DriftFollower(tracker, reference_time_s=200.0)
    for k in range(60):
        t_l = 200.0 - 3.3 * k  # surveyed in reverse scan order, one every 5 s
        t = 200.0 + 5.0 * k
        listed = rng.uniform(0, 100, 3)
        focused = listed + v * (t - t_l) + rng.normal(0.0, noise)
        assert follower.observe(t, listed, focused, t_l).accepted
    t, t_l = 520.0, 50.0
    got = follower.correction_um(t, t_l)
    # the error is dominated by the velocity's: its sd times (t - t_l), plus the offset's
    sd = np.hypot(tracker.velocity_sigma_um_per_s * (t - t_l),
                  tracker.prediction_sigma_um(t))
    assert np.all(np.abs(got - v * (t - t_l)) <= 3 * sd)
    # ignoring the listing times (all listed at t_ref) would be off by v * (t_ref - t_l): more
    # than FiND's capture range (~3 sigma)
    naive = follower.drift_um(t)
    assert np.linalg.norm((naive - v * (t - t_l)) / SIGMA) > 3
    assert np.linalg.norm((got - v * (t - t_l)) / SIGMA) < 1.5


def start_errors(anchor: bool, runs: int = 100) -> np.ndarray:
    """Start errors (normalised, (runs, 40, 3)) of a survey of emitters every 5 s with listing
    errors of 0.8 sigma per axis on a 5 nm/s drift."""
    v = np.array([3.5e-3, 3.5e-3, 0.7e-3])
    out = np.empty((runs, 40, 3))
    for rep in range(runs):
        rng = np.random.default_rng(rep)
        f = DriftFollower(anchor=anchor)
        for k in range(40):
            t = 5.0 * (k + 1)
            out[rep, k] = (f.correction_um(t) - v * t) / SIGMA
            f.observe(t, rng.normal(0.0, 0.8 * SIGMA), v * t)  # focused on the truth
    return out


def test_listing_errors_are_not_taken_for_drift():
    """Zero-mean listing errors of 0.8 sigma: after 5 emitters the start error stays well
    inside the capture range, anchored or not (the list offset state takes what the anchor
    took before). 100 runs x 35 emitters x 3 axes: the RMS is known to ~1 %."""
    anchored, free = start_errors(True), start_errors(False)
    rms_a = np.sqrt(np.mean(anchored[:, 5:] ** 2))
    rms_f = np.sqrt(np.mean(free[:, 5:] ** 2))
    assert rms_a < 0.45 and rms_a <= 1.03 * rms_f
    # before any emitter the correction is zero either way
    assert np.all(anchored[:, 0] == free[:, 0])


def test_the_emitters_depths_are_not_taken_for_a_z_drift():
    """A region survey lists every candidate at the scan plane's z; the emitters sit at depths
    uniform in -0.1 +- 0.5 µm around it (a mean depth 0.1 µm below the plane). No drift: the z
    drift the follower states after 10 emitters (14 s) must be within 3 of its own standard
    deviations of zero in >= 95 % of 200 runs (binomial: >= 183 expected at 97.7 % coverage),
    and the list offset must carry the mean depth."""
    inside, offsets, drift = 0, [], []
    for rep in range(200):
        rng = np.random.default_rng([rep, 16])
        f = DriftFollower()
        for k in range(10):
            t = 1.4 * (k + 1)
            depth = np.array([0.0, 0.0, rng.uniform(-0.6, 0.4)])
            f.observe(t, np.zeros(3), depth + rng.normal(0.0, 0.02, 3))
        z, sd = f.drift_since_listing_um(14.0)[2], f.drift_sd_um(14.0)[2]
        inside += abs(z) <= 3 * sd
        offsets.append(f.list_offset_um[2])
        drift.append(z)
    assert inside >= 183
    assert np.sqrt(np.mean(np.square(drift))) < 0.115
    assert abs(np.mean(offsets) + 0.1) < 0.03  # mean depth, sd of the mean ~0.01


def test_following_off_corrects_nothing_and_learns_nothing():
    f = DriftFollower(enabled=False)
    assert f.observe(1.0, np.zeros(3), np.ones(3)) is None
    assert np.all(f.correction_um(100.0, 0.0) == 0.0) and f.updates == []


def test_a_reference_emitter_measures_the_drift_more_precisely_than_listings():
    v = np.array([4e-3, 4e-3, 1e-3])
    plain, ref = DriftFollower(), DriftFollower()
    rng = np.random.default_rng(3)
    for k in range(10):
        t = 10.0 * (k + 1)
        listed = rng.uniform(0, 100, 3)
        for f in (plain, ref):
            f.observe(t, listed, listed + v * t + rng.normal(0.0, SIGMA))
    ref.set_reference("R", 100.0, np.array([50.0, 50.0, 50.0]))
    assert not ref.reference_due(150.0, 60.0) and ref.reference_due(160.0, 60.0)
    expected = np.array([50.0, 50.0, 50.0]) + ref.drift_um(160.0) - ref.drift_um(100.0)
    assert np.allclose(ref.reference_start_um(160.0), expected)
    true_ref = np.array([50.0, 50.0, 50.0]) - ref.reference.drift_um + v * 100.0
    for k in range(6):
        t = 160.0 + 60.0 * k
        ref.observe_reference(t, true_ref + v * (t - 100.0) + rng.normal(0.0, 0.03 * SIGMA))
        plain.tracker.predict(t)
    t = 500.0
    assert np.all(ref.tracker.prediction_sigma_um(t) < plain.tracker.prediction_sigma_um(t))


def test_bad_follower_input_is_refused():
    with pytest.raises(ValueError, match="reference_time_s"):
        DriftFollower(reference_time_s=math.nan)
    with pytest.raises(ValueError, match="focus_sigma_um"):
        DriftFollower(focus_sigma_um=0.0)


# -- a drifting field on the simulator -------------------------------------------------------------
def drifting_field():
    """16 emitters on 9 x 9 µm drifting 15 nm/s along (1, 1, 0.2): ~1 µm in a 70 s survey,
    against a capture range of ~0.3 µm laterally."""
    return field_scenario(7, n_emitters=16, region_um=((44.0, 53.0), (44.0, 53.0)),
                          close_pair_fraction=0.0, drift_nm_per_s=15.0,
                          drift_direction=(1.0, 1.0, 0.2))


def run(follow: bool, search: bool):
    scenario = drifting_field()
    hw = open_hardware(scenario=scenario, seed=7)
    try:
        targets = [EmitterTarget(e.name, tuple(p)) for e, p in
                   zip(scenario.emitters, scenario.coarse_positions_um, strict=True)]
        t0 = hw.clock.now()
        out = survey(hw.stage, hw.counter, CAL, targets, "paper", SurveyOptions(
            snr=10.0, follow_drift=follow, search=search, trace_periods=20, max_iterations=50,
            n_average=20, clock=hw.clock))
        index = {e.name: k for k, e in enumerate(scenario.emitters)}
        zone = TargetZone(0.1)
        in_zone, err = [], []
        for r in out.rows:
            k = index[r[C.NAME]]
            t_f = r[C.FOCUSED_AT] + t0
            final = np.array([r[C.FINAL_X], r[C.FINAL_Y], r[C.FINAL_Z]])
            in_zone.append(bool(math.isfinite(t_f) and zone.contains(
                (final - hw.microscope.true_emitter_position_um(k, t_f)) / SIGMA)))
            t_start = r[C.TIME] - r[C.DURATION] + t0
            applied = np.array([r[c] for c in C.DRIFT_COLUMNS])
            err.append((applied - scenario.sample.drift.offset_um(t_start)) / SIGMA)
    finally:
        hw.close()
    return out, np.array(in_zone), np.array(err)


def test_a_drifting_field_is_focused_with_drift_following_and_lost_without():
    out, in_zone, err = run(follow=True, search=True)
    assert len(out.rows) == 16 and in_zone.all()
    drift_end = out.rows[-1][C.TIME]
    assert drift_end * 15e-3 > 3 * 0.3  # the drift really was several capture ranges
    # the applied correction follows the true drift: after the first quarter, its error is
    # well inside the capture range (~3 sigma) on every axis
    assert np.all(np.sqrt(np.mean(err[4:] ** 2, axis=0)) < 1.0)
    assert out.drift is not None and out.drift.tracker.n_accepted >= 14
    # the same field without drift following (nor search): the later emitters are lost
    _, lost_zone, lost_err = run(follow=False, search=False)
    assert lost_zone.sum() <= 8
    assert np.linalg.norm(lost_err[-1]) > 5  # nothing corrected: the whole drift is error


def test_a_reference_emitter_is_refocused_every_interval_and_feeds_the_tracker():
    scenario = drifting_field()
    hw = open_hardware(scenario=scenario, seed=7)
    try:
        targets = [EmitterTarget(e.name, tuple(p)) for e, p in
                   zip(scenario.emitters[:6], scenario.coarse_positions_um[:6], strict=True)]
        t0 = hw.clock.now()
        out = survey(hw.stage, hw.counter, CAL, targets, "paper", SurveyOptions(
            snr=10.0, trace_periods=20, reference_interval_s=8.0, clock=hw.clock))
        ref = out.rows[0][C.NAME]
        k = [e.name for e in scenario.emitters].index(ref)
        truth = [hw.microscope.true_emitter_position_um(k, c.time_s + t0)
                 for c in out.reference_checks]
    finally:
        hw.close()
    assert [r[C.NAME] for r in out.rows] == [t.name for t in targets]  # no extra rows
    checks = out.reference_checks
    # 6 emitters of ~4 s: a check before every second emitter after the first 8 s
    assert len(checks) >= 2 and all(c.name == ref and c.outcome == "focused" for c in checks)
    assert all(c.update in ("accepted", "readmitted") for c in checks)
    times = [c.time_s for c in checks]
    assert all(b - a >= 8.0 for a, b in zip(times, times[1:], strict=False))
    # each re-focus found the reference where it had drifted to
    for c, p in zip(checks, truth, strict=True):
        assert np.linalg.norm((c.final_um - p) / SIGMA) < 1.0


def drift_coverage(stated, rejected: list | None = None) -> float:
    """% of (emitter, axis-all) drift statements within 3 stated sd of the truth: a scan lists
    40 candidates over 270 s (t_ref = 270 s), the survey focuses them in scan order (the
    earliest listed first: the velocity's share of the correction is largest while it is least
    known) from t = 280 s, 8 s apart, on a linear drift of (3, -2, 1) nm/s with listing errors
    of 0.5 sigma per axis; 100 runs. ``stated(follower, t, t_l)``: the sd the survey states;
    ``rejected`` collects each run's offsets the tracker's gate rejected."""
    v = np.array([3e-3, -2e-3, 1e-3])
    inside = n = 0
    for rep in range(100):
        rng = np.random.default_rng([rep, 23])
        f = DriftFollower(reference_time_s=270.0)
        for k in range(40):
            t_l, t = 270.0 * k / 39, 280.0 + 8.0 * k
            est, sd = f.drift_since_listing_um(t, t_l), stated(f, t, t_l)
            if k >= 3:  # once the first offsets gave a velocity
                n += 1
                inside += bool(np.all(np.abs(est - v * (t - t_l)) <= 3.0 * sd))
            listed = rng.uniform(0.0, 50.0, 3)
            f.observe(t, listed, listed + v * (t - t_l) + rng.normal(0.0, 0.5 * SIGMA), t_l)
        if rejected is not None:
            rejected.append(f.tracker.n_rejected)
    return 100.0 * inside / n


def test_the_drift_since_listing_states_its_velocitys_share_of_the_error():
    """An offset measures A(t) - A(t_l), A(t_l) = v (t_l - t_ref): linear in the tracker's
    state, so the first offsets (listed 270 s before t_ref: 0.8 µm of drift in x) pass its gate
    (taking them as d(t) alone with v = 0 rejected them, and the corrections were 3 sd off
    until a readmission) and the statement's sd includes the velocity's share. Within 3 sd on
    all three axes (99.2 % for a normal error) in >= 98.7 % of 3700 statements (three binomial
    sds below); the drift's sd alone stated less (99.3 %; 71 % before the lag was in the
    tracker's model)."""
    rejected: list = []
    honest = drift_coverage(lambda f, t, t_l: f.drift_since_listing_sd_um(t, t_l), rejected)
    assert honest >= 98.7
    assert np.mean(rejected) < 0.1
    assert drift_coverage(lambda f, t, t_l: f.drift_sd_um(t)) < honest
