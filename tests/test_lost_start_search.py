"""Shell search for lost starts: coverage, budget, detection probability, false alarms."""

import math

import numpy as np
import pytest
from scipy import stats
from scipy.spatial import cKDTree

from find_plugin.core.survey.lost_start import (
    DEFAULT_SPACING,
    ShellSearch,
    count_threshold,
    covering_radius,
    shell_offsets,
)

B, T = 1100.0, 10e-3  # background (counts/s) and dwell (s)


def random_ball(rng, n, radius):
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1)[:, None]
    return d * radius * rng.random(n)[:, None] ** (1 / 3)


def random_shell(rng, n, r0, r1):
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1)[:, None]
    return d * rng.uniform(r0, r1, n)[:, None]


@pytest.mark.parametrize("radius,spacing", [(6.0, DEFAULT_SPACING), (4.0, 2.3), (2.5, 1.0)])
def test_every_point_of_the_ball_is_within_the_covering_radius(radius, spacing):
    rng = np.random.default_rng(1)
    pts = shell_offsets(radius, spacing, include_origin=True)  # the start was measured
    probe = np.vstack([random_ball(rng, 4000, radius), random_shell(rng, 2000, radius, radius)])
    d, _ = cKDTree(pts).query(probe)
    assert d.max() <= covering_radius(spacing) + 1e-9
    # the bound is tight: some points are nearly that far from every sample
    assert d.max() > 0.9 * covering_radius(spacing)


def test_default_spacing_covers_within_one_unit_and_samples_go_outward():
    assert covering_radius(DEFAULT_SPACING) == pytest.approx(1.0)
    pts = shell_offsets(6.0)
    r = np.linalg.norm(pts, axis=1)
    assert np.all(np.diff(r) >= -1e-9) and r[0] > 0  # nearest first, start not repeated
    assert len(np.unique(np.round(pts, 9), axis=0)) == len(pts)
    assert len(shell_offsets(6.0, include_origin=True)) == len(pts) + 1


def test_count_threshold_is_the_exact_poisson_quantile():
    for b in (0.5, 11.0, 300.0):
        for alpha in (1e-2, 1e-3, 1e-6):
            n = count_threshold(b, alpha)
            assert stats.poisson.sf(n - 1, b) <= alpha < stats.poisson.sf(n - 2, b)


def simulate(search, rng, emitter, imax):
    while (u := search.ask()) is not None:
        lam = (B + imax * math.exp(-0.5 * float(np.sum((u - emitter) ** 2)))) * T
        search.tell(int(rng.poisson(lam)), T, B)
    return search


def exact_found_probability(search, emitter, imax):
    """1 - prod_j (1 - h_j c_j): the chance that some shell sample hits and is confirmed."""
    b = B * T
    k1 = count_threshold(b, search.alpha_1)
    k2 = count_threshold(b, search.alpha_2) if search.alpha_2 < 1 else 0
    lam = (B + imax * np.exp(-0.5 * np.sum((search.offsets - emitter) ** 2, axis=1))) * T
    h = stats.poisson.sf(k1 - 1, lam)
    c = stats.poisson.sf(k2 - 1, lam) if k2 > 0 else np.ones_like(lam)
    return 1.0 - np.prod(1.0 - h * c)


@pytest.mark.parametrize("confirm", [True, False])
def test_detection_rate_matches_its_exact_probability(confirm):
    """Emitters 3-5 sigma off, faint (5-40 kcps) so that misses happen: the number found is
    a sum of Bernoulli(p_k) with p_k computed exactly; it must lie within 4 sd of its mean."""
    rng = np.random.default_rng(2)
    n = 150
    ems = random_shell(rng, n, 3.0, 5.0)
    imax = np.exp(rng.uniform(math.log(1.5e3), math.log(8e3), n))
    found, p = [], []
    for e, i in zip(ems, imax, strict=True):
        s = ShellSearch(max_radius=6.0, spacing=2.0, confirm=confirm, refine=False,
                        budget=10_000)
        p.append(exact_found_probability(s, e, i))
        found.append(simulate(s, rng, e, i).found)
    p = np.array(p)
    assert 0.2 < p.mean() < 0.95  # the test can fail either way
    assert abs(sum(found) - p.sum()) <= 4.0 * math.sqrt(np.sum(p * (1 - p)))


def test_realistic_emitters_are_recovered_and_handed_over_close():
    rng = np.random.default_rng(3)
    n = 40
    ems = random_shell(rng, n, 3.0, 5.0)
    imax = np.exp(rng.uniform(math.log(25e3), math.log(250e3), n))
    p_miss, dist, found = 0.0, [], 0
    for e, i in zip(ems, imax, strict=True):
        s = ShellSearch()
        p_miss += 1.0 - exact_found_probability(s, e, i)
        s = simulate(s, rng, e, i)
        found += s.found
        if s.found:
            dist.append(np.linalg.norm(s.best_offset - e))
    assert p_miss < 1e-6 and found == n  # bright emitters: a miss would be a bug
    # the climb ends next to the emitter: within 2 units (FiND's fast regime) every time
    assert max(dist) <= 2.0


def test_budget_is_respected_and_limits_the_searched_radius():
    rng = np.random.default_rng(4)
    s = ShellSearch(budget=60)
    simulate(s, rng, np.array([0.0, 0.0, 9.0]), 100e3)  # out of reach: nothing found
    assert s.n_measurements <= 60 and s.done and not s.found and s.best_offset is None
    assert s.status == "not_found" and s.ask() is None
    full = ShellSearch()
    assert s.searched_radius < full.offsets[-1].dot(full.offsets[-1]) ** 0.5
    assert np.linalg.norm(s.offsets[59]) - 1.0 - 1e-9 <= s.searched_radius


def test_false_alarms_on_background_stay_within_the_stated_bound():
    """Background only, a generous false_alarm = 0.05 so that the bound is testable: the
    number of searches ending 'found' is binomial with p <= 0.05."""
    rng = np.random.default_rng(5)
    runs, fa = 200, 0.05
    hits = 0
    for _ in range(runs):
        s = ShellSearch(max_radius=3.0, spacing=2.0, false_alarm=fa, refine=False)
        while s.ask() is not None:
            s.tell(int(rng.poisson(B * T)), T, B)
        hits += s.found
    assert hits <= stats.binom.ppf(1 - 1e-4, runs, fa)
    assert s.alpha_1 * s.alpha_2 * s.budget <= fa * (1 + 1e-12)


def test_ask_tell_protocol():
    s = ShellSearch(max_radius=2.0)
    u = s.ask()
    assert np.allclose(s.ask(), u)  # asking again repeats the pending point
    s.tell(0, T, B)
    assert s.measurements[0].stage == "search" and np.allclose(s.measurements[0].offset, u)
    s.ask()
    s.tell_rate(1e6, T, B)  # a clear hit: confirmation is asked at the same place
    assert s.status == "confirming"
    assert np.allclose(s.ask(), s.measurements[-1].offset)
    with pytest.raises(RuntimeError):
        ShellSearch().tell(0, T, B)


@pytest.mark.parametrize("kwargs,name", [
    (dict(max_radius=0.0), "max_radius"), (dict(spacing=-1.0), "spacing"),
    (dict(budget=0), "budget"), (dict(false_alarm=1.0), "false_alarm"),
    (dict(max_climb=-1), "max_climb"),
])
def test_bad_parameters_raise(kwargs, name):
    with pytest.raises(ValueError, match=name):
        ShellSearch(**kwargs)


@pytest.mark.parametrize("args,name", [
    ((-1, T, B), "counts"), ((2.5, T, B), "counts"), ((3, 0.0, B), "dwell_s"),
    ((3, T, -5.0), "background_cps"),
])
def test_bad_tell_raises(args, name):
    s = ShellSearch(max_radius=2.0)
    s.ask()
    with pytest.raises(ValueError, match=name):
        s.tell(*args)
