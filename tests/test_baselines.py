"""Baselines and the compare benchmark's metrics (fast, seeded)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from find_plugin.bench import baselines, compare
from find_plugin.bench.baselines import MethodTrace, measure
from find_plugin.bench.montecarlo import random_starts
from find_plugin.bench.noise import GaussianNoise, PoissonNoise
from find_plugin.core import TargetZone

ZONE = TargetZone()
NOISELESS = GaussianNoise(np.inf)


def test_raster_fit_is_exact_without_noise_and_counts_measurements():
    starts = random_starts(20, 1.01, np.random.default_rng(0))
    tr = baselines.raster_fit(starts, NOISELESS, np.random.default_rng(1), n_xy=7, n_z=9,
                              repeats=2)
    assert tr.offsets.shape == (3, 20, 3)
    np.testing.assert_array_equal(tr.measurements, [0, 7 * 7 * 2, 7 * 7 * 2 + 9 * 2])
    np.testing.assert_allclose(tr.offsets[-1], 0.0, atol=1e-4)


def test_raster_argmax_lands_on_the_nearest_grid_point():
    starts = np.array([[0.3, -0.2, 0.45]])
    tr = baselines.raster_argmax(starts, NOISELESS, np.random.default_rng(1), n_xy=9, n_z=9)
    grid = np.linspace(-2, 2, 9)
    expected = starts[0] + grid[np.argmin(np.abs(grid[:, None] + starts[0]), axis=0)]
    np.testing.assert_allclose(tr.offsets[-1, 0], expected, atol=1e-12)


@pytest.mark.parametrize("fn, kw", [
    (baselines.spsa, dict(a=1.5, c=1.0)),
    (baselines.nes, dict(population=6, learning_rate=1.5, sigma=0.7)),
    (baselines.pso, dict(particles=8)),
])
def test_optimisers_focus_a_noiseless_emitter(fn, kw):
    starts = random_starts(200, 1.01, np.random.default_rng(2))
    tr = fn(starts, NOISELESS, np.random.default_rng(3), budget=120, **kw)
    assert tr.offsets.shape[0] == tr.measurements.size
    assert tr.measurements[-1] <= 120
    assert ZONE.contains(tr.offsets[-1]).mean() >= 0.9


def test_measure_with_repeats_averages_dwells():
    g = np.full((20000, 2), 0.5)
    rng = np.random.default_rng(4)
    one = measure(GaussianNoise(2.0), g, rng)
    four = measure(GaussianNoise(2.0), g, rng, repeats=4)
    ratio = four.var() / one.var()
    assert ratio == pytest.approx(0.25, rel=4 * math.sqrt(2 / 20000) * 2)
    pois = measure(PoissonNoise(10.0), g, rng, repeats=3)
    assert pois.mean() == pytest.approx(0.5, abs=4 * math.sqrt(0.5 / 10 / 3 / 40000))


def test_fix95_entry_and_seconds_on_a_hand_made_trace():
    n = 100
    r_in, r_out = 0.1, 1.0
    offsets = np.full((5, n, 3), 0.0)
    offsets[..., 0] = r_out
    offsets[2:, :, 0] = r_in  # every run enters at checkpoint 2 ...
    offsets[3, :10, 0] = r_out  # ... 10 runs leave again at checkpoint 3
    m = np.array([0, 4, 8, 12, 16])
    tr = MethodTrace("hand", offsets, m, m + 1)
    row = compare.metrics(tr, dwell_s=0.01, settle_s=0.005)
    assert row["entry_med"] == 8 and row["entry_p95"] == 8
    assert row["fix95"] == 16  # 90 % stay from 8, 100 % from 16
    assert row["seconds"] == pytest.approx(16 * 0.01 + 17 * 0.005)
    assert row["success"] == pytest.approx(0.9)  # the 10 leavers fall below 0.9 on average
    offsets[3, :10, 0] = r_in
    row = compare.metrics(MethodTrace("hand", offsets, m, m), dwell_s=0.01)
    assert row["fix95"] == 8


def test_conditions_carry_the_bound_and_a_budget():
    """Each condition's budget is clip(2.5 K_CR, 60, 800) rounded up to whole 12-measurement
    blocks, K_CR being the condition's own bound; the Poisson SNR is N / sqrt(N + B)."""
    from find_plugin.core.cramer_rao import crb_measurements

    conds = compare.conditions()
    assert {c["label"] for c in conds} >= {"SNR 1", "SNR 5", "SNR 20", "N 10", "N 100, B 10"}
    for c in conds:
        bound = (crb_measurements(snr=c["snr"]) if c["kind"] == "gauss" else
                 crb_measurements(photons=c["photons"], background=c["background"]))
        assert c["k_cr"] == pytest.approx(bound)
        want = min(800.0, max(60.0, 2.5 * bound))
        assert c["budget"] % 12 == 0 and want <= c["budget"] < want + 12
        if c["kind"] == "poisson":
            assert c["snr"] == pytest.approx(c["photons"] / math.sqrt(c["photons"]
                                                                      + c["background"]))


def test_tuned_raster_needs_several_times_the_default_at_snr_5():
    """At SNR 5 the cheapest raster + fit that ends in the zone 95 % of the time costs at
    least 3x the measurements after which 95 % of the default method's runs stay there (full
    benchmark: ~90 vs ~16-20)."""
    from find_plugin.core.methods import DEFAULT_METHOD, Knowledge, make_method

    c = next(c for c in compare.conditions() if c["label"] == "SNR 5")
    cfg = compare.tune_raster(baselines.raster_fit, c, 200, seed=5)
    assert cfg["cost"] is not None
    starts = random_starts(600, 1.01, np.random.default_rng(6))
    default = compare.find_trace(make_method(DEFAULT_METHOD, Knowledge(snr=5.0)), starts,
                                 GaussianNoise(5.0), 60, np.random.default_rng(7))
    fix = compare.metrics(default, 0.01)["fix95"]
    assert fix is not None and cfg["cost"] >= 3 * fix
