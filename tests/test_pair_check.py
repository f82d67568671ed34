"""The members' check of a resolved pair (core/survey/pair_fit.py ``members_check``): before a
survey writes two focused rows, the pair's model must predict counts it was not fitted to, at
each member and 1 sigma beyond and beside it. A true pair passes; a third emitter beyond a
member (a single emitter's neighbour that the two-emitter fit took for a partner) fails.

Fixed seeds; the tolerances are binomial over the 40 fits of each case.
"""

from __future__ import annotations

import numpy as np
import pytest

from find_plugin.core.survey.pair_fit import (
    PAIR_THRESHOLD,
    fit_shape,
    ring_offsets,
)
from find_plugin.core.survey.pair_probes import check_points, clear_of_third, members_check
from find_plugin.core.survey.widths import WidthPrior

BACKGROUND = 11.0  # counts per dwell: 1.1 kcps at 10 ms
TIGHT = WidthPrior(np.zeros(2), np.full(2, 0.03))
SEPARATION, RATIO = 1.5, 1.5  # sigmas apart, the brighter over the dimmer


def counts_at(rng, offsets, amplitude: float, third: float = 0.0, flicker: float = 0.05):
    """Poisson counts at normalised ``offsets`` (m, 2 or 3) of a pair SEPARATION apart on x
    (total amplitude ``amplitude`` counts per dwell) and, with ``third`` > 0, a third emitter of
    ``third`` x ``amplitude`` 2 sigma beyond the dimmer member."""
    off = np.asarray(offsets, dtype=float)
    off = np.column_stack([off, np.zeros(len(off))]) if off.shape[1] == 2 else off
    a1 = amplitude * RATIO / (1 + RATIO)
    a2 = amplitude - a1
    x1, x2 = SEPARATION * a2 / amplitude, -SEPARATION * a1 / amplitude
    emitters = [(a1, (x1, 0.0)), (a2, (x2, 0.0))] + ([(third * amplitude, (x2 - 2.0, 0.0))]
                                                      if third else [])
    lam = np.full(len(off), BACKGROUND)
    for a, (x0, y0) in emitters:
        bright = a * np.exp(-0.5 * ((off[:, 0] - x0) ** 2 + (off[:, 1] - y0) ** 2
                                    + off[:, 2] ** 2))
        lam += bright * np.maximum(1.0 + flicker * rng.standard_normal(len(off)), 0.0)
    return off, rng.poisson(lam)


def _checks(third: float, seeds=range(40)) -> list[bool]:
    """Whether the check passed, for each seed's ring fit that found the pair."""
    passed = []
    for seed in seeds:
        rng = np.random.default_rng(seed)
        off, counts = counts_at(rng, np.vstack([ring_offsets()] * 8), 1500.0)
        fit = fit_shape(off, counts, BACKGROUND, TIGHT)
        assert fit.ratio > PAIR_THRESHOLD and fit.pair_parameters is not None
        points, fresh = counts_at(rng, np.vstack([check_points(fit)] * 2), 1500.0, third)
        chi2, limit = members_check(fit, points, fresh)
        passed.append(chi2 <= limit)
    return passed


def test_a_true_pair_passes_the_members_check():
    passed = _checks(third=0.0)
    assert sum(passed) >= 38  # false alarm 1e-3 by construction: P(more than 2 of 40) ~ 1e-5


def test_a_third_emitter_beyond_a_member_fails_it():
    passed = _checks(third=0.5)
    assert sum(passed) <= 6  # measured: 2 of these 40 pass


def test_the_check_points_are_each_member_beyond_and_beside_it():
    rng = np.random.default_rng(0)
    off, counts = counts_at(rng, np.vstack([ring_offsets()] * 8), 1500.0)
    fit = fit_shape(off, counts, BACKGROUND, TIGHT)
    points = check_points(fit)
    members = np.column_stack([fit.pair_centres, fit.pair_depths])
    assert points.shape == (8, 3)
    np.testing.assert_allclose(points[[0, 4]], members)
    for k, sign in ((0, -1), (1, 1)):  # beyond: away from the other member, 1 sigma
        step = points[4 * k + 1] - members[k]
        axis = (members[1] - members[0]) / np.linalg.norm(members[1, :2] - members[0, :2])
        assert np.linalg.norm(step) == pytest.approx(1.0)
        assert sign * step[:2] @ axis[:2] == pytest.approx(1.0)


def test_bad_input_is_refused():
    rng = np.random.default_rng(1)
    off, counts = counts_at(rng, np.vstack([ring_offsets()] * 8), 1500.0)
    fit = fit_shape(off, counts, BACKGROUND, TIGHT)
    with pytest.raises(ValueError, match="3 offsets but 2 counts"):
        members_check(fit, np.zeros((3, 3)), np.zeros(2))


def test_probes_are_kept_clear_of_a_listed_third_emitter_only():
    """Probes every 0.25 sigma on a line from the focus through a member at (1, 0) toward a
    listing at (4.5, 0): the listing is a third emitter (beyond the members' reach, no member),
    so the probes beyond x = 0.98 are left out (there it lies less than 12.4 squared sigmas
    farther than the member: 19.25 - 7 x < 12.4). A listed partner within reach, or a listing
    at a member, cuts nothing; nor does an empty listing."""
    probes = np.column_stack([np.linspace(-2.0, 2.25, 18), np.zeros(18), np.zeros(18)])
    members = np.array([[1.0, 0.0], [-0.2, 0.0]])
    kept = clear_of_third(probes, members, [[4.5, 0.0]])
    assert np.allclose(kept[:, 0], np.arange(-2.0, 0.76, 0.25))
    assert np.all(kept[:, 1:] == 0.0)
    for listed in ([[2.0, 0.3]], [[1.1, 0.0], [-0.2, 0.1]], np.zeros((0, 2))):
        assert len(clear_of_third(probes, members, listed)) == len(probes)
