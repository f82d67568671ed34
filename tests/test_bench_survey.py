"""``bench survey``: how it scores a survey against the simulator's truth, what its command
runs, and one real recovery run on a one-emitter field (the full runs are the stored benchmark,
benchmarks/survey.md, too long for the test suite)."""

from __future__ import annotations

import argparse
import json
from types import SimpleNamespace

import numpy as np
import pytest

import find_plugin.sim.scenarios as scenarios
from find_plugin.bench import survey as bench
from find_plugin.bench import survey_score as score
from find_plugin.hardware import open_hardware


def parse(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    bench.add_arguments(parser)
    return parser.parse_args(list(argv))


def test_a_focus_is_scored_in_the_zone_of_where_the_emitter_is_then():
    """In the zone at the true position at that moment; not 0.5 sigma off (the zone's radius
    is sqrt(2 eps) = 0.45 sigma), not where a drifting emitter was 20 minutes earlier, not
    NaN; the neighbour check names the emitter whose zone it is."""
    scenario = scenarios.field_scenario(4, n_emitters=3, drift_nm_per_s=5.0,
                                        region_um=((40.0, 60.0), (40.0, 60.0)))
    hw = open_hardware(scenario=scenario, seed=4)
    try:
        scope = hw.microscope
        for k, emitter in enumerate(scenario.emitters):
            here = scope.true_emitter_position_um(k, 10.0)
            sigma = np.asarray(emitter.sigma_um)
            assert score.in_zone(scope, k, 10.0, here)
            assert score.zones_of(scope, 10.0, here) == [k]
            assert not score.in_zone(scope, k, 10.0, here + sigma * [0.5, 0.0, 0.0])
            assert not score.in_zone(scope, k, 1210.0, here)  # 6 µm of drift later
            assert not score.in_zone(scope, k, 10.0, np.full(3, np.nan))
            assert not score.in_zone(scope, k, float("nan"), here)
    finally:
        hw.close()


def test_only_emitters_without_a_close_neighbour_count_as_isolated():
    sigma = (0.12, 0.10, 0.37)
    at = [(10.0, 10.0, 50.0), (10.06, 10.0, 50.0), (20.0, 20.0, 50.0), (20.3, 20.0, 50.0)]
    field = SimpleNamespace(emitters=[SimpleNamespace(position_um=np.array(p), sigma_um=sigma)
                                      for p in at])
    # 0.5 sigma apart (a pair), then 2.5 sigma apart (separable)
    assert score.isolated(field).tolist() == [False, False, True, True]
    assert score.isolated(field, min_sigmas=3.0).tolist() == [False, False, False, False]


def test_the_user_calibration_is_off_by_at_most_ten_percent_and_seeded():
    nominal = np.array([0.12, 0.10, 0.37])
    for seed in range(5):
        cal = bench.user_calibration(seed)
        assert np.all(np.abs(np.asarray(cal.sigma_um) / nominal - 1) <= 0.1)
        assert abs(cal.peak_rate_cps / 200e3 - 1) <= 0.1 and cal.dwell_s == 10e-3
        assert cal == bench.user_calibration(seed)
    assert bench.user_calibration(0) != bench.user_calibration(1)


def test_the_command_runs_the_parts_asked_for_and_writes_their_tables(monkeypatch, tmp_path):
    calls = []

    def fake(part):
        def run(seed, out, **kw):
            calls.append((part, seed, kw))
            return {"part": part, "search": kw.get("search"), "focused %": 97.5}
        return run

    for part in ("discovery", "drift", "recovery"):
        monkeypatch.setattr(bench, f"run_{part}", fake(part))
    out = tmp_path / "survey.json"
    assert bench.run(parse("--parts", "recovery", "--seed", "7", "--quick", "--json",
                           str(out), "--output", str(tmp_path))) == 0
    assert [(p, s, kw["search"], kw["quick"]) for p, s, kw in calls] == [
        ("recovery", 7, True, True), ("recovery", 7, False, True)]
    data = json.loads(out.read_text())
    assert data["seed"] == 7 and "drift" not in data and "discovery" not in data
    assert [row["search"] for row in data["recovery"]] == [True, False]


@pytest.mark.parametrize("parts", ["", "nothing", "drift,bogus"])
def test_unknown_parts_are_refused_before_anything_runs(parts, tmp_path):
    with pytest.raises(ValueError, match="--parts"):
        bench.run(parse("--parts", parts, "--output", str(tmp_path)))
    assert list(tmp_path.iterdir()) == []


def test_a_start_three_sigma_off_is_recovered_by_the_search(monkeypatch, tmp_path):
    """The recovery part for real on a one-emitter field: the start is 3-5 sigma off, the
    lost-start search finds the emitter and the focus ends in its zone."""
    field = scenarios.field_scenario

    def one_emitter(seed, **kw):
        return field(seed, **{**kw, "n_emitters": 1, "region_um": ((49.0, 51.0), (49.0, 51.0))})

    monkeypatch.setattr(scenarios, "field_scenario", one_emitter)
    row = bench.run_recovery(0, tmp_path, search=True, quick=True)
    assert row["emitters"] == 1 and row["searches"] == 1
    assert row["focused %"] == 100.0 and row["ended on a neighbour"] == 0
    assert 0 < row["median search cost (measurements)"] < 200
