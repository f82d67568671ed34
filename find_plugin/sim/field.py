"""Fields of emitters: random positions over a region with the paper's spread of brightness and
SNR, and the coarse emitter lists a user would have of them (µm, counts/s, s)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from .sample import PAPER_SIGMA_UM, Emitter, flicker_for_snr


@dataclass
class FieldSpec:
    """How :func:`random_field` draws emitters (rates in counts/s, distances in µm, times in s).

    Peak rates and SNRs are drawn log-uniformly in their ranges; the SNR is realised at
    ``reference_dwell_s`` through each emitter's ``flicker_rel`` (capped by the Poisson limit,
    so dim emitters may end below the drawn SNR, as in the paper where SNR and I_max correlate).
    """

    peak_range_cps: tuple[float, float] = (25e3, 250e3)
    snr_range: tuple[float, float] = (5.0, 50.0)
    reference_dwell_s: float = 0.01
    background_cps: float = 1000.0
    dark_cps: float = 100.0
    sigma_um: tuple[float, float, float] = PAPER_SIGMA_UM
    min_spacing_um: float = 4.0
    blinking_fraction: float = 0.0
    blink_off_rate_per_s: float = 20.0
    blink_on_rate_per_s: float = 30.0
    bleach_rate_per_s: float = 0.0


def random_field(
    n: int,
    region_um: Sequence[Sequence[float]],
    rng: np.random.Generator | int | None = 0,
    spec: FieldSpec | None = None,
    **spec_overrides,
) -> list[Emitter]:
    """Return ``n`` emitters at random positions inside ``region_um`` ((x0, x1), (y0, y1),
    (z0, z1)) µm, at least ``spec.min_spacing_um`` apart laterally, with peak rates and SNRs drawn
    as in the paper (I_max 25-250 kcps, SNR 5-50 at the reference dwell). ``spec_overrides`` are
    :class:`FieldSpec` fields (e.g. ``min_spacing_um=3.0``)."""
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n!r}")
    spec = _field_spec(spec, spec_overrides)
    region = np.asarray(region_um, dtype=float)
    if region.shape != (3, 2) or np.any(region[:, 1] < region[:, 0]):
        raise ValueError(f"region_um must be ((x0, x1), (y0, y1), (z0, z1)), got {region_um!r}")
    rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    positions: list[np.ndarray] = []
    attempts = 0
    while len(positions) < n:
        attempts += 1
        if attempts > 1000 * max(n, 1):
            raise ValueError(
                f"cannot place {n} emitters {spec.min_spacing_um} µm apart in {region_um!r}")
        p = rng.uniform(region[:, 0], region[:, 1])
        if positions:
            d = np.linalg.norm(np.array(positions)[:, :2] - p[:2], axis=1)
            if np.any(d < spec.min_spacing_um):
                continue
        positions.append(p)
    return field_emitters(positions, rng, spec)


def _field_spec(spec: FieldSpec | None, overrides: dict) -> FieldSpec:
    spec = spec if spec is not None else FieldSpec()
    for key in overrides:
        if key not in FieldSpec.__dataclass_fields__:
            raise ValueError(f"unknown random_field option {key!r}")
    return replace(spec, **overrides)


def field_emitters(
    positions_um: Sequence[Sequence[float]] | np.ndarray,
    rng: np.random.Generator | int | None = 0,
    spec: FieldSpec | None = None,
    **spec_overrides,
) -> list[Emitter]:
    """Return emitters at the given (n, 3) positions (µm) with photophysics drawn as in
    :func:`random_field` (peak rate and SNR log-uniform in ``spec``'s ranges, SNR realised at
    ``spec.reference_dwell_s`` through ``flicker_rel``, a ``spec.blinking_fraction`` of
    blinkers), named E000, E001, ... (E1000 and on past 999) in the given order."""
    spec = _field_spec(spec, spec_overrides)
    rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    positions = np.asarray(positions_um, dtype=float).reshape(-1, 3)
    lo_i, hi_i = spec.peak_range_cps
    lo_s, hi_s = spec.snr_range
    emitters = []
    for k, p in enumerate(positions):
        peak = float(np.exp(rng.uniform(np.log(lo_i), np.log(hi_i))))
        snr = float(np.exp(rng.uniform(np.log(lo_s), np.log(hi_s))))
        t = spec.reference_dwell_s
        flicker = flicker_for_snr(peak * t, spec.background_cps * t, spec.dark_cps * t, snr)
        blinks = rng.random() < spec.blinking_fraction
        emitters.append(Emitter(
            position_um=p, peak_rate_cps=peak, sigma_um=spec.sigma_um,
            blink_off_rate_per_s=spec.blink_off_rate_per_s if blinks else 0.0,
            blink_on_rate_per_s=spec.blink_on_rate_per_s if blinks else 0.0,
            bleach_rate_per_s=spec.bleach_rate_per_s, flicker_rel=flicker,
            name=f"E{k:03d}"))
    return emitters


def coarse_positions_um(
    emitters: Sequence[Emitter],
    rng: np.random.Generator | int | None = 0,
    error_sigmas: float | tuple[float, float] = (0.5, 2.0),
) -> np.ndarray:
    """Return (n, 3) coarse positions in µm: each true position displaced in a random direction
    by a normalised distance (in units of that emitter's sigmas) drawn uniformly in
    ``error_sigmas`` (a fixed value when a single number)."""
    rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    lo, hi = (error_sigmas, error_sigmas) if np.isscalar(error_sigmas) else error_sigmas
    if not 0 <= lo <= hi:
        raise ValueError(f"error_sigmas must be >= 0 with lo <= hi, got {error_sigmas!r}")
    out = np.empty((len(emitters), 3))
    for k, e in enumerate(emitters):
        u = rng.standard_normal(3)
        u /= np.linalg.norm(u)
        out[k] = e.position_um + e.sigma_um * u * rng.uniform(lo, hi)
    return out


def emitter_list_csv(
    emitters: Sequence[Emitter],
    positions_um: np.ndarray | None = None,
    rng: np.random.Generator | int | None = 0,
    error_sigmas: float | tuple[float, float] = (0.5, 2.0),
) -> str:
    """Return a CSV ``name,x_um,y_um,z_um`` (header line first) of coarse emitter positions:
    ``positions_um`` (n, 3) when given, else :func:`coarse_positions_um` with ``error_sigmas``."""
    if positions_um is None:
        positions_um = coarse_positions_um(emitters, rng, error_sigmas)
    positions_um = np.asarray(positions_um, dtype=float)
    if positions_um.shape != (len(emitters), 3):
        raise ValueError(f"positions_um must have shape ({len(emitters)}, 3), "
                         f"got {positions_um.shape}")
    lines = ["name,x_um,y_um,z_um"]
    for k, (e, p) in enumerate(zip(emitters, positions_um, strict=True)):
        name = e.name or f"E{k:03d}"
        lines.append(f"{name},{p[0]:.4f},{p[1]:.4f},{p[2]:.4f}")
    return "\n".join(lines) + "\n"
