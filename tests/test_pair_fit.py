"""The ring test (core/survey/pair_fit.py): one emitter or two, on counts it did not make itself.

Statistical claims use fixed seeds; tolerances are binomial from the number of fits.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from find_plugin.core.survey.pair_fit import (
    PAIR_THRESHOLD,
    RING_RADIUS,
    fit_shape,
    ring_offsets,
)
from find_plugin.core.survey.pair_probes import member_design
from find_plugin.core.survey.triple_fit import third_emitter_evidence
from find_plugin.core.survey.widths import WidthPopulation, WidthPrior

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
    assert np.allclose(np.hypot(*off[1:].T), RING_RADIUS)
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


def counts_at(rng, offsets, members, amplitudes, flicker=0.0):
    """Counts at normalised 3D ``offsets`` (m, 3) of emitters at ``members`` (k, 3)."""
    lam = np.full(len(offsets), BACKGROUND)
    for a, m in zip(amplitudes, np.asarray(members, dtype=float), strict=True):
        bright = a * np.exp(-0.5 * np.sum((offsets - m) ** 2, axis=1))
        lam += bright * np.maximum(1.0 + flicker * rng.standard_normal(len(offsets)), 0.0)
    return rng.poisson(lam)


def _worse_member_trace(fit) -> float:
    return float(max(np.trace(c) for c in fit.pair_covariance))


def test_designed_probes_locate_both_members_better_than_more_rings():
    """An unequal pair 1.2 sigma apart (1200 and 400 counts, 10 % flicker), one depth 0.3 off:
    after 4 ring rounds, 4 more rounds designed on the fit leave the worse-located member's
    variance smaller than 4 more ring rounds in >= 16 of 20 draws (expected ~all)."""
    rng = np.random.default_rng(12)
    members = np.array([[0.3, 0.0, 0.0], [-0.9, 0.0, 0.3]])
    ring = np.column_stack([ring_offsets(), np.zeros(9)])
    grid = np.array([(x, y, z) for x in np.arange(-2, 2.01, 0.25)
                     for y in np.arange(-2, 2.01, 0.25) for z in (-1.0, 0.0, 1.0)])
    better = 0
    for _ in range(20):
        first = np.vstack([ring] * 4)
        n1 = counts_at(rng, first, members, (1200, 400), 0.1)
        fit = fit_shape(first, n1, BACKGROUND, TIGHT)
        designed = np.vstack([member_design(fit, grid, 9) for _ in range(4)])
        traces = []
        for more in (np.vstack([ring] * 4), designed):
            off = np.vstack([first, more])
            counts = np.concatenate([n1, counts_at(rng, more, members, (1200, 400), 0.1)])
            traces.append(_worse_member_trace(fit_shape(off, counts, BACKGROUND, TIGHT)))
        better += traces[1] < traces[0]
    assert better >= 16


def test_off_plane_probes_give_each_member_its_depth():
    """Two members 1.5 sigma apart at depths +0.35 and -0.25 (normalised), probed on a lateral
    grid in the focal plane and one axial sigma above and below: the fitted depths lie within
    3 stated sd of the truth in >= 36 of 40 draws, and within 0.15 in most."""
    rng = np.random.default_rng(21)
    members = np.array([[0.75, 0.0, 0.35], [-0.75, 0.0, -0.25]])
    grid = np.array([(x, y, z) for x in (-1.5, -0.75, 0.0, 0.75, 1.5) for y in (-0.75, 0, 0.75)
                     for z in (-1.0, 0.0, 1.0)])
    covered = close = 0
    for _ in range(40):
        off = np.vstack([grid] * 2)
        f = fit_shape(off, counts_at(rng, off, members, (900, 700)), BACKGROUND, TIGHT)
        order = [0, 1] if f.pair_centres[0, 0] > 0 else [1, 0]
        err = f.pair_depths - members[order, 2]
        sd = np.sqrt(f.pair_covariance[:, 2, 2])
        covered += bool(np.all(np.abs(err) < 3 * sd))
        close += bool(np.all(np.abs(err) < 0.15))
    assert covered >= 36 and close >= 30


def test_a_member_held_at_the_fits_bound_is_not_within_reach():
    """A bright neighbour 3 sigma off the focus (beyond the centres' bound) with a faint
    emitter at the focus: the pair fit reaches for the neighbour's tail and holds a member at
    the bound, which must not count as a located member."""
    rng = np.random.default_rng(30)
    off = np.vstack([ring_offsets(2.0)] * 6)
    off3 = np.column_stack([off, np.zeros(len(off))])
    counts = counts_at(rng, off3, [[0.0, 0.0, 0.0], [3.0, 0.0, 0.0]], (400, 3000))
    f = fit_shape(off, counts, BACKGROUND, TIGHT)
    assert np.max(np.abs(f.pair_centres)) > 1.3
    assert not f.members_within_reach
    single = fit_shape(*ring_counts(rng, 1500, 4, separation=1.5), BACKGROUND, TIGHT)
    assert single.members_within_reach


def _third_evidence(rng, members, amplitudes) -> float:
    """The third-emitter evidence after 4 ring rounds and 4 rounds designed on their fit
    (5 % flicker) of emitters at normalised ``members``."""
    ring = np.column_stack([ring_offsets(), np.zeros(9)])
    grid = np.array([(x, y, z) for x in np.arange(-2, 2.01, 0.25)
                     for y in np.arange(-2, 2.01, 0.25) for z in (-1.0, 0.0, 1.0)])
    first = np.vstack([ring] * 4)
    n1 = counts_at(rng, first, members, amplitudes, 0.05)
    more = np.vstack([member_design(fit_shape(first, n1, BACKGROUND, TIGHT), grid, 9)] * 4)
    offsets = np.vstack([first, more])
    counts = np.concatenate([n1, counts_at(rng, more, members, amplitudes, 0.05)])
    return third_emitter_evidence(fit_shape(offsets, counts, BACKGROUND, TIGHT))


def test_a_third_emitter_under_a_pair_shows_as_evidence_two_do_not():
    """24 pairs 1.2-2 sigma apart (1000 and 600 counts) against 24 triples (an equal pair
    1.2 sigma apart, 700 counts each, and a third of 1000 counts 2 sigma from its middle, 60-120
    degrees off its axis, where the two-emitter fit puts one member at the pair's blend): the
    evidence for a third emitter exceeds the pair's threshold (15, a chi-square of 4 degrees
    of freedom beyond it with P 0.005) for at most 1 pair (measured 0, the largest 8.2) and at
    least 20 triples (measured 24, the least 20.8)."""
    rng = np.random.default_rng(31)
    pairs, triples = [], []
    for _ in range(24):
        a = rng.uniform(0.0, np.pi)
        axis = np.array([np.cos(a), np.sin(a), 0.0])
        s = rng.uniform(1.2, 2.0)
        pairs.append(_third_evidence(rng, [0.4 * s * axis, -0.6 * s * axis + [0, 0, 0.2]],
                                     (1000, 600)))
        phi = a + np.deg2rad(rng.uniform(60.0, 120.0))
        third = 2.0 * np.array([np.cos(phi), np.sin(phi), 0.0])
        triples.append(_third_evidence(rng, [0.6 * axis, -0.6 * axis, third], (700, 700, 1000)))
    assert sum(e > PAIR_THRESHOLD for e in pairs) <= 1, np.round(pairs, 1)
    assert sum(e > PAIR_THRESHOLD for e in triples) >= 20, np.round(triples, 1)


def test_the_depth_bound_widens_only_beyond_a_close_pairs_reach():
    """A member within 1.5 lateral sigmas of the focus is held within 1 axial sigma of the
    plane (a close pair's members lie within half an axial sigma; a non-Gaussian axial profile
    fitted deeper there makes a phantom member); from 2 sigmas on within 2 (a chance
    neighbour's depth is any); a fit's parameters are clipped to it."""
    from find_plugin.core.survey.emitter_model import clip_parameters, depth_bound

    assert depth_bound(0.0) == depth_bound(1.5) == 1.0
    assert depth_bound(2.0) == depth_bound(3.0) == 2.0
    assert 1.0 < depth_bound(1.75) < 2.0
    theta = np.array([0.0, 0.0, 0.3, 0.0, 1.8, 2.2, 0.0, 1.8, 0.0, 0.0, 0.0])
    clipped = clip_parameters(theta, 2)
    assert clipped[4] == 1.0 and clipped[7] == 1.8
