"""Generic tests that every registered focusing method must pass (the method registry)."""

from __future__ import annotations

import numpy as np
import pytest

from find_plugin.bench.montecarlo import random_starts, run_focus
from find_plugin.bench.noise import GaussianNoise, PoissonNoise
from find_plugin.core import Calibration, TargetZone, gaussian_psf
from find_plugin.core.methods import (
    DEFAULT_METHOD,
    Knowledge,
    is_model_based,
    make_method,
    method_info,
    method_names,
    register_method,
)
from find_plugin.core.parameters import resolve_parameters

#: Every method gets the same knowledge: photons at the peak (all methods accept it).
KNOW = Knowledge(photons=400.0, background=4.0)
CAL = Calibration(sigma_um=(0.12, 0.10, 0.37), peak_rate_cps=200e3, background_cps=2e3,
                  dwell_s=2e-3)
METHODS = method_names()
ZONE = TargetZone()


def test_the_registry_lists_named_described_methods():
    assert {"paper", DEFAULT_METHOD} <= set(METHODS)
    for name in METHODS:
        info = method_info(name)
        assert info.name == name and len(info.description) > 10
    with pytest.raises(ValueError, match="unknown focusing method 'nope'; choose one of paper"):
        method_info("nope")
    with pytest.raises(ValueError, match="already registered"):
        register_method("paper", "again", method_info("paper").factory)


@pytest.mark.parametrize("name", METHODS)
def test_converges_on_a_noiseless_gaussian_from_1_5_sigma_in_um(name):
    """Noiseless anisotropic PSF in µm: from 1.5 sigma (normalised) into the target zone
    (methods that keep a confident focus stop moving once there); a method's emitter estimate,
    when it has one, within 0.01 sigma (0.1 for a tracking filter, which keeps some process
    noise to follow a drift)."""
    rng = np.random.default_rng(3)
    emitter_um = np.array([50.0, 40.0, 30.0])
    directions = random_starts(4, 1.5, rng)
    for u0 in directions:
        start_um = emitter_um + CAL.to_um(u0)
        method = make_method(name, KNOW)
        focuser = method.focuser(np.zeros(3), max_step=0.5, step_scale=CAL.sigma,
                                 keep_trajectory=False)
        for _ in range(60):
            samples_um = start_um + CAL.to_um(focuser.ask()[0])
            rates = CAL.rate_cps(gaussian_psf(CAL.to_normalised(samples_um - emitter_um)))
            focuser.tell(CAL.normalise_rate(rates)[None, :])
        final_um = start_um + CAL.to_um(focuser.position[0])
        assert np.linalg.norm(CAL.to_normalised(final_um - emitter_um)) < ZONE.radius
        if method.estimate is not None:
            estimate_um = start_um + CAL.to_um(method.estimate[0])
            tolerance = 0.1 if method.tracks else 0.01
            assert np.linalg.norm(CAL.to_normalised(estimate_um - emitter_um)) < tolerance


def _draws(seed: int, n: int, k: int, iterations: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.standard_normal((n, k)) * 0.1 for _ in range(iterations)]


@pytest.mark.parametrize("name", METHODS)
def test_a_batch_equals_single_runs_with_the_same_noise(name):
    n = 3
    starts = random_starts(n, 1.01, np.random.default_rng(4))
    batch = make_method(name, KNOW).focuser(starts)
    k = batch.measurements_per_iteration
    draws = _draws(5, n, k, 12)
    for d in draws:
        batch.tell(gaussian_psf(batch.ask()) + d)
    for i in range(n):
        single = make_method(name, KNOW).focuser(starts[i])
        for d in draws:
            single.tell(gaussian_psf(single.ask()) + d[i:i + 1])
        np.testing.assert_allclose(single.position[0], batch.position[i], atol=1e-9)


@pytest.mark.parametrize("name", METHODS)
def test_respects_the_step_cap_in_um(name):
    cap_um = 0.04
    starts = random_starts(50, 2.0, np.random.default_rng(6))
    focuser = make_method(name, KNOW).focuser(starts, max_step=cap_um, step_scale=CAL.sigma)
    rng = np.random.default_rng(7)
    noise = PoissonNoise(400.0, 4.0)
    longest = 0.0
    for _ in range(15):
        samples = focuser.ask()
        step = focuser.tell(noise.measure(gaussian_psf(samples), rng))
        longest = max(longest, float(np.linalg.norm(step * CAL.sigma, axis=1).max()))
    assert 0.5 * cap_um < longest <= cap_um * (1 + 1e-12)


@pytest.mark.parametrize("name", METHODS)
def test_reproducible_with_a_seed(name):
    starts = random_starts(20, 1.2, np.random.default_rng(8))
    runs = []
    for _ in range(2):
        focuser = make_method(name, KNOW).focuser(starts)
        runs.append(run_focus(focuser, GaussianNoise(5.0), 8, np.random.default_rng(9)).offsets)
    np.testing.assert_array_equal(runs[0], runs[1])


@pytest.mark.parametrize("name", METHODS)
def test_resolve_parameters_builds_every_method(name):
    params = resolve_parameters(CAL, name)  # auto SNR: the calibration's shot noise
    assert params.method == name and params.snr == CAL.shot_noise_snr and params.delta > 0
    assert params.move_cap_um > params.max_step_um
    method = params.build()
    assert method.delta == params.delta
    assert (method.learning_rate is None) == (params.learning_rate is None)


def test_resolve_parameters_refuses_bad_values_by_name():
    with pytest.raises(ValueError, match="snr must be > 0"):
        resolve_parameters(CAL, snr=-1.0)
    with pytest.raises(ValueError, match=r"delta must be > 0 \(normalised\)"):
        resolve_parameters(CAL, delta=float("nan"))
    with pytest.raises(ValueError, match="unknown focusing method"):
        resolve_parameters(CAL, "fast")
    auto = resolve_parameters(CAL, "paper", delta="auto", learning_rate=0)
    assert auto.delta == pytest.approx(1.035, abs=0.01)
    assert TargetZone(auto.eps).radius == pytest.approx(np.sqrt(0.2))


@pytest.mark.parametrize("name", METHODS)
def test_the_declared_traits_are_what_the_built_method_does(name):
    """A method's MethodInfo says what it is without building it; built, it is that: a
    model-based method keeps an estimate and takes no centre measurement, a method that needs
    an SNR builds from an SNR alone, one that needs photons refuses an SNR."""
    info = method_info(name)
    method = make_method(name, KNOW)
    assert (method.name, method.wants_centre, method.tracks) == (name, info.wants_centre,
                                                                 info.tracks)
    assert is_model_based(name) == info.model_based
    assert info.label and method.label.startswith(info.label)
    focuser = method.focuser(np.array([[0.5, -0.4, 0.3]]))
    focuser.tell(gaussian_psf(focuser.ask()))
    assert (method.estimate is not None) == info.model_based
    assert (method.learning_rate is not None) == (info.needs_snr or info.needs_photons)
    if info.needs_photons:
        with pytest.raises(ValueError, match="photons"):
            make_method(name, Knowledge(snr=10.0))
    else:
        make_method(name, Knowledge(snr=10.0))
    assert not (info.needs_snr and info.needs_photons)


def test_an_installed_method_that_does_not_load_is_named_with_the_reason(caplog):
    """An entry point whose module fails to import, or registers nothing under its name, is
    left out with a warning; asking for it says why (the other methods still work)."""
    from importlib import metadata

    from find_plugin.core.methods import registry

    group = registry.ENTRY_POINT_GROUP
    entries = [metadata.EntryPoint("broken", "no_such_module_for_find_plugin", group),
               metadata.EntryPoint("silent", "json", group),
               metadata.EntryPoint("paper", "json", group)]
    try:
        for entry in entries:
            registry._load_entry_point(entry)
        why = registry.unavailable_methods()
        assert "failed to load" in why["broken"] and "registered no method" in why["silent"]
        with pytest.raises(ValueError, match=r"'broken' is installed but its entry point "
                                             "no_such_module_for_find_plugin failed to load"):
            method_info("broken")
        assert method_info("paper").origin == "find_plugin.core.methods.paper"  # not replaced
        assert "already registered" in caplog.text
    finally:
        registry._BROKEN.pop("broken", None)
        registry._BROKEN.pop("silent", None)
