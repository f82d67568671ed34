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
    still within 0.25 sigma of the emitter; without the dark gate they are pulled off."""
    gated = _run(_kalman(), 50, 340, np.random.default_rng(5), dark=(300, 340))
    assert np.max(np.linalg.norm(gated[-1], axis=1)) < 0.25
    ungated = _run(_kalman(gate_dark=1e9), 50, 340, np.random.default_rng(5), dark=(300, 340))
    assert np.max(np.linalg.norm(ungated[-1], axis=1)) > 0.25
