"""Naming a resolved pair's members from the list's measured precision (loops/survey_naming).

The case behind it (bench survey, recovery part, seeds 4417 and 5821): a pair 0.7-0.9 sigma
apart, both members listed, every start 3-5 sigma off. The member nearer the start was the
other emitter, and the row said "focused" under the wrong name.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from find_plugin.loops.survey_naming import (
    MIN_START_ERRORS,
    StartErrors,
    member_named,
    member_place,
    naming_sd_um,
    own_member,
    pair_names_both,
    rival_sd_um,
)
from find_plugin.loops.survey_place import ListedPositions

SIGMA = np.array([0.12, 0.10, 0.37])
E1 = np.array([50.0, 50.0, 50.0])
E2 = E1 + SIGMA * [0.55, -0.7, 0.0]  # 0.89 sigma from E1


def errors(rms_sigmas: float, n: int = 30, seed: int = 0) -> StartErrors:
    out = StartErrors()
    for u in np.random.default_rng(seed).normal(0.0, rms_sigmas, (n, 3)):
        out.record(u)
    return out


def shape(members) -> SimpleNamespace:
    m = np.array(members, dtype=float)
    sep = float(np.linalg.norm((m[0] - m[1]) / SIGMA))
    return SimpleNamespace(members_um=m, fit=SimpleNamespace(separation=sep))


def test_the_lists_precision_is_measured_only_from_enough_rows():
    few = errors(2.0, MIN_START_ERRORS - 1)
    assert few.rms() is None
    draws = np.random.default_rng(3).normal(0.0, 2.0, (400, 3))
    many = StartErrors()
    for u in draws:
        many.record(u)
    many.record([np.nan, 0.0, 0.0])  # skipped
    assert len(many) == 30  # only the latest are kept, and their RMS is the precision, at its
    # one-sigma upper bound for 30 rows (x 1.16)
    rms = np.sqrt(np.mean(draws[-30:] ** 2, axis=0))
    np.testing.assert_allclose(many.rms(), rms * 1.16, rtol=0.01)
    np.testing.assert_allclose(np.sqrt(np.mean(rms**2)), 2.0, rtol=0.25)


def test_a_list_worse_than_stated_widens_the_rivals_reach_never_narrows_it():
    stated = SIGMA * 1.0
    np.testing.assert_allclose(rival_sd_um(stated, SIGMA, StartErrors()), stated)
    np.testing.assert_allclose(rival_sd_um(stated, SIGMA, errors(0.3)), stated)
    assert np.all(rival_sd_um(stated, SIGMA, errors(2.3)) > 1.8 * SIGMA)
    # naming takes the measured precision either way, at least 0.1 sigma
    assert np.all(naming_sd_um(stated, SIGMA, errors(0.3)) < 0.5 * SIGMA)
    np.testing.assert_allclose(naming_sd_um(stated, SIGMA, StartErrors()), stated)
    np.testing.assert_allclose(naming_sd_um(0.0 * SIGMA, SIGMA, StartErrors()), 0.1 * SIGMA)


def test_starts_far_off_do_not_name_a_close_pairs_member():
    """E1's start 3.5 sigma off, nearer E2 than E1 (as on seed 4417): with the list measured
    at ~2.3 sigma, which member is E1 is unknown, and E2 is listed: "ambiguous"."""
    start = E1 + SIGMA * [3.18, -1.24, 0.64]
    listing = ListedPositions([("E1", start), ("E2", E2 + SIGMA * [-2.0, 3.0, 1.5])])
    own = int(np.argmin([np.linalg.norm((m - start) / SIGMA) for m in (E1, E2)]))
    assert own == 1  # the nearer member is the other emitter
    far = errors(2.3)
    place = member_place("E1", start, shape([E1, E2]), own, np.zeros(3), SIGMA, listing,
                         SIGMA, far)
    assert place is not None and place.kind == "ambiguous" and place.neighbour == "E2"
    assert "which of the two is E1 is not known" in place.reason
    # a stated one-sigma list is no better: the margin (chi-square 4.6) is short of 7.8
    assert not member_named([E1, E2], own, start, SIGMA)
    # without another listed name that could be the other member, the row keeps its member
    alone = ListedPositions([("E1", start), ("E9", E1 + SIGMA * [40.0, 0.0, 0.0])])
    assert member_place("E1", start, shape([E1, E2]), own, np.zeros(3), SIGMA, alone, SIGMA,
                        far) is None


@pytest.mark.parametrize("separation", [1.5, 2.0])
def test_precise_candidates_name_both_members_of_a_pair(separation):
    """Candidates 0.2 sigma from each member of a pair 1.5-2 sigma apart, the list measured at
    0.3 sigma: each row names its own member, and the pair explains both listed names (at 1
    sigma the margin is chi-square 6.7 < 7.8: P(own) 0.97, not named)."""
    e2 = E1 + SIGMA * [separation, 0.0, 0.0]
    s1, s2 = E1 + SIGMA * [0.2, -0.1, 0.1], e2 + SIGMA * [-0.1, 0.2, -0.1]
    listing = ListedPositions([("C1", s1), ("C2", s2)])
    precise = errors(0.3)
    for start, own in ((s1, 0), (s2, 1)):
        assert member_place("C", start, shape([E1, e2]), own, np.zeros(3), SIGMA, listing,
                            SIGMA, precise) is None
    assert pair_names_both(s1, shape([E1, e2]), 0, "C2", np.zeros(3), SIGMA, listing, SIGMA,
                           precise)
    # the swapped assignment is never explained
    assert not pair_names_both(s1, shape([E1, e2]), 1, "C2", np.zeros(3), SIGMA, listing,
                               SIGMA, precise)
    # nor, at 1 sigma, from starts 4 sigma off on the far side of each other's member
    w1, w2 = E1 + SIGMA * [3.0, 2.5, 0.0], e2 + SIGMA * [-3.0, -2.5, 0.0]
    far = ListedPositions([("C1", w1), ("C2", w2)])
    assert not pair_names_both(w1, shape([E1, e2]), 0, "C2", np.zeros(3), SIGMA, far, SIGMA,
                               errors(2.5))


def test_a_pair_met_among_the_first_rows_of_a_far_off_list_is_not_named():
    """Seed 7788's 8th row: a pair 1.9 sigma apart, each start 3.4 sigma off and nearer the
    other member. From the stated one-sigma error the margin (chi-square 8.7) named the wrong
    member; four rows 3-5 sigma off already tell the list is worse."""
    e2 = E1 + SIGMA * [-1.94, 0.44, 0.51]
    start = E1 + SIGMA * [-3.2, 1.14, -0.46]
    listing = ListedPositions([("E60", start), ("E70", e2 + SIGMA * [2.0, -2.5, 1.0])])
    assert member_named([E1, e2], 1, start, SIGMA)  # the stated error alone names it
    four = StartErrors()
    for u in ([3.1, -1.2, 2.0], [-2.5, 2.9, 0.4], [1.0, 3.3, -2.6], [-3.6, -0.8, 1.9]):
        four.record(np.array(u) / np.sqrt(1.5))  # |u| 3-5 sigma: ~2.3 sigma per axis
    place = member_place("E60", start, shape([E1, e2]), 1, np.zeros(3), SIGMA, listing, SIGMA,
                         four)
    assert place is not None and place.neighbour == "E70"


def test_a_start_nearer_a_listed_neighbours_member_is_the_other_members():
    """The drift part's E190 (seed 7788): its start 1.3 sigma from the bright member of a
    resolved pair 2.1 sigma apart (laterally), which is a listed neighbour's emitter (listed
    0.3 sigma off it); the dim member, 2 sigma from the start, is E190's. Nearest the start
    alone picks the neighbour's emitter; matched to the listing, the dim member."""
    bright, dim = E1, E1 + SIGMA * [-1.2, -1.7, 0.6]
    start = E1 + SIGMA * [-0.6, 0.1, 1.2]
    listed_bright = (bright + SIGMA * [0.2, 0.2, 0.0])[None]
    assert own_member([bright, dim], start, None, SIGMA) == 0
    assert own_member([bright, dim], start, listed_bright, SIGMA) == 1
    # a listing beyond two sigmas of either member is no member's: the nearer the start
    assert own_member([bright, dim], start, (bright + SIGMA * [3.0, 0.0, 0.0])[None],
                      SIGMA) == 0
    # a pair listed as two candidates: each row takes the member of its own candidate
    s1, s2 = bright + SIGMA * [0.2, -0.1, 0.0], dim + SIGMA * [-0.1, 0.2, 0.0]
    assert own_member([bright, dim], s1, s2[None], SIGMA) == 0
    assert own_member([bright, dim], s2, s1[None], SIGMA) == 1
