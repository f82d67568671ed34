"""Whose light a lost-start search found (core/survey/identity.py): the list's density, the
chance of meeting another emitter, and P(own) from the survey's own search outcomes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from find_plugin.core.survey.identity import (
    MIN_LISTED_FOR_DENSITY,
    WINDOW,
    SearchLedger,
    lateral_density,
    p_other,
)

RADIUS = 6.0  # the survey's default search radius (normalised)


def poisson_field(rng, density: float, side: float) -> np.ndarray:
    """(n, 3) normalised positions of a Poisson field of ``density`` on a side x side square
    (z: a thin layer)."""
    n = rng.poisson(density * side * side)
    return np.column_stack([rng.uniform(0, side, n), rng.uniform(0, side, n),
                            rng.normal(0.0, 1.0, n)])


def test_the_lists_density_is_estimated_within_its_poisson_error():
    rng = np.random.default_rng(11)
    density, side = 0.0012, 1200.0  # the survey field's: ~1700 emitters
    for _ in range(5):
        field = poisson_field(rng, density, side)
        tolerance = 4.0 / math.sqrt(len(field))  # four relative standard errors
        assert lateral_density(field) == pytest.approx(density, rel=tolerance)
    assert lateral_density(iter(field)) == lateral_density(field)  # a stream, read once


def test_a_short_or_flat_list_has_no_density():
    line = np.column_stack([np.arange(30.0), np.zeros(30), np.zeros(30)])
    assert lateral_density(line) == 0.0
    few = np.random.default_rng(2).uniform(0, 10, (MIN_LISTED_FOR_DENSITY - 1, 3))
    assert lateral_density(few) == 0.0
    assert lateral_density(np.full((20, 3), np.nan)) == 0.0


def test_the_chance_of_another_emitter_within_a_radius():
    assert p_other(0.0, 0.01) == 0.0
    assert p_other(5.0, 0.0) == 0.0
    assert p_other(5.0, 0.01) == pytest.approx(1.0 - math.exp(-0.01 * math.pi * 25.0))
    rng = np.random.default_rng(5)
    seen = np.mean([np.any(np.hypot(*rng.uniform(-15.0, 15.0, (rng.poisson(0.01 * 900), 2)).T)
                           <= 5.0) for _ in range(400)])  # 400 independent 30 x 30 fields
    expected = p_other(5.0, 0.01)
    assert abs(seen - expected) <= 4.0 * math.sqrt(expected * (1 - expected) / 400)


def test_without_a_density_every_hit_is_the_own_emitter():
    ledger = SearchLedger(0.0)
    for _ in range(50):
        ledger.record(False, RADIUS)
    assert ledger.p_own(3.0) == 1.0


def test_searches_that_mostly_find_light_make_a_hit_the_own_emitter():
    ledger = SearchLedger(0.0012)
    for k in range(100):
        ledger.record(k % 20 != 0, 3.0 + (k % 5) * 0.4 if k % 20 else RADIUS)
    assert ledger.hits == 95 and ledger.searches == 100
    assert ledger.p_own(4.0) > 0.85
    assert "10 of the latest 10 searches found light" in ledger.describe()


def test_only_the_latest_searches_count():
    """A survey whose first 40 searches found light and whose latest ten found nothing (its
    emitters drifted out of reach): a hit now is another emitter's."""
    ledger = SearchLedger(0.0012)
    for _ in range(40):
        ledger.record(True, 3.0)
    assert ledger.p_own(4.0) > 0.85
    for _ in range(WINDOW):
        ledger.record(False, RADIUS)
    assert ledger.p_own(4.0) == 0.0
    assert ledger.hits == 40 and ledger.recent_hits == 0
    assert "0 of the latest 10" in ledger.describe()


def test_searches_that_mostly_find_nothing_make_a_hit_another_emitter():
    ledger = SearchLedger(0.0012)
    for k in range(300):
        ledger.record(k % 20 == 0, 4.0 if k % 20 == 0 else RADIUS)
    assert ledger.p_own(4.0) < 0.2
    assert ledger.p_own(1.5) < 0.8  # however near the start
    assert ledger.p_own(math.nan) == 0.0


def test_a_bad_reach_is_refused():
    with pytest.raises(ValueError, match="reach"):
        SearchLedger(0.001).record(True, math.nan)
    with pytest.raises(ValueError, match="reach"):
        SearchLedger(0.001).record(False, -1.0)


def simulated_searches(rng, field: np.ndarray, own_offset_sd: float | None, n: int
                       ) -> list[tuple[bool, float, bool]]:
    """n searches in ``field`` (normalised lateral positions): the own emitter at a Gaussian
    offset of ``own_offset_sd`` per axis from the start (None: out of reach); the first emitter
    within RADIUS is the hit. Returns (found, distance, own) per search."""
    out = []
    for _ in range(n):
        start = rng.uniform(100.0, 1100.0, 2)
        d = np.hypot(*(field[:, :2] - start).T)
        others = d[d <= RADIUS]
        own = (np.inf if own_offset_sd is None
               else float(np.hypot(*rng.normal(0.0, own_offset_sd, 2))))
        nearest = min(float(others.min()) if others.size else np.inf, own)
        if nearest > RADIUS:
            out.append((False, RADIUS, False))
        else:
            out.append((True, nearest, nearest == own))
    return out


@pytest.mark.parametrize(("own_sd", "expect_own"), [(2.0, True), (None, False)])
def test_on_a_simulated_field_the_ledger_tells_the_two_surveys_apart(own_sd, expect_own):
    """A survey whose starts are 2 sigma off (its searches find the own emitter) against one
    whose emitters are out of reach (its searches find other emitters by chance), both in a
    Poisson field of the survey's density: after the first 20 searches, the own hits of the
    first pass the P(own) >= 0.8 test and the chance hits of the second fail it, each at least
    19 times in 20 (seed 7)."""
    rng = np.random.default_rng(7)
    density = 0.0012
    field = poisson_field(rng, density, 1200.0)
    ledger = SearchLedger(lateral_density(field))
    verdicts = []
    for k, (found, distance, own) in enumerate(simulated_searches(rng, field, own_sd, 600)):
        if found and k >= 20:
            verdicts.append((ledger.p_own(distance) >= 0.8, own))
        ledger.record(found, distance)
    passed = [v for v, own in verdicts if own == expect_own]
    assert len(passed) >= 20
    share = np.mean(passed) if expect_own else 1.0 - np.mean(passed)
    assert share >= 0.95, (share, len(passed))
