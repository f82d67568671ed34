"""Focusing metrics shared by the benchmarks: zone entry, fix95 (with a distribution-free
interval), the paper's success criterion (with a Wilson interval) and seconds to fix95.

A trace holds the focus estimate of N runs at C + 1 checkpoints (normalised offsets from the
emitter) and the cumulative measurements at each checkpoint (see
:class:`~find_plugin.bench.baselines.MethodTrace`).
"""

from __future__ import annotations

import math

import numpy as np

from ..core import TargetZone
from .baselines import MethodTrace

SETTLE_S = 5e-3


def stay_index(offsets: np.ndarray, zone: TargetZone) -> np.ndarray:
    """Return per run the first checkpoint from which the focus stays in the zone to the end
    (C + 1: never), from the (C+1, N, 3) normalised ``offsets``."""
    inside = zone.contains(offsets)
    t = inside.shape[0]
    out = ~inside
    last_out = np.where(out.any(axis=0), t - 1 - np.argmax(out[::-1], axis=0), -1)
    return np.where(inside[-1], last_out + 1, t)  # t = never settles


def quantile_ci(sorted_idx: np.ndarray, q: float, m: np.ndarray) -> tuple:
    """Return the ``q`` quantile of sorted checkpoint indices as measurements ``m``, with its
    distribution-free 95 % interval from binomial order statistics (None: beyond ``m``)."""
    from scipy import stats
    n = sorted_idx.size
    k = int(math.ceil(q * n)) - 1
    lo = int(stats.binom.ppf(0.025, n, q)) - 1
    hi = int(stats.binom.ppf(0.975, n, q))

    def val(i):
        i = min(max(i, 0), n - 1)
        j = sorted_idx[i]
        return None if j >= m.size else int(m[j])

    return val(k), val(lo), val(hi)


def wilson(k: int, n: int) -> tuple[float, float]:
    """Return the Wilson 95 % interval of a proportion k / n."""
    z = 1.959964
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    # clipped to [0, 1]: at k = 0 or n the rounding would leave -1e-17 ("-0 %" in a table)
    return max(centre - half, 0.0), min(centre + half, 1.0)


def metrics(trace: MethodTrace, dwell_s: float, settle_s: float = SETTLE_S,
            zone: TargetZone | None = None) -> dict:
    """Return the metric row of ``trace`` (see the module docstring)."""
    zone = zone or TargetZone()
    m = trace.measurements
    t_in = zone.t_focus(trace.offsets)
    entered = t_in >= 0
    entry = np.where(entered, m[np.maximum(t_in, 0)], np.inf)
    n = entry.size
    med = float(np.median(entry))
    p95 = float(np.quantile(entry, 0.95, method="higher"))
    succ = zone.success(trace.offsets)
    k = int(succ.sum())
    lo, hi = wilson(k, n)
    stay = np.sort(stay_index(trace.offsets, zone))
    fix, fix_lo, fix_hi = quantile_ci(stay, 0.95, m)
    seconds = None
    if fix is not None:
        j = int(np.searchsorted(m, fix))
        seconds = float(m[j] * dwell_s + trace.moves[j] * settle_s)
    return dict(method=trace.name, entry_med=None if math.isinf(med) else med,
                entry_p95=None if math.isinf(p95) else p95, success=k / n,
                success_ci=(round(lo, 4), round(hi, 4)), fix95=fix, fix95_ci=(fix_lo, fix_hi),
                seconds=seconds, budget=int(m[-1]), n=n)


