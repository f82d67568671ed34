"""Realistic PSFs in the simulator: the PSF models, their cache, the Gaussian
path left bit-identical, and a vectorial PSF served through the real drivers and emulators.

The vectorial tests need the optional ``psfmodels`` library (extra ``psf``) and skip without
it; they compute their PSFs once per run into a temporary cache (the user's is not touched).
"""

from __future__ import annotations

import math
import sys
import time

import numpy as np
import pytest

from find_plugin.cli import main
from find_plugin.sim import vectorial
from find_plugin.sim.drift import Drift
from find_plugin.sim.optics import (
    PSF_PRESETS,
    GaussianPSF,
    PSFModel,
    PSFUnavailable,
    make_psf,
    psf_names,
    resolve_psf,
)
from find_plugin.sim.sample import Detector, Emitter, Sample
from find_plugin.sim.scenarios import make_scenario, scenario_calibration, with_psf

AIR = {"na": 0.95, "immersion_index": 1.0, "sample_index": 1.0}


@pytest.fixture(scope="module")
def psf_cache(tmp_path_factory):
    """Point the PSF cache at a fresh directory for this module (and skip without psfmodels)."""
    pytest.importorskip("psfmodels")
    directory = tmp_path_factory.mktemp("psf-cache")
    patch = pytest.MonkeyPatch()
    patch.setenv(vectorial.CACHE_ENV, str(directory))
    patch.setattr(vectorial, "_MEMORY", {})
    yield directory
    patch.undo()


@pytest.fixture(scope="module")
def presets(psf_cache):
    """The presets the tests use, each computed once."""
    made: dict[str, PSFModel] = {}

    def get(name: str) -> PSFModel:
        if name not in made:
            made[name] = make_psf(name)
        return made[name]
    return get


def _fwhm(x: np.ndarray, y: np.ndarray) -> float:
    """Full width at half maximum of a sampled single peak (linear interpolation)."""
    y = y / y.max()
    above = np.nonzero(y >= 0.5)[0]
    a, b = above[0], above[-1]
    lo = x[a - 1] + (0.5 - y[a - 1]) * (x[a] - x[a - 1]) / (y[a] - y[a - 1])
    hi = x[b] + (0.5 - y[b]) * (x[b + 1] - x[b]) / (y[b + 1] - y[b])
    return float(hi - lo)


def _axial(psf: PSFModel, z: np.ndarray, r: float = 0.0) -> np.ndarray:
    return psf.weights(np.column_stack([np.full_like(z, r), np.zeros_like(z), z]))


# -- the Gaussian: the default, the tests' model, unchanged ---------------------------------------
def test_gaussian_model_and_the_preset_names():
    g = GaussianPSF((0.12, 0.10, 0.37))
    assert isinstance(g, PSFModel)
    u = np.array([[0.12, 0.0, 0.0], [0.0, 0.2, 0.37], [0.0, 0.0, 0.0]])
    assert g.weights(u) == pytest.approx(np.exp([-0.5, -2.5, 0.0]), rel=1e-15)
    assert np.all(g.peak_offset_um == 0) and np.all(g.fitted_sigma_um == [0.12, 0.10, 0.37])
    names = psf_names()
    assert names[0] == "gaussian" and resolve_psf("gaussian") is None and resolve_psf(None) is None
    for name in ("air-0.8", "air-0.95", "air-0.95-cover-40um", "air-0.95-cover+20um",
                 *(f"oil-{na}-water-{d}um" for na in ("1.3", "1.4", "1.45") for d in (0, 5, 10,
                                                                                        20))):
        assert name in PSF_PRESETS
    assert len(names) == 19
    assert isinstance(make_psf("gaussian"), GaussianPSF)
    with pytest.raises(ValueError, match="unknown PSF 'nope'; choose one of gaussian, air-0.8"):
        make_psf("nope")


def _old_path_counts(sample_module=None):
    """Counts of a blinking, flickering, drifting emitter and of an indexed 80-emitter field."""
    rng = np.random.default_rng(11)
    em = [Emitter(np.array([50.0, 50.0, 50.0]), 2e5, (0.12, 0.10, 0.37), blink_off_rate_per_s=5,
                  blink_on_rate_per_s=20, flicker_rel=0.05, name="a")]
    drift = Drift(velocity_um_per_s=(0.003, 0.004, 0.0), diffusion_um_per_sqrt_s=(0.001,) * 3,
                  seed=3)
    s = Sample(em, 1000.0, Detector(technical_noise_rel=0.01), drift, seed=7, psf=None)
    single = [s.detect([50.05, 49.97, 50.2], 0.002 * k, 0.002) for k in range(8)]
    pos = rng.uniform(40, 60, (80, 3))
    pos[:, 2] = rng.uniform(49.5, 50.5, 80)
    field = [Emitter(p, float(rng.uniform(2e4, 2e5)), (0.12, 0.10, 0.37)) for p in pos]
    f = Sample(field, 1000.0, Detector(), None, seed=5)
    many = [f.detect(pos[k] + [0.05, -0.03, 0.1], 0.01 * k, 0.002) for k in range(8)]
    return single, many, f.expected_rate_cps(pos[3] + [0.02, 0.01, 0.0], 0.0), f, pos


def test_the_gaussian_path_is_bit_identical_to_before():
    """The numbers below come from sim/sample.py before PSF models existed (commit 2d562fd)."""
    single, many, rate, _, _ = _old_path_counts()
    assert single == [304, 291, 313, 290, 310, 301, 310, 1]
    assert many == [54, 77, 133, 123, 207, 300, 142, 77]
    assert rate == 80133.38853926718
    a, b = make_scenario("field", 2), make_scenario("field", 2, "gaussian")
    assert np.array_equal(a.start_um, b.start_um) and b.psf is None
    assert [a.sample.detect(a.start_um, 0.01 * k, 0.01) for k in range(5)] == [
        b.sample.detect(b.start_um, 0.01 * k, 0.01) for k in range(5)]


def test_a_gaussian_model_through_the_model_path_gives_the_same_rates():
    """Sample(psf=GaussianPSF) (the model path and its lateral index) = the built-in path."""
    _, _, _, plain, pos = _old_path_counts()
    model = Sample(plain.emitters, 1000.0, Detector(), None, seed=5,
                   psf=GaussianPSF((0.12, 0.10, 0.37)))
    assert model._cells is not None  # the index is used (80 emitters)
    rng = np.random.default_rng(2)
    for p in pos[:20] + rng.normal(0, 0.2, (20, 3)):
        assert model.expected_rate_cps(p, 0.0) == pytest.approx(plain.expected_rate_cps(p, 0.0),
                                                                rel=1e-12)


# -- the vectorial confocal PSF ------------------------------------------------------------------
def test_peak_is_one_at_the_peak_offset_and_the_grid_covers_the_focusing_range(presets):
    rng = np.random.default_rng(0)
    for name in ("air-0.95", "oil-1.3-water-5um"):
        p = presets(name)
        assert p.weights(p.peak_offset_um[None])[0] == pytest.approx(1.0, abs=1e-12)
        s = p.fitted_sigma_um
        cloud = p.peak_offset_um + rng.uniform(-1, 1, (20000, 3)) * 4 * s
        assert p.weights(cloud).max() <= 1.0 + 1e-9
        assert p.lateral_reach_um >= 3 * s[0]
        lo, hi = p.axial_range_um
        assert lo <= p.peak_offset_um[2] - 4 * s[2] and hi >= p.peak_offset_um[2] + 4 * s[2]
        far = np.array([[p.lateral_reach_um * 1.01, 0, p.peak_offset_um[2]],
                        [0, 0, hi + 0.01], [0, 0, lo - 0.01], [np.nan, 0, 0]])
        assert np.all(p.weights(far) == 0.0)


def test_the_batched_and_the_single_offset_lookups_agree_up_to_the_grid_edges(presets):
    p = presets("oil-1.3-water-5um")
    lo, hi = p.axial_range_um
    rng = np.random.default_rng(5)
    r = rng.uniform(0, 1.05 * p.lateral_reach_um, 3000)
    r[:300] = p.lateral_reach_um * (1 - rng.uniform(0, 1e-3, 300))  # the last cells
    theta = rng.uniform(0, 2 * np.pi, r.size)
    z = rng.uniform(lo - 0.1, hi + 0.1, r.size)
    z[300:600] = hi - rng.uniform(0, 1e-3, 300)
    pts = np.column_stack([r * np.cos(theta), r * np.sin(theta), z])
    batched = p.weights(pts)
    single = np.array([p.weights(q[None])[0] for q in pts])
    assert batched == pytest.approx(single, abs=1e-9)
    assert np.all(batched >= 0) and 0 < np.count_nonzero(batched) < len(pts)


def test_the_confocal_psf_is_laterally_symmetric(presets):
    p = presets("oil-1.3-water-5um")
    r = np.linspace(0, 0.4, 9)
    z = p.peak_offset_um[2] + np.array([-0.5, 0.0, 0.3])
    for zz in z:
        ref = p.weights(np.column_stack([r, 0 * r, 0 * r + zz]))
        for theta in (0.7, 2.0, 4.1):
            pts = np.column_stack([r * math.cos(theta), r * math.sin(theta), 0 * r + zz])
            assert p.weights(pts) == pytest.approx(ref, abs=1e-9)
            assert p.weights(-pts * [1, 1, 0] + [0, 0, zz]) == pytest.approx(ref, abs=1e-9)


def test_aberration_free_air_0_95_has_the_textbook_confocal_widths(presets):
    """NA 0.95 in air, 532 nm excitation, 700 nm emission, 1 AU pinhole.

    Lateral: with a pinhole of 1 AU the lateral FWHM is that of the excitation, 0.51 lambda_ex /
    NA (scalar paraxial); the vectorial focus of a 72 deg half-angle is ~10 % wider, so 0.95-1.25
    x 0.51 lambda_ex / NA (measured: 1.11 x). Axial: between the point-pinhole confocal value
    0.64 lambda_bar / (n - sqrt(n^2 - NA^2)) (lambda_bar = sqrt(2) l_ex l_em / sqrt(l_ex^2 +
    l_em^2); a finite pinhole can only widen it) and 1.3 x that (measured 1.13 x), and below the
    wide-pinhole (emission-limited) value 0.88 lambda_em / (n - sqrt(n^2 - NA^2)).
    """
    p = presets("air-0.95")
    na, lex, lem = 0.95, 0.532, 0.700
    r = np.linspace(-0.6, 0.6, 2401)
    lateral = _fwhm(r, p.weights(np.column_stack([r, 0 * r, 0 * r])))
    assert 0.95 <= lateral / (0.51 * lex / na) <= 1.25
    z = np.linspace(-1.0, 1.0, 4001)
    axial = _fwhm(z, _axial(p, z))
    depth_term = 1.0 - math.sqrt(1.0 - na * na)
    lam_bar = math.sqrt(2) * lex * lem / math.hypot(lex, lem)
    point_pinhole = 0.64 * lam_bar / depth_term
    assert 1.0 <= axial / point_pinhole <= 1.3
    assert axial < 0.88 * lem / depth_term
    assert abs(p.peak_offset_um[2]) < 0.01  # no aberration, no focal shift
    assert p.fitted_sigma_um[0] == pytest.approx(lateral / 2.3548, rel=0.05)
    assert p.fitted_sigma_um[2] == pytest.approx(axial / 2.3548, rel=0.1)


def test_oil_into_water_shifts_the_focus_deeper_and_makes_the_axial_profile_asymmetric(presets):
    """An oil objective (n_i 1.515, NA 1.3) focusing into water (n_s 1.33): the nominal focus
    must go deeper than the emitter to reach its maximum. The paraxial estimate of that offset
    is depth (n_i / n_s - 1) (the actual focus moves by depth (n_s / n_i - 1) of the nominal
    one); the vectorial maximum lags it at depth, so 0.5-1.5 x that (measured 0.86 x at 5 µm,
    0.61 x at 10 µm). The axial profile is symmetric at the cover glass and becomes asymmetric
    with depth (its shallow flank wider: at -2 sigma_z 0.19, at +2 sigma_z 0.07 at 5 µm), and the
    fitted Gaussian's centre falls short of the peak."""
    shifts = []
    for depth in (0, 5, 10):
        p = presets(f"oil-1.3-water-{depth}um")
        shift = float(p.peak_offset_um[2])
        shifts.append(shift)
        s = p.fitted_sigma_um[2]
        up, down = _axial(p, np.array([shift + 2 * s, shift - 2 * s]))
        if depth == 0:
            assert abs(shift) < 0.01 and abs(up - down) < 0.01
            continue
        paraxial = depth * (1.515 / 1.33 - 1)
        assert 0.5 <= shift / paraxial <= 1.5
        assert down - up > 0.05
        assert p.fitted_centre_um[2] < shift - 0.02
    assert shifts[0] < shifts[1] < shifts[2]


def test_the_cache_is_hit_on_the_second_construction(psf_cache, monkeypatch, tmp_path):
    first = vectorial.VectorialConfocalPSF(**AIR, pinhole_au=0.8, cache_dir=tmp_path)
    assert first.loaded_from == "computed"
    files = list(tmp_path.glob("confocal-*.npz"))
    assert len(files) == 1 and first.optics.key() in files[0].name
    monkeypatch.setattr(vectorial, "_MEMORY", {})  # as in a new process

    def no_compute(optics):
        raise AssertionError("recomputed a cached PSF")
    monkeypatch.setattr(vectorial, "compute_grid", no_compute)
    t0 = time.perf_counter()
    second = vectorial.VectorialConfocalPSF(**AIR, pinhole_au=0.8, cache_dir=tmp_path)
    assert time.perf_counter() - t0 < 0.5
    assert second.loaded_from == "disk"
    third = vectorial.VectorialConfocalPSF(**AIR, pinhole_au=0.8, cache_dir=tmp_path)
    assert third.loaded_from == "memory"
    pts = np.random.default_rng(3).normal(0, 0.3, (200, 3))
    assert np.array_equal(first.weights(pts), second.weights(pts))
    assert np.array_equal(first.fitted_sigma_um, second.fitted_sigma_um)
    other = vectorial.ConfocalOptics(**AIR, pinhole_au=0.9)
    assert other.key() != first.optics.key()  # every parameter is in the file name


def test_an_unreadable_cache_file_is_recomputed(psf_cache, monkeypatch, tmp_path):
    optics = vectorial.ConfocalOptics(na=0.8, immersion_index=1.0, sample_index=1.0)
    path = tmp_path / f"confocal-{optics.key()}.npz"
    path.write_bytes(b"not a numpy file")
    monkeypatch.setattr(vectorial, "_MEMORY", {})
    p = vectorial.VectorialConfocalPSF(**vectorial.asdict(optics), cache_dir=tmp_path)
    assert p.loaded_from == "computed" and p.weights(p.peak_offset_um[None])[0] == 1.0
    path.write_bytes(path.read_bytes()[:5000])  # a truncated file (a bad zip)
    monkeypatch.setattr(vectorial, "_MEMORY", {})
    p = vectorial.VectorialConfocalPSF(**vectorial.asdict(optics), cache_dir=tmp_path)
    assert p.loaded_from == "computed"
    assert [f.name for f in tmp_path.iterdir()] == [path.name]  # no temporary files left


def test_without_psfmodels_a_realistic_psf_is_a_one_line_error(monkeypatch, tmp_path, capsys):
    monkeypatch.setitem(sys.modules, "psfmodels", None)  # import psfmodels -> ImportError
    monkeypatch.setenv(vectorial.CACHE_ENV, str(tmp_path))
    monkeypatch.setattr(vectorial, "_MEMORY", {})
    with pytest.raises(PSFUnavailable, match=r'pip install "find-plugin\[psf\]"'):
        make_psf("air-0.95")
    assert main(["focus", "--psf", "air-0.95", "--output", str(tmp_path), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["error: the PSF 'air-0.95' needs the psfmodels library, which is not "
                   'installed: pip install "find-plugin[psf]"']
    assert not list(tmp_path.glob("*.csv"))
    assert main(["sim-server", "--psf", "air-0.95"]) == 2
    assert 'pip install "find-plugin[psf]"' in capsys.readouterr().err


def test_an_unknown_psf_name_is_a_one_line_error_listing_the_choices(tmp_path, capsys):
    assert main(["focus", "--psf", "oil-9", "--output", str(tmp_path), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: --psf = 'oil-9': must be one of gaussian, ")
    assert "air-0.95-cover+40um" in err[0]
    assert main(["sim-server", "--psf", "oil-9"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown PSF 'oil-9'; choose one of gaussian" in err[0]


# -- served through the simulator ------------------------------------------------------------------
def test_a_scenario_through_a_realistic_psf_tells_the_honest_sigma_and_the_true_peak(presets):
    p = presets("oil-1.3-water-5um")
    plain = make_scenario("default", 3)
    sc = make_scenario("default", 3, p)
    e = sc.emitters[0]
    assert sc.psf is p and sc.sample.psf is p
    assert np.array_equal(e.sigma_um, p.fitted_sigma_um)
    assert scenario_calibration(sc).sigma_um == pytest.approx(tuple(p.fitted_sigma_um))
    peak = sc.sample.peak_position_um(0, 0.0)
    assert np.allclose(peak, e.position_um + p.peak_offset_um)
    # the start keeps its normalised offset, now from the true peak in fitted sigmas
    u_plain = (plain.start_um - plain.emitters[0].position_um) / plain.emitters[0].sigma_um
    assert (sc.start_um - peak) / p.fitted_sigma_um == pytest.approx(u_plain)
    bg = sc.sample.expected_rate_cps([0.0, 0.0, 0.0], 0.0)
    at_peak = sc.sample.expected_rate_cps(peak, 0.0) - bg
    at_nominal = sc.sample.expected_rate_cps(e.position_um, 0.0) - bg
    det = sc.sample.detector
    assert at_peak == pytest.approx(det.saturate(
        e.peak_rate_cps + sc.sample.background_cps + det.dark_cps) - bg, rel=1e-9)
    assert at_nominal < 0.5 * at_peak  # 0.6 µm off in z: the nominal position is not the peak


def test_a_second_psf_on_the_same_scenario_replaces_the_first(presets):
    a, b = presets("oil-1.3-water-5um"), presets("air-0.95")
    once = make_scenario("default", 4, b)
    twice = with_psf(with_psf(make_scenario("default", 4), a), b)
    assert np.allclose(twice.start_um, once.start_um)
    assert np.array_equal(twice.emitters[0].sigma_um, b.fitted_sigma_um)
    assert twice.sample.psf is b


def test_a_field_through_a_realistic_psf_uses_the_lateral_index(presets):
    p = presets("air-0.95")
    sc = make_scenario("field", 1, p)
    sample = sc.sample
    assert sample._cells is not None and sample._cell_um == pytest.approx(p.lateral_reach_um)
    rng = np.random.default_rng(4)
    for k in rng.choice(len(sc.emitters), 15, replace=False):
        f = sample.peak_position_um(int(k), 0.0) + rng.normal(0, 0.15, 3)
        pos = sample._pos + sample.drift.offset_um(0.0)
        brute = float(np.dot(sample._peak, p.weights(f - pos)))
        want = sample.detector.saturate(brute + sample.background_cps + sample.detector.dark_cps)
        assert sample.expected_rate_cps(f, 0.0) == pytest.approx(want, rel=1e-12)


def test_a_z_line_scan_through_the_drivers_peaks_at_the_shifted_focus(presets):
    """The E-727 and SR400 emulators, through the real drivers: a z line scan over the
    emitter of "default" seen through oil NA 1.3 into water 10 µm deep peaks at the PSF's
    shifted maximum (+0.85 µm), not at the emitter's nominal z, and follows the model's
    asymmetric profile within the shot noise."""
    from find_plugin.hardware import open_hardware

    p = presets("oil-1.3-water-10um")
    hw = open_hardware("simulated", "simulated", "default", 5, psf="oil-1.3-water-10um")
    try:
        scope = hw.microscope
        assert scope.scenario.psf.name == p.name
        nominal = scope.true_emitter_position_um(0)
        peak = scope.true_peak_position_um(0)
        z = peak[2] + np.arange(-1.2, 1.2001, 0.04)
        dwell = 0.01
        rates = []
        for zz in z:
            hw.stage.move_to_um(np.array([nominal[0], nominal[1], zz]))
            assert hw.stage.wait_on_target(1.0)
            rates.append(hw.counter.rate_cps(dwell))
        rates = np.array(rates)
        bg = scope.sample.expected_rate_cps(nominal + [5.0, 0, 0], 0.0)
    finally:
        hw.close()
    signal = rates - bg
    k = int(np.argmax(np.convolve(signal, np.ones(3) / 3, mode="same")))
    assert abs(z[k] - peak[2]) <= 0.08
    assert abs(z[k] - nominal[2]) > 0.7
    i_max = scope.sample.emitters[0].peak_rate_cps
    model = i_max * _axial(p, z - nominal[2])
    noise = np.sqrt(np.maximum(rates, 1.0) / dwell)
    assert np.mean(((signal - model) / noise) ** 2) < 2.0  # chi^2 per point (sensor noise too)
