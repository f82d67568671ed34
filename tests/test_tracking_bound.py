"""The tracking bound: the periodic PCRB recursion agrees with the continuous limit
sqrt(q / J_mean) of a random walk observed every measurement, grows with the walk and the dark
fraction, and the sample information is Poisson Fisher information."""

from __future__ import annotations

import math

import pytest

from find_plugin.core.tracking_bound import (
    sample_information,
    steady_state_bound,
    tracking_bound_nm,
)


def test_sample_information_is_the_poisson_fisher_information():
    g = math.exp(-0.5 * 1.3**2)
    assert sample_information(1.3, photons=600.0, background=3.0) == pytest.approx(
        (600 * g * 1.3) ** 2 / (600 * g + 3.0))
    assert sample_information(1.0, snr=10.0) == pytest.approx(100 * math.exp(-1.0))


def test_the_steady_state_bound_matches_the_random_walk_limit():
    q, j = 1e-6, 400.0
    p = steady_state_bound([j], q)
    # exact scalar Riccati root for one measurement per step: P = P_f + q, 1/P_f = 1/P + J
    exact = (q + math.sqrt(q * q + 4 * q / j)) / 2
    assert p == pytest.approx(exact, rel=1e-6)
    assert steady_state_bound([j, 0, 0], q) > p  # a third of the samples on this axis


def test_the_bound_grows_with_the_walk_and_the_dark_fraction():
    kw = dict(sigma_um=(0.12, 0.10, 0.37), dt_s=0.026, delta=1.4, photons=628.0,
              background=3.5)
    b1 = tracking_bound_nm(walk_nm_per_sqrt_s=1.0, **kw)
    b5 = tracking_bound_nm(walk_nm_per_sqrt_s=5.0, **kw)
    dark = tracking_bound_nm(walk_nm_per_sqrt_s=1.0, on_fraction=0.6, **kw)
    assert all(b5 > b1) and all(dark > b1)
    assert b1 == pytest.approx([1.26, 1.15, 2.21], abs=0.05)
