"""The tracking bound: the periodic PCRB recursion agrees with the continuous limit
sqrt(q / J_mean) of a random walk observed every measurement, grows with the walk and the dark
fraction, and the sample information is Poisson Fisher information; the bound of a run of
finite length (the velocity learnt as it goes) is the explicit matrix recursion and tends to
the long-run one."""

from __future__ import annotations

import math

import numpy as np
import pytest

from find_plugin.core.tracking_bound import (
    finite_horizon_bound,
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


def _matrix_recursion(info, q, n, p0, v0, skip):
    """The same bound by explicit 2x2 matrix algebra (np.linalg), for the cross-check."""
    f = np.array([[1.0, 1.0], [0.0, 1.0]])
    j = np.diag([1 / p0**2, 1 / v0**2])
    out = []
    for k in range(n):
        j = j + np.diag([info[k % len(info)], 0.0])
        p = f @ np.linalg.inv(j) @ f.T + np.diag([q, 0.0])
        out.append(p[0, 0])
        j = np.linalg.inv(p)
    return float(np.mean(out[int(skip * n):]))


def test_the_finite_horizon_bound_is_the_matrix_recursion_and_tends_to_the_long_run_one():
    info, q = [450.0, 0.0, 0.0], 1.9e-7
    finite = finite_horizon_bound(info, q, 800, 1.0, 0.05, 0.1)
    assert finite == pytest.approx(_matrix_recursion(info, q, 800, 1.0, 0.05, 0.1), rel=1e-9)
    # a short run learns the velocity as it goes: above the steady state, which it tends to
    long_run = steady_state_bound(info, q)
    assert finite > 1.5 * long_run
    assert finite_horizon_bound(info, q, 400000, 1.0, 0.05, 0.5) == pytest.approx(long_run,
                                                                                 rel=0.02)


def test_bench_trackings_bound_for_30_s_runs():
    """bench tracking's emitter (SNR 25, 26 ms per measurement, delta 1.4): 30 s runs from the
    tracker's prior, averaged after 3 s, are bounded at ~1.39 / 1.24 / 3.14 nm; the axial
    bound is ~1.4x the long run's (2.2 nm), the lateral ones ~1.1x."""
    kw = dict(sigma_um=(0.12, 0.10, 0.37), walk_nm_per_sqrt_s=1.0, dt_s=0.026, delta=1.404,
              photons=630.0, background=3.4)
    run = tracking_bound_nm(duration_s=30.0, **kw)
    assert run == pytest.approx([1.39, 1.24, 3.14], abs=0.03)
    assert run[2] / tracking_bound_nm(**kw)[2] == pytest.approx(1.43, abs=0.03)
