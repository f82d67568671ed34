"""The ring test (core/survey/pair_fit.py): one emitter or two, on counts it did not make itself.

Statistical claims use fixed seeds; tolerances are binomial from the number of fits.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from find_plugin.core.survey.pair_fit import (
    PAIR_THRESHOLD,
    WidthPopulation,
    WidthPrior,
    fit_shape,
    ring_offsets,
)

BACKGROUND = 11.0  # counts per dwell: 1.1 kcps at 10 ms


def ring_counts(rng, amplitude, rounds, *, separation=0.0, ratio=1.0, angle=0.0,
                widths=(1.0, 1.0), centre=(0.0, 0.0), flicker=0.0):
    """Counts of ``rounds`` rings around a single emitter or a pair (normalised units)."""
    off = np.vstack([ring_offsets()] * rounds)
    w = np.asarray(widths)
    d = separation * np.array([math.cos(angle), math.sin(angle)]) * w
    a1 = amplitude * ratio / (1 + ratio) if separation > 0 else amplitude
    a2 = amplitude - a1
    c = np.asarray(centre, dtype=float)
    lam = np.full(len(off), BACKGROUND)
    for a, x0 in ((a1, c + d * a2 / amplitude), (a2, c - d * a1 / amplitude)):
        if a > 0:
            bright = a * np.exp(-0.5 * np.sum(((off - x0) / w) ** 2, axis=1))
            lam += bright * np.maximum(1.0 + flicker * rng.standard_normal(len(off)), 0.0)
    return off, rng.poisson(lam)


TIGHT = WidthPrior(np.zeros(2), np.full(2, 0.03))


def test_the_ring_is_the_centre_then_evenly_spaced_points():
    off = ring_offsets()
    assert off.shape == (9, 2) and np.all(off[0] == 0)
    assert np.allclose(np.hypot(*off[1:].T), 1.25)
    with pytest.raises(ValueError, match="radius"):
        ring_offsets(0.0)


@pytest.mark.parametrize("amplitude", [300, 1500])
def test_single_emitters_are_rarely_called_pairs(amplitude):
    """100 single emitters, a focus error of 0.1 sigma, the widths' prior tight: the false pair
    rate must stay low (expected < 0.5 %; P(>= 4 of 100 | 0.5 %) < 0.002)."""
    rng = np.random.default_rng(amplitude)
    false = sum(fit_shape(*ring_counts(rng, amplitude, 2, centre=rng.normal(0, 0.1, 2)),
                          BACKGROUND, TIGHT).ratio > PAIR_THRESHOLD for _ in range(100))
    assert false <= 3


def test_flicker_is_not_taken_for_a_pair():
    """20 % per-dwell brightness flicker (an SNR-5 emitter) spreads the counts far beyond
    Poisson: the dispersion must see it and keep the false pair rate low (<= 3 of 80)."""
    rng = np.random.default_rng(5)
    fits = [fit_shape(*ring_counts(rng, 1500, 4, flicker=0.2), BACKGROUND, TIGHT)
            for _ in range(80)]
    assert np.median([f.dispersion for f in fits]) > 3
    assert sum(f.ratio > PAIR_THRESHOLD for f in fits) <= 3


def test_a_pair_one_and_a_half_sigma_apart_is_found_and_located():
    """Two equal emitters 1.5 sigma apart, 1500 counts together, 4 rounds: found in >= 90 % of
    40 (expected ~100 %), the separation within 0.4 sigma in most, the members' stated
    covariance covering their true positions (a 3-sigma chi-square test) in >= 85 %."""
    rng = np.random.default_rng(15)
    found = close = covered = 0
    for _ in range(40):
        angle = rng.uniform(0, math.pi)
        f = fit_shape(*ring_counts(rng, 1500, 4, separation=1.5, angle=angle), BACKGROUND,
                      TIGHT)
        found += f.ratio > PAIR_THRESHOLD
        close += abs(f.separation - 1.5) < 0.4
        truth = 0.75 * np.array([[math.cos(angle), math.sin(angle)],
                                 [-math.cos(angle), -math.sin(angle)]])
        ok = True
        for k in range(2):
            err = min((f.pair_centres[k] - truth[j] for j in range(2)),
                      key=lambda e: float(e @ e))
            ok &= float(err @ np.linalg.solve(f.pair_covariance[k][:2, :2], err)) < 11.8  # chi2 2
        covered += ok
    assert found >= 36 and close >= 32 and covered >= 34


def test_the_population_learns_the_widths_so_a_wrong_calibration_is_no_pair():
    """The true widths are 10 % off the calibration in x and -10 % in y (an elongation a pair
    would give). After 8 emitters the population's prior is centred on them, and single
    emitters measured with that prior are not called pairs (<= 2 of 40)."""
    rng = np.random.default_rng(8)
    widths = (1.1, 0.9)
    population = WidthPopulation()
    for _ in range(8):
        f = fit_shape(*ring_counts(rng, 1500, 2, widths=widths), BACKGROUND, population.prior())
        population.add(f.log_width, f.log_width_sd)
    prior = population.prior()
    assert np.allclose(np.exp(prior.log_width), widths, atol=0.04)
    false = sum(fit_shape(*ring_counts(rng, 1500, 2, widths=widths), BACKGROUND, prior).ratio
                > PAIR_THRESHOLD for _ in range(40))
    assert false <= 2


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="counts"):
        fit_shape(ring_offsets(), [1, 2, 3], BACKGROUND)
    with pytest.raises(ValueError, match="background"):
        fit_shape(ring_offsets(), np.ones(9), -1.0)
