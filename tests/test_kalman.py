"""The Kalman tracker's gating (core, batched, fixed seeds): a blink does not pull the
estimate, and a PSF width 10 % off at high SNR (samples many noise sd off the prediction on
one side) does not bias it (it did, by ~0.24 sigma, when the gate looked at the noise sd
alone)."""

from __future__ import annotations

import numpy as np

from find_plugin.core.kalman import KalmanTracker
from find_plugin.core.likelihood import RulePlacedStencil
from find_plugin.core.methods import Knowledge, Method, make_method

PHOTONS, BACKGROUND = 630.0, 3.4  # SNR 25 at the peak (bench tracking's emitter)


def _run(method, n_runs, measurements, rng, width=(1.0, 1.0, 1.0), dark=None):
    """Track a static emitter at the origin whose true widths are ``width`` times the
    calibrated ones (Poisson counts); return the estimates (K, N, 3)."""
    focuser = method.focuser(np.zeros((n_runs, 3)), keep_trajectory=False)
    w = np.asarray(width, dtype=float)
    history = []
    for k in range(measurements):
        x = focuser.ask()  # (N, 1, 3) in the method's units
        g = np.exp(-0.5 * np.sum((x / w) ** 2, axis=-1))
        if dark is not None and dark[0] <= k < dark[1]:
            g = np.zeros_like(g)
        focuser.tell((rng.poisson(PHOTONS * g + BACKGROUND) - BACKGROUND) / PHOTONS)
        history.append(method.estimate.copy())
    return np.array(history)


def _kalman(**options) -> Method:
    if not options:
        return make_method("kalman", Knowledge(photons=PHOTONS, background=BACKGROUND))
    rule = KalmanTracker(photons=PHOTONS, background=BACKGROUND, **options)
    return Method("Kalman tracker", RulePlacedStencil(rule), rule, 1.3, None, False, tracks=True)


def test_a_psf_width_10_percent_off_does_not_bias_the_estimate():
    """True widths 1/1.08, 1/0.906 and 0.99 of the calibrated ones (bench tracking's worst
    case): the estimate's mean over the last 1000 of 2000 measurements stays within 0.05 sigma
    on every axis in each of 50 runs (the jitter of one estimate is ~0.02 sigma)."""
    est = _run(_kalman(), 50, 2000, np.random.default_rng(4), width=(1 / 1.08, 1 / 0.906, 0.99))
    mean = est[1000:].mean(axis=0)
    assert np.max(np.abs(mean)) < 0.05, np.abs(mean).max(axis=0)


def test_a_blink_does_not_pull_the_estimate():
    """After 300 measurements, 40 of background only (a blink): every one of 50 estimates is
    still within 0.25 sigma of the emitter and its amplitude still ~1, with the on/off model and
    with the older hard gate; with neither the dark samples drag the amplitude down."""
    for method in (_kalman(), _kalman(blink=False)):
        gated = _run(method, 50, 340, np.random.default_rng(5), dark=(300, 340))
        assert np.max(np.linalg.norm(gated[-1], axis=1)) < 0.25
        assert np.min(method.rule.amplitude) > 0.9
    ungated = _kalman(blink=False, gate_dark=1e9)
    _run(ungated, 50, 340, np.random.default_rng(5), dark=(300, 340))
    assert np.mean(ungated.rule.amplitude) < 0.8


def test_dark_samples_are_not_used_and_the_uncertainty_grows_meanwhile():
    """During a dark period the on-probability of every measurement is ~0, the estimate does
    not move (beyond its drift prediction, ~0 here) and the position variance grows; the first
    bright samples after it are believed again (on-probability ~1, variance shrinking)."""
    method = _kalman()
    rule = method.rule
    focuser = method.focuser(np.zeros((20, 3)), keep_trajectory=False)
    rng = np.random.default_rng(8)
    var, on, est = [], [], []
    for k in range(400):
        x = focuser.ask()
        g = np.exp(-0.5 * np.sum(x**2, axis=-1)) * (not 300 <= k < 330)
        focuser.tell((rng.poisson(PHOTONS * g + BACKGROUND) - BACKGROUND) / PHOTONS)
        var.append(np.trace(rule.covariance(), axis1=1, axis2=2))
        on.append(rule.on_probability.copy())
        est.append(rule.estimate.copy())
    var, on, est = np.array(var), np.array(on), np.array(est)
    assert np.all(on[302:330] < 0.01)  # dark: not used
    assert np.all(on[200:300].mean(axis=0) > 0.97) and np.all(on[340:].mean(axis=0) > 0.97)
    assert np.all(var[329] > 1.2 * var[299])  # the uncertainty grew while dark
    assert np.max(np.abs(est[329] - est[299])) < 0.02  # and the estimate stayed put
    assert np.all(var[399] < 0.9 * var[329])  # back: believed again
    assert np.max(np.linalg.norm(est[-1], axis=1)) < 0.15


def test_a_blinking_emitter_40_percent_dark_stays_tracked_in_the_fast_simulation():
    """The batched simulation of bench tracking's emitter (SNR 25, 5 nm/s, widths and I_max
    off by up to 10 %), blinking on -> off 20 /s, off -> on 30 /s (dark 40 %): in each of 16
    runs (fixed seed) the true intensity at the focus stays >= 0.97 on average; the older
    hard gate keeps the emitter too, but the on/off model is more precise."""
    from find_plugin.bench.tracking_sim import Conditions, simulate

    cond = Conditions(off_rate=20.0, on_rate=30.0)
    res = simulate("kalman", cond, n_runs=16, duration_s=30.0, seed=3)
    assert np.all(res["per_run_intensity"] >= 0.97), res["per_run_intensity"]
    assert np.all(np.array(res["rms_nm"]) < [4.0, 4.0, 9.0]), res["rms_nm"]


def test_the_photostable_error_is_at_the_bound_of_runs_of_that_length():
    """bench tracking's emitter in the fast simulation (SNR 25, 5 nm/s plus a 1 nm/sqrt(s)
    walk, widths and I_max off by up to 10 %), 32 runs of 30 s (fixed seed): the RMS error on
    every axis is within 1.15x the posterior Cramér–Rao bound of such runs (1.39 / 1.24 / 3.14
    nm; the figure's sampling error is ~5 % here). With the older acceleration noise (q 1e-9,
    the velocity wandering within the ~5 s the axial estimate averages) the axial error was
    1.19x."""
    from find_plugin.bench.tracking_sim import Conditions, simulate
    from find_plugin.core.tracking_bound import tracking_bound_nm

    res = simulate("kalman", Conditions(dt_s=0.026), n_runs=32, duration_s=30.0, seed=5)
    bound = tracking_bound_nm((0.12, 0.10, 0.37), 1.0, 0.026, 1.404, photons=630.0,
                              background=3.4, duration_s=30.0)
    assert np.all(np.array(res["rms_nm"]) < 1.15 * bound), (res["rms_nm"], bound)
