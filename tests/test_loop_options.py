"""The loops' options objects (loops.options): frozen, checked once when made, a bad value
refused with the field's name before any motion."""

from __future__ import annotations

import dataclasses
import inspect

import pytest

from find_plugin.core import Calibration
from find_plugin.core.parameters import resolve_parameters
from find_plugin.loops import autocalibrate, discover, focus, survey, track
from find_plugin.loops import options as lo

CAL = Calibration(sigma_um=(0.12, 0.10, 0.37), peak_rate_cps=200e3, background_cps=1100.0,
                  dwell_s=2e-3)


@pytest.mark.parametrize(("cls", "kw", "name"), [
    (lo.FocusOptions, {"max_iterations": 0}, "max_iterations"),
    (lo.FocusOptions, {"max_iterations": 2.5}, "max_iterations"),
    (lo.FocusOptions, {"eps": 1.0}, "eps"),
    (lo.FocusOptions, {"bounding_box_um": -1.0}, "bounding_box_um"),
    (lo.FocusOptions, {"max_step_um": float("nan")}, "max_step_um"),
    (lo.FocusOptions, {"max_rate_cps": 0.0}, "max_rate_cps"),
    (lo.FocusOptions, {"settle_timeout_s": float("inf")}, "settle_timeout_s"),
    (lo.FocusOptions, {"should_stop": True}, "should_stop"),
    (lo.FocusOptions, {"clock": object()}, "clock"),
    (lo.FocusOptions, {"on_row": "rows"}, "on_row"),
    (lo.FocusOptions, {"zone_window": 0}, "zone_window"),
    (lo.FocusOptions, {"lost_threshold": 1.5}, "lost_threshold"),
    (lo.FocusOptions, {"max_measurements": 0}, "max_measurements"),
    (lo.TrackOptions, {"duration_s": 0.0}, "duration_s"),
    (lo.TrackOptions, {"duration_s": 1.0, "lost_threshold": None}, "lost_threshold"),
    (lo.TrackOptions, {"duration_s": 1.0, "max_refocus": -1}, "max_refocus"),
    (lo.TrackOptions, {"duration_s": 1.0, "velocity_window_s": 0.0}, "velocity_window_s"),
    (lo.SurveyOptions, {"trace_periods": -1}, "trace_periods"),
    (lo.SurveyOptions, {"n_average": 0}, "n_average"),
    (lo.SurveyOptions, {"trace_dwell_s": 0.0}, "trace_dwell_s"),
    (lo.SurveyOptions, {"reference_interval_s": -5.0}, "reference_interval_s"),
    (lo.SurveyOptions, {"search_radius": 0.0}, "search_radius"),
    (lo.SurveyOptions, {"search_budget": 0}, "search_budget"),
    (lo.SurveyOptions, {"listed_times_s": {"A": float("nan")}}, "listed_times_s"),
    (lo.SurveyOptions, {"done_names": "A"}, "done_names"),
    (lo.SurveyOptions, {"transit_step_um": 0.0}, "transit_step_um"),
    (lo.DiscoverOptions, {"region_um": (0, 0, 0, 1)}, "region_um"),
    (lo.DiscoverOptions, {"region_um": (0, 0, 1, 1), "dwell_s": 0.0}, "dwell_s"),
    (lo.DiscoverOptions, {"region_um": (0, 0, 1, 1), "z_um": float("nan")}, "z_um"),
    (lo.DiscoverOptions, {"region_um": (0, 0, 1, 1), "band_um": -1.0}, "band_um"),
    (lo.AutoCalibrationOptions, {"dwell_s": 0.0}, "dwell_s"),
    (lo.AutoCalibrationOptions, {"sigma_guess_um": (0.1, 0.1)}, "sigma_guess_um"),
    (lo.AutoCalibrationOptions, {"points_per_line": 5}, "points_per_line"),
    (lo.AutoCalibrationOptions, {"trace_periods": 2}, "trace_periods"),
    (lo.AutoCalibrationOptions, {"min_tail_sigmas": 2.0}, "min_tail_sigmas"),
])
def test_a_bad_value_is_refused_naming_the_field(cls, kw, name):
    with pytest.raises(ValueError, match=name):
        cls(**kw)


def test_options_are_frozen_normalised_and_checked_again_when_replaced():
    options = lo.FocusOptions(max_iterations=12.0, bounding_box_um=3)
    assert options.max_iterations == 12 and isinstance(options.max_iterations, int)
    assert isinstance(options.bounding_box_um, float)
    with pytest.raises(dataclasses.FrozenInstanceError):
        options.max_iterations = 5
    assert dataclasses.replace(options, eps=0.2).eps == 0.2
    with pytest.raises(ValueError, match="eps"):
        dataclasses.replace(options, eps=0.0)
    assert lo.FocusOptions().should_stop is lo.never_stop and not lo.never_stop()
    assert lo.SurveyOptions(done_names=["A", "B"]).done_names == frozenset({"A", "B"})
    with pytest.raises(TypeError, match="duration_s"):
        lo.TrackOptions()  # required


def test_the_defaults_are_each_jobs_own():
    assert lo.FocusOptions().bounding_box_um == 2.0 and lo.FocusOptions().max_iterations == 60
    assert lo.TrackOptions(duration_s=1.0).bounding_box_um == 10.0
    assert lo.SurveyOptions().max_iterations == 30 and lo.SurveyOptions().stop_when_focused is None
    assert lo.AutoCalibrationOptions().settle_timeout_s == 1.0


def test_a_focus_inside_a_run_takes_the_runs_shared_options_and_no_row_callback():
    rows = []
    run = lo.TrackOptions(duration_s=5.0, bounding_box_um=4.0, max_iterations=15,
                       max_rate_cps=1e6, lost_threshold=0.2, on_row=rows.append)
    inner = run.focus_options()
    assert isinstance(inner, lo.FocusOptions) and inner.on_row is None
    assert (inner.bounding_box_um, inner.max_iterations, inner.max_rate_cps) == (4.0, 15, 1e6)
    assert inner.lost_threshold == 0.3  # the focus's own rule, not the track's
    assert run.focus_options(max_iterations=3).max_iterations == 3


def test_resolve_takes_a_name_with_the_options_tuning_or_passes_resolved_parameters_on():
    params = lo.FocusOptions(snr=10.0, eps=0.2, max_step_um=0.3).resolve(CAL, "paper")
    assert (params.method, params.snr, params.eps, params.max_step_um) == ("paper", 10.0, 0.2,
                                                                            0.3)
    given = resolve_parameters(CAL, "paper", snr=5.0)
    assert lo.RunOptions(snr=20.0).resolve(CAL, given) is given


def test_every_loop_takes_stage_counter_calibration_method_options():
    for loop in (focus, track):
        assert list(inspect.signature(loop).parameters) == [
            "stage", "counter", "calibration", "method", "options"]
    assert list(inspect.signature(survey).parameters) == [
        "stage", "counter", "calibration", "targets", "method", "options"]
    assert list(inspect.signature(discover).parameters) == [
        "stage", "counter", "calibration", "options"]
    assert list(inspect.signature(autocalibrate).parameters) == ["stage", "counter", "options"]
    with pytest.raises(TypeError, match="FocusOptions"):
        focus(None, None, CAL, "paper", lo.SurveyOptions())
    with pytest.raises(TypeError, match="TrackOptions"):
        track(None, None, CAL, "kalman", None)
    with pytest.raises(TypeError, match="SurveyOptions"):
        survey(None, None, CAL, [], "paper", lo.FocusOptions())
