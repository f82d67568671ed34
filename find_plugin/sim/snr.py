"""The in-focus SNR of a confocal emitter measurement and its inverses (counts per dwell, counts/s,
s). See :mod:`find_plugin.sim.sample` for the noise model."""

from __future__ import annotations

import math


def in_focus_snr(
    signal_counts: float,
    background_counts: float = 0.0,
    dark_counts: float = 0.0,
    technical_noise_rel: float = 0.0,
    flicker_rel: float = 0.0,
) -> float:
    """Return the in-focus SNR = N / std of the per-dwell counts.

    ``signal_counts`` N: the emitter's mean counts per dwell at focus; ``background_counts``:
    laser background counts per dwell (fluctuates with the technical noise); ``dark_counts``:
    dark counts per dwell. The variance is Poisson (N + background + dark) plus the variance of
    the mean ``(1 + a) * (N * (1 + b) + background)`` with ``a`` the technical and ``b`` the
    flicker fluctuation (independent Gaussians, relative std ``technical_noise_rel`` and
    ``flicker_rel``). Without technical noise and flicker this is ``N / sqrt(N + B)``.
    """
    n, bl, d = float(signal_counts), float(background_counts), float(dark_counts)
    if n < 0 or bl < 0 or d < 0:
        raise ValueError("counts must be >= 0")
    sa2, sb2 = technical_noise_rel**2, flicker_rel**2
    mean_sq = (1 + sa2) * (n * n * (1 + sb2) + 2 * n * bl + bl * bl)
    var = n + bl + d + mean_sq - (n + bl) ** 2
    return n / math.sqrt(var) if var > 0 else math.inf


def background_for_snr(
    peak_rate_cps: float,
    dwell_s: float,
    target_snr: float,
    dark_cps: float = 100.0,
    technical_noise_rel: float = 0.0,
) -> float:
    """Return the laser background rate (counts/s) giving ``target_snr`` at focus for an emitter
    of ``peak_rate_cps`` measured with ``dwell_s`` (the inverse of :func:`in_focus_snr`).

    Raises ValueError when the target is unreachable (above the background-free SNR).
    """
    if not (peak_rate_cps > 0 and dwell_s > 0 and target_snr > 0):
        raise ValueError("peak_rate_cps, dwell_s and target_snr must be > 0")
    n = peak_rate_cps * dwell_s
    d = dark_cps * dwell_s
    r2 = technical_noise_rel**2
    # var(x) = n + x + d + r2 (n + x)^2 must equal (n / snr)^2, x = background counts
    a = r2
    b = 1 + 2 * r2 * n
    c = n + d + r2 * n * n - (n / target_snr) ** 2
    if c > 0:
        best = in_focus_snr(n, 0.0, d, technical_noise_rel)
        raise ValueError(
            f"target_snr {target_snr!r} is unreachable for {peak_rate_cps!r} cps in {dwell_s!r} s "
            f"(at most {best:.3g} without background)")
    x = -c / b if a == 0 else (-b + math.sqrt(b * b - 4 * a * c)) / (2 * a)
    return x / dwell_s


def flicker_for_snr(signal_counts: float, background_counts: float, dark_counts: float,
                    target_snr: float) -> float:
    """Return the per-emitter ``flicker_rel`` giving ``target_snr`` (no technical noise), or 0
    when Poisson noise alone already gives an SNR at or below the target."""
    n = float(signal_counts)
    extra = (n / target_snr) ** 2 - (n + background_counts + dark_counts)
    return math.sqrt(extra) / n if extra > 0 and n > 0 else 0.0
