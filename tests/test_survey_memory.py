"""A survey's memory does not grow with its list: the disk-backed listing answers as the
in-memory one did, is removed after the survey (also when reading the list fails), and a survey
of a long streamed list holds no more Python memory than one of a short list."""

from __future__ import annotations

import gc
import tempfile
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from find_plugin.core import Calibration
from find_plugin.hardware import open_hardware
from find_plugin.loops import columns as C
from find_plugin.loops.emitters import EmitterTarget
from find_plugin.loops.options import SurveyOptions
from find_plugin.loops.survey import survey
from find_plugin.loops.survey_listing import SurveyListing
from find_plugin.loops.survey_place import ListedPositions, PeakRegistry

CAL = Calibration(peak_rate_cps=200e3, background_cps=1100.0, dwell_s=10e-3)


def listings() -> set[str]:
    """The survey listings' directories now in the temporary directory."""
    return {p.name for p in Path(tempfile.gettempdir()).glob("find-survey-listing-*")}


def random_targets(n: int, seed: int) -> list[EmitterTarget]:
    """``n`` targets on 20 x 20 µm (dense: many share a lateral cell), a few listed twice at one
    position under two names, and some on cell borders."""
    rng = np.random.default_rng(seed)
    pos = rng.uniform(-10.0, 10.0, (n, 3))
    pos[:20] = np.round(pos[:20] / 2.0) * 2.0  # exactly on the grid's lines
    pos[20:30] = pos[30:40]  # one position, two names
    return [EmitterTarget(f"T{k}", tuple(map(float, p)), k, bool(k % 7 == 0))
            for k, p in enumerate(pos)]


def test_the_listing_answers_as_listed_positions_in_the_same_order():
    targets = random_targets(3000, seed=5)
    old = ListedPositions((t.name, t.position) for t in targets)
    rng = np.random.default_rng(6)
    with SurveyListing(iter(targets)) as new:
        assert len(new) == len(targets)
        assert list(new.targets()) == targets  # names, positions, lines, close pairs, order
        for _ in range(300):
            p, r = rng.uniform(-12.0, 12.0, 3), float(rng.uniform(0.0, 4.0))
            want = [(name, q.tolist()) for name, q in old.near(p, r)]
            got = [(name, q.tolist()) for name, q in new.near(p, r)]
            assert got == want
        new.add("late", (0.5, 0.5, 0.0))
        assert "late" in new and "T5" in new and "T5.b" not in new
        assert [n for n, _ in new.near(np.array([0.5, 0.5, 0.0]), 1e-9)] == ["late"]


def test_the_listings_peaks_answer_as_the_peak_registry():
    rng = np.random.default_rng(8)
    sigma = np.array([0.1, 0.12, 0.4])
    old, drift = PeakRegistry(), np.array([0.3, -0.2, 0.1])
    with SurveyListing() as listing:
        for k in range(400):
            final = rng.uniform(0.0, 2.0, 3)
            old.add(f"P{k}", final, drift)
            listing.peaks.add(f"P{k}", final, drift)
        asked = rng.uniform(0.0, 2.0, (500, 3))
        found = [listing.peaks.same_peak(p, drift, sigma) for p in asked]
        assert found == [old.same_peak(p, drift, sigma) for p in asked]
        assert sum(bool(f) for f in found) > 100  # the lookups were really tested


def test_the_listing_is_removed_after_use_and_when_reading_the_list_fails(monkeypatch,
                                                                          tmp_path):
    # a temporary directory of its own: another survey on the machine (a benchmark beside the
    # suite) makes and removes listings in the system's meanwhile
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    before = listings()
    assert before == set()
    with SurveyListing(random_targets(10, seed=1)) as listing:
        assert listing.path.name in listings() - before
        listing.mark_surveyed("T1")
        assert listing.surveyed("T1") and not listing.surveyed("T2")
    assert listings() == before

    def failing():
        yield from random_targets(5000, seed=2)
        raise ValueError("line 5001: not a number")

    hw = open_hardware(scenario="default", seed=3)
    try:
        with pytest.raises(ValueError, match="line 5001"):
            survey(hw.stage, hw.counter, CAL, failing(), "paper", SurveyOptions(clock=hw.clock))
    finally:
        hw.close()
    assert listings() == before


def run_survey(targets, surveyed: int, traced: bool = False, **options):
    """Survey ``targets`` on the simulator (quickly: no trace, no shape test) until
    ``surveyed`` rows are made; return the outcome, the rows given to on_row and, when
    ``traced``, the peak of the Python memory traced during the survey (B; else 0)."""
    hw = open_hardware(scenario="default", seed=3)
    rows: list[dict] = []
    peak = 0
    try:
        if traced:
            gc.collect()  # no garbage of earlier runs freed (or not) while traced
            tracemalloc.start()
        out = survey(hw.stage, hw.counter, CAL, targets, options=SurveyOptions(
            trace_periods=0, shape_test=False, search=False, clock=hw.clock,
            on_row=rows.append, should_stop=lambda: len(rows) >= surveyed, **options))
        if traced:
            peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
        hw.close()
    return out, rows, peak


def long_list(n: int):
    """The simulator's one emitter, then ``n`` more listed targets far from it (a generator:
    the list is never in memory as a whole)."""
    hw = open_hardware(scenario="default", seed=3)
    try:
        start = tuple(map(float, hw.microscope.scenario.coarse_positions_um[0]))
    finally:
        hw.close()
    yield EmitterTarget("E0", start)
    for k in range(n):
        yield EmitterTarget(f"far{k}", (float(k % 400) * 0.1, 90.0 + float(k // 400) * 0.01,
                                        50.0), k + 1)


def test_a_long_list_costs_no_more_memory_than_a_short_one():
    """One emitter surveyed of 10 001 and of 100 001 listed targets (the rest stopped by
    should_stop). The survey keeps nothing per listed target in Python: 90 000 more targets
    may add at most 1 byte each (90 kB; a survey holding its list in memory adds ~110 B each).
    SQLite's page cache, which tracemalloc does not see, is bounded by CACHE_KIB."""
    run_survey(long_list(0), 1)  # the modules a survey imports when it first runs
    short, rows_short, peak_short = run_survey(long_list(10_000), 1, traced=True)
    long, rows_long, peak_long = run_survey(long_list(100_000), 1, traced=True)
    assert len(rows_short) == len(rows_long) == 1 and long.stopped and short.stopped
    assert rows_long[0][C.OUTCOME] == rows_short[0][C.OUTCOME] == "focused"
    assert peak_long - peak_short <= 90_000 * 1


def test_without_kept_rows_the_outcome_summarises_the_same():
    hw = open_hardware(scenario="default", seed=3)
    try:
        listed = [EmitterTarget(f"E{k}", tuple(map(float, p)))
                  for k, p in enumerate(hw.microscope.scenario.coarse_positions_um[:1])]
    finally:
        hw.close()
    targets = [*listed, EmitterTarget("nothing", (30.0, 30.0, 50.0))]
    kept, rows_kept, _ = run_survey(targets, 2)
    tallied, rows_tallied, _ = run_survey(targets, 2, keep_rows=False)
    assert kept.rows == rows_kept and tallied.rows == []
    assert rows_tallied == rows_kept  # the same seeded survey
    assert tallied.summary() == kept.summary() and tallied.counts == kept.counts
    assert tallied.n_rows == kept.n_rows == 2
