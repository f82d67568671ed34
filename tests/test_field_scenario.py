"""The realistic 'field' scenario: density and region, z spread, close pairs, drift
over hours (constant velocity + random walk), reproducibility, and the cost of querying it."""

from __future__ import annotations

import csv
import io
import math
import time
import tracemalloc

import numpy as np
import pytest

from find_plugin.sim.field import random_field
from find_plugin.sim.sample import PAPER_SIGMA_UM, Drift, Sample
from find_plugin.sim.scenarios import field_scenario, make_scenario

SIGMA = np.array(PAPER_SIGMA_UM)
TWO_HOURS_S = 7200.0


def positions(sc) -> np.ndarray:
    return np.array([e.position_um for e in sc.emitters])


def lateral_nn_sigmas(pos: np.ndarray) -> np.ndarray:
    """Each emitter's nearest lateral neighbour, in units of the lateral PSF sigmas."""
    d = (pos[:, None, :2] - pos[None, :, :2]) / SIGMA[:2]
    r = np.sqrt((d * d).sum(axis=-1))
    r[np.diag_indices(len(pos))] = np.inf
    return r.min(axis=1)


def test_field_density_region_and_z_spread():
    sc = make_scenario("field", 0)
    pos = positions(sc)
    assert len(sc.emitters) == 150 == len(sc.coarse_positions_um)
    assert np.allclose(sc.region_um, [[30, 70], [30, 70], [49.5, 50.5]])
    assert np.all(pos[:, :2] >= 30) and np.all(pos[:, :2] <= 70)
    assert np.all(np.abs(pos[:, 2] - 50.0) <= 0.5)
    assert pos[:, 2].min() < 49.6 and pos[:, 2].max() > 50.4  # the whole +-0.5 µm is used
    density = 150 / 40**2
    assert density == pytest.approx(0.094, abs=1e-3)
    # a Poisson field: mean nearest-neighbour distance 1 / (2 sqrt(density)) = 1.63 µm (edges
    # add a little); a 4 µm minimum spacing as in the old field would give > 4 µm
    d = np.linalg.norm(pos[:, None, :2] - pos[None, :, :2], axis=-1)
    d[np.diag_indices(150)] = np.inf
    assert 1.3 < d.min(axis=1).mean() < 2.1
    peaks = np.array([e.peak_rate_cps for e in sc.emitters])
    assert peaks.min() >= 25e3 and peaks.max() <= 250e3
    snr = [sc.sample.in_focus_snr(sc.dwell_s, i) for i in range(150)]
    assert 4.9 <= min(snr) < 10 and 30 < max(snr) <= 50.1
    assert np.allclose([e.sigma_um for e in sc.emitters], SIGMA)


def test_close_pairs_are_closer_than_one_psf_sigma():
    sc = make_scenario("field", 0)
    pos = positions(sc)
    assert len(sc.close_pairs) == 4  # 5 % of 150 emitters, in whole pairs
    for i, j in sc.close_pairs:
        assert i < j
        lateral = np.linalg.norm((pos[i, :2] - pos[j, :2]) / SIGMA[:2])
        assert 0.3 - 1e-9 <= lateral <= 1.0 + 1e-9
        assert abs(pos[i, 2] - pos[j, 2]) <= 0.5 * SIGMA[2] + 1e-9
    members = {k for pair in sc.close_pairs for k in pair}
    assert len(members) == 8
    nn = lateral_nn_sigmas(pos)
    assert (nn <= 1.0).sum() >= 8  # the pairs, plus any chance neighbours
    assert (nn <= 1.0).mean() < 0.15
    # the fraction is a parameter: none, or many
    assert field_scenario(0, close_pair_fraction=0.0).close_pairs == []
    many = field_scenario(1, n_emitters=100, close_pair_fraction=0.2)
    assert len(many.close_pairs) == 10 and len(many.emitters) == 100


def test_drift_after_two_hours_is_velocity_plus_a_bounded_random_walk():
    sc = make_scenario("field", 0)
    drift = sc.sample.drift
    v = drift.velocity_um_per_s
    assert np.linalg.norm(v) * 1e3 == pytest.approx(5.0)  # 5 nm/s
    d = drift.diffusion_um_per_sqrt_s
    assert np.allclose(d, 1e-3)  # 1 nm/sqrt(s) per axis
    offset = drift.offset_um(TWO_HOURS_S)
    walk_sd = d * math.sqrt(TWO_HOURS_S)  # 85 nm per axis
    assert np.all(np.abs(offset - v * TWO_HOURS_S) < 5 * walk_sd)
    assert np.linalg.norm(offset) == pytest.approx(36.0, abs=5 * np.linalg.norm(walk_sd))
    # the sample stays inside the 0-100 µm travel over the 2 h
    moved = positions(sc) + offset
    assert np.all(moved > 0) and np.all(moved < 100)
    # ensemble: the walk's variance after 2 h is D^2 t per axis
    m = 40
    walks = np.array([field_scenario(s, n_emitters=1).sample.drift.walk_um(TWO_HOURS_S)
                      for s in range(m)])
    ratio = walks.var(axis=0, ddof=0).mean() / (1e-3**2 * TWO_HOURS_S)
    assert abs(ratio - 1) < 4 * math.sqrt(2 / (3 * m))


def test_drift_moves_what_the_detector_sees():
    sc = make_scenario("field", 2)
    s = sc.sample
    k = int(np.argmax(lateral_nn_sigmas(positions(sc))))  # the most isolated emitter
    t = 3600.0
    here = s.emitter_position_um(k, t)
    assert np.linalg.norm(here - sc.emitters[k].position_um) > 15.0  # 18 µm in 1 h
    dwell = sc.dwell_s
    counts = np.array([s.detect(s.emitter_position_um(k, t + j * dwell), t + j * dwell, dwell)
                       for j in range(400)])
    expected = s.detector.saturate(sc.emitters[k].peak_rate_cps + s.background_cps
                                   + s.detector.dark_cps) * dwell
    assert counts.mean() == pytest.approx(expected, rel=0.1)
    assert s.expected_rate_cps(here, t) == pytest.approx(expected / dwell, rel=1e-3)


def test_field_is_reproducible_per_seed():
    a, b, c = (make_scenario("field", 5), make_scenario("field", 5), make_scenario("field", 6))
    assert np.array_equal(positions(a), positions(b))
    assert np.array_equal(a.coarse_positions_um, b.coarse_positions_um)
    assert a.close_pairs == b.close_pairs and a.emitter_list_csv() == b.emitter_list_csv()
    assert not np.allclose(positions(a), positions(c))
    times = [10.0, 1800.0, TWO_HOURS_S]
    assert np.array_equal([a.sample.drift.offset_um(t) for t in times],
                          [b.sample.drift.offset_um(t) for t in times])
    f = a.coarse_positions_um[0]
    assert ([a.sample.detect(f, 0.01 * j, 0.01) for j in range(50)]
            == [b.sample.detect(f, 0.01 * j, 0.01) for j in range(50)])


def test_coarse_list_is_half_to_two_sigmas_off():
    sc = make_scenario("field", 0)
    rows = list(csv.DictReader(io.StringIO(sc.emitter_list_csv())))
    assert sc.emitter_list_csv().splitlines()[0] == "name,x_um,y_um,z_um"
    assert len(rows) == 150 and len({r["name"] for r in rows}) == 150
    listed = np.array([[float(r[k]) for k in ("x_um", "y_um", "z_um")] for r in rows])
    r = np.linalg.norm((listed - positions(sc)) / SIGMA, axis=1)
    assert r.min() >= 0.5 - 1e-3 and r.max() <= 2.0 + 1e-3
    assert np.allclose(sc.start_um, sc.coarse_positions_um[0])


def test_paper_field_is_the_old_field():
    sc = make_scenario("paper-field", 3)
    old = random_field(100, ((10.0, 90.0), (10.0, 90.0), (49.5, 50.5)),
                       np.random.default_rng(3), reference_dwell_s=10e-3, background_cps=1000.0,
                       dark_cps=100.0, min_spacing_um=4.0)
    assert np.array_equal(positions(sc), [e.position_um for e in old])
    assert sc.sample.drift.is_static and sc.close_pairs == []


def test_field_builder_refuses_bad_input():
    with pytest.raises(ValueError, match="travel"):
        field_scenario(0, region_um=((80.0, 120.0), (30.0, 70.0)))
    with pytest.raises(ValueError, match="close_pair_fraction"):
        field_scenario(0, close_pair_fraction=1.5)
    with pytest.raises(ValueError, match="minimum spacing"):
        field_scenario(0, min_spacing_um=4.0)
    with pytest.raises(ValueError, match="unknown field_scenario option"):
        field_scenario(0, brightness=2.0)
    with pytest.raises(ValueError, match="drift_direction"):
        field_scenario(0, drift_direction=(0.0, 0.0, 0.0))


# -- the drift's random walk over hours ---------------------------------------------------------
def test_random_walk_forward_trajectory_is_the_plain_cumulative_sum():
    """The checkpointed generator gives the same walk as summing the per-step Gaussians of the
    seeded stream (so the 'drift' scenario's trajectory is unchanged), in any query pattern."""
    d, step = 0.002, 1e-3
    ref = np.cumsum(np.random.default_rng(4).standard_normal((200_000, 3)) * d * math.sqrt(step),
                    axis=0)
    walk = Drift(diffusion_um_per_sqrt_s=(d, d, d), seed=4, step_s=step)
    for k in (1, 7, 999, 60_000, 60_001, 123_456, 200_000):
        assert np.allclose(walk.walk_um(k * step), ref[k - 1], atol=1e-12)


def test_past_queries_return_the_same_trajectory():
    d = (0.001, 0.001, 0.001)
    probe = np.random.default_rng(0).uniform(0, TWO_HOURS_S, 30)
    forward = [Drift(diffusion_um_per_sqrt_s=d, seed=9, step_s=0.05).offset_um(t) for t in probe]
    late = Drift(diffusion_um_per_sqrt_s=d, seed=9, step_s=0.05)
    late.offset_um(TWO_HOURS_S)
    assert np.allclose([late.offset_um(t) for t in probe], forward, atol=1e-12)
    assert 110 <= late.checkpoints <= 132  # about one per simulated minute


def test_random_walk_memory_is_bounded_over_hours():
    walk = Drift(diffusion_um_per_sqrt_s=(0.001,) * 3, seed=1, step_s=1e-3)  # 7.2 M steps
    tracemalloc.start()
    try:
        walk.offset_um(TWO_HOURS_S)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 3e6  # one block of steps at a time, not 7.2 M x 3 floats (173 MB)
    assert 110 <= walk.checkpoints <= 132  # about one per simulated minute


def test_query_speed_over_two_simulated_hours():
    """100k queries (half detect, half expected_rate_cps) following the emitters over 2 h of
    simulated time: measured 1.5-2 s of CPU on the development machine (CPU time, not wall
    time, so that a busy machine does not fail the test)."""
    sc = make_scenario("field", 0)
    s = sc.sample
    n = 100_000
    times = np.linspace(0.0, TWO_HOURS_S, n // 2).tolist()
    velocity = s.drift.velocity_um_per_s
    targets = positions(sc)
    start = time.process_time()
    total = 0
    for j, t in enumerate(times):  # 100 queries per emitter, then on to the next one
        f = targets[(j // 100) % len(targets)] + velocity * t
        total += s.detect(f, t, 0.01)
        total += int(s.expected_rate_cps(f, t + 0.01) > 0)
    elapsed = time.process_time() - start
    assert total > 0
    assert elapsed < 8.0, f"100k queries took {elapsed:.2f} s"


def test_grid_index_gives_the_same_rates_as_the_full_sum():
    sc = make_scenario("field", 1)

    class Unindexed(Sample):
        INDEX_MIN_EMITTERS = 10**9

    full = Unindexed(sc.emitters, sc.sample.background_cps, sc.sample.detector,
                     field_scenario(1).sample.drift, seed=1)
    rng = np.random.default_rng(2)
    for k in range(300):
        t = float(rng.uniform(0, TWO_HOURS_S))
        i = int(rng.integers(len(sc.emitters)))
        f = sc.sample.emitter_position_um(i, t) + rng.normal(0, 0.3, 3)
        a, b = sc.sample.expected_rate_cps(f, t), full.expected_rate_cps(f, t)
        assert a == pytest.approx(b, rel=1e-9, abs=1e-6), (k, a, b)
