"""The batched ask/tell focuser, its stencil, the target zone and Calibration."""

import numpy as np
import pytest

from find_plugin.bench.montecarlo import random_starts, run_focus
from find_plugin.bench.noise import GaussianNoise, PoissonNoise
from find_plugin.core import (
    PAPER_SIGMA_UM,
    Calibration,
    Focuser,
    SixPointStencil,
    TargetZone,
    gaussian_psf,
)


def test_six_point_stencil_geometry():
    delta = np.array([[1.0, 0.5, 2.0]])
    offsets = SixPointStencil().offsets(delta)[0]
    assert offsets.shape == (6, 3)
    # pairs are opposite, along one axis each, of length delta_j
    np.testing.assert_allclose(offsets[0::2], -offsets[1::2])
    np.testing.assert_allclose(np.abs(offsets[0::2]), np.diag([1.0, 0.5, 2.0]))


def test_ask_returns_positions_around_centre():
    f = Focuser([[1.0, 2.0, 3.0], [0.0, 0.0, 0.0]], delta=0.5, learning_rate=1)
    samples = f.ask()
    assert samples.shape == (2, 6, 3)
    np.testing.assert_allclose(samples.mean(axis=1), f.position)
    np.testing.assert_allclose(np.linalg.norm(samples - f.position[:, None], axis=2), 0.5)


def test_tell_applies_the_paper_update():
    lam, delta = 1.3, 0.8
    f = Focuser([0.2, -0.1, 0.4], delta=delta, learning_rate=lam)
    f.ask()
    s = np.array([[0.9, 0.5, 0.3, 0.7, 0.2, 0.6]])
    step = f.tell(s)
    expected = lam / (2 * delta) * np.array([0.9 - 0.5, 0.3 - 0.7, 0.2 - 0.6])
    np.testing.assert_allclose(step[0], expected)
    np.testing.assert_allclose(f.position[0], [0.2, -0.1, 0.4] + expected)
    assert f.iteration == 1
    assert f.trajectory.shape == (2, 1, 3)


def test_step_cap_shortens_along_the_same_direction():
    f = Focuser([0, 0, 0], delta=1, learning_rate=10, max_step=0.1,
                step_scale=(0.12, 0.10, 0.37))
    f.ask()
    step = f.tell(np.array([[1.0, 0.0, 0.5, 0.0, 0.0, 0.0]]))[0]
    assert np.linalg.norm(step * [0.12, 0.10, 0.37]) == pytest.approx(0.1)
    assert step[0] / step[1] == pytest.approx(2.0)


@pytest.mark.parametrize("sigma", [(0.1, 0.1, 0.1), PAPER_SIGMA_UM, (0.3, 0.05, 0.8)])
@pytest.mark.parametrize("start_um", [(0.1, -0.05, 0.3), (-0.1, 0.08, -0.25)])
def test_converges_on_noiseless_gaussian_in_physical_units(sigma, start_um):
    cal = Calibration(sigma_um=sigma, peak_rate_cps=1e5, background_cps=2e3)
    emitter_um = np.array([10.0, 20.0, 30.0])
    origin = emitter_um + np.array(start_um)
    f = Focuser(np.zeros(3), delta=1.03, learning_rate=1.5)
    for _ in range(40):
        samples_um = origin + cal.to_um(f.ask())
        rate = cal.rate_cps(gaussian_psf(cal.to_normalised(samples_um - emitter_um)))
        f.tell(cal.normalise_rate(rate))
    final_um = origin + cal.to_um(f.position[0])
    np.testing.assert_allclose(final_um, emitter_um, atol=0.01 * min(sigma))


def test_batch_equals_single_runs_with_the_same_noise():
    rng = np.random.default_rng(3)
    n, iterations = 5, 12
    starts = random_starts(n, 1.2, rng)
    noise = rng.normal(0, 0.2, (iterations, n, 6))
    batch = Focuser(starts, delta=1.03, learning_rate=0.9)
    for i in range(iterations):
        batch.tell(gaussian_psf(batch.ask()) + noise[i])
    for k in range(n):
        single = Focuser(starts[k], delta=1.03, learning_rate=0.9)
        for i in range(iterations):
            single.tell(gaussian_psf(single.ask()) + noise[i, k:k + 1])
        np.testing.assert_array_equal(single.trajectory[:, 0], batch.trajectory[:, k])


def test_monte_carlo_is_reproducible_with_a_seed():
    def run(seed):
        rng = np.random.default_rng(seed)
        f = Focuser(random_starts(50, 1.01, rng), delta=1.03, learning_rate=0.94)
        return run_focus(f, PoissonNoise(30, 3), 20, rng).offsets

    np.testing.assert_array_equal(run(11), run(11))
    assert not np.array_equal(run(11), run(12))


def test_target_zone_t_focus_and_success():
    zone = TargetZone(0.1)
    assert zone.radius == pytest.approx(np.sqrt(0.2))
    # run 0 enters at iteration 2 and stays; run 1 enters at 1 then leaves far; run 2 never
    traj = np.zeros((5, 3, 3))
    traj[:, 0, 0] = [1.0, 0.8, 0.3, 0.1, 0.0]
    traj[:, 1, 0] = [1.0, 0.2, 1.5, 2.0, 2.0]
    traj[:, 2, 0] = [2.0, 2.0, 2.0, 2.0, 2.0]
    np.testing.assert_array_equal(zone.t_focus(traj), [2, 1, -1])
    np.testing.assert_array_equal(zone.success(traj), [True, False, False])


def test_calibration_round_trips_and_paper_learning_rate():
    cal = Calibration(sigma_um=PAPER_SIGMA_UM, peak_rate_cps=200e3, background_cps=1e3,
                      dwell_s=2e-3)
    pos = np.array([[1.0, -2.0, 3.0], [0.5, 0.5, 0.5]])
    np.testing.assert_allclose(cal.to_um(cal.to_normalised(pos)), pos)
    rate = np.array([1e3, 50e3, 201e3])
    np.testing.assert_allclose(cal.rate_cps(cal.normalise_rate(rate)), rate)
    assert cal.normalise_rate(201e3) == pytest.approx(1.0)
    # paper: lambda 1.48, sigma 0.1 um, I_max 200 kcps -> 7.4e-8
    assert cal.experimental_learning_rate(1.48) == pytest.approx(7.4e-8)
    assert cal.learning_rate_from_experimental(7.4e-8) == pytest.approx(1.48)
    assert cal.photons_at_peak == pytest.approx(400)


def test_isotropic_parameters_equal_one_physical_step():
    cal = Calibration(sigma_um=PAPER_SIGMA_UM, peak_rate_cps=200e3)
    delta, lam = cal.isotropic_parameters(1.0, 1.48)
    np.testing.assert_allclose(cal.delta_um(delta), 0.1)  # one 0.1 um step on every axis
    # the physical displacement per unit intensity difference is the same on every axis
    f = Focuser(np.zeros(3), delta=delta, learning_rate=lam)
    f.ask()
    step_um = cal.to_um(f.tell(np.array([[1.0, 0, 1.0, 0, 1.0, 0]])))[0]
    np.testing.assert_allclose(step_um, step_um[1])


@pytest.mark.parametrize("kwargs,name", [
    ({"delta": 0}, "delta"), ({"delta": -1}, "delta"), ({"learning_rate": 0}, "learning_rate"),
    ({"learning_rate": float("nan")}, "learning_rate"), ({"max_step": -0.1}, "max_step"),
    ({"start": [0, 0]}, "start"), ({"start": [[0, 0, float("nan")]]}, "start"),
    ({"delta": [1, 2]}, "delta"),
])
def test_bad_focuser_arguments_name_the_argument(kwargs, name):
    args = {"start": [0.0, 0.0, 0.0], **kwargs}
    with pytest.raises(ValueError, match=name):
        Focuser(**args)


def test_bad_tell_values():
    f = Focuser(np.zeros((2, 3)))
    with pytest.raises(RuntimeError):
        f.tell(np.zeros((2, 6)))
    f.ask()
    with pytest.raises(ValueError, match="values"):
        f.tell(np.zeros((3, 6)))
    with pytest.raises(ValueError, match="values"):
        f.tell(np.full((2, 6), np.nan))


@pytest.mark.parametrize("kwargs,name", [
    ({"sigma_um": (0.1, 0.1)}, "sigma_um"), ({"sigma_um": (0.1, 0, 0.3)}, "sigma_um"),
    ({"peak_rate_cps": 0}, "peak_rate_cps"), ({"background_cps": -1}, "background_cps"),
    ({"dwell_s": 0}, "dwell_s"), ({"peak_rate_cps": float("nan")}, "peak_rate_cps"),
])
def test_bad_calibration_names_the_field(kwargs, name):
    with pytest.raises(ValueError, match=name):
        Calibration(**kwargs)


def test_noise_models_validate_and_have_the_right_statistics():
    with pytest.raises(ValueError, match="snr"):
        GaussianNoise(0)
    with pytest.raises(ValueError, match="photons"):
        PoissonNoise(-1)
    rng = np.random.default_rng(5)
    g = np.full((20000, 6), 0.5)
    s = GaussianNoise(4).measure(g, rng)
    assert s.mean() == pytest.approx(0.5, abs=4 * 0.25 / np.sqrt(s.size))
    assert s.std() == pytest.approx(0.25, rel=0.02)
    p = PoissonNoise(20, 5).measure(g, rng)
    assert p.mean() == pytest.approx(0.5, abs=4 * np.sqrt(15) / 20 / np.sqrt(p.size))
    assert p.var() == pytest.approx((20 * 0.5 + 5) / 400, rel=0.03)


def test_a_rule_can_plan_its_own_samples_independent_of_the_step_cap():
    class Planner:
        """Samples around a fixed point and always asks for a long step."""

        def reset(self, n_runs):
            self.planned = None

        def step(self, position, samples, values, stencil, delta):
            self.planned = np.full((position.shape[0], 6, 3), 0.25)
            return np.full_like(position, 5.0)

        def sample_positions(self, position, delta):
            return self.planned

    f = Focuser(np.zeros((2, 3)), delta=1.0, rule=Planner(), max_step=0.1)
    first = f.ask()  # nothing planned yet: the stencil around the start
    np.testing.assert_allclose(first, SixPointStencil().offsets(np.ones((2, 3))))
    f.tell(np.zeros((2, 6)))
    assert np.linalg.norm(f.position[0]) == pytest.approx(0.1)  # the step was capped ...
    np.testing.assert_allclose(f.ask(), 0.25)  # ... but the planned samples are not shifted
