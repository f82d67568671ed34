"""Judging a survey emitter from its focus run and its trace (no hardware)."""

import math

import numpy as np
import pytest

from find_plugin.core import Calibration
from find_plugin.loops.outcome import Ending, FocusOutcome, Status
from find_plugin.loops.shape_verdict import ShapeVerdict
from find_plugin.loops.survey_judge import (
    FocusCost,
    Judging,
    focus_cost,
    focus_point,
    judge,
    never_in_zone_reason,
    retrospective_cost,
    unconfirmed_in_box,
    worth_tracing,
)
from find_plugin.loops.survey_trace import trace_stats

CAL = Calibration(sigma_um=(0.1, 0.1, 0.3), peak_rate_cps=1e5, background_cps=1e3,
                  dwell_s=1e-3)


def _outcome(rates, *, status=Status.FOCUSED, ending=Ending.FOCUSED, estimate=None,
             t_focus=-1, **kw) -> FocusOutcome:
    """A run whose centre stays at the origin, one iteration per 0.1 s."""
    rates = np.asarray(rates, dtype=float)
    n = rates.size
    traj = np.zeros((n, 3))
    est = np.full(3, np.nan) if estimate is None else np.asarray(estimate, dtype=float)
    return FocusOutcome(status, ending, "the run's reason", t_focus, n - 1, traj[0], traj[-1],
                        traj[-1], 1.0, 0.9, 1.0, None, 0.1 * n, traj, rates,
                        0.1 * np.arange(1, n + 1), measurements=7 * (n - 1), estimate_um=est,
                        **kw)


def _judging(wants_centre=True, n_average=3) -> Judging:
    return Judging(CAL, wants_centre, eps=0.1, n_average=n_average, trace_dwell_s=0.01)


def _bright(i_max=1e5, periods=10):
    """A trace with a clear signal of ``i_max`` counts/s above the background."""
    return trace_stats(CAL.background_cps + i_max + np.linspace(-100.0, 100.0, periods),
                       CAL.background_cps)


def _pair(kind="pair") -> ShapeVerdict:
    return ShapeVerdict(kind, None, 12, 2, members_um=np.array([[0.0, 0, 0], [0.3, 0, 0]]),
                        amplitudes_cps=np.array([7e4, 4e4]))


def test_only_a_focused_run_an_exhausted_one_or_an_unconfirmed_one_is_traced():
    rates = [CAL.background_cps] * 3
    assert worth_tracing(_outcome(rates), unconfirmed=False)
    exhausted = _outcome(rates, status=Status.NOT_FOCUSED, ending=Ending.MAX_ITERATIONS)
    assert worth_tracing(exhausted, unconfirmed=False)
    refused = _outcome(rates, status=Status.NOT_FOCUSED, ending=Ending.MOTION_REFUSED)
    assert not worth_tracing(refused, unconfirmed=False)
    assert worth_tracing(refused, unconfirmed=True)


def test_unconfirmed_counts_only_inside_the_box_at_the_estimate_or_else_the_last_centre():
    seen = []

    def inside(point):
        seen.append(np.asarray(point))
        return True

    rates = [CAL.background_cps] * 3
    assert not unconfirmed_in_box(_outcome(rates), inside) and not seen
    plain = _outcome(rates, status=Status.NOT_FOCUSED, ending=Ending.NOT_CONFIRMED)
    assert unconfirmed_in_box(plain, inside)
    np.testing.assert_array_equal(seen[-1], np.zeros(3))
    placed = _outcome(rates, status=Status.NOT_FOCUSED, ending=Ending.NOT_CONFIRMED,
                      estimate=[0.1, 0.2, 0.3])
    assert unconfirmed_in_box(placed, inside)
    np.testing.assert_array_equal(seen[-1], [0.1, 0.2, 0.3])
    assert not unconfirmed_in_box(placed, lambda point: False)


def test_the_focus_point_of_a_centre_method_is_the_mean_of_its_last_centres():
    run = _outcome([1.0] * 5)
    run.trajectory_um[:, 0] = np.arange(5.0)
    final, when = focus_point(run, t_run_s=100.0, wants_centre=True, n_average=2)
    np.testing.assert_allclose(final, [3.5, 0.0, 0.0])
    assert when == pytest.approx(100.0 + (0.4 + 0.5) / 2)


def test_the_focus_point_of_a_model_method_is_its_estimate_else_its_centres():
    run = _outcome([1.0] * 5, estimate=[1.0, 2.0, 3.0])
    final, when = focus_point(run, t_run_s=100.0, wants_centre=False, n_average=2)
    np.testing.assert_array_equal(final, [1.0, 2.0, 3.0])
    assert when == pytest.approx(100.5)
    no_estimate = _outcome([1.0] * 5)
    final, when = focus_point(no_estimate, t_run_s=0.0, wants_centre=False, n_average=2)
    np.testing.assert_array_equal(final, np.zeros(3))
    assert when == pytest.approx(0.45)


def test_the_retrospective_cost_needs_the_runs_rows():
    run = _outcome([1.0] * 5)
    assert retrospective_cost(run, 2, {}) == FocusCost(2)
    assert retrospective_cost(run, 2, {2: 15}) == FocusCost(2, 15, pytest.approx(0.3))
    assert math.isnan(retrospective_cost(run, 9, {9: 60}).seconds)  # past the run's times


def test_a_centre_methods_cost_is_retrospective_with_the_own_i_max():
    bg = CAL.background_cps
    run = _outcome([bg, bg + 5e4, bg + 9.5e4, bg + 9.6e4, bg + 9.7e4], t_focus=0)
    run.trajectory_um[:, 0] = [1.0, 0.5, 0.0, -0.5, -1.0]  # 5 sigma apart: one in the zone
    rows = {k: 7 * k + 1 for k in range(5)}
    judging = _judging(n_average=1)  # the estimate is the first centre above 1 - eps
    # with the calibration's I_max (1e5) the first centre above 1 - eps is iteration 2; with
    # an own I_max of 5e4, already iteration 1; with 2e5, none is
    assert focus_cost(run, 1e5, judging, rows) == FocusCost(2, 15, pytest.approx(0.3))
    assert focus_cost(run, 5e4, judging, rows) == FocusCost(1, 8, pytest.approx(0.2))
    assert focus_cost(run, 2e5, judging, rows) == FocusCost(-1)


def test_a_model_methods_cost_is_its_own():
    run = _outcome([1.0] * 5, t_focus=3, t_focus_measurements=4, t_focus_s=0.04)
    assert focus_cost(run, 1e5, _judging(wants_centre=False), {}) == FocusCost(3, 4, 0.04)


def test_no_signal_is_judged_before_anything_else():
    bg = CAL.background_cps
    run = _outcome([bg, bg + 9e4, bg], t_focus=1)
    flat = trace_stats(np.full(5, bg), bg)
    verdict = judge(run, flat, _judging(), {}, unconfirmed=True, shape=_pair(), own_member=1)
    assert verdict.status is Status.BLEACHED
    assert verdict.reason.startswith("no signal at focus")
    assert verdict.searchable and verdict.cost is None
    dark = _outcome([bg, bg, bg])
    verdict = judge(dark, flat, _judging(), {}, unconfirmed=False, shape=None, own_member=0)
    assert verdict.status is Status.NOT_FOUND


def test_an_unconfirmed_focus_with_signal_is_not_focused_for_the_runs_reason():
    run = _outcome([CAL.background_cps + 1e5] * 4)
    verdict = judge(run, _bright(), _judging(), {}, unconfirmed=True, shape=None, own_member=0)
    assert (verdict.status, verdict.reason, verdict.searchable) == (
        Status.NOT_FOCUSED, "the run's reason", True)


@pytest.mark.parametrize("wants_centre, words", [
    (True, "intensity never reached 1 - eps in 3 iterations (21 measurements)"),
    (False, "the estimate never reached the target zone with probability >= 0.95 in 3 "
            "iterations (21 measurements)"),
])
def test_a_run_never_in_zone_is_not_focused(wants_centre, words):
    run = _outcome([CAL.background_cps] * 4, t_focus=-1)
    assert never_in_zone_reason(run, wants_centre) == words
    verdict = judge(run, _bright(), _judging(wants_centre), {}, unconfirmed=False, shape=None,
                    own_member=0)
    assert (verdict.status, verdict.reason, verdict.searchable) == (
        Status.NOT_FOCUSED, words, True)
    assert verdict.i_max_cps == pytest.approx(1e5)


def test_a_focused_run_gives_its_cost_and_the_traces_i_max():
    run = _outcome([CAL.background_cps + 1e5] * 4)
    rows = {k: 7 * k + 1 for k in range(4)}
    verdict = judge(run, _bright(), _judging(), rows, unconfirmed=False, shape=None,
                    own_member=0)
    assert (verdict.status, verdict.reason, verdict.searchable) == (Status.FOCUSED, "", False)
    assert verdict.cost == FocusCost(0, 1, pytest.approx(0.1))
    assert verdict.i_max_cps == pytest.approx(1e5)


def test_a_blend_is_an_unresolved_pair_and_a_resolved_pair_takes_its_members_amplitude():
    run = _outcome([CAL.background_cps + 1e5] * 4)
    blend = _pair("blend")
    verdict = judge(run, _bright(), _judging(), {}, unconfirmed=False, shape=blend,
                    own_member=0)
    assert (verdict.status, verdict.reason) == (Status.PAIR_UNRESOLVED, blend.describe())
    assert verdict.cost is None and not verdict.searchable
    verdict = judge(run, _bright(), _judging(), {}, unconfirmed=False, shape=_pair(),
                    own_member=1)
    assert verdict.status is Status.FOCUSED
    assert verdict.i_max_cps == 4e4
