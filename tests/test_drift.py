"""Drift tracking: consistency of the prediction, velocity, outliers, jumps, bad input."""

import math

import numpy as np
import pytest
from scipy import stats

from find_plugin.core.survey.drift import DriftTracker, steady_state_prediction_sigma

SIG = np.array([0.12, 0.10, 0.37])  # µm
V = np.array([0.004, 0.003, 0.002])  # µm/s
RW = 0.002  # µm/sqrt(s)
VW = 2e-5  # µm/s/sqrt(s): the velocity wanders too, as the filter assumes
DT = 14.4  # s between emitters (500 emitters in 2 h)


def trajectory(rng, n, p_wrong=0.0, velocity=False):
    """Times, true drift and measured offsets (listing error 1 sigma, wrong emitters).

    The truth follows the filter's model: drift = integral of a wandering velocity (from V)
    plus a random walk. With ``velocity`` the true velocities are returned too.
    """
    t = DT * np.arange(1, n + 1)
    v = V + np.cumsum(rng.normal(0, VW * math.sqrt(DT), (n, 3)), axis=0)
    drift = np.cumsum(v * DT, axis=0) + np.cumsum(rng.normal(0, RW * math.sqrt(DT), (n, 3)),
                                                  axis=0)
    meas = drift + rng.normal(0, 1, (n, 3)) * SIG
    wrong = rng.random(n) < p_wrong
    wrong[:3] = False  # keep the first measurements honest (a separate test covers that)
    ang = rng.uniform(0, 2 * np.pi, n)
    dist = rng.uniform(1.0, 3.0, n)  # a neighbour 1-3 µm away
    meas[wrong, 0] += dist[wrong] * np.cos(ang[wrong])
    meas[wrong, 1] += dist[wrong] * np.sin(ang[wrong])
    if velocity:
        return t, drift, meas, wrong, v
    return t, drift, meas, wrong


def tracker():
    return DriftTracker(measurement_sigma_um=SIG, random_walk_um_per_sqrt_s=RW)


def test_prediction_error_is_consistent_with_its_stated_sigma_across_independent_runs():
    """With 10 % wrong emitters, the next-emitter prediction error e over its stated sigma s is
    standard normal per axis: sum of (e/s)^2 over M runs x 3 axes ~ chi2(3M)."""
    rng = np.random.default_rng(1)
    runs, n = 150, 60
    z2, sig = [], []
    for _ in range(runs):
        t, drift, meas, _ = trajectory(rng, n + 1, p_wrong=0.1)
        tr = tracker()
        for k in range(n):
            tr.update(t[k], meas[k])
        e = tr.predict(t[n]) - drift[n]
        s = tr.prediction_sigma_um(t[n])
        z2.append(np.sum((e / s) ** 2))
        sig.append(s)
    dof = 3 * runs
    assert stats.chi2.ppf(1e-4, dof) <= np.sum(z2) <= stats.chi2.ppf(1 - 1e-4, dof)
    # the stated sigma itself: at most the steady-state bound, plus what 60 emitters leave of
    # the velocity prior (shrinks as n^-3/2; a 10 % allowance is far above it here)
    bound = steady_state_prediction_sigma(DT, SIG, RW, 2e-5)
    assert np.all(np.median(sig, axis=0) <= 1.1 * bound)
    assert np.all(bound < SIG)  # a useful bound: far inside FiND's ~3 sigma capture range


def test_velocity_estimate_converges_within_its_uncertainty():
    rng = np.random.default_rng(2)
    runs, n = 60, 120
    z2, sv = [], []
    for _ in range(runs):
        t, drift, meas, _, v = trajectory(rng, n, velocity=True)
        tr = tracker()
        for k in range(n):
            tr.update(t[k], meas[k])
        z2.append(np.sum(((tr.velocity_um_per_s - v[-1]) / tr.velocity_sigma_um_per_s) ** 2))
        sv.append(tr.velocity_sigma_um_per_s)
    dof = 3 * runs
    assert stats.chi2.ppf(1e-4, dof) <= np.sum(z2) <= stats.chi2.ppf(1 - 1e-4, dof)
    # and it is sharp: better than 1 nm/s after 120 emitters (30 min)
    assert np.all(np.mean(sv, axis=0) < 1e-3)


def test_wrong_emitters_are_rejected_and_good_ones_kept():
    rng = np.random.default_rng(3)
    n = 500
    t, drift, meas, wrong = trajectory(rng, n, p_wrong=0.1)
    tr = tracker()
    status = np.array([tr.update(t[k], meas[k]).status for k in range(n)])
    assert np.all(status[wrong] == "rejected")  # 1-3 µm off: chi2 >> gate, P(accept) ~ 0
    good = ~wrong
    rejected_good = int(np.sum(status[good] == "rejected"))
    # a good measurement fails the gate with probability 1 - 0.999 (binomial upper bound)
    assert rejected_good <= stats.binom.ppf(1 - 1e-4, good.sum(), 1e-3)
    assert tr.n_readmitted == 0


def test_an_early_outlier_does_not_capture_the_tracker():
    rng = np.random.default_rng(4)
    n = 40
    t, drift, meas, _ = trajectory(rng, n + 1)
    meas[0, :2] += [1.5, -1.0]  # the very first emitter was the wrong one
    tr = tracker()
    for k in range(n):
        tr.update(t[k], meas[k])
    e = tr.predict(t[n]) - drift[n]  # at the next emitter
    assert np.all(np.abs(e) <= 4.0 * tr.prediction_sigma_um(t[n]))
    assert tr.n_readmitted >= 1


def test_a_sample_jump_is_reacquired_after_readmit_after_emitters():
    rng = np.random.default_rng(5)
    n, k_jump = 80, 50
    t, drift, meas, _ = trajectory(rng, n + 1)
    jump = np.array([1.2, -0.8, 0.5])
    drift[k_jump:] += jump
    meas[k_jump:] += jump
    tr = tracker()
    status = [tr.update(t[k], meas[k]).status for k in range(n)]
    assert status[k_jump : k_jump + 2] == ["rejected", "rejected"]
    assert status[k_jump + 2] == "readmitted"
    assert all(s == "accepted" for s in status[k_jump + 3 : k_jump + 6])
    # after re-acquisition the prediction at the next emitter is within 4 of its own sigma
    e = tr.predict(t[n]) - drift[n]
    assert np.all(np.abs(e) <= 4.0 * tr.prediction_sigma_um(t[n]))


def test_failed_focus_is_ignored():
    tr = tracker()
    tr.update(10.0, [0.0, 0.0, 0.0])
    before = tr.predict(20.0)
    u = tr.update(20.0, [5.0, 5.0, 5.0], ok=False)
    assert u.status == "ignored" and not u.accepted
    assert np.allclose(tr.predict(20.0), before) and tr.n_rejected == 0


def test_steady_state_sigma_is_what_a_long_run_settles_to():
    tr = tracker()
    for k in range(1, 3000):
        tr.update(k * DT, tr.predict(k * DT))  # the data do not change the covariance
    s = tr.prediction_sigma_um(3000 * DT)
    assert np.allclose(s, steady_state_prediction_sigma(DT, SIG, RW, 2e-5), rtol=1e-3)


@pytest.mark.parametrize("kwargs,name", [
    (dict(measurement_sigma_um=0.0), "measurement_sigma_um"),
    (dict(measurement_sigma_um=(0.1, 0.1)), "measurement_sigma_um"),
    (dict(random_walk_um_per_sqrt_s=-1.0), "random_walk_um_per_sqrt_s"),
    (dict(gate_probability=1.0), "gate_probability"),
    (dict(readmit_after=1), "readmit_after"),
    (dict(initial_velocity_sigma_um_per_s=math.nan), "initial_velocity_sigma_um_per_s"),
])
def test_bad_parameters_raise(kwargs, name):
    with pytest.raises(ValueError, match=name):
        DriftTracker(**kwargs)


def test_bad_updates_raise():
    tr = tracker()
    tr.update(10.0, [0, 0, 0])
    with pytest.raises(ValueError, match="t_s"):
        tr.update(5.0, [0, 0, 0])
    with pytest.raises(ValueError, match="t_s"):
        tr.predict(math.nan)
    with pytest.raises(ValueError, match="offset_um"):
        tr.update(20.0, [0, 0])
    with pytest.raises(ValueError, match="offset_um"):
        tr.update(20.0, [0, math.inf, 0])
    with pytest.raises(ValueError, match="sigma_um"):
        tr.update(20.0, [0, 0, 0], sigma_um=-1)
