"""The statistics of a survey emitter's intensity trace and the no-signal verdict."""

import math

import numpy as np
import pytest

from find_plugin.loops.outcome import Status
from find_plugin.loops.survey_trace import (
    MIN_TRACE_SIGNIFICANCE,
    SEEN_MARGIN,
    TraceStats,
    no_signal_reason,
    no_signal_status,
    own_intensity,
    trace_stats,
    )


def _stats(mean: float, sd: float, significance: float = 0.0) -> TraceStats:
    return TraceStats(periods=5, mean_cps=mean, sd_cps=sd, i_max_cps=mean,
                      snr=math.nan, significance=significance)


def test_the_statistics_of_a_known_trace():
    stats = trace_stats([10.0, 12.0, 14.0], background_cps=2.0)
    assert stats.periods == 3
    assert stats.mean_cps == pytest.approx(12.0)
    assert stats.sd_cps == pytest.approx(2.0)  # the sample sd (ddof 1)
    assert stats.i_max_cps == pytest.approx(10.0)
    assert stats.snr == pytest.approx(6.0)
    assert stats.significance == pytest.approx(10.0 / (2.0 / math.sqrt(3)))
    assert stats.has_signal


def test_a_flat_trace_has_no_snr_but_its_signal_counts():
    stats = trace_stats(np.full(8, 5000.0), background_cps=1000.0)
    assert stats.sd_cps == 0.0
    assert math.isnan(stats.snr)  # NaN, never inf
    assert stats.significance == math.inf
    assert stats.has_signal


def test_a_flat_trace_at_the_background_has_no_signal():
    stats = trace_stats(np.full(8, 1000.0), background_cps=1000.0)
    assert math.isnan(stats.snr)
    assert stats.significance == 0.0
    assert not stats.has_signal


def test_a_single_period_has_no_sd_and_no_snr():
    stats = trace_stats([3000.0], background_cps=1000.0)
    assert math.isnan(stats.sd_cps) and math.isnan(stats.snr)
    assert stats.i_max_cps == pytest.approx(2000.0)
    assert stats.significance == math.inf  # above the background with no spread to measure


def test_an_empty_trace_has_no_signal():
    stats = trace_stats([], background_cps=1000.0)
    assert stats.periods == 0
    assert math.isnan(stats.mean_cps) and math.isnan(stats.i_max_cps)
    assert stats.significance == 0.0
    assert not stats.has_signal


def test_the_signal_threshold_is_the_minimum_significance():
    assert _stats(1.0, 1.0, MIN_TRACE_SIGNIFICANCE).has_signal
    assert not _stats(1.0, 1.0, np.nextafter(MIN_TRACE_SIGNIFICANCE, 0.0)).has_signal
    assert not _stats(1.0, 1.0, math.nan).has_signal


def test_a_blinking_trace_is_significant_though_its_snr_is_low():
    rng = np.random.default_rng(7)
    on = rng.random(200) < 0.5
    trace = np.where(on, 20000.0, 1000.0) + rng.normal(0.0, 100.0, 200)
    stats = trace_stats(trace, background_cps=1000.0)
    assert stats.snr < 3.0
    assert stats.has_signal


def test_bleached_when_the_run_saw_the_emitter_brighter_than_the_margin():
    bg, sd = 1000.0, 100.0
    threshold = (SEEN_MARGIN + MIN_TRACE_SIGNIFICANCE) * sd
    stats = _stats(bg, sd)
    seen = [bg, bg + threshold + 1.0, math.nan]
    unseen = [bg, bg + threshold - 1.0, math.nan]
    assert no_signal_status(stats, seen, bg, dwell_s=0.01) is Status.BLEACHED
    assert no_signal_status(stats, unseen, bg, dwell_s=0.01) is Status.NOT_FOUND


def test_without_a_trace_sd_the_noise_is_the_shot_noise_of_one_period():
    bg, dwell = 400.0, 0.01
    noise = math.sqrt(bg / dwell)  # 200 counts/s at the trace's mean
    threshold = (SEEN_MARGIN + MIN_TRACE_SIGNIFICANCE) * noise
    stats = _stats(bg, math.nan)
    assert no_signal_status(stats, [bg + threshold + 1.0], bg, dwell) is Status.BLEACHED
    assert no_signal_status(stats, [bg + threshold - 1.0], bg, dwell) is Status.NOT_FOUND


def test_the_shot_noise_is_at_least_that_of_one_count_per_second():
    dwell = 0.01
    threshold = (SEEN_MARGIN + MIN_TRACE_SIGNIFICANCE) * math.sqrt(1.0 / dwell)
    stats = _stats(0.0, 0.0)
    assert no_signal_status(stats, [threshold + 1.0], 0.0, dwell) is Status.BLEACHED
    assert no_signal_status(stats, [threshold - 1.0], 0.0, dwell) is Status.NOT_FOUND


def test_a_run_without_finite_rates_did_not_find_the_emitter():
    stats = _stats(1000.0, 10.0)
    assert no_signal_status(stats, [math.nan, math.nan], 1000.0, 0.01) is Status.NOT_FOUND
    assert no_signal_status(stats, [], 1000.0, 0.01) is Status.NOT_FOUND


def test_the_no_signal_reason_gives_the_trace_and_the_background():
    reason = no_signal_reason(_stats(1234.5678, 1.0), 1100.0)
    assert reason == "no signal at focus (trace 1235 counts/s; background 1100)"


def test_the_intensity_of_the_own_i_max():
    assert own_intensity(0.9, 1e5, 9e4) == pytest.approx(1.0)
    assert math.isnan(own_intensity(0.9, 1e5, 0.0))
    assert math.isnan(own_intensity(0.9, 1e5, math.nan))
    assert math.isnan(own_intensity(math.nan, 1e5, 9e4))
