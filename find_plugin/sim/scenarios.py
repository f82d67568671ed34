"""Named, seeded simulation scenarios: a configured :class:`Sample` plus the ground truth.

Positions in µm, rates in counts/s, times in s. The stage's travel is 0-100 µm per axis.

SNR convention (see :func:`find_plugin.sim.sample.in_focus_snr`): with N the emitter's counts per
dwell at focus and B the background plus dark counts per dwell, SNR = N / std(per-dwell counts)
= N / sqrt(N + B + technical-noise variance), the technical/flicker noise adding in quadrature
to the Poisson noise. For a background-free Poisson emitter SNR = sqrt(N): 200 kcps in a 2 ms
dwell gives N = 400 and SNR = 20. This is the paper's noise model (intensity normalised to
I_max, noise std 1/SNR); it equals mean/std of the raw in-focus trace when B << N (all scenarios
except "dim", whose noise comes mostly from a strong background, and "blinking", whose raw trace
also contains the off periods: there ``target_snr`` is the SNR while on).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from .sample import (
    PAPER_SIGMA_UM,
    Detector,
    Drift,
    Emitter,
    Sample,
    background_for_snr,
    coarse_positions_um,
    emitter_list_csv,
    random_field,
)

CENTRE_UM = (50.0, 50.0, 50.0)


@dataclass
class Scenario:
    """A simulated sample with its ground truth and suggested measurement settings.

    ``start_um``: suggested start focus (x, y, z) µm; ``dwell_s``: suggested dwell (s) at which
    ``target_snr`` holds for emitter 0; ``coarse_positions_um``: (n, 3) coarse positions, as a
    user's emitter list would give them (true position plus an error of 0.5-2 sigma).
    """

    name: str
    seed: int
    sample: Sample
    emitters: list[Emitter]
    start_um: np.ndarray
    dwell_s: float
    description: str
    target_snr: float | None = None
    coarse_positions_um: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))

    def emitter_list_csv(self) -> str:
        """Return the coarse emitter list as CSV ``name,x_um,y_um,z_um``."""
        return emitter_list_csv(self.emitters, self.coarse_positions_um)


def _offset_one_sigma(rng: np.random.Generator, position_um: np.ndarray,
                      sigma_um: np.ndarray) -> np.ndarray:
    """Return ``position_um`` moved by one sigma (normalised radius 1) in a random direction."""
    u = rng.standard_normal(3)
    u /= np.linalg.norm(u)
    return position_um + sigma_um * u


def _single(name: str, seed: int, description: str, *, peak_cps: float = 200e3,
            dwell_s: float = 2e-3, background_cps: float = 1000.0, dark_cps: float = 100.0,
            technical_noise_rel: float = 0.0, drift: Drift | None = None,
            **emitter_kw) -> Scenario:
    rng = np.random.default_rng(seed)
    emitter = Emitter(np.array(CENTRE_UM), peak_cps, PAPER_SIGMA_UM, name="NV0", **emitter_kw)
    detector = Detector(dark_cps=dark_cps, technical_noise_rel=technical_noise_rel)
    sample = Sample([emitter], background_cps, detector, drift, seed=seed)
    start = _offset_one_sigma(rng, emitter.position_um, emitter.sigma_um)
    return Scenario(
        name=name, seed=seed, sample=sample, emitters=[emitter], start_um=start,
        dwell_s=dwell_s, description=description,
        target_snr=sample.in_focus_snr(dwell_s), coarse_positions_um=start[None, :].copy())


def _default(seed: int) -> Scenario:
    return _single("default", seed, "One photostable NV at (50, 50, 50) µm, paper PSF, "
                   "I_max 200 kcps, SNR ~20 at a 2 ms dwell; start one sigma off.")


def _dim(seed: int) -> Scenario:
    peak, dwell, tech = 30e3, 2e-3, 0.01
    bg = background_for_snr(peak, dwell, 3.0, dark_cps=100.0, technical_noise_rel=tech)
    return _single("dim", seed, "A dim emitter (I_max 30 kcps) on a strong background: "
                   "SNR ~3 at a 2 ms dwell; start one sigma off.",
                   peak_cps=peak, dwell_s=dwell, background_cps=bg, technical_noise_rel=tech)


def _blinking(seed: int) -> Scenario:
    return _single("blinking", seed, "The default NV, blinking: on -> off 20 /s, off -> on 30 /s "
                   "(on 60 % of the time, mean on period 50 ms).",
                   blink_off_rate_per_s=20.0, blink_on_rate_per_s=30.0)


def _bleaching(seed: int) -> Scenario:
    return _single("bleaching", seed, "The default NV, bleaching at 0.2 /s (mean survival 5 s).",
                   bleach_rate_per_s=0.2)


def _drift(seed: int) -> Scenario:
    drift = Drift(velocity_um_per_s=(0.003, 0.004, 0.0),
                  diffusion_um_per_sqrt_s=(0.001, 0.001, 0.001), seed=seed)
    return _single("drift", seed, "The default NV drifting at 5 nm/s laterally (3, 4, 0) nm/s "
                   "plus a 1 nm/sqrt(s) random walk per axis.", drift=drift)


def _field(seed: int) -> Scenario:
    rng = np.random.default_rng(seed)
    dwell, bg, dark = 10e-3, 1000.0, 100.0
    emitters = random_field(100, ((10.0, 90.0), (10.0, 90.0), (49.5, 50.5)), rng,
                            reference_dwell_s=dwell, background_cps=bg, dark_cps=dark,
                            min_spacing_um=4.0)
    sample = Sample(emitters, bg, Detector(dark_cps=dark), None, seed=seed)
    coarse = coarse_positions_um(emitters, rng, (0.5, 2.0))
    return Scenario(
        name="field", seed=seed, sample=sample, emitters=emitters, start_um=coarse[0].copy(),
        dwell_s=dwell, description="A survey field of 100 NV-NDs at least 4 µm apart in "
        "x, y 10-90 µm, z 49.5-50.5 µm: I_max 25-250 kcps, SNR 5-50 at a 10 ms dwell; coarse "
        "positions 0.5-2 sigma off.",
        target_snr=sample.in_focus_snr(dwell, 0), coarse_positions_um=coarse)


_SCENARIOS: dict[str, Callable[[int], Scenario]] = {
    "default": _default,
    "dim": _dim,
    "blinking": _blinking,
    "bleaching": _bleaching,
    "drift": _drift,
    "field": _field,
}


def scenario_names() -> list[str]:
    """Return the names accepted by :func:`make_scenario`."""
    return list(_SCENARIOS)


def make_scenario(name: str = "default", seed: int = 0) -> Scenario:
    """Return the scenario ``name`` built with ``seed`` (same seed, same sample and truth)."""
    try:
        build = _SCENARIOS[name]
    except KeyError:
        raise ValueError(
            f"unknown scenario {name!r}; choose one of {', '.join(_SCENARIOS)}") from None
    return build(int(seed))
