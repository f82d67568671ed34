"""The axial test of a focused peak (core.survey.axial_profile; loops.survey_axial through the
real drivers and emulators): one emitter along z, or two at different depths."""

from __future__ import annotations

import math

import numpy as np
import pytest

from find_plugin.core import PAPER_SIGMA_UM, Calibration, TargetZone
from find_plugin.core.survey.axial_profile import (
    HEIGHT_FLOOR,
    MAX_ROUNDS,
    MIN_ROUNDS,
    Centre,
    axial_profile,
    centre_from_trace,
)
from find_plugin.core.survey.drift import DriftTracker
from find_plugin.hardware import open_hardware
from find_plugin.loops import columns as C
from find_plugin.loops.emitters import EmitterTarget
from find_plugin.loops.options import SurveyOptions
from find_plugin.loops.survey import survey
from find_plugin.sim.sample import Detector, Emitter, Sample
from find_plugin.sim.scenarios import Scenario

BACKGROUND = 11.0  # counts per 10 ms dwell
SIGMA = np.array(PAPER_SIGMA_UM)


def _judged(rng, peak_counts: float, probe_level: float, flicker: float):
    """One emitter's test as the survey runs it: a 100-dwell trace at the centre, then rounds
    of the two probes (each at ``probe_level`` of the centre) until decided."""
    def counts(level, size):
        bright = np.clip(1.0 + flicker * rng.standard_normal(size), 0.0, None)
        return rng.poisson(peak_counts * level * bright + BACKGROUND)

    centre = centre_from_trace(counts(1.0, 100), 1.0, BACKGROUND)
    rounds = []
    while True:
        rounds.append(counts(probe_level, 2))
        profile = axial_profile(np.array(rounds), centre, BACKGROUND)
        if profile.decided:
            return profile


def test_a_single_emitter_is_not_taken_for_a_blend_at_any_brightness_flicker_or_calibration():
    """600 single emitters, 25-250 kcps, flicker 0-20 % per dwell (the survey fields' SNR 5-50),
    the axial sigma calibrated 10 % too small to 10 % too large: the probes measure
    exp(-1 / (2 g^2)) of the centre, g the true sigma over the calibrated. None flagged in
    18000 such draws while the test was built; 3 in 600 would be a false-flag rate of 0.5 %
    (the survey's 99 % goal has no room for it)."""
    rng = np.random.default_rng(20261221)
    flags = rounds = 0
    for _ in range(600):
        g = rng.uniform(0.9, 1.1)
        profile = _judged(rng, float(np.exp(rng.uniform(np.log(250), np.log(2500)))),
                          math.exp(-0.5 / g**2), rng.uniform(0.0, 0.2))
        flags += profile.blend
        rounds += profile.measured
        assert MIN_ROUNDS <= profile.measured <= MAX_ROUNDS
    assert flags <= 2
    assert rounds / 600 < 4.0  # most are decided in the first rounds


@pytest.mark.parametrize("height", [0.13, 0.21])
def test_a_blend_flatter_along_z_is_flagged(height):
    """Two emitters at different depths whose maximum lies outside the brighter one's zone have
    an axial height of 0.03-0.24 (C212 of bench survey's pairs seed 2026: 0.13; C018 of seed
    9001: 0.21). Flicker <= 10 % per dwell, 60-160 kcps: flagged in >= 85 % of 200 (measured
    while building: 100 % at 0.13, 86-100 % at 0.21)."""
    rng = np.random.default_rng(7)
    flagged = sum(_judged(rng, float(rng.uniform(600, 1600)), 1.0 - height,
                          rng.uniform(0.0, 0.1)).blend for _ in range(200))
    assert flagged >= (0.95 if height < 0.2 else 0.85) * 200


def test_the_noiseless_height_of_a_gaussian_and_of_no_signal():
    """A Gaussian at its calibrated sigma: 1 - exp(-1/2); no signal at the centre: no height,
    decided at once (nothing to judge), never a blend."""
    centre = Centre(1000.0 + BACKGROUND, 0.0, 0.0)
    level = 1000.0 * math.exp(-0.5) + BACKGROUND
    profile = axial_profile([[level, level]] * 2, centre, BACKGROUND)
    assert profile.height == pytest.approx(1.0 - math.exp(-0.5), abs=1e-12)
    assert profile.single and not profile.blend and profile.decided
    dark = axial_profile([[BACKGROUND, BACKGROUND]], Centre(BACKGROUND, 1.0, 0.0), BACKGROUND)
    assert math.isnan(dark.height) and dark.decided and not dark.blend
    assert HEIGHT_FLOOR < 0.34  # below a single emitter's height at a calibration 10 % off


def test_the_trace_tells_the_flicker_at_its_upper_bound():
    """A 100-dwell trace of a 15 % flicker: the centre's counts, the variance of their mean and
    the flicker (its one-sigma upper bound: above the truth in most draws, within 40 %)."""
    rng = np.random.default_rng(3)
    above = 0
    for _ in range(200):
        n = rng.poisson(1000.0 * np.clip(1 + 0.15 * rng.standard_normal(100), 0, None)
                        + BACKGROUND)
        c = centre_from_trace(n, 1.0, BACKGROUND)
        assert c.counts == pytest.approx(n.mean())
        assert c.counts_var == pytest.approx(n.var(ddof=1) / 100)
        assert 0.5 * 0.15**2 < c.flicker_sq < 1.4**2 * 0.15**2
        above += c.flicker_sq > 0.15**2
    assert above >= 0.7 * 200
    # a trace at half the probe dwell: counts per probe dwell
    half = centre_from_trace(np.full(100, 500.0), 2.0, BACKGROUND)
    assert half.counts == pytest.approx(1000.0) and half.flicker_sq == 0.0


CAL = Calibration(peak_rate_cps=200e3, background_cps=1100.0, dwell_s=10e-3)
ZONE = TargetZone(0.1)


def _scene(seed: int, depth: float) -> Scenario:
    """One emitter at (50, 50, 50) µm, 120-220 kcps, and with ``depth`` > 0 a second one 0.8
    times as bright up to 0.8 lateral sigmas off and ``depth`` axial sigmas above or below."""
    rng = np.random.default_rng(seed)
    own = np.array([50.0, 50.0, 50.0])
    a = rng.uniform(120e3, 220e3)
    phi, lateral = rng.uniform(0, 2 * np.pi), rng.uniform(0.0, 0.8)
    emitters = [Emitter(own, a, PAPER_SIGMA_UM, name="E0")]
    if depth > 0:
        off = [lateral * np.cos(phi), lateral * np.sin(phi), depth * rng.choice([-1, 1])]
        emitters.append(Emitter(own + SIGMA * off, 0.8 * a, PAPER_SIGMA_UM, name="E1"))
    sample = Sample(emitters, 1000.0, Detector(dark_cps=100.0), None, seed=seed)
    return Scenario(name="axial", seed=seed, sample=sample, emitters=emitters,
                    start_um=own.copy(), dwell_s=10e-3, description="")


def _surveyed(seed: int, depth: float) -> tuple[dict, list[int]]:
    """Survey the scene's listed emitter; return its row and the emitters in whose zone the
    row ended."""
    scene = _scene(seed, depth)
    pos = np.array([e.position_um for e in scene.emitters])
    hw = open_hardware(scenario=scene, seed=seed)
    try:
        listed = tuple(pos[0] + SIGMA * [0.3, -0.2, 0.3])
        out = survey(hw.stage, hw.counter, CAL, [EmitterTarget("C0", listed)],
                     options=SurveyOptions(trace_periods=100, clock=hw.clock, follow_drift=False,
                                           drift_tracker=DriftTracker(
                                               measurement_sigma_um=0.3 * SIGMA)))
    finally:
        hw.close()
    row = out.rows[0]
    at = np.array([row[C.FINAL_X], row[C.FINAL_Y], row[C.FINAL_Z]])
    return row, [k for k in range(len(pos)) if ZONE.contains((at - pos[k]) / SIGMA)]


def test_an_axial_blend_is_recorded_as_an_unresolved_pair_and_a_single_as_focused():
    """Through survey() on the emulators: two emitters 1.9 axial sigmas apart (0.8 : 1) make a
    peak the ring takes for one emitter; 3 such scenes are each recorded "pair (unresolved)"
    with the axial test's reason (12 of 12 while building, seeds 100-111, none "focused"
    outside a zone) and 3 single emitters "focused" in their zone (12 of 12)."""
    for seed in (100, 103, 105):
        row, zones = _surveyed(seed, 1.9)
        assert row[C.OUTCOME] == "pair (unresolved)", (seed, row[C.REASON])
        assert "flatter along z" in row[C.REASON]
    for seed in (100, 101, 102):
        row, zones = _surveyed(seed, 0.0)
        assert row[C.OUTCOME] == "focused" and zones == [0], (seed, row[C.REASON])


class _Stage:
    """A stage that records where it was sent (µm); ``stop_after`` travels, then it stops."""

    def __init__(self, stop_after: int = 10**9) -> None:
        self.visits: list[np.ndarray] = []
        self.stop_after = stop_after

    def travel_to_um(self, goal, should_stop, settle_timeout_s) -> bool:
        if len(self.visits) >= self.stop_after:
            return False
        self.visits.append(np.asarray(goal, dtype=float).copy())
        return True


class _Counter:
    """Counts of one Gaussian emitter at the focus (1000 counts per dwell over the background)
    wherever ``stage`` was last sent."""

    def __init__(self, stage: _Stage, focus: np.ndarray) -> None:
        self.stage, self.focus, self.rng = stage, focus, np.random.default_rng(1)

    def _mean(self, dwell: float) -> float:
        at = self.stage.visits[-1] if self.stage.visits else self.focus
        u = (at - self.focus) / SIGMA
        return (1000.0 * math.exp(-0.5 * float(u @ u)) + BACKGROUND) * dwell / 0.01

    def counts(self, dwell: float) -> int:
        return int(self.rng.poisson(self._mean(dwell)))

    def rate_cps(self, dwell: float) -> float:
        return self.counts(dwell) / dwell

    def achieved_dwell_s(self, dwell: float) -> float:
        return dwell


def test_measure_axial_probes_above_and_below_and_returns_to_the_focus():
    """The probes one calibrated axial sigma above and below the focus, two dwells a round,
    without a trace 20 dwells at the focus first; the stage ends at the focus. A probe outside
    the emitter's box: untested (no dwell); a stop: None."""
    from find_plugin.loops.survey_axial import CENTRE_DWELLS, measure_axial

    cal = Calibration(sigma_um=tuple(SIGMA), peak_rate_cps=100e3, background_cps=1100.0,
                      dwell_s=10e-3)
    focus = np.array([50.0, 50.0, 50.0])
    stage = _Stage()
    profile, spent = measure_axial(stage, _Counter(stage, focus), cal, focus, np.zeros(0), 0.01,
                                   inside=lambda p: True, settle_timeout_s=1.0,
                                   should_stop=lambda: False)
    assert profile.single and spent == CENTRE_DWELLS + 2 * profile.measured
    dz = np.array([0.0, 0.0, SIGMA[2]])
    assert np.allclose(stage.visits[0], focus + dz) and np.allclose(stage.visits[1], focus - dz)
    assert np.allclose(stage.visits[-1], focus) and len(stage.visits) == 2 * profile.measured + 1
    assert profile.height == pytest.approx(1 - math.exp(-0.5), abs=0.05)
    outside = measure_axial(_Stage(), _Counter(_Stage(), focus), cal, focus, np.zeros(0), 0.01,
                            inside=lambda p: p[2] < focus[2] + 0.1, settle_timeout_s=1.0,
                            should_stop=lambda: False)
    assert outside == (None, 0)
    stopped = _Stage(stop_after=1)
    assert measure_axial(stopped, _Counter(stopped, focus), cal, focus, np.zeros(0), 0.01,
                         inside=lambda p: True, settle_timeout_s=1.0,
                         should_stop=lambda: True) is None


def test_a_probe_counts_one_dwell_scaled_to_the_dwell_asked_for():
    """``count_at`` (the ring's and the axial test's probe): the counts of a short dwell are
    scaled up to the dwell asked for, a dwell the counter did not achieve gives NaN, a stopped
    move None (and no dwell)."""
    from find_plugin.loops.probe import count_at

    class Short:
        def __init__(self, achieved: float) -> None:
            self.achieved, self.dwells = achieved, 0

        def counts(self, dwell: float) -> int:
            self.dwells += 1
            return 500

        def achieved_dwell_s(self, dwell: float) -> float:
            return self.achieved

    stage, goal = _Stage(), np.array([50.0, 50.0, 50.2])
    kw = {"should_stop": lambda: False, "settle_timeout_s": 1.0}
    assert count_at(stage, Short(5e-3), goal, 10e-3, **kw) == pytest.approx(1000.0)
    assert np.allclose(stage.visits[-1], goal)
    assert math.isnan(count_at(stage, Short(0.0), goal, 10e-3, **kw))
    counter = Short(10e-3)
    assert count_at(_Stage(stop_after=0), counter, goal, 10e-3, **kw) is None
    assert counter.dwells == 0


@pytest.mark.parametrize("x", [-0.8, -0.4, 0.0, 0.4, 0.8])
def test_the_axial_offset_of_a_peak_is_found_from_the_two_probes(x):
    """A Gaussian peak x axial sigmas from the probes' centre (600 counts at its maximum, 10 %
    flicker): over 200 draws the offset's mean is within 0.02 of x (its sd is about 0.055, so
    the mean's is 0.004) and a correction leaves at most 0.1 sd of error; a centred peak is
    moved in at most a quarter of the draws, never by more than 0.3."""
    from find_plugin.core.survey.axial_profile import axial_offset

    rng = np.random.default_rng(int(17 + 10 * x))
    level = 600.0 * np.exp(-0.5 * (np.array([1.0, -1.0]) - x) ** 2)
    found, moves = [], []
    for _ in range(200):
        rounds = []
        while True:
            bright = np.clip(1.0 + 0.1 * rng.standard_normal(2), 0.0, None)
            rounds.append(rng.poisson(level * bright + BACKGROUND))
            offset = axial_offset(np.array(rounds), BACKGROUND)
            if offset.decided:
                break
        found.append(offset.offset)
        moves.append(offset.move)
    moves = np.array(moves)
    assert abs(np.mean(found) - x) < 0.02
    assert np.std(x - moves) < 0.1
    if x == 0.0:
        assert np.mean(moves != 0.0) < 0.25 and np.max(np.abs(moves)) < 0.3


def test_no_signal_at_a_probe_gives_no_offset_and_no_move():
    from find_plugin.core.survey.axial_profile import axial_offset

    dark = axial_offset(np.array([[BACKGROUND, 300.0], [BACKGROUND - 2, 310.0]]), BACKGROUND)
    assert math.isnan(dark.offset) and dark.decided and dark.move == 0.0
    assert axial_offset(np.zeros((0, 2)), BACKGROUND).move == 0.0


def test_centre_depth_moves_the_stage_to_the_peak_along_z():
    """A point 0.5 axial sigmas above the emitter: the probes bracket it, the stage ends
    within 0.15 axial sigmas of its depth; a probe outside the box: no dwell, no move; a
    stop: None."""
    from find_plugin.loops.survey_axial import centre_depth

    cal = Calibration(sigma_um=tuple(SIGMA), peak_rate_cps=100e3, background_cps=1100.0,
                      dwell_s=10e-3)
    emitter = np.array([50.0, 50.0, 50.0])
    start = emitter + [0.0, 0.0, 0.5 * SIGMA[2]]
    stage = _Stage()
    point, offsets, spent = centre_depth(stage, _Counter(stage, emitter), cal, start,
                                         inside=lambda p: True, settle_timeout_s=1.0,
                                         should_stop=lambda: False)
    assert abs(point[2] - emitter[2]) < 0.15 * SIGMA[2] and np.allclose(point[:2], start[:2])
    assert np.allclose(stage.visits[-1], point) and offsets[0].offset < -0.3
    assert spent == 2 * sum(o.rounds for o in offsets)
    boxed = _Stage()
    point, offsets, spent = centre_depth(boxed, _Counter(boxed, emitter), cal, start,
                                         inside=lambda p: p[2] < start[2] + 0.1,
                                         settle_timeout_s=1.0, should_stop=lambda: False)
    assert np.allclose(point, start) and offsets == [] and spent == 0
    stopped = _Stage(stop_after=1)
    assert centre_depth(stopped, _Counter(stopped, emitter), cal, start, inside=lambda p: True,
                        settle_timeout_s=1.0, should_stop=lambda: True) is None


@pytest.mark.parametrize("off", [0.5, -0.5])
def test_centre_depth_finds_an_aberrated_psfs_peak_over_the_real_drivers(monkeypatch, tmp_path,
                                                                         off):
    """Under a strongly aberrated vectorial PSF (air-0.95-cover+40um: asymmetric along z, not
    the Gaussian the offset's formula assumes), through the E-727 and SR400 drivers and their
    emulators: from 0.5 fitted axial sigmas above or below the emitter's peak, centre_depth
    ends within 0.2 of it (needs the ``psf`` extra)."""
    pytest.importorskip("psfmodels")
    from find_plugin.loops.safety import SafeCounter, SafeStage
    from find_plugin.loops.survey_axial import centre_depth
    from find_plugin.sim import vectorial
    from find_plugin.sim.scenarios import with_psf

    monkeypatch.setenv(vectorial.CACHE_ENV, str(tmp_path))
    monkeypatch.setattr(vectorial, "_MEMORY", {})
    scene = with_psf(_scene(120, 0.0), "air-0.95-cover+40um")
    sigma = np.asarray(scene.emitters[0].sigma_um)  # the PSF's fitted sigmas
    cal = Calibration(sigma_um=tuple(sigma * [1.05, 0.95, 1.06]), peak_rate_cps=200e3,
                      background_cps=1100.0, dwell_s=10e-3)
    hw = open_hardware(scenario=scene, seed=120)
    try:
        peak = hw.microscope.true_peak_position_um(0)
        start = peak + [0.0, 0.0, off * sigma[2]]
        stage = SafeStage(hw.stage, max_step_um=10.0)
        stage.travel_to_um(start, lambda: False, 5.0)
        point, offsets, _ = centre_depth(stage, SafeCounter(hw.counter, 5e6), cal, start,
                                         inside=lambda p: True, settle_timeout_s=5.0,
                                         should_stop=lambda: False)
    finally:
        hw.close()
    assert abs(point[2] - peak[2]) < 0.2 * sigma[2], (offsets, point - peak)
    assert np.sign(offsets[0].offset) == -np.sign(off)
