"""Auto-calibration: the measured SNR and the default's noise
model, limits named right, wide axial PSFs, and the measured profiles' shape (asymmetry,
misfit) with thresholds that a Gaussian PSF at the same counts does not trigger."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from find_plugin.core import Calibration
from find_plugin.core.parameters import resolve_parameters, takes_snr
from find_plugin.core.profile import ASYMMETRY_FLOOR, analyse_profile, misfit_limit
from find_plugin.hardware import open_hardware
from find_plugin.loops.autocalibrate import AutoCalibrationError, autocalibrate_detailed
from find_plugin.loops.options import AutoCalibrationOptions
from find_plugin.loops.safety import SafeStage
from find_plugin.procedures.focus import FocusProcedure
from find_plugin.procedures.headless import run_headless
from find_plugin.sim.optics import GaussianPSF
from find_plugin.sim.scenarios import make_scenario, scenario_calibration

EMITTER = np.array([50.0, 40.0, 30.0])
SIGMA = np.array([0.12, 0.10, 0.37])


class Stage:
    """Ideal stage: moves instantly, 0..100 µm travel on every axis."""

    def __init__(self, start_um) -> None:
        self._pos = np.asarray(start_um, dtype=float).copy()

    def position_um(self):
        return self._pos.copy()

    target_um = position_um

    def limits_um(self):
        return np.zeros(3), np.full(3, 100.0)

    def move_to_um(self, position_um):
        self._pos = np.asarray(position_um, dtype=float).copy()

    def wait_on_target(self, timeout_s, should_stop=None):
        return True

    def servo_on(self):
        return True

    def halt(self):
        pass

    def close(self):
        pass


class Counter:
    """Poisson counts of one emitter whose axial profile has the sigma ``below`` under its peak
    and ``above`` over it (a Gaussian when they are equal), separable from the lateral one."""

    def __init__(self, stage, sigma=SIGMA, peak=200e3, bg=5e3, seed=0, below=None, above=None,
                 emitter=EMITTER) -> None:
        self.stage, self.sigma, self.peak, self.bg = stage, np.asarray(sigma, float), peak, bg
        self.below = self.sigma[2] if below is None else below
        self.above = self.sigma[2] if above is None else above
        self.emitter = np.asarray(emitter, dtype=float)
        self.rng = np.random.default_rng(seed)

    def _mean(self):
        d = self.stage.position_um() - self.emitter
        sz = self.below if d[2] < 0 else self.above
        u = d / np.array([self.sigma[0], self.sigma[1], sz])
        return self.peak * np.exp(-0.5 * u @ u) + self.bg

    def rate_cps(self, dwell_s):
        return self.rng.poisson(self._mean() * dwell_s) / dwell_s

    def counts(self, dwell_s):
        return int(self.rng.poisson(self._mean() * dwell_s))

    def trace_cps(self, n, dwell_s):
        return self.rng.poisson(self._mean() * dwell_s, size=n) / dwell_s

    def achieved_dwell_s(self, dwell_s):
        return dwell_s

    def close(self):
        pass


def _start(seed, sigma=SIGMA):
    """One sigma off the emitter in a random direction (as the simulator's scenarios start)."""
    u = np.random.default_rng([seed, 7]).standard_normal(3)
    return EMITTER + sigma * u / np.linalg.norm(u)


def _boxed(stage, half=2.0):
    p = stage.position_um()
    return SafeStage(stage, box_lower_um=p - half, box_upper_um=p + half, max_step_um=10.0)


# -- 1. the measured SNR does not switch the default's noise model ---------------------------
def test_a_measured_snr_reaches_only_the_methods_that_take_an_snr():
    cal = Calibration(peak_rate_cps=150e3, background_cps=2e3, dwell_s=2e-3)
    default = resolve_parameters(cal, "ml-placed", measured_snr=11.0)
    assert default.knowledge.snr is None  # Poisson counts of the measured calibration
    assert default.knowledge.photons == pytest.approx(cal.photons_at_peak)
    assert default.knowledge.background == pytest.approx(cal.background_cps * cal.dwell_s)
    assert default.snr == pytest.approx(cal.shot_noise_snr)
    paper = resolve_parameters(cal, "paper", measured_snr=11.0)
    assert paper.knowledge.snr == 11.0 and paper.snr == 11.0
    # a tracker acquiring with the default from FiND-6's parameters: photon counts again
    acquire = paper.with_method("ml-placed", cal)
    assert acquire.knowledge.snr is None and acquire.knowledge.photons == pytest.approx(300.0)
    assert paper.with_method("paper", cal).knowledge.snr == 11.0
    assert not takes_snr("shot-noise") and not takes_snr("kalman") and takes_snr("lock-in")
    assert resolve_parameters(cal, "shot-noise", measured_snr=11.0).knowledge.photons == 300.0
    # an SNR the user gives is still the paper's additive model, and wins over a measured one
    assert resolve_parameters(cal, "ml-placed", snr=5.0, measured_snr=11.0).knowledge.snr == 5.0


def test_after_auto_calibration_fi_nd_6_gets_the_measured_snr_and_the_csv_the_profiles(
        tmp_path):
    proc = FocusProcedure(method="paper", auto_calibrate_first=True, seed=4, max_iterations=2)
    path = run_headless(proc, tmp_path, progress=False)
    params = proc.run_parameters()
    assert params.knowledge.snr == pytest.approx(proc.auto_snr)
    assert proc.snr_used == pytest.approx(proc.auto_snr)
    text = path.read_text(encoding="utf-8")
    assert "PSF profile: x: peak" in text and "the Gaussian model fits every profile" in text
    assert "[auto-calibration]" in text
    result = proc.auto_result
    assert result.gaussian_fits and len(result.profiles) == 3


# -- 2. the limit that stops a scan is named, with what to change ----------------------------
def test_a_wide_axial_psf_in_a_small_box_names_the_bounding_box_and_the_flag():
    sigma = np.array([0.12, 0.10, 1.0])
    stage = Stage(EMITTER + [0.0, 0.0, 0.6])
    with pytest.raises(AutoCalibrationError) as info:
        autocalibrate_detailed(_boxed(stage, 1.0), Counter(stage, sigma, seed=1),
                               AutoCalibrationOptions(dwell_s=1e-3, sigma_guess_um=sigma))
    err = info.value
    assert err.axis == "z" and err.limit == "bounding box"
    text = str(err)
    assert "the bounding box ends at" in text and "--box" in text and "at least" in text
    assert "travel" not in text


def test_an_emitter_at_the_end_of_the_travel_names_the_travel():
    emitter = np.array([50.0, 40.0, 0.2])
    stage = Stage(emitter)
    with pytest.raises(AutoCalibrationError) as info:
        autocalibrate_detailed(stage, Counter(stage, seed=2, emitter=emitter),
                               AutoCalibrationOptions(dwell_s=1e-3))
    assert info.value.axis == "z" and info.value.limit == "travel"
    assert "the travel ends at 0.000 µm" in str(info.value)
    assert "bounding box" not in str(info.value)


# -- 3. sigma_z near 1 µm ----------------------------------------------------------------------
@pytest.mark.parametrize("guess_z", [0.37, 1.0])
def test_sigma_z_of_one_micron_is_calibrated_inside_the_default_box(guess_z):
    sigma = np.array([0.12, 0.10, 1.0])
    for seed in range(4):
        stage = Stage(_start(seed, sigma))
        res = autocalibrate_detailed(_boxed(stage), Counter(stage, sigma, seed=seed),
                                     AutoCalibrationOptions(
                                         dwell_s=1e-3, sigma_guess_um=(0.12, 0.10, guess_z)))
        np.testing.assert_allclose(res.calibration.sigma, sigma, rtol=0.10)
        assert np.all(np.abs(res.focus_um - EMITTER) <= 0.1 * sigma + 0.02), res.focus_um
        assert res.gaussian_fits, res.model_mismatch


def test_sigma_z_of_one_micron_through_the_simulated_drivers():
    """A Gaussian scenario whose sigma_z is 1.0 µm, through the E-727 / SR400 emulators, in the
    focus procedure's default 2 µm box, starting from the paper's sigma as the guess."""
    for seed in (0, 1):
        scenario = make_scenario("default", seed, psf=GaussianPSF((0.12, 0.10, 1.0)))
        hw = open_hardware(scenario=scenario, seed=seed)
        try:
            res = autocalibrate_detailed(_boxed(hw.stage), hw.counter, AutoCalibrationOptions(
                dwell_s=2e-3, sigma_guess_um=(0.12, 0.10, 0.37)))
        finally:
            hw.close()
        np.testing.assert_allclose(res.calibration.sigma, (0.12, 0.10, 1.0), rtol=0.10)
        assert res.calibration.peak_rate_cps == pytest.approx(
            scenario_calibration(scenario).peak_rate_cps, rel=0.10)
        assert res.gaussian_fits, res.model_mismatch


# -- 4. the profiles ---------------------------------------------------------------------------
def test_the_line_scans_are_kept_and_their_shape_derived():
    stage = Stage(_start(3))
    res = autocalibrate_detailed(stage, Counter(stage, seed=3),
                                 AutoCalibrationOptions(dwell_s=1e-3))
    scanned = sum(p.positions.size for p in res.profiles)
    assert scanned == 19 + 19 + 31  # one scan per axis (no rescan needed here)
    for i, p in enumerate(res.profiles):
        assert p.positions.shape == p.rates.shape and np.all(np.diff(p.positions) >= 0)
        assert p.rates.max() > 100e3  # counts/s, the emitter seen
        assert p.peak == pytest.approx(EMITTER[i], abs=0.2 * SIGMA[i])
        assert p.sigma == pytest.approx(SIGMA[i], rel=0.15)
        assert p.half_max_left > 0 and p.half_max_right > 0
        assert abs(p.asymmetry) <= p.asymmetry_limit and p.chi2_red <= p.chi2_limit
    assert np.all(np.abs(res.peak_um - EMITTER) <= 0.2 * SIGMA), res.peak_um
    assert res.gaussian_fits and res.model_mismatch == ""
    assert "asymmetry" in res.profile_text() and "reduced chi-square" in res.profile_text()


def test_noiseless_profiles_give_the_exact_asymmetry():
    x = np.linspace(-1.0, 1.2, 31)
    gauss = 1e3 + 2e5 * np.exp(-0.5 * ((x - 0.1) / 0.37) ** 2)
    flat = analyse_profile(x, gauss, 1e3, dwell_s=1e3)  # practically no noise
    assert flat.asymmetry == pytest.approx(0.0, abs=1e-3) and flat.peak == pytest.approx(0.1)
    assert flat.half_max_left == pytest.approx(0.37 * np.sqrt(2 * np.log(2)), rel=1e-3)
    assert flat.asymmetry_limit == ASYMMETRY_FLOOR and flat.gaussian_fits
    s = np.where(x < 0.1, 0.28, 0.5)
    split = analyse_profile(x, 1e3 + 2e5 * np.exp(-0.5 * ((x - 0.1) / s) ** 2), 1e3, 1e3)
    assert split.asymmetry == pytest.approx((0.5 - 0.28) / (0.5 + 0.28), abs=1e-3)
    assert split.asymmetric and split.misfit and not split.gaussian_fits
    assert misfit_limit(19) == pytest.approx(stats.chi2.isf(1e-4, 16) / 16)


@pytest.mark.parametrize(("peak", "bg", "dwell", "seeds"), [
    (200e3, 5e3, 1e-3, 12),  # the default's 200 photons per dwell
    (2e6, 5e3, 1e-3, 6),  # 2000 photons: the model is tested hardest
    (30e3, 160e3, 2e-3, 6),  # the dim scenario's SNR 3
])
def test_a_gaussian_psf_at_the_same_counts_does_not_trigger_the_mismatch(peak, bg, dwell,
                                                                          seeds):
    for seed in range(seeds):
        stage = Stage(_start(100 + seed))
        res = autocalibrate_detailed(_boxed(stage), Counter(stage, peak=peak, bg=bg, seed=seed),
                                     AutoCalibrationOptions(dwell_s=dwell))
        assert res.gaussian_fits, res.model_mismatch


def test_an_asymmetric_axial_profile_is_reported():
    """sigma 0.28 µm below the peak and 0.50 µm above it: asymmetry (0.50 - 0.28) / 0.78."""
    for seed in range(4):
        stage = Stage(_start(seed))
        res = autocalibrate_detailed(_boxed(stage), Counter(stage, seed=seed, below=0.28,
                                                            above=0.50),
                                     AutoCalibrationOptions(dwell_s=1e-3))
        z = res.profiles[2]
        assert z.asymmetric and z.asymmetry == pytest.approx(0.28, abs=0.1)
        assert not res.gaussian_fits
        assert "the Gaussian model does not fit this PSF's axial (z) profile (asymmetry +0." \
            in res.model_mismatch
        assert res.profiles[0].gaussian_fits and res.profiles[1].gaussian_fits


def test_the_oil_into_water_psf_is_reported_through_the_simulated_drivers():
    """The realistic PSF of an oil objective (NA 1.4) 10 µm deep into water: its axial profile
    is asymmetric, and the auto-calibration says that the Gaussian does not fit it."""
    pytest.importorskip("psfmodels")
    for seed in (0, 2):
        scenario = make_scenario("default", seed, psf="oil-1.4-water-10um")
        hw = open_hardware(scenario=scenario, seed=seed)
        try:
            res = autocalibrate_detailed(_boxed(hw.stage), hw.counter, AutoCalibrationOptions(
                dwell_s=2e-3, sigma_guess_um=scenario_calibration(scenario).sigma_um))
        finally:
            hw.close()
        assert "axial (z) profile" in res.model_mismatch
        assert res.profiles[2].peak == pytest.approx(
            scenario.sample.peak_position_um(0, 0.0)[2], abs=0.15)
