"""The force model (paper Eq. 1) and its optimum, against independent numbers."""

import math

import numpy as np
import pytest

from find_plugin.bench.montecarlo import random_directions, run_focus
from find_plugin.bench.noise import GaussianNoise
from find_plugin.core import (
    Focuser,
    closed_form_learning_rate,
    eq_s6_learning_rate,
    force_map,
    optimal_parameters,
    predicted_t_focus,
    resultant_force,
)

R_EPS = math.sqrt(0.2)


def eq1_by_hand(r, lam, d, snr):
    """Eq. 1 written out with the math module, term by term."""
    nbar = 1 / snr
    attract = -2 * r * lam / d * math.exp(-r * r / 2 - d * d / 2) * math.sinh(r * d)
    ground = lam**2 / d**2 * math.exp(-r * r - d * d) * math.sinh(r * d) ** 2
    noise = 3 * lam**2 * nbar**2 / (2 * d**2)
    return attract + ground + noise


@pytest.mark.parametrize("r,lam,d,snr", [(0.447, 1.48, 1.03, 10), (1.2, 0.3, 0.5, 2),
                                         (0.1, 2.0, 1.5, 100), (2.5, 0.07, 1.0, 1)])
def test_resultant_force_matches_eq1_written_out(r, lam, d, snr):
    assert resultant_force(r, lam, d, snr) == pytest.approx(eq1_by_hand(r, lam, d, snr),
                                                             rel=1e-12)


@pytest.mark.parametrize("snr", [1, 5, 20, 26, 100])
def test_optimum_delta_is_1_03(snr):
    assert optimal_parameters(snr).delta == pytest.approx(1.03, abs=0.02)


@pytest.mark.parametrize("snr", [1, 5, 10, 26])
def test_optimum_agrees_with_brute_force_grid(snr):
    lams = np.linspace(0.01, 3, 1200)
    deltas = np.linspace(0.3, 2.0, 681)
    attraction = force_map(lams, deltas, snr)
    i, j = np.unravel_index(np.argmax(attraction), attraction.shape)
    opt = optimal_parameters(snr)
    assert opt.delta == pytest.approx(deltas[i], abs=0.005)
    assert opt.learning_rate == pytest.approx(lams[j], rel=0.01)
    assert opt.attraction == pytest.approx(attraction[i, j], rel=1e-4)


def test_paper_learning_rates():
    # The paper's lambda = 1.48 at SNR 10 is the exact optimum; 1.6 at SNR 26 is Eq. S6.
    assert optimal_parameters(10).learning_rate == pytest.approx(1.48, abs=0.01)
    assert float(eq_s6_learning_rate(26)) == pytest.approx(1.60, abs=0.01)
    assert float(closed_form_learning_rate(10)) == pytest.approx(0.64 / (0.4 + 0.08))


@pytest.mark.parametrize("snr", [5, 10, 20, 50, 100])
def test_exact_optimum_within_15_percent_of_closed_form(snr):
    ratio = optimal_parameters(snr).learning_rate / float(closed_form_learning_rate(snr))
    assert 0.85 <= ratio <= 1.15


def test_predicted_t_focus():
    # Inside the zone: zero; repulsive force: infinite; otherwise the integral, checked by a
    # midpoint sum.
    assert predicted_t_focus(0.3, 1.5, 1.0, 10) == 0.0
    assert predicted_t_focus(1.0, 5.0, 0.05, 1) == math.inf
    r = np.linspace(R_EPS, 1.01, 20001)
    mid = 0.5 * (r[1:] + r[:-1])
    riemann = np.sum(2 * mid / -resultant_force(mid, 1.48, 1.03, 10) * np.diff(r))
    assert predicted_t_focus(1.01, 1.48, 1.03, 10) == pytest.approx(riemann, rel=1e-4)


@pytest.mark.parametrize("snr,lam,delta", [(1, 0.075, 1.03), (20, 1.72, 1.03), (20, 1.0, 0.5)])
def test_monte_carlo_force_agrees_with_eq1(snr, lam, delta):
    n = 40_000
    rng = np.random.default_rng(7)
    focuser = Focuser(random_directions(n, rng) * R_EPS, delta=delta, learning_rate=lam)
    runs = run_focus(focuser, GaussianNoise(snr), 1, rng)
    change = np.sum(runs.offsets[1] ** 2, axis=1) - R_EPS**2
    se = change.std(ddof=1) / math.sqrt(n)
    analytic = float(resultant_force(R_EPS, lam, delta, snr))
    assert abs(change.mean() - analytic) <= 3 * se + 0.02 * abs(analytic)


@pytest.mark.parametrize("call", [
    lambda: resultant_force(0.4, -1, 1, 10),
    lambda: resultant_force(0.4, 1, 0, 10),
    lambda: resultant_force(0.4, 1, 1, 0),
    lambda: optimal_parameters(-3),
    lambda: optimal_parameters(10, eps=1.5),
    lambda: optimal_parameters(float("nan")),
])
def test_bad_theory_arguments_raise(call):
    with pytest.raises(ValueError):
        call()


def test_error_messages_name_the_argument():
    with pytest.raises(ValueError, match="delta"):
        resultant_force(0.4, 1, -1, 10)
    with pytest.raises(ValueError, match="learning_rate"):
        resultant_force(0.4, 0, 1, 10)
    with pytest.raises(ValueError, match="snr"):
        optimal_parameters(0)
    with pytest.raises(ValueError, match="eps"):
        optimal_parameters(5, eps=0)
