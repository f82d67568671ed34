"""Auto-calibration against a fake Stage/Counter with Poisson counts (fixed seeds)."""

from __future__ import annotations

import numpy as np
import pytest

from find_plugin.core.fitting import fit_gaussian_line, trace_statistics
from find_plugin.instruments.interfaces import Counter, Stage
from find_plugin.loops.autocalibrate import (
    AutoCalibrationError,
    autocalibrate,
    autocalibrate_detailed,
)
from find_plugin.loops.options import AutoCalibrationOptions


class FakeStage:
    """Ideal stage: moves instantly, 0..100 µm travel on every axis."""

    def __init__(self, start_um) -> None:
        self._pos = np.asarray(start_um, dtype=float).copy()
        self.moves = 0

    def position_um(self):
        return self._pos.copy()

    def target_um(self):
        return self._pos.copy()

    def limits_um(self):
        return np.zeros(3), np.full(3, 100.0)

    def move_to_um(self, position_um):
        self._pos = np.asarray(position_um, dtype=float).copy()
        self.moves += 1

    def wait_on_target(self, timeout_s, should_stop=None):
        return True

    def servo_on(self):
        return True

    def halt(self):
        pass

    def close(self):
        pass


class FakeCounter:
    """Poisson photon counter looking at one Gaussian emitter through ``stage``."""

    def __init__(self, stage, emitter_um, sigma_um, peak_cps, background_cps, seed) -> None:
        self.stage = stage
        self.emitter = np.asarray(emitter_um, dtype=float)
        self.sigma = np.asarray(sigma_um, dtype=float)
        self.peak, self.bg = peak_cps, background_cps
        self.rng = np.random.default_rng(seed)
        self.dwell_total_s = 0.0

    def _mean_cps(self):
        u = (self.stage.position_um() - self.emitter) / self.sigma
        return self.peak * np.exp(-0.5 * u @ u) + self.bg

    def counts(self, dwell_s):
        self.dwell_total_s += dwell_s
        return int(self.rng.poisson(self._mean_cps() * dwell_s))

    def rate_cps(self, dwell_s):
        return self.counts(dwell_s) / dwell_s

    def trace_cps(self, n_periods, dwell_s):
        self.dwell_total_s += n_periods * dwell_s
        return self.rng.poisson(self._mean_cps() * dwell_s, size=n_periods) / dwell_s

    def achieved_dwell_s(self, dwell_s):
        return dwell_s

    def close(self):
        pass


SIGMA = np.array([0.12, 0.10, 0.37])
EMITTER = np.array([50.0, 40.0, 30.0])


def _setup(seed, peak=200e3, bg=5e3, start_offset_sigmas=(0.6, -0.5, 0.7), sigma=SIGMA):
    stage = FakeStage(EMITTER + np.asarray(start_offset_sigmas) * sigma)
    counter = FakeCounter(stage, EMITTER, sigma, peak, bg, seed)
    return stage, counter


def test_fakes_satisfy_the_protocols():
    stage, counter = _setup(0)
    assert isinstance(stage, Stage)
    assert isinstance(counter, Counter)


def test_recovers_parameters_within_10_percent_under_200_measurements():
    """30 seeded emitters; per-run statistical errors (about 1 % I_max, 2.5 % SNR, 3.5 % sigma)
    make a 10 % miss a ~3-sigma event, so at most 2 of 30 runs may miss any tolerance."""
    peak, bg, dwell = 200e3, 5e3, 1e-3
    n, b = peak * dwell, bg * dwell
    true_snr = n / np.sqrt(n + b)
    misses, ratios = 0, []
    for seed in range(30):
        stage, counter = _setup(seed, peak, bg)
        res = autocalibrate_detailed(stage, counter, AutoCalibrationOptions(dwell_s=dwell))
        cal = res.calibration
        assert res.measurements < 200
        assert counter.dwell_total_s / dwell < 200  # the same count from the counter's side
        assert cal.dwell_s == dwell
        np.testing.assert_allclose(res.focus_um, EMITTER, atol=0.3 * SIGMA.min())
        r = np.array([cal.peak_rate_cps / peak, res.snr / true_snr, *(cal.sigma / SIGMA)])
        ratios.append(r)
        misses += int(np.any(np.abs(r - 1) > 0.10))
    assert misses <= 2
    mean = np.mean(ratios, axis=0)  # no bias beyond 3 standard errors (~2 %)
    np.testing.assert_allclose(mean, 1.0, atol=0.02)


def test_dim_emitter_and_other_psf_are_still_recovered():
    sigma = np.array([0.15, 0.15, 0.5])
    stage, counter = _setup(3, peak=60e3, bg=2e3, sigma=sigma)
    res = autocalibrate_detailed(stage, counter, AutoCalibrationOptions(
        dwell_s=2e-3, sigma_guess_um=(0.12, 0.1, 0.37)))
    np.testing.assert_allclose(res.calibration.sigma, sigma, rtol=0.10)
    assert res.calibration.peak_rate_cps == pytest.approx(60e3, rel=0.10)


def test_autocalibrate_returns_the_core_calibration():
    stage, counter = _setup(5)
    cal = autocalibrate(stage, counter, AutoCalibrationOptions(dwell_s=1e-3))
    assert cal.sigma.shape == (3,)
    assert cal.photons_at_peak == pytest.approx(200.0, rel=0.1)


def test_no_emitter_raises_with_the_axis():
    stage, counter = _setup(1, peak=0.0)
    with pytest.raises(AutoCalibrationError) as info:
        autocalibrate(stage, counter)
    assert info.value.axis == "x"


def test_scan_outside_travel_raises():
    stage, counter = _setup(1)
    stage.move_to_um([0.05, 40.0, 30.0])
    with pytest.raises(AutoCalibrationError) as info:
        autocalibrate(stage, counter)
    assert info.value.axis == "x"


@pytest.mark.parametrize("kwargs, name", [
    (dict(dwell_s=0.0), "dwell_s"), (dict(sigma_guess_um=(0.1, 0.1)), "sigma_guess_um"),
    (dict(points_per_line=3), "points_per_line"), (dict(trace_periods=0), "trace_periods"),
])
def test_bad_arguments_name_themselves(kwargs, name):
    stage, counter = _setup(0)
    with pytest.raises(ValueError, match=name):
        autocalibrate(stage, counter, AutoCalibrationOptions(**kwargs))


def test_line_fit_recovers_a_noiseless_gaussian():
    x = np.linspace(-1, 1, 15)
    y = 3.0 + 40.0 * np.exp(-0.5 * ((x - 0.12) / 0.3) ** 2)
    fit = fit_gaussian_line(x, y)
    assert fit.centre[0] == pytest.approx(0.12, abs=1e-6)
    assert fit.sigma[0] == pytest.approx(0.3, rel=1e-6)
    assert fit.offset[0] == pytest.approx(3.0, abs=1e-5)
    fixed = fit_gaussian_line(x, y, offset=3.0)
    assert fixed.amplitude[0] == pytest.approx(40.0, rel=1e-6)


def test_trace_statistics_scales_sub_periods_to_one_dwell():
    rng = np.random.default_rng(0)
    n = 400.0  # photons per dwell at the peak, background 0
    sub = rng.poisson(n / 4, size=40000) / 0.25  # rate per dwell/4 in units of counts per dwell
    st = trace_statistics(sub, 0.0, periods_per_dwell=4)
    assert st.snr == pytest.approx(np.sqrt(n), rel=0.02)
    with pytest.raises(ValueError, match="background"):
        trace_statistics(sub, 1e9)
