"""Argument checks shared by the core: each error names the argument and what was wrong."""

from __future__ import annotations

import numpy as np


def positive(name: str, value, allow_inf: bool = False) -> np.ndarray:
    """Return ``value`` as a float array after checking it is finite (unless allowed) and > 0."""
    arr = np.asarray(value, dtype=float)
    if np.any(np.isnan(arr)):
        raise ValueError(f"{name} must not be NaN, got {value!r}")
    if not allow_inf and np.any(~np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {value!r}")
    if np.any(arr <= 0):
        raise ValueError(f"{name} must be > 0, got {value!r}")
    return arr


def non_negative(name: str, value) -> np.ndarray:
    """Return ``value`` as a float array after checking it is finite and >= 0."""
    arr = np.asarray(value, dtype=float)
    if np.any(~np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {value!r}")
    if np.any(arr < 0):
        raise ValueError(f"{name} must be >= 0, got {value!r}")
    return arr


def epsilon(value: float) -> float:
    """Check the intensity tolerance eps lies in the open interval (0, 1)."""
    eps = float(value)
    if not np.isfinite(eps) or not 0.0 < eps < 1.0:
        raise ValueError(f"eps must be in the open interval (0, 1), got {value!r}")
    return eps


def finite_array(name: str, value, shape: tuple[int | None, ...]) -> np.ndarray:
    """Return ``value`` as a float array of ``shape`` (None = any length), all finite."""
    arr = np.asarray(value, dtype=float)
    mismatch = arr.ndim != len(shape) or any(
        s is not None and s != n for s, n in zip(shape, arr.shape, strict=True)
    )
    if mismatch:
        want = "x".join("N" if s is None else str(s) for s in shape)
        raise ValueError(f"{name} must have shape {want}, got {arr.shape}")
    if np.any(~np.isfinite(arr)):
        raise ValueError(f"{name} must be finite (no NaN or inf)")
    return arr


def per_axis(name: str, value, n_runs: int) -> np.ndarray:
    """Broadcast a scalar, a (3,) per-axis, an (N,) per-run or an (N, 3) value to (N, 3)."""
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 1 and arr.shape[0] == n_runs and n_runs != 3:
        arr = arr[:, None]
    try:
        out = np.broadcast_to(arr, (n_runs, 3)).astype(float)
    except ValueError:
        raise ValueError(
            f"{name} must be a scalar, per-axis (3,), per-run ({n_runs},) or ({n_runs}, 3); "
            f"got shape {arr.shape}"
        ) from None
    return out


def noise_model(snr, photons, background):
    """Return the validated (snr, photons, background) of a noise model: exactly one of the SNR
    (additive noise) or the photons at the peak (Poisson counts, on ``background`` photons),
    each a number or a per-run array; the other is None."""
    if (snr is None) == (photons is None):
        raise ValueError("give exactly one of snr (Gaussian noise) or photons (Poisson)")
    return (None if snr is None else positive("snr", snr, allow_inf=True),
            None if photons is None else positive("photons", photons),
            non_negative("background", background))
