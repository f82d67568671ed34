"""The final check of a focus (core.verification.FocusCheck): it confirms a focus only where
measurements show the peak, on the Gaussian and on a peak the model does not describe."""

from __future__ import annotations

import math

import numpy as np
import pytest

from find_plugin.core.verification import CONFIRMED, PENDING, REJECTED, FocusCheck


def gaussian(u: np.ndarray) -> np.ndarray:
    return np.exp(-0.5 * np.sum(u**2, axis=-1))


def skewed(u: np.ndarray) -> np.ndarray:
    """A peak at the origin whose axial profile is 1.3x wider on +z than on -z (index mismatch
    makes a real confocal PSF asymmetric like this); a Gaussian fit's centre is off its max."""
    z = np.where(u[..., 2] > 0, u[..., 2] / 1.3, u[..., 2] / 0.8)
    return np.exp(-0.5 * (u[..., 0] ** 2 + u[..., 1] ** 2 + z**2))


def run_checks(check: FocusCheck, psf, rng, photons: float, background: float,
               scale: float = 1.0, offset: float = 0.0) -> int:
    """Drive ``check`` with Poisson counts of ``psf`` (``scale`` x the calibrated peak,
    ``offset`` extra normalised background) until every run is decided; return the rounds."""
    rounds = 0
    while np.any(check.verdict == PENDING):
        lam = photons * (scale * psf(check.ask()) + offset) + background
        check.tell((rng.poisson(lam) - background) / photons)
        rounds += 1
    return rounds


def binomial_ceiling(p: float, n: int) -> float:
    """p plus three binomial standard deviations at n (the tolerance of a rate at n runs)."""
    return p + 3.0 * math.sqrt(p * (1 - p) / n)


def test_a_noiseless_offset_is_polished_onto_the_peak_once_the_noise_is_known():
    """One round cannot tell the emitter's flicker: a second must (FLICKER_MIN_DOF), unless
    the method measured it in as many samples."""
    start = np.array([[0.3, -0.2, 0.25]])
    check = FocusCheck(start, photons=1e9, background=0.0)
    check.tell(gaussian(check.ask()))
    assert check.verdict[0] == PENDING and check.moves[0] == 0
    check.tell(gaussian(check.ask()))
    assert check.verdict[0] == CONFIRMED and check.rounds[0] == 2
    told = FocusCheck(start, photons=1e9, background=0.0, flicker=0.0, flicker_samples=7)
    told.tell(gaussian(told.ask()))
    assert told.verdict[0] == CONFIRMED and told.rounds[0] == 1
    # the balance artanh(r) / h is exact for a Gaussian: the polish lands on the peak
    np.testing.assert_allclose(check.position[0], 0.0, atol=1e-6)
    assert check.centre[0] == pytest.approx(gaussian(start)[0])


def test_a_far_candidate_is_stepped_towards_the_peak_and_measured_again():
    check = FocusCheck(np.array([[1.2, 0.0, 0.0]]), photons=1e9, background=0.0)
    check.tell(gaussian(check.ask()))
    assert check.verdict[0] == PENDING and check.moves[0] == 1
    assert check.position[0, 0] == pytest.approx(0.7)  # capped at max_move 0.5
    run_checks(check, gaussian, np.random.default_rng(0), 1e9, 0.0)
    assert check.verdict[0] == CONFIRMED
    np.testing.assert_allclose(check.position[0], 0.0, atol=1e-3)  # Poisson at 1e9 photons


@pytest.mark.parametrize("psf", [gaussian, skewed], ids=["gaussian", "skewed"])
def test_false_confirmations_stay_under_one_percent_at_snr_5(psf):
    """SNR 5 on a background (125 photons on 500 per dwell), candidates spread as a
    model-based method's estimates (sd 0.15 sigma per axis, biased 0.3 sigma along z on the
    skewed peak, as a Gaussian fit of it is), the method's posterior as the prior."""
    rng = np.random.default_rng(12)
    n = 3000
    start = rng.normal(0.0, 0.15, (n, 3))
    if psf is skewed:
        start[:, 2] += 0.3
    prior = np.broadcast_to(np.diag([0.15**2 + 0.1**2] * 2 + [0.15**2 + 0.25**2]), (n, 3, 3))
    check = FocusCheck(start, photons=125.0, background=500.0, prior_covariance=prior,
                       probability=0.98, max_rounds=12)
    run_checks(check, psf, rng, 125.0, 500.0)
    true = psf(check.position[:, None, :])[:, 0]
    confirmed = check.verdict == CONFIRMED
    assert np.mean(confirmed & (true < 0.9)) <= binomial_ceiling(0.01, n)
    assert confirmed.mean() >= 0.95
    # the check's own probability of the zone is honest: confirmed foci are in it
    assert np.mean(true[confirmed] >= 0.9) >= 0.98


def flickering_rounds(check: FocusCheck, rng, photons: float, flicker: float) -> None:
    """Drive ``check`` until decided with Poisson counts of a Gaussian whose brightness
    fluctuates by ``flicker`` (relative sd) in every dwell, on no background."""
    while np.any(check.verdict == PENDING):
        lam = photons * gaussian(check.ask()) * np.maximum(
            0.0, 1.0 + flicker * rng.standard_normal(check.ask().shape[:2]))
        check.tell(rng.poisson(lam) / photons)


@pytest.mark.parametrize("method_samples", [0, 12], ids=["model-free", "method-told"])
def test_a_flickering_emitter_is_not_confirmed_beyond_what_the_counts_show(method_samples):
    """700 photons at the peak, brightness flicker 17.5 % per dwell (an emitter of SNR 5.7 in
    the survey field): one round's counting variance says sd 0.035 sigma per axis, the balance
    really scatters 0.13. The confirmed foci are in the zone as often as the check claims;
    with the method's flicker estimate (12 samples, as the survey's focus has) it may confirm
    from one round. A check confirming on one round's counting variance missed ~1 % here."""
    rng = np.random.default_rng(33)
    n, photons, flicker = 4000, 700.0, 0.175
    start = rng.normal(0.0, 0.12, (n, 3))
    prior = np.broadcast_to(np.diag([0.12**2 + 0.1**2] * 2 + [0.12**2 + 0.25**2]), (n, 3, 3))
    estimate = flicker * np.sqrt(rng.chisquare(max(method_samples, 1), n) / max(method_samples, 1))
    check = FocusCheck(start, photons=photons, background=0.0, prior_covariance=prior,
                       probability=0.98, max_rounds=12, flicker=estimate,
                       flicker_samples=method_samples)
    flickering_rounds(check, rng, photons, flicker)
    confirmed = check.verdict == CONFIRMED
    outside = np.linalg.norm(check.position, axis=1) > math.sqrt(0.2)
    assert confirmed.mean() >= 0.97
    # claimed P >= 0.98 per focus: at most 2 % outside (three binomial sds at n)
    assert np.mean(outside[confirmed]) <= binomial_ceiling(0.02, n)
    # and honest on average: the claimed P's complement bounds the misses (a check that took
    # one round's counting variance claimed 6e-6 and missed 0.8 %)
    claimed_miss = float(np.mean(1.0 - check.p_in_zone[confirmed]))
    assert np.mean(outside[confirmed]) <= binomial_ceiling(claimed_miss, int(confirmed.sum()))


def test_a_background_far_above_the_calibrated_one_contradicts_the_calibration():
    """The dim scenario under the default calibration: the 'peak' is a faint emitter on a
    background that normalises to 0.8: far too flat for the calibrated sigma."""
    check = FocusCheck(np.zeros((1, 3)), photons=2000.0, background=10.0)
    run_checks(check, gaussian, np.random.default_rng(1), 2000.0, 10.0, scale=0.15,
               offset=0.8)
    assert check.verdict[0] == REJECTED and check.contradicted[0]
    assert "contradict the calibration" in check.reason[0] and "background" in check.reason[0]


def test_a_psf_much_narrower_than_the_calibrated_sigma_contradicts_it():
    check = FocusCheck(np.zeros((1, 3)), photons=2000.0, background=10.0)
    run_checks(check, lambda u: gaussian(2.5 * u), np.random.default_rng(2), 2000.0, 10.0)
    assert check.verdict[0] == REJECTED and check.contradicted[0]
    assert "narrower" in check.reason[0]


def test_a_calibration_10_percent_off_is_no_contradiction():
    rng = np.random.default_rng(3)
    for f_sigma in (0.9, 1.1):
        for f_i in (0.9, 1.1):
            check = FocusCheck(np.zeros((20, 3)), photons=2000.0, background=8000.0,
                               peak_sd=0.2)
            run_checks(check, lambda u, f=f_sigma: gaussian(u / f), rng, 2000.0, 8000.0,
                       scale=f_i)
            assert not check.contradicted.any()
            assert (check.verdict == CONFIRMED).all()


@pytest.mark.parametrize("scale", [0.3, 3.0])
def test_a_peak_far_from_the_calibrated_i_max_contradicts_it(scale):
    check = FocusCheck(np.zeros((1, 3)), photons=2000.0, background=10.0, peak_sd=0.2)
    run_checks(check, gaussian, np.random.default_rng(6), 2000.0, 10.0, scale=scale)
    assert check.verdict[0] == REJECTED and check.contradicted[0]
    assert "calibrated I_max" in check.reason[0]
    # a survey's emitter of unknown brightness (no peak_sd) is confirmed at any brightness
    free = FocusCheck(np.zeros((1, 3)), photons=2000.0, background=10.0, amplitude=scale)
    run_checks(free, gaussian, np.random.default_rng(6), 2000.0, 10.0, scale=scale)
    assert free.verdict[0] == CONFIRMED


def test_a_dark_emitter_is_no_evidence_and_is_never_confirmed():
    check = FocusCheck(np.zeros((1, 3)), photons=2000.0, background=10.0, max_rounds=3)
    run_checks(check, gaussian, np.random.default_rng(4), 2000.0, 10.0, scale=0.0)
    assert check.verdict[0] == REJECTED and check.dark_rounds[0] == 3
    assert check.pooled_rounds[0] == 0 and "no signal" in check.reason[0]


def test_a_batch_decides_as_its_runs_alone():
    rng = np.random.default_rng(5)
    start = rng.normal(0, 0.3, (4, 3))
    values = [rng.normal(gaussian(start[:, None, :] + FocusCheck(start, snr=20.0).offsets), 0.05)
              for _ in range(3)]
    batch = FocusCheck(start, snr=20.0)
    alone = [FocusCheck(start[i:i + 1], snr=20.0) for i in range(4)]
    for v in values:
        batch.tell(v)
        for i, c in enumerate(alone):
            if c.verdict[0] == PENDING:
                c.tell(v[i:i + 1])
    for i, c in enumerate(alone):
        assert c.verdict[0] == batch.verdict[i]
        np.testing.assert_allclose(c.position[0], batch.position[i])


@pytest.mark.parametrize("kwargs, name", [
    ({"radius": 0.0}, "radius"), ({"probability": 1.0}, "probability"),
    ({"max_rounds": 0}, "max_rounds"), ({"photons": -1.0, "snr": None}, "photons")])
def test_bad_arguments_name_themselves(kwargs, name):
    args = {"snr": 5.0, **kwargs}
    with pytest.raises(ValueError, match=name):
        FocusCheck(np.zeros((1, 3)), **args)


def test_a_focus_off_the_emitter_is_no_peak_not_a_calibration_error():
    """Centre and probes all at 0.4 of the peak (a side lobe or a neighbour's tail, where a
    model fit went astray): never confirmed, and not blamed on the calibration."""
    check = FocusCheck(np.array([[2.5, 0.0, 0.0]]), photons=2000.0, background=10.0,
                       max_rounds=6)
    run_checks(check, lambda u: gaussian(u) * 0 + 0.4, np.random.default_rng(7), 2000.0, 10.0)
    assert check.verdict[0] == REJECTED and not check.contradicted[0]
    assert "no peak" in check.reason[0]
