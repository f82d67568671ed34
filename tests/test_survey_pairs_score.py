"""bench survey's close-pair scoring: each rate with its Wilson 95 % interval."""

from __future__ import annotations

from find_plugin.bench.survey_pairs import FULL_FIELD, QUICK_FIELD, rate


def test_a_rate_carries_its_wilson_interval_in_percent():
    assert rate(9, 10) == "9/10 (60-98 %)"
    assert rate(0, 8) == "0/8 (0-32 %)"
    assert rate(0, 0) == "0/0"


def test_the_full_field_holds_enough_pairs_and_the_quick_one_stays_small():
    """40 % of the emitters in pairs, 0.3-2 sigma uniform: ~59 % of them >= 1 sigma; the full
    field must expect >= 45 of those (so a seed rarely falls below 40), the quick one stays
    at most its 30 emitters."""
    n_full, _ = FULL_FIELD
    assert 0.4 * n_full / 2 * (2.0 - 1.0) / (2.0 - 0.3) >= 45
    assert QUICK_FIELD[0] <= 30
