"""Named, seeded simulation scenarios: a configured :class:`Sample` plus the ground truth.

Positions in µm, rates in counts/s, times in s. The stage's travel is 0-100 µm per axis.

Single emitters: "default", "dim", "blinking", "bleaching", "drift". Fields: "field", the
realistic survey field of :func:`field_scenario` (150 NV-NDs on 40 x 40 µm, close pairs, 5 nm/s
drift plus a random walk; build variants with :func:`field_scenario` itself), and
"paper-field", the drift-free field of the paper's Fig. 4 (100 NV-NDs at least 4 µm apart).

SNR convention (see :func:`find_plugin.sim.sample.in_focus_snr`): with N the emitter's counts per
dwell at focus and B the background plus dark counts per dwell, SNR = N / std(per-dwell counts)
= N / sqrt(N + B + technical-noise variance), the technical/flicker noise adding in quadrature
to the Poisson noise. For a background-free Poisson emitter SNR = sqrt(N): 200 kcps in a 2 ms
dwell gives N = 400 and SNR = 20. This is the paper's noise model (intensity normalised to
I_max, noise std 1/SNR); it equals mean/std of the raw in-focus trace when B << N (all scenarios
except "dim", whose noise comes mostly from a strong background, and "blinking", whose raw trace
also contains the off periods: there ``target_snr`` is the SNR while on).

:func:`scenario_calibration` is the one place that derives a scenario's own calibration (what a
user who calibrated that sample would have): the command line and the Procedures use it on the
simulator for every calibration value the user did not give.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from ..core.calibration import Calibration
from .field import FieldSpec, coarse_positions_um, emitter_list_csv, field_emitters, random_field
from .optics import PSFModel, resolve_psf
from .sample import PAPER_SIGMA_UM, Detector, Drift, Emitter, Sample, background_for_snr

CENTRE_UM = (50.0, 50.0, 50.0)
TRAVEL_UM = (0.0, 100.0)
"""The stage's travel per axis (µm)."""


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
    close_pairs: list[tuple[int, int]] = field(default_factory=list)
    """Index pairs (i, j), i < j, of emitters placed closer than ~1 PSF sigma laterally."""
    region_um: np.ndarray | None = None
    """((x0, x1), (y0, y1), (z0, z1)) µm the emitters were drawn in, for fields."""
    psf: PSFModel | None = None
    """The realistic PSF under every emitter (:func:`with_psf`; None: their own Gaussians)."""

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


def _paper_field(seed: int) -> Scenario:
    rng = np.random.default_rng(seed)
    dwell, bg, dark = 10e-3, 1000.0, 100.0
    emitters = random_field(100, ((10.0, 90.0), (10.0, 90.0), (49.5, 50.5)), rng,
                            reference_dwell_s=dwell, background_cps=bg, dark_cps=dark,
                            min_spacing_um=4.0)
    sample = Sample(emitters, bg, Detector(dark_cps=dark), None, seed=seed)
    coarse = coarse_positions_um(emitters, rng, (0.5, 2.0))
    return Scenario(
        name="paper-field", seed=seed, sample=sample, emitters=emitters,
        start_um=coarse[0].copy(), dwell_s=dwell, description="The paper's Fig. 4 survey (the "
        "earlier 'field' scenario): 100 NV-NDs at least 4 µm apart in x, y 10-90 µm, "
        "z 49.5-50.5 µm, no drift: I_max 25-250 kcps, SNR 5-50 at a 10 ms dwell; coarse "
        "positions 0.5-2 sigma off.",
        target_snr=sample.in_focus_snr(dwell, 0), coarse_positions_um=coarse,
        region_um=np.array([[10.0, 90.0], [10.0, 90.0], [49.5, 50.5]]))


# -- the realistic survey field --------------------------------------------------------------
FIELD_N_EMITTERS = 150
FIELD_REGION_UM = ((30.0, 70.0), (30.0, 70.0))
"""Default lateral region of :func:`field_scenario`: 40 x 40 µm centred on the travel."""


def _partner_positions(rng: np.random.Generator, primaries: np.ndarray, region: np.ndarray,
                       sigma_um: np.ndarray, sigmas: tuple[float, float]) -> np.ndarray:
    """Return one partner per primary (n, 3) µm, at a normalised lateral distance drawn
    uniformly in ``sigmas`` (in units of the lateral PSF sigmas) in a random direction, and
    within +-sigma_z / 2 in z; an axis offset that would leave ``region`` is mirrored (which
    keeps the distance), z is clipped (which can only bring the pair closer)."""
    n = len(primaries)
    s = rng.uniform(sigmas[0], sigmas[1], n)
    theta = rng.uniform(0.0, 2.0 * math.pi, n)
    d = np.column_stack([s * sigma_um[0] * np.cos(theta), s * sigma_um[1] * np.sin(theta),
                         rng.uniform(-0.5, 0.5, n) * sigma_um[2]])
    partners = primaries + d
    for ax in (0, 1):
        out = (partners[:, ax] < region[ax, 0]) | (partners[:, ax] > region[ax, 1])
        partners[out, ax] = primaries[out, ax] - d[out, ax]
    partners[:, 2] = np.clip(partners[:, 2], region[2, 0], region[2, 1])
    return partners


def field_scenario(
    seed: int = 0,
    *,
    n_emitters: int = FIELD_N_EMITTERS,
    region_um: Sequence[Sequence[float]] = FIELD_REGION_UM,
    z_centre_um: float = 50.0,
    z_spread_um: float = 0.5,
    close_pair_fraction: float = 0.05,
    close_pair_sigmas: tuple[float, float] = (0.3, 1.0),
    drift_nm_per_s: float = 5.0,
    drift_direction: Sequence[float] = (1.0, 1.0, 0.2),
    random_walk_nm_per_sqrt_s: float = 1.0,
    drift_step_s: float = 0.05,
    dwell_s: float = 10e-3,
    background_cps: float = 1000.0,
    dark_cps: float = 100.0,
    coarse_error_sigmas: tuple[float, float] = (0.5, 2.0),
    name: str = "field",
    **spec_overrides,
) -> Scenario:
    """Return a survey field: ``n_emitters`` NV-NDs at random 3D positions, some in close
    pairs, on a drifting sample.

    Geometry: lateral positions uniform (a Poisson field, no minimum spacing) in ``region_um``
    ((x0, x1), (y0, y1)) µm, z uniform in ``z_centre_um`` +- ``z_spread_um`` µm. A fraction
    ``close_pair_fraction`` of the emitters (rounded to whole pairs, both members counted) sit
    in pairs whose lateral separation, normalised by the PSF's lateral sigmas, is uniform in
    ``close_pair_sigmas`` (below 1 sigma: unresolved by the confocal PSF), their z within
    +-sigma_z / 2. The emitters are then shuffled (pair members are not adjacent in the list).

    The default, 150 emitters on 40 x 40 µm, is 0.094 emitters/µm² (mean nearest-neighbour
    distance of a Poisson field 1 / (2 sqrt(density)) = 1.6 µm, 14 lateral sigmas). That is
    the density one aims for when drop-casting a diluted NV-ND suspension for single-emitter
    confocal work, as in the paper: sparse enough that most emitters are isolated in a coarse
    scan (a neighbour within 0.5 µm for about 7 % of them by chance), dense enough to find
    tens of emitters per scan; the extra close pairs stand for the aggregates drop-casting
    always leaves.

    Photophysics (``spec_overrides``: :class:`FieldSpec` fields such as ``peak_range_cps``,
    ``snr_range``, ``sigma_um``, ``blinking_fraction``, ``bleach_rate_per_s``): as in the paper,
    I_max 25-250 kcps and SNR 5-50 (log-uniform) at ``dwell_s`` (s), paper PSF sigmas, with
    ``background_cps`` laser background and ``dark_cps`` dark counts (counts/s); photostable,
    non-blinking by default.

    Drift: a constant velocity of ``drift_nm_per_s`` (nm/s, magnitude) along
    ``drift_direction`` plus a random walk of ``random_walk_nm_per_sqrt_s`` (nm/sqrt(s)) per
    axis, generated on a ``drift_step_s`` (s) grid. The default direction (1, 1, 0.2) moves
    the sample by (25.2, 25.2, 5.0) µm in 2 h, which keeps the default region inside the
    stage's 0-100 µm travel.

    Coarse positions (the user's emitter list, from a scan at t = 0): each true position
    displaced by ``coarse_error_sigmas`` (0.5-2) sigmas in a random direction. Same ``seed``,
    same field, drift and noise.
    """
    n = int(n_emitters)
    if n < 1:
        raise ValueError(f"n_emitters must be >= 1, got {n_emitters!r}")
    lateral = np.asarray(region_um, dtype=float)
    region = _field_region(lateral, region_um, z_centre_um, z_spread_um)
    if not 0 <= close_pair_fraction <= 1:
        raise ValueError(f"close_pair_fraction must be in [0, 1], got {close_pair_fraction!r}")
    lo, hi = close_pair_sigmas
    if not 0 < lo <= hi:
        raise ValueError(f"close_pair_sigmas must be 0 < lo <= hi, got {close_pair_sigmas!r}")
    direction, norm = _drift_direction(drift_nm_per_s, random_walk_nm_per_sqrt_s,
                                       drift_direction)
    spec = _field_spec(dwell_s, background_cps, dark_cps, spec_overrides)
    sigma = np.asarray(spec.sigma_um, dtype=float)

    pos_seq, photo_seq, coarse_seq, drift_seq = np.random.SeedSequence(seed).spawn(4)
    rng = np.random.default_rng(pos_seq)
    n_pairs = int(math.floor(close_pair_fraction * n / 2 + 0.5))
    n_primary = n - n_pairs
    primaries = rng.uniform(region[:, 0], region[:, 1], (n_primary, 3))
    paired = rng.choice(n_primary, n_pairs, replace=False) if n_pairs else np.zeros(0, int)
    partners = _partner_positions(rng, primaries[paired], region, sigma,
                                  (float(lo), float(hi)))
    order = rng.permutation(n)  # list position k holds candidate order[k]
    where = np.empty(n, dtype=int)
    where[order] = np.arange(n)
    positions = np.vstack([primaries, partners])[order]
    pairs = sorted(tuple(sorted((int(where[a]), int(where[n_primary + b]))))
                   for b, a in enumerate(paired))

    emitters = field_emitters(positions, np.random.default_rng(photo_seq), spec)
    velocity = (drift_nm_per_s * 1e-3 / norm) * direction if drift_nm_per_s > 0 else np.zeros(3)
    walk = random_walk_nm_per_sqrt_s * 1e-3
    drift = Drift(velocity, (walk, walk, walk), seed=int(drift_seq.generate_state(1)[0]),
                  step_s=drift_step_s)
    sample = Sample(emitters, background_cps, Detector(dark_cps=dark_cps), drift, seed=seed)
    coarse = coarse_positions_um(emitters, np.random.default_rng(coarse_seq),
                                 coarse_error_sigmas)
    area = float(np.prod(lateral[:, 1] - lateral[:, 0]))
    moved = velocity * 7200.0 * 1e3
    description = (
        f"A survey field of {n} NV-NDs at random 3D positions in x {lateral[0, 0]:g}-"
        f"{lateral[0, 1]:g} µm, y {lateral[1, 0]:g}-{lateral[1, 1]:g} µm "
        f"({n / area:.3g} emitters/µm²), z {z_centre_um:g} +- {z_spread_um:g} µm; "
        f"{2 * n_pairs} of them in {n_pairs} close pairs ({lo:g}-{hi:g} lateral sigmas apart); "
        f"I_max {spec.peak_range_cps[0] / 1e3:g}-{spec.peak_range_cps[1] / 1e3:g} kcps, "
        f"SNR {spec.snr_range[0]:g}-{spec.snr_range[1]:g} at a {dwell_s * 1e3:g} ms dwell; "
        f"drift {drift_nm_per_s:g} nm/s (({moved[0] / 1e3:.1f}, {moved[1] / 1e3:.1f}, "
        f"{moved[2] / 1e3:.1f}) µm in 2 h) plus a {random_walk_nm_per_sqrt_s:g} nm/sqrt(s) "
        f"random walk; coarse positions {coarse_error_sigmas[0]:g}-{coarse_error_sigmas[1]:g} "
        f"sigma off.")
    return Scenario(
        name=name, seed=seed, sample=sample, emitters=emitters, start_um=coarse[0].copy(),
        dwell_s=dwell_s, description=description, target_snr=sample.in_focus_snr(dwell_s, 0),
        coarse_positions_um=coarse, close_pairs=pairs, region_um=region)


def _field_region(lateral: np.ndarray, region_um, z_centre_um: float,
                  z_spread_um: float) -> np.ndarray:
    """The field's (3, 2) box (µm), checked inside the stage's travel."""
    if lateral.shape != (2, 2) or np.any(lateral[:, 1] <= lateral[:, 0]):
        raise ValueError(f"region_um must be ((x0, x1), (y0, y1)) with x0 < x1 and y0 < y1 µm, "
                         f"got {region_um!r}")
    if not z_spread_um >= 0:
        raise ValueError(f"z_spread_um must be >= 0 µm, got {z_spread_um!r}")
    region = np.vstack([lateral, [z_centre_um - z_spread_um, z_centre_um + z_spread_um]])
    if np.any(region < TRAVEL_UM[0]) or np.any(region > TRAVEL_UM[1]):
        raise ValueError(f"the field ({region.tolist()} µm) must lie inside the stage's travel "
                         f"{TRAVEL_UM} µm")
    return region


def _drift_direction(drift_nm_per_s: float, random_walk_nm_per_sqrt_s: float,
                     drift_direction) -> tuple[np.ndarray, float]:
    """The drift's direction and its norm, checked (a direction is needed only for a drift)."""
    if not (drift_nm_per_s >= 0 and random_walk_nm_per_sqrt_s >= 0):
        raise ValueError("drift_nm_per_s and random_walk_nm_per_sqrt_s must be >= 0")
    direction = np.asarray(drift_direction, dtype=float).reshape(-1)
    norm = float(np.linalg.norm(direction)) if direction.shape == (3,) else 0.0
    if drift_nm_per_s > 0 and not (norm > 0 and math.isfinite(norm)):
        raise ValueError(f"drift_direction must be a non-zero (x, y, z), got {drift_direction!r}")
    return direction, norm


def _field_spec(dwell_s: float, background_cps: float, dark_cps: float,
                overrides: dict) -> FieldSpec:
    """The field's photophysics: the defaults at this dwell and background, then
    ``overrides`` (FieldSpec fields; no minimum spacing in a Poisson field)."""
    if "min_spacing_um" in overrides:
        raise ValueError("field_scenario places emitters without a minimum spacing "
                         "(use random_field for that)")
    for key in overrides:
        if key not in FieldSpec.__dataclass_fields__:
            raise ValueError(f"unknown field_scenario option {key!r}")
    spec = FieldSpec(reference_dwell_s=dwell_s, background_cps=background_cps,
                     dark_cps=dark_cps, min_spacing_um=0.0)
    return replace(spec, **overrides)


def _field(seed: int) -> Scenario:
    return field_scenario(seed)


_SCENARIOS: dict[str, Callable[[int], Scenario]] = {
    "default": _default,
    "dim": _dim,
    "blinking": _blinking,
    "bleaching": _bleaching,
    "drift": _drift,
    "field": _field,
    "paper-field": _paper_field,
}


def scenario_calibration(scenario: Scenario, dwell_s: float | None = None) -> Calibration:
    """Return the calibration a user who calibrated ``scenario``'s sample would have.

    The emitter's PSF sigma per axis (µm), its peak rate I_max above background and the
    background (laser background plus dark counts), both as the detector measures them (dead
    time included), in counts/s, for ``dwell_s`` (s; default the scenario's own). I_max is
    that of the emitter while on (a blinking emitter's "on" brightness). A field of several
    emitters (emitters of unknown brightness, surveyed with a brightness prior N(1, 1) in units
    of I_max) gives the 90th percentile of their I_max, so that the prior covers the dim end
    within 1 sd and the brightest within about 0.3 sd (for the default field, 25-250 kcps
    log-uniform, about 200 kcps: the survey benchmark's nominal emitter), and the median sigma
    per axis.
    """
    sample = scenario.sample
    detector = sample.detector
    emitters = scenario.emitters or sample.emitters
    base = detector.saturate(sample.background_cps + detector.dark_cps)
    peaks = [detector.saturate(e.peak_rate_cps + sample.background_cps + detector.dark_cps)
             - base for e in emitters]
    sigma = np.median(np.array([np.asarray(e.sigma_um, dtype=float) for e in emitters]), axis=0)
    return Calibration(sigma_um=tuple(float(v) for v in sigma),
                       peak_rate_cps=float(np.percentile(peaks, 90)) if len(peaks) > 1
                       else float(peaks[0]), background_cps=float(base),
                       dwell_s=float(scenario.dwell_s if dwell_s is None else dwell_s))


def scenario_names() -> list[str]:
    """Return the names accepted by :func:`make_scenario`."""
    return list(_SCENARIOS)


def make_scenario(name: str = "default", seed: int = 0,
                  psf: str | PSFModel | None = None) -> Scenario:
    """Return the scenario ``name`` built with ``seed`` (same seed, same sample and truth),
    seen through ``psf`` (a :data:`~find_plugin.sim.optics.PSF_PRESETS` name or a model;
    None or "gaussian": each emitter's own Gaussian), see :func:`with_psf`."""
    try:
        build = _SCENARIOS[name]
    except KeyError:
        raise ValueError(
            f"unknown scenario {name!r}; choose one of {', '.join(_SCENARIOS)}") from None
    model = resolve_psf(psf)
    return with_psf(build(int(seed)), model)


def with_psf(scenario: Scenario, psf: str | PSFModel | None) -> Scenario:
    """Put ``psf`` (a preset name or a model; None or "gaussian": no change) under every
    emitter of ``scenario``, in place, and return it.

    The emitters' ``sigma_um`` become the model's ``fitted_sigma_um`` (so that whatever reads
    the scenario's sigma, e.g. :func:`scenario_calibration`, gets the honest value); the start
    and the coarse positions keep their normalised offsets, now from each emitter's true peak
    (``Sample.peak_position_um``: nominal position + ``peak_offset_um``) in units of the fitted
    sigma, as a coarse scan through that PSF would see them. Positions are unchanged.
    """
    model = resolve_psf(psf)
    if model is None:
        return scenario
    fitted = np.asarray(model.fitted_sigma_um, dtype=float)
    shift = np.asarray(model.peak_offset_um, dtype=float)
    old = 0.0 if scenario.psf is None else np.asarray(scenario.psf.peak_offset_um, dtype=float)
    emitters = scenario.emitters

    def moved(point: np.ndarray, k: int) -> np.ndarray:
        e = emitters[k]
        return e.position_um + shift + (point - e.position_um - old) * fitted / e.sigma_um

    if len(scenario.coarse_positions_um) == len(emitters):
        scenario.coarse_positions_um = np.array(
            [moved(p, k) for k, p in enumerate(scenario.coarse_positions_um)]).reshape(-1, 3)
    scenario.start_um = moved(np.asarray(scenario.start_um, dtype=float), 0)
    for e in {id(e): e for e in [*emitters, *scenario.sample.emitters]}.values():
        e.sigma_um = fitted.copy()
    scenario.sample.set_psf(model)
    scenario.psf = model
    scenario.description += f" PSF {model.name}: {model.description}."
    return scenario
