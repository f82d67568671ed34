"""The core's plug-ins: stencils, schedules, shot-noise parameters, ML step, CRB, default."""

from __future__ import annotations

import math

import numpy as np
import pytest

from find_plugin.bench.montecarlo import random_starts, run_focus
from find_plugin.bench.noise import GaussianNoise, PoissonNoise
from find_plugin.core import Focuser, GradientStep, SixPointStencil, TargetZone, gaussian_psf
from find_plugin.core.cramer_rao import (
    crb_measurements,
    information_per_sample,
    max_information_per_sample,
)
from find_plugin.core.likelihood import (
    MaximumLikelihoodStep,
    PlacedMaximumLikelihoodStep,
    RulePlacedStencil,
)
from find_plugin.core.methods import Knowledge, make_method
from find_plugin.core.methods.ml_placed import SINGLE_POINT_SNR
from find_plugin.core.rules import ScheduledGradientStep, harmonic_schedule, lock_in_step
from find_plugin.core.stencils import CyclingStencil, TetrahedralStencil
from find_plugin.core.theory import resultant_force, shot_noise_level, shot_noise_parameters

ZONE = TargetZone()


# -- stencils ------------------------------------------------------------------------------
def test_tetrahedron_geometry():
    st = TetrahedralStencil()
    off = st.offsets(np.full((2, 3), 0.7))
    assert off.shape == (2, 4, 3)
    np.testing.assert_allclose(np.linalg.norm(off, axis=2), 0.7)
    np.testing.assert_allclose(off.sum(axis=1), 0.0, atol=1e-15)
    v = off[0] / 0.7
    np.testing.assert_allclose(v.T @ v, 4.0 / 3.0 * np.eye(3), atol=1e-14)
    cos = v @ v.T
    np.testing.assert_allclose(cos[~np.eye(4, dtype=bool)], -1.0 / 3.0)


def test_tetrahedral_gradient_is_exact_for_a_plane_and_per_axis_delta():
    st = TetrahedralStencil()
    delta = np.array([[0.5, 1.0, 2.0]])
    grad = np.array([0.3, -1.2, 0.7])
    values = 5.0 + st.offsets(delta)[0] @ grad
    np.testing.assert_allclose(st.gradient(values[None], delta)[0], grad, rtol=1e-12)


def test_tetrahedral_gradient_noise_is_three_quarters_nbar2_over_delta2():
    rng = np.random.default_rng(0)
    n, nbar, d = 40000, 0.5, 0.8
    st = TetrahedralStencil()
    g = st.gradient(nbar * rng.standard_normal((n, 4)), np.full((n, 3), d))
    expected = 0.75 * nbar**2 / d**2
    # variance of a sample variance: relative standard error sqrt(2/n) = 0.7 %; allow 4 sigma
    np.testing.assert_allclose(g.var(axis=0), expected, rtol=4 * math.sqrt(2 / n))


# -- schedules / lock-in ---------------------------------------------------------------------
def test_harmonic_schedule_values():
    s = harmonic_schedule(3, 2.0)
    np.testing.assert_allclose(s(np.array([0, 3, 4, 7])), [1.0, 1.0, 1 / 1.5, 1 / 3.0])
    with pytest.raises(ValueError, match="tau"):
        harmonic_schedule(1, 0.0)
    with pytest.raises(ValueError, match="lock_in_after"):
        harmonic_schedule(-1, 1.0)


def test_scheduled_step_is_the_core_gradient_step_times_the_schedule():
    rng = np.random.default_rng(1)
    pos = rng.normal(size=(5, 3))
    st = SixPointStencil()
    delta = np.ones((5, 3))
    samples = pos[:, None] + st.offsets(delta)
    vals = gaussian_psf(samples)
    rule = lock_in_step(0.8, lock_in_after=1, tau=1.0)
    rule.reset(5)
    core = GradientStep(0.8)
    core.reset(5)
    ref = core.step(pos, samples, vals, st, delta)
    np.testing.assert_allclose(rule.step(pos, samples, vals, st, delta), ref)  # t = 0
    np.testing.assert_allclose(rule.step(pos, samples, vals, st, delta), ref)  # t = 1
    np.testing.assert_allclose(rule.step(pos, samples, vals, st, delta), ref / 2)  # t = 2
    assert isinstance(rule, ScheduledGradientStep)


def test_lock_in_beats_constant_lambda_at_snr_2():
    """At SNR 2 the constant step settles at ~90 % in zone; the anneal keeps improving."""
    n, snr = 600, 2.0
    starts = random_starts(n, 1.01, np.random.default_rng(2))
    m = make_method("paper", Knowledge(snr=snr))
    tau = math.exp(m.delta**2 / 2) / m.rule.learning_rate
    const = run_focus(Focuser(starts, delta=m.delta, rule=GradientStep(m.rule.learning_rate)),
                      GaussianNoise(snr), 40, np.random.default_rng(3))
    lock = run_focus(Focuser(starts, delta=m.delta,
                             rule=lock_in_step(m.rule.learning_rate, 6, tau)),
                     GaussianNoise(snr), 40, np.random.default_rng(3))
    p_const = ZONE.contains(const.offsets[-1]).mean()
    p_lock = ZONE.contains(lock.offsets[-1]).mean()
    # binomial standard error <= 0.02 each; require a 3-sigma improvement
    assert p_lock - p_const > 3 * math.sqrt(2) * 0.013
    assert p_lock > 0.95


# -- shot noise --------------------------------------------------------------------------------
def test_shot_noise_level_is_the_mean_sample_variance():
    n, b, d, r = 20.0, 2.0, 1.0, 0.44
    g = np.exp(-0.5 * (r**2 + d**2)) * np.array(
        [np.exp(r * d), np.exp(-r * d), 1, 1, 1, 1])
    expected = math.sqrt(np.mean((n * g + b) / n**2))
    assert shot_noise_level(d, n, b, r) == pytest.approx(expected, rel=1e-12)


def test_shot_noise_parameters_maximise_the_attraction():
    opt = shot_noise_parameters(10.0, 1.0)
    r = ZONE.radius
    for d in (0.6, 0.9, 1.3, 1.8):
        snr = 1.0 / shot_noise_level(d, 10.0, 1.0, r)
        for lam in (0.2, 0.5, 1.0):
            assert -resultant_force(r, lam, d, snr) <= opt.attraction + 1e-9
    assert opt.attraction > 0


# -- maximum-likelihood step ------------------------------------------------------------------
@pytest.mark.parametrize("stencil", [TetrahedralStencil(), SixPointStencil()])
def test_ml_step_finds_a_noiseless_emitter(stencil):
    starts = np.array([[1.0, 0.0, 0.0], [0.3, -0.8, 0.5], [-0.6, 0.6, -0.6], [0.0, 0.0, 1.5]])
    rule = MaximumLikelihoodStep(snr=1e6, fit_amplitude=True)
    f = Focuser(starts, delta=1.0, stencil=stencil, rule=rule)
    runs = run_focus(f, GaussianNoise(np.inf), 6, np.random.default_rng(0),
                     brightness=lambda i, r: np.full(4, 0.5))
    np.testing.assert_allclose(runs.offsets[-1], 0.0, atol=1e-4)
    np.testing.assert_allclose(rule.amplitude, 0.5, rtol=1e-3)


def test_ml_step_batch_equals_single_runs():
    starts = random_starts(3, 1.01, np.random.default_rng(4))
    batch = MaximumLikelihoodStep(snr=5.0)
    fb = Focuser(starts, delta=1.0, stencil=TetrahedralStencil(), rule=batch)
    rng = np.random.default_rng(5)
    draws = [rng.standard_normal((3, 4)) / 5.0 for _ in range(5)]
    for d in draws:
        fb.tell(gaussian_psf(fb.ask()) + d)
    for i in range(3):
        single = Focuser(starts[i], delta=1.0, stencil=TetrahedralStencil(),
                         rule=MaximumLikelihoodStep(snr=5.0))
        for d in draws:
            single.tell(gaussian_psf(single.ask()) + d[i:i + 1])
        np.testing.assert_allclose(single.position[0], fb.position[i], atol=1e-10)


def test_ml_step_with_poisson_weights_converges():
    n = 400
    starts = random_starts(n, 1.01, np.random.default_rng(6))
    m = make_method("ml-placed", Knowledge(photons=30.0, background=3.0))
    runs = run_focus(Focuser(starts, delta=m.delta, stencil=m.stencil, rule=m.rule),
                     PoissonNoise(30.0, 3.0), 48 // m.stencil.n_points, np.random.default_rng(7))
    assert ZONE.contains(runs.offsets[-1]).mean() >= 0.97  # 48 measurements (fix95 ~ 21)


def test_ml_step_measures_an_emitters_flicker_near_its_peak():
    """Poisson counts (700 photons at the peak) whose brightness fluctuates by 17.5 % per
    sample: after 40 samples the fitted step's ``flicker`` is that within its sampling error
    (~ sqrt(2 / n) relative on the variance, n the samples near the peak); a steady emitter's
    is near 0; a step that assumes its noise model has none."""
    n, photons = 600, 700.0
    rng = np.random.default_rng(8)
    starts = rng.normal(0.0, 0.3, (n, 3))
    for flicker in (0.175, 0.0):
        m = make_method("ml-placed", Knowledge(photons=photons, background=0.0,
                                               amplitude_sd=1.0))
        f = Focuser(starts, delta=m.delta, stencil=m.stencil, rule=m.rule)
        for _ in range(40):  # one sample per iteration
            x = f.ask()
            lam = photons * gaussian_psf(x) * np.maximum(
                0.0, 1.0 + flicker * rng.standard_normal(x.shape[:2]))
            f.tell(rng.poisson(lam) / photons)
        est, k = m.flicker, m.flicker_samples
        assert np.median(k) >= 10
        tolerance = 3.0 * flicker * math.sqrt(2.0 / np.median(k)) / math.sqrt(n) + 0.02
        assert abs(np.sqrt(np.mean(est**2)) - flicker) <= max(tolerance, 0.03)
    assert make_method("ml-placed", Knowledge(photons=photons, background=0.0)).flicker is not None
    assert MaximumLikelihoodStep(snr=5.0).flicker is None


def test_ml_step_validation():
    with pytest.raises(ValueError, match="exactly one"):
        MaximumLikelihoodStep()
    with pytest.raises(ValueError, match="snr"):
        MaximumLikelihoodStep(snr=-1.0)
    with pytest.raises(ValueError, match="window"):
        MaximumLikelihoodStep(snr=5.0, window=2)
    with pytest.raises(ValueError, match="refine_iterations"):
        MaximumLikelihoodStep(snr=5.0, refine_iterations=0)


# -- the default and its acceptance figures (small N, bounds from the binomial error) --------
def _stay_fraction(runs, iteration):
    inside = ZONE.contains(runs.offsets)
    return inside[iteration:].all(axis=0).mean()


KNOWN = dict(amplitude_known=True, start_distance=1.01, start_distance_sd=0.15)


def _run_method(m, starts, noise, measurements, seed):
    f = Focuser(starts, delta=m.delta, stencil=m.stencil, rule=m.rule)
    return run_focus(f, noise, measurements // m.stencil.n_points, np.random.default_rng(seed))


def test_default_at_snr_20_stays_in_zone_from_six_measurements():
    n = 400
    starts = random_starts(n, 1.01, np.random.default_rng(8))
    m = make_method("ml-placed", Knowledge(snr=20.0, **KNOWN))
    assert m.stencil.n_points == 1
    runs = _run_method(m, starts, GaussianNoise(20.0), 12, 9)
    assert _stay_fraction(runs, 6) >= 0.97  # benchmark: fix95 = 4-5 (100 % from 6)


def test_default_at_snr_5_settles_within_16_measurements_and_beats_the_paper():
    n = 1000
    starts = random_starts(n, 1.01, np.random.default_rng(10))
    ml = _run_method(make_method("ml-placed", Knowledge(snr=5.0, **KNOWN)), starts,
                     GaussianNoise(5.0), 40, 11)
    paper = _run_method(make_method("paper", Knowledge(snr=5.0)), starts, GaussianNoise(5.0),
                        42, 11)
    # measured on 2000-run batches: 95-96 % stay from 16 on (fix95 15-16); binomial standard
    # error 0.7 % at n = 1000, so >= 93 % is a 3-sigma floor
    assert _stay_fraction(ml, 16) >= 0.93
    assert _stay_fraction(ml, 24) >= 0.98
    assert _stay_fraction(ml, 24) > _stay_fraction(paper, 4) + 0.05  # paper at 24 measurements


def test_placed_ml_method_picks_points_and_validates():
    assert make_method("ml-placed", Knowledge(snr=SINGLE_POINT_SNR + 0.1)).stencil.n_points == 1
    assert make_method("ml-placed", Knowledge(snr=SINGLE_POINT_SNR - 0.1)).stencil.n_points == 6
    low = Knowledge(photons=1.0, background=0.1)  # SNR 0.95
    assert make_method("ml-placed", low).stencil.n_points == 6
    assert make_method("ml-placed", Knowledge(snr=5.0), points=4).stencil.n_points == 4
    m = make_method("ml-placed", Knowledge(snr=5.0, **KNOWN))
    assert m.rule.start_distance == 1.01 and not m.rule.fit_amplitude
    assert make_method("ml-placed", Knowledge(snr=5.0)).rule.start_distance is None
    with pytest.raises(ValueError, match="exactly one"):
        make_method("ml-placed", Knowledge())
    with pytest.raises(ValueError, match="start_distance"):
        make_method("ml-placed", Knowledge(snr=5.0, start_distance=0.0))


# -- cycling stencil and the placed ML step ------------------------------------------------------
def test_cycling_stencil_walks_its_cycle():
    st = CyclingStencil(1, "axes")
    d = np.full((1, 3), 0.5)
    got = [st.offsets(d)[0, 0] for _ in range(7)]
    expected = 0.5 * np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [-1, 0, 0], [0, -1, 0],
                               [0, 0, -1], [1, 0, 0]])
    np.testing.assert_allclose(got, expected)
    cube = CyclingStencil(4, "cube")
    v = cube.offsets(np.ones((1, 3)))[0]
    np.testing.assert_allclose(v.T @ v, 4.0 / 3.0 * np.eye(3), atol=1e-14)
    st.reset()
    np.testing.assert_allclose(st.offsets(d)[0, 0], [0.5, 0, 0])
    with pytest.raises(ValueError, match="points"):
        CyclingStencil(0)
    with pytest.raises(ValueError, match="cycle"):
        CyclingStencil(1, "spiral")


def test_cycling_pair_gradient_is_the_central_difference():
    st = CyclingStencil(2, "pairs")
    delta = np.array([[0.5, 1.0, 2.0]])
    grad = np.array([0.3, -1.2, 0.7])
    for axis in range(3):
        off = st.offsets(delta)
        values = 5.0 + off[0] @ grad
        expected = np.zeros(3)
        expected[axis] = grad[axis]
        np.testing.assert_allclose(st.gradient(values[None], delta)[0], expected, atol=1e-12)


def test_placed_step_samples_around_its_estimate():
    starts = random_starts(5, 1.01, np.random.default_rng(12))
    rule = PlacedMaximumLikelihoodStep(snr=5.0, fit_amplitude=False, points=1, max_step=50.0)
    f = Focuser(starts, delta=1.0, stencil=RulePlacedStencil(rule), rule=rule)
    rng = np.random.default_rng(13)
    for i in range(8):
        x = f.ask()
        if i:
            # sample = estimate + delta e_j, the axes cycle continuing from iteration 0
            direction = CyclingStencil(1, "axes").directions(i)[0]
            np.testing.assert_allclose(x[:, 0], rule.estimate + direction, atol=1e-12)
        f.tell(gaussian_psf(x) + rng.standard_normal((5, 1)) / 5.0)
        np.testing.assert_allclose(f.position, rule.estimate, atol=1e-12)  # no cap, no keep


def test_placed_step_keeps_a_confident_focus():
    starts = random_starts(200, 1.01, np.random.default_rng(14))
    rule = PlacedMaximumLikelihoodStep(snr=20.0, fit_amplitude=False, points=1,
                                       keep_probability=0.97)
    f = Focuser(starts, delta=1.0, stencil=RulePlacedStencil(rule), rule=rule)
    rng = np.random.default_rng(15)
    kept_moves = []
    for _ in range(20):
        f.tell(gaussian_psf(f.ask()) + rng.standard_normal((200, 1)) / 20.0)
        kept = rule.p_in_zone >= 0.97
        kept_moves.append(np.abs(f.last_step[kept]).max(initial=0.0))
    assert max(kept_moves) == 0.0
    # the keep decision is calibrated: of the runs kept at >= 97 % posterior probability, the
    # share truly in the zone is >= 97 % minus 3 binomial standard errors
    kept = rule.p_in_zone >= 0.97
    n_kept = int(kept.sum())
    assert n_kept >= 150
    inside = ZONE.contains(f.position)
    assert inside[kept].mean() >= 0.97 - 3 * math.sqrt(0.97 * 0.03 / n_kept)
    assert inside.mean() >= 0.99
    with pytest.raises(ValueError, match="keep_probability"):
        PlacedMaximumLikelihoodStep(snr=5.0, keep_probability=1.0)
    with pytest.raises(ValueError, match="placement"):
        PlacedMaximumLikelihoodStep(snr=5.0, placement="random")


def test_start_shell_prior_adds_radial_information_and_keeps_exact_fits():
    starts = np.array([[1.01, 0.0, 0.0], [0.0, -1.01, 0.0]])
    rule = MaximumLikelihoodStep(snr=1e6, fit_amplitude=False, start_distance=1.01,
                                 start_distance_sd=0.15)
    f = Focuser(starts, delta=1.0, stencil=SixPointStencil(), rule=rule)
    run_focus(f, GaussianNoise(np.inf), 5, np.random.default_rng(0))
    np.testing.assert_allclose(f.position, 0.0, atol=1e-3)
    placed = PlacedMaximumLikelihoodStep(snr=5.0, fit_amplitude=False, start_distance=1.01,
                                         start_distance_sd=0.15)
    fr = Focuser(starts, delta=1.0, stencil=RulePlacedStencil(placed), rule=placed)
    fr.tell(gaussian_psf(fr.ask()))
    with_shell = placed.fisher()
    placed.start_distance = None
    extra = with_shell - placed.fisher()
    radial = (placed.estimate - starts) / np.linalg.norm(placed.estimate - starts, axis=1,
                                                         keepdims=True)
    expected = radial[:, :, None] * radial[:, None, :] / 0.15**2
    np.testing.assert_allclose(extra, expected, rtol=1e-6, atol=1e-6)


# -- Cramér-Rao bound --------------------------------------------------------------------------
def test_crb_predicts_the_in_zone_share_of_an_efficient_estimator():
    """K samples at the emitter +- 1 sigma along the axes (K/3 per axis, J_max each) and a
    prior-free ML fit: the share of estimates in the zone approaches the bound's prediction
    chi2_3.cdf(r_eps^2 K J_max / 3) from below (Monte-Carlo, 4000 runs), and K_CR is where
    that prediction reaches 95 %."""
    from scipy import stats

    snr, k, n = 5.0, 24, 4000
    axes = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [-1, 0, 0], [0, -1, 0], [0, 0, -1.0]])
    rng = np.random.default_rng(31)
    rule = MaximumLikelihoodStep(snr=snr, fit_amplitude=False, prior_sigma=1e3, iterations=8)
    rule.reset(n)
    for i in range(k):
        x = np.repeat(axes[i % 6][None, None, :], n, axis=0)
        y = gaussian_psf(x) + rng.standard_normal((n, 1)) / snr
        rule.step(np.zeros((n, 3)), x, y, None, np.ones((n, 3)))
    share = ZONE.contains(rule.estimate).mean()
    j_max = max_information_per_sample(snr=snr)[0]
    predicted = stats.chi2.cdf(ZONE.radius**2 * k * j_max / 3, 3)
    se = math.sqrt(predicted * (1 - predicted) / n)
    assert predicted - 0.03 <= share <= predicted + 3 * se
    k_cr = crb_measurements(snr=snr)
    assert stats.chi2.cdf(ZONE.radius**2 * k_cr * j_max / 3, 3) == pytest.approx(0.95)
    # the bound scales as 1 / SNR^2 (Gaussian noise) and 1 / N (shot noise), floor 3
    assert crb_measurements(snr=1.0) / crb_measurements(snr=2.0) == pytest.approx(4.0)
    assert crb_measurements(photons=10.0) / crb_measurements(photons=20.0) == pytest.approx(2.0)
    assert crb_measurements(snr=100.0) == 3.0
    assert crb_measurements(photons=10.0, background=1.0) > crb_measurements(photons=10.0)


def test_single_sample_information_peaks_where_stated():
    rho = np.linspace(0.01, 4, 4000)
    u = np.stack([rho, 0 * rho, 0 * rho], axis=1)
    j = information_per_sample(u, snr=3.0)
    assert rho[np.argmax(j)] == pytest.approx(1.0, abs=2e-3)
    assert max_information_per_sample(snr=3.0)[0] == pytest.approx(j.max(), rel=1e-5)
    jp, best = max_information_per_sample(photons=10.0)
    assert best == pytest.approx(math.sqrt(2), abs=1e-4)
    assert jp == pytest.approx(20 / math.e, rel=1e-6)
    with pytest.raises(ValueError, match="probability"):
        crb_measurements(snr=1.0, probability=1.5)
