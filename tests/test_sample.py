"""The simulated sample: PSF, counting statistics, dead time, blinking, bleaching, drift, fields,
and the scenarios' SNR. Fixed seeds; tolerances derived from the sample sizes (4 sigma)."""

from __future__ import annotations

import csv
import io
import math

import numpy as np
import pytest
from scipy.optimize import curve_fit

from find_plugin.sim.field import coarse_positions_um, emitter_list_csv, random_field
from find_plugin.sim.sample import (
    PAPER_SIGMA_UM,
    Detector,
    Drift,
    Emitter,
    EmitterState,
    Sample,
    background_for_snr,
    in_focus_snr,
)
from find_plugin.sim.scenarios import make_scenario, scenario_names

CENTRE = np.array([50.0, 50.0, 50.0])


def _gauss(x, a, x0, s, c):
    return a * np.exp(-0.5 * ((x - x0) / s) ** 2) + c


def _fit_sigma(x, y, s0):
    popt, _ = curve_fit(_gauss, x, y, p0=(y.max() - y.min(), x[np.argmax(y)], s0, y.min()))
    return popt


def _one(**kw) -> Emitter:
    return Emitter(CENTRE.copy(), kw.pop("peak", 200e3), **kw)


# -- PSF ------------------------------------------------------------------------------------
@pytest.mark.filterwarnings("ignore:Covariance of the parameters")  # exact fit: no covariance
@pytest.mark.parametrize("axis", [0, 1, 2])
def test_expected_rate_profile_is_the_configured_gaussian(axis):
    sample = Sample([_one()], background_cps=1000.0, detector=Detector(dark_cps=100.0))
    sigma = PAPER_SIGMA_UM[axis]
    x = np.linspace(-4 * sigma, 4 * sigma, 81)
    rates = []
    for dx in x:
        f = CENTRE.copy()
        f[axis] += dx
        rates.append(sample.expected_rate_cps(f, 0.0))
    a, x0, s, c = _fit_sigma(x, np.array(rates), sigma)
    assert abs(s / sigma - 1) < 0.02
    assert abs(x0) < 1e-3 * sigma
    assert abs(a + c - sample.expected_rate_cps(CENTRE, 0.0)) < 0.01 * a


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_counted_profile_fits_configured_sigma_within_2_percent(axis):
    sample = Sample([_one()], background_cps=1000.0, seed=3)
    sigma = PAPER_SIGMA_UM[axis]
    x = np.linspace(-3 * sigma, 3 * sigma, 61)
    counts = []
    t = 0.0
    for dx in x:
        f = CENTRE.copy()
        f[axis] += dx
        counts.append(sample.detect(f, t, 0.2))  # 40 000 counts at the peak
        t += 0.2
    _, _, s, _ = _fit_sigma(x, np.array(counts, dtype=float), sigma)
    assert abs(s / sigma - 1) < 0.02


def test_two_emitters_add():
    e1, e2 = _one(peak=100e3), Emitter(CENTRE + [1.0, 0, 0], 50e3)
    det = Detector(dark_cps=0.0, dead_time_s=0.0)
    both = Sample([e1, e2], detector=det)
    f = CENTRE + [0.5, 0, 0]
    expected = sum(e.peak_rate_cps * math.exp(-0.5 * (0.5 / 0.12) ** 2) for e in (e1, e2))
    assert both.expected_rate_cps(f, 0.0) == pytest.approx(expected, rel=1e-12)


# -- counting statistics ----------------------------------------------------------------------
def test_counts_are_poisson_with_the_expected_mean():
    sample = Sample([_one()], background_cps=2000.0, seed=11)
    f = CENTRE + [0.1, -0.05, 0.2]
    dwell, n = 2e-3, 20000
    mu = sample.expected_rate_cps(f, 0.0) * dwell
    c = np.array([sample.detect(f, k * dwell, dwell) for k in range(n)], dtype=float)
    assert abs(c.mean() - mu) < 4 * math.sqrt(mu / n)
    # variance of the sample variance for Poisson: mu/n + 2 mu^2/(n-1)
    se_var = math.sqrt(mu / n + 2 * mu * mu / (n - 1))
    assert abs(c.var(ddof=1) - mu) < 4 * se_var


def test_technical_noise_adds_relative_variance_in_quadrature():
    rel = 0.05
    det = Detector(dark_cps=0.0, dead_time_s=0.0, technical_noise_rel=rel)
    sample = Sample([_one(peak=500e3)], detector=det, seed=5)
    dwell, n = 2e-3, 20000
    c = np.array([sample.detect(CENTRE, k * dwell, dwell) for k in range(n)], dtype=float)
    mu = 1000.0
    expected_var = mu + (rel * mu) ** 2  # 1000 + 2500
    assert abs(c.mean() - mu) < 4 * math.sqrt(expected_var / n)
    assert abs(c.var(ddof=1) / expected_var - 1) < 4 * math.sqrt(2 / n) * 1.5
    assert in_focus_snr(mu, technical_noise_rel=rel) == pytest.approx(mu / math.sqrt(3500))


def test_same_seed_same_counts_different_seed_different_counts():
    def run(seed):
        s = Sample([_one()], 1000.0, seed=seed)
        return [s.detect(CENTRE, k * 1e-3, 1e-3) for k in range(50)]

    assert run(1) == run(1)
    assert run(1) != run(2)


# -- dead time --------------------------------------------------------------------------------
def test_dead_time_saturation_formula():
    det = Detector(dark_cps=0.0, dead_time_s=22e-9)
    for rate in (1e3, 1e5, 1e6, 1e7, 1e8):
        assert det.saturate(rate) == pytest.approx(rate / (1 + rate * 22e-9), rel=1e-12)
    assert det.saturate(1e12) < 1 / 22e-9  # never above 1/tau


def test_sample_saturates_total_rate_including_dark_counts():
    det = Detector(dark_cps=500.0, dead_time_s=50e-9)
    sample = Sample([_one(peak=5e6)], background_cps=1e4, detector=det, seed=2)
    true = 5e6 + 1e4 + 500.0
    measured = true / (1 + true * 50e-9)
    assert sample.expected_rate_cps(CENTRE, 0.0) == pytest.approx(measured, rel=1e-12)
    dwell, n = 1e-3, 2000
    c = np.array([sample.detect(CENTRE, k * dwell, dwell) for k in range(n)], dtype=float)
    mu = measured * dwell
    assert abs(c.mean() - mu) < 4 * math.sqrt(mu / n)
    assert mu < 0.8 * true * dwell  # the saturation is really there (x0.8 at 5 MHz)


# -- blinking ---------------------------------------------------------------------------------
def test_blinking_duty_cycle_and_on_period():
    k_off, k_on = 20.0, 30.0
    e = _one(peak=100e3, blink_off_rate_per_s=k_off, blink_on_rate_per_s=k_on)
    assert e.duty_cycle == pytest.approx(0.6)
    sample = Sample([e], detector=Detector(dark_cps=0.0, dead_time_s=0.0), seed=7)
    dt, total = 1e-3, 200.0
    states = [sample.emitter_state(0, k * dt) for k in range(int(total / dt))]
    on = np.array([s is EmitterState.ON for s in states])
    # error of a telegraph time average: var = 2 p (1 - p) / ((k_on + k_off) T)
    p = k_on / (k_on + k_off)
    sd = math.sqrt(2 * p * (1 - p) / ((k_on + k_off) * total))
    assert abs(on.mean() - p) < 4 * sd
    switches_off = int(np.sum(on[:-1] & ~on[1:]))
    mean_on_s = on.sum() * dt / switches_off
    assert abs(mean_on_s * k_off - 1) < 4 / math.sqrt(switches_off) + 0.03  # 0.03: 1 ms grid


def test_blinking_counts_follow_the_on_fraction():
    e = _one(peak=100e3, blink_off_rate_per_s=20.0, blink_on_rate_per_s=30.0)
    sample = Sample([e], detector=Detector(dark_cps=0.0, dead_time_s=0.0), seed=8)
    dwell, total = 1e-2, 200.0
    c = np.array([sample.detect(CENTRE, k * dwell, dwell) for k in range(int(total / dwell))])
    frac = c.sum() / (100e3 * total)
    sd = math.sqrt(2 * 0.24 / (50 * total))
    assert abs(frac - 0.6) < 4 * sd
    assert (c == 0).mean() > 0.2  # whole dwells off
    assert c.max() > 0.9 * 1000  # whole dwells on


def test_blink_history_does_not_depend_on_query_pattern():
    def emitter():
        return _one(blink_off_rate_per_s=50.0, blink_on_rate_per_s=50.0)

    a = Sample([emitter()], seed=4)
    b = Sample([emitter()], seed=4)
    coarse = [a.emitter_state(0, t) for t in np.arange(0, 5, 0.05)]
    for t in np.arange(0, 5, 0.001):  # b is queried 50x more often
        b.emitter_state(0, t)
    b2 = Sample([emitter()], seed=4)
    fine = [b2.emitter_state(0, t) for t in np.arange(0, 5, 0.05)]
    assert coarse == fine


# -- bleaching --------------------------------------------------------------------------------
def test_bleaching_survival_is_exponential():
    k, n = 0.5, 4000
    emitters = [Emitter(CENTRE + [3.0 * i, 0, 0], 1e3, bleach_rate_per_s=k) for i in range(n)]
    sample = Sample(emitters, seed=9)
    for t in (0.5, 1.0, 2.0, 4.0):
        alive = np.mean([sample.emitter_state(i, t) is not EmitterState.BLEACHED
                         for i in range(n)])
        p = math.exp(-k * t)
        assert abs(alive - p) < 4 * math.sqrt(p * (1 - p) / n)


def test_bleached_emitter_leaves_only_background():
    det = Detector(dark_cps=100.0, dead_time_s=0.0)
    sample = Sample([_one(bleach_rate_per_s=1.0)], background_cps=900.0, detector=det, seed=1)
    tb = sample.bleach_time_s(0)
    assert 0 < tb < math.inf
    assert sample.emitter_state(0, tb - 1e-6) is EmitterState.ON
    assert sample.expected_rate_cps(CENTRE, tb + 1.0) == pytest.approx(1000.0)
    counts = [sample.detect(CENTRE, tb + 1 + k, 1.0) for k in range(20)]
    assert abs(np.mean(counts) - 1000.0) < 4 * math.sqrt(1000.0 / 20)


# -- drift ------------------------------------------------------------------------------------
def test_constant_drift_velocity_moves_the_emitter():
    sample = Sample([_one()], drift=Drift(velocity_um_per_s=(0.003, 0.004, 0.0)))
    assert np.allclose(sample.emitter_position_um(0, 10.0), CENTRE + [0.03, 0.04, 0.0])
    # the focus has to follow: at the old position the rate has dropped
    assert sample.expected_rate_cps(CENTRE, 100.0) < 0.5 * sample.expected_rate_cps(CENTRE, 0.0)


def test_random_walk_increment_variance_and_growth():
    d = 0.002  # µm/sqrt(s)
    walk = Drift(diffusion_um_per_sqrt_s=(d, d, d), seed=1)
    dt = 0.01
    xs = np.array([walk.offset_um(k * dt) for k in range(10001)])
    inc = np.diff(xs, axis=0).ravel()
    n = inc.size
    assert abs(inc.var() / (d * d * dt) - 1) < 4 * math.sqrt(2 / n)
    # ensemble: variance grows linearly with t
    m = 600
    ends = np.array([[Drift(diffusion_um_per_sqrt_s=(d, d, d), seed=s).offset_um(t)
                      for t in (1.0, 9.0)] for s in range(m)])  # (m, 2, 3)
    for j, t in enumerate((1.0, 9.0)):
        var = ends[:, j, :].var()
        assert abs(var / (d * d * t) - 1) < 4 * math.sqrt(2 / (3 * m))


def test_drift_is_independent_of_query_times():
    d = (0.01, 0.01, 0.01)
    a, b = Drift(diffusion_um_per_sqrt_s=d, seed=3), Drift(diffusion_um_per_sqrt_s=d, seed=3)
    for t in np.arange(0.0, 2.0, 0.0003):
        b.offset_um(t)
    assert np.allclose(a.offset_um(2.0), b.offset_um(2.0))


def test_past_queries_are_served_without_rewinding():
    sample = Sample([_one(blink_off_rate_per_s=5, blink_on_rate_per_s=5)],
                    drift=Drift(diffusion_um_per_sqrt_s=(0.01,) * 3, seed=1), seed=1)
    sample.detect(CENTRE, 10.0, 0.01)
    assert sample.detect(CENTRE, 1.0, 0.01) >= 0  # earlier than the last query: no error
    assert sample.emitter_state(0, 0.5) in tuple(EmitterState)


# -- validation -------------------------------------------------------------------------------
@pytest.mark.parametrize("kw, word", [
    ({"position_um": (1, 2)}, "position_um"),
    ({"peak_rate_cps": -1.0}, "peak_rate_cps"),
    ({"sigma_um": (0.1, 0.0, 0.3)}, "sigma_um"),
    ({"bleach_rate_per_s": -0.1}, "bleach_rate_per_s"),
])
def test_emitter_rejects_bad_input_naming_the_argument(kw, word):
    args = {"position_um": CENTRE, "peak_rate_cps": 1e5, **kw}
    with pytest.raises(ValueError, match=word):
        Emitter(**args)


def test_unreachable_snr_is_refused():
    with pytest.raises(ValueError, match="unreachable"):
        background_for_snr(10e3, 1e-3, 5.0)  # at most sqrt(10) without background
    bg = background_for_snr(30e3, 2e-3, 3.0, dark_cps=100.0, technical_noise_rel=0.01)
    assert in_focus_snr(60.0, bg * 2e-3, 0.2, 0.01) == pytest.approx(3.0)


# -- fields of emitters -----------------------------------------------------------------------
def test_random_field_properties():
    region = ((10.0, 90.0), (10.0, 90.0), (49.0, 51.0))
    emitters = random_field(100, region, 42, min_spacing_um=4.0)
    assert len(emitters) == 100
    pos = np.array([e.position_um for e in emitters])
    lo, hi = np.array(region).T
    assert np.all(pos >= lo) and np.all(pos <= hi)
    lateral = np.linalg.norm(pos[:, None, :2] - pos[None, :, :2], axis=-1)
    lateral[np.diag_indices(100)] = np.inf
    assert lateral.min() >= 4.0
    peaks = np.array([e.peak_rate_cps for e in emitters])
    assert peaks.min() >= 25e3 and peaks.max() <= 250e3
    assert peaks.min() < 40e3 and peaks.max() > 180e3  # spread over the range
    sample = Sample(emitters, background_cps=1000.0, detector=Detector(dark_cps=100.0))
    snr = np.array([sample.in_focus_snr(0.01, i) for i in range(100)])
    assert snr.min() >= 4.9 and snr.max() <= 50.1
    assert snr.min() < 8 and snr.max() > 30
    assert len({e.name for e in emitters}) == 100
    again = random_field(100, region, 42, min_spacing_um=4.0)
    assert all(np.array_equal(a.position_um, b.position_um)
               for a, b in zip(emitters, again, strict=True))


def test_random_field_refuses_impossible_spacing():
    with pytest.raises(ValueError, match="cannot place"):
        random_field(10, ((0, 10), (0, 10), (0, 1)), 0, min_spacing_um=5.0)


def test_emitter_list_csv_round_trip_with_coarse_errors():
    emitters = random_field(20, ((10, 90), (10, 90), (50, 50)), 1)
    text = emitter_list_csv(emitters, rng=2, error_sigmas=(0.5, 2.0))
    rows = list(csv.DictReader(io.StringIO(text)))
    assert text.splitlines()[0] == "name,x_um,y_um,z_um"
    assert [r["name"] for r in rows] == [e.name for e in emitters]
    for r, e in zip(rows, emitters, strict=True):
        p = np.array([float(r["x_um"]), float(r["y_um"]), float(r["z_um"])])
        r_norm = np.linalg.norm((p - e.position_um) / e.sigma_um)
        assert 0.5 - 1e-3 <= r_norm <= 2.0 + 1e-3
    fixed = coarse_positions_um(emitters, 0, 1.0)
    assert np.allclose(np.linalg.norm((fixed - [e.position_um for e in emitters])
                                      / np.array([e.sigma_um for e in emitters]), axis=1), 1.0)


# -- scenarios --------------------------------------------------------------------------------
def test_scenario_names_and_unknown_name():
    assert set(scenario_names()) >= {"default", "dim", "blinking", "bleaching", "drift", "field"}
    with pytest.raises(ValueError, match="unknown scenario"):
        make_scenario("nope")


@pytest.mark.parametrize("name, snr", [("default", 20.0), ("dim", 3.0), ("drift", 20.0)])
def test_scenario_in_focus_snr_matches_the_stated_value(name, snr):
    sc = make_scenario(name, seed=1)
    assert sc.target_snr == pytest.approx(snr, rel=0.02)
    s, dwell = sc.sample, sc.dwell_s
    n = 8000
    # an in-focus trace: the focus follows the true (drifting) position
    c = np.array([s.detect(s.emitter_position_um(0, (k + 0.5) * dwell), k * dwell, dwell)
                  for k in range(n)], dtype=float)
    base = s.detector.saturate(s.background_cps + s.detector.dark_cps) * dwell
    measured = (c.mean() - base) / c.std(ddof=1)
    # the SNR estimate's relative error is about sqrt(1/(2n)) plus the mean's
    assert abs(measured / sc.target_snr - 1) < 4 * math.sqrt(1 / (2 * n) + 1 / (n * snr**2))


def test_default_scenario_start_is_one_sigma_off_and_seeded():
    a, b, c = make_scenario("default", 0), make_scenario("default", 0), make_scenario("default", 1)
    e = a.emitters[0]
    assert np.allclose(e.position_um, CENTRE)
    assert np.allclose(e.sigma_um, PAPER_SIGMA_UM)
    assert e.peak_rate_cps == 200e3
    assert np.linalg.norm((a.start_um - e.position_um) / e.sigma_um) == pytest.approx(1.0)
    assert np.allclose(a.start_um, b.start_um) and not np.allclose(a.start_um, c.start_um)


@pytest.mark.parametrize("name, n", [("field", 150), ("paper-field", 100)])
def test_field_scenario_is_a_paper_like_survey(name, n):
    sc = make_scenario(name, 0)
    assert len(sc.emitters) == n == len(sc.coarse_positions_um)
    pos = np.array([e.position_um for e in sc.emitters])
    assert np.all((pos > 0) & (pos < 100))
    snr = [sc.sample.in_focus_snr(sc.dwell_s, i) for i in range(n)]
    assert 4.9 <= min(snr) < 10 and 30 < max(snr) <= 50.1
    assert len(sc.emitter_list_csv().splitlines()) == n + 1


def test_bleaching_and_blinking_scenarios_have_their_photophysics():
    bl = make_scenario("blinking", 0).emitters[0]
    assert bl.blinks and bl.duty_cycle == pytest.approx(0.6)
    bc = make_scenario("bleaching", 0)
    assert bc.emitters[0].bleach_rate_per_s > 0 and bc.sample.bleach_time_s(0) < math.inf


def test_telegraph_on_time_is_never_negative_for_windows_after_a_gap():
    # Regression: a switch between the last update and the window start used to subtract time.
    from find_plugin.sim.sample import _Telegraph

    rng = np.random.default_rng(12)
    process = _Telegraph(k_off=200.0, k_on=300.0, rng=rng)
    t = 0.0
    for _ in range(2000):
        gap, dwell = rng.exponential(0.01), 0.002
        on = process.on_time(t + gap, t + gap + dwell)
        assert 0.0 <= on <= dwell + 1e-12
        t += gap + dwell
