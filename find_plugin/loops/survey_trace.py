"""The intensity trace a survey records at an emitter's focus, and what it says.

The trace is a few periods of counting at the final position (rates in counts/s; dwells in s).
Its mean above the background is the emitter's own I_max; its signal counts only when the mean
stands out from the background by :data:`MIN_TRACE_SIGNIFICANCE` standard errors. Without
signal, the focus run's centre rates tell an emitter that bleached (it was seen bright during
the run) from one that was never found.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .outcome import Status

#: Minimum significance of the trace's signal, (mean - background) / (standard error of the
#: mean), to count as an emitter. The standard error, not the per-period std, is the right
#: yardstick: a blinking emitter has a large per-period std but a clearly non-zero mean.
MIN_TRACE_SIGNIFICANCE = 3.0

#: How far (in per-period noise) above the background the run's brightest centre rate must
#: have been, beyond :data:`MIN_TRACE_SIGNIFICANCE`, for a trace without signal to mean bleached
SEEN_MARGIN = 5.0


@dataclass(frozen=True)
class TraceStats:
    """The statistics of one intensity trace.

    ``mean_cps`` and ``sd_cps`` (sample sd, ddof 1): counts/s over the periods (NaN without
    periods, resp. without two); ``i_max_cps``: the mean above the background (counts/s);
    ``snr``: mean / sd, NaN (never inf) unless two periods differ; ``significance``: ``i_max``
    in standard errors of the mean (inf for a signal with no spread to measure, 0 without
    periods).
    """

    periods: int
    mean_cps: float
    sd_cps: float
    i_max_cps: float
    snr: float
    significance: float

    @property
    def has_signal(self) -> bool:
        """Get whether the trace shows an emitter (significance >= the minimum; NaN: no)."""
        return self.significance >= MIN_TRACE_SIGNIFICANCE


def trace_stats(trace_cps, background_cps: float) -> TraceStats:
    """Return the statistics of ``trace_cps`` (counts/s per period) over ``background_cps``."""
    trace = np.asarray(trace_cps, dtype=float)
    n = len(trace)
    mean = float(np.mean(trace)) if n else math.nan
    sd = float(np.std(trace, ddof=1)) if n > 1 else math.nan
    i_max = mean - background_cps
    snr = mean / sd if sd > 0 and math.isfinite(sd) else math.nan
    sem = sd / math.sqrt(n) if n > 1 else math.nan
    significance = i_max / sem if sem > 0 else (math.inf if i_max > 0 else 0.0)
    return TraceStats(n, mean, sd, i_max, snr, significance)


def no_signal_status(stats: TraceStats, centre_rates_cps, background_cps: float,
                     dwell_s: float) -> Status:
    """Return BLEACHED or NOT_FOUND for a trace without signal.

    BLEACHED when the focus run's brightest finite centre rate (counts/s) stood above the
    background by more than (:data:`SEEN_MARGIN` + :data:`MIN_TRACE_SIGNIFICANCE`) times the
    trace's per-period noise: its sd, or without one the shot noise of a ``dwell_s`` (s)
    period at the trace's mean (at least 1 count/s).
    """
    rates = np.asarray(centre_rates_cps, dtype=float)
    finite = rates[np.isfinite(rates)]
    peak_seen = float(np.max(finite)) - background_cps if finite.size else -math.inf
    sd = stats.sd_cps
    noise = sd if sd > 0 else math.sqrt(max(stats.mean_cps, 1.0) / dwell_s)
    seen = peak_seen > SEEN_MARGIN * noise + MIN_TRACE_SIGNIFICANCE * noise
    return Status.BLEACHED if seen else Status.NOT_FOUND


def no_signal_reason(stats: TraceStats, background_cps: float) -> str:
    """Return the row's reason for a trace without signal (rates in counts/s)."""
    return (f"no signal at focus (trace {stats.mean_cps:.4g} counts/s; "
            f"background {background_cps:.4g})")


def own_intensity(final_intensity: float, peak_rate_cps: float, i_max_cps: float) -> float:
    """Return the focus run's final rate above background as a fraction of the emitter's own
    I_max (the trace's, counts/s); ``final_intensity`` is normalised to the calibration's
    ``peak_rate_cps``. NaN when either is unknown or ``i_max_cps`` is not positive."""
    focus_rate = float(final_intensity) * peak_rate_cps
    return focus_rate / i_max_cps if i_max_cps > 0 and math.isfinite(focus_rate) else math.nan
