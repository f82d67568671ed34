"""Regression tests of the README's headline figures: bench hardware, compare and survey.

Each test is a quick fixed-seed run of the benchmark's own entry points on fewer runs (or a
smaller field) than the stored table in ``benchmarks/``, with seeds of its own (an independent
sample, not a replay), and holds every headline to the stored figure within the statistics of
both sample sizes, not to a number written here:

- a fraction (emitters discovered, focused, recovered; runs that stay in the zone by the stored
  fix95) passes unless the test's count is improbably low for a true rate at the lower end of
  the stored figure's Wilson 95 % interval: P(Bin(n, p_low) <= k) >= ALPHA;
- fix95 (the measurements after which 95 % of runs stay in the zone) is a fraction too: the runs
  that stay by the stored fix95 h, against p_low = the Wilson lower bound of the 95 % of the
  stored runs that did;
- a count that should be zero (false candidates, wrong "focused" claims) passes unless it is
  improbably high for the rate at the upper end of the stored 0 / N's interval, or the design
  bound where the product states one (a "focused" is claimed at probability >= 0.98).

ALPHA is one-sided per figure; with about fifteen figures a change that leaves the behaviour
as it is trips one with probability ~1.5 %, while a change that breaks a headline (fix95
doubled, a fifth of the emitters lost) fails. Each test runs in about 20 s or less on a quiet
2-core machine.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from find_plugin.bench.metrics import stay_index, wilson
from find_plugin.core import TargetZone
from find_plugin.core.methods import DEFAULT_METHOD

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"
ALPHA = 1e-3
#: The final check confirms a focus when the peak is in the zone with probability >= 0.98
#: (core.verification.FocusCheck): at most 2 % of "focused" claims may be wrong.
CLAIM_WRONG_RATE = 0.02


def stored(name: str) -> dict:
    return json.loads((BENCHMARKS / f"{name}.json").read_text(encoding="utf-8"))


def lower_bound(k: int, n: int) -> float:
    """The lower end of the Wilson 95 % interval of k / n."""
    return max(0.0, wilson(k, n)[0])


def upper_bound(k: int, n: int) -> float:
    """The upper end of the Wilson 95 % interval of k / n."""
    return min(1.0, wilson(k, n)[1])


def count_of(percent: float, n: int) -> int:
    """The count behind a stored percentage of n."""
    return int(round(percent / 100.0 * n))


def assert_not_worse(k: int, n: int, p_low: float, what: str) -> None:
    """k successes of n are consistent with a true rate of at least ``p_low``."""
    from scipy import stats

    p = float(stats.binom.cdf(k, n, p_low))
    assert p >= ALPHA, (f"{what}: {k} of {n} ({k / max(n, 1):.1%}) is below a rate of "
                        f"{p_low:.1%} (P = {p:.2g} < {ALPHA:g})")


def assert_not_more(w: int, n: int, p_high: float, what: str) -> None:
    """w failures of n are consistent with a true rate of at most ``p_high``."""
    from scipy import stats

    p = float(stats.binom.sf(w - 1, n, p_high)) if w > 0 else 1.0
    assert p >= ALPHA, (f"{what}: {w} of {n} is more than a rate of {p_high:.1%} allows "
                        f"(P = {p:.2g} < {ALPHA:g})")


def fix95_bound(n_stored: int) -> float:
    """The lower bound of the share of runs staying in the zone by the stored fix95."""
    return lower_bound(math.ceil(0.95 * n_stored), n_stored)


def test_the_statistics_catch_a_broken_figure_and_pass_an_unchanged_one():
    """The tolerance itself: 19/20 at a stored 148/150 passes, 12/20 fails; 0 wrong of 20
    passes against 2 %, 4 fail."""
    p_low = lower_bound(148, 150)
    assert_not_worse(19, 20, p_low, "unchanged")
    with pytest.raises(AssertionError, match="below a rate"):
        assert_not_worse(12, 20, p_low, "broken")
    assert_not_more(0, 20, CLAIM_WRONG_RATE, "unchanged")
    with pytest.raises(AssertionError, match="more than a rate"):
        assert_not_more(4, 20, CLAIM_WRONG_RATE, "broken")


# -- bench compare: fix95 with a user's knowledge (vectorised Monte-Carlo) ---------------------
COMPARE_RUNS = 800


def _compare_row(table: dict, label: str, method: str) -> tuple[dict, int]:
    from find_plugin.bench.compare import REALISTIC

    entry = next(c for c in table["conditions"] if c["label"] == label)
    row = next(r for r in entry["rows"] if r["method"] == REALISTIC[method])
    return row, int(entry["n"])


def test_compare_headline_fix95_with_what_a_user_knows():
    """bench compare's headline rows (I_max and sigma +-10 %, SNR +-30 %, no start distance):
    the default's fix95 at SNR 5, 10, 20 and FiND-6's at SNR 5, and the default needing fewer
    measurements than FiND-6 (their distribution-free 95 % intervals apart)."""
    from find_plugin.bench.compare import R0, conditions
    from find_plugin.bench.metrics import metrics
    from find_plugin.bench.montecarlo import random_starts
    from find_plugin.bench.realistic import realistic_trace

    table = stored("compare")
    by_label = {c["label"]: c for c in conditions()}
    zone = TargetZone()
    fix = {}
    for ci, (label, method) in enumerate((("SNR 5", DEFAULT_METHOD), ("SNR 5", "paper"),
                                          ("SNR 10", DEFAULT_METHOD),
                                          ("SNR 20", DEFAULT_METHOD))):
        row, n_stored = _compare_row(table, label, method)
        c = by_label[label]
        starts = random_starts(COMPARE_RUNS, R0, np.random.default_rng([20261220, ci, 999]))
        trace = realistic_trace(method, c, starts, c["budget"],
                                np.random.default_rng([20261220, ci, 40]))
        h = row["fix95"]
        assert h is not None, f"{label} {method}: the stored fix95 is beyond the budget"
        stay = stay_index(trace.offsets, zone)  # checkpoint index, never = size
        checkpoint = int(np.searchsorted(trace.measurements, h, side="right")) - 1
        k = int(np.sum(stay <= checkpoint))
        assert_not_worse(k, COMPARE_RUNS, fix95_bound(n_stored),
                         f"bench compare {label} {method}: runs in the zone from {h} "
                         f"measurements on")
        fix[(label, method)] = metrics(trace, c["dwell_s"])
    default, paper = fix[("SNR 5", DEFAULT_METHOD)], fix[("SNR 5", "paper")]
    assert default["fix95_ci"][1] is not None and paper["fix95_ci"][0] is not None
    assert default["fix95_ci"][1] < paper["fix95_ci"][0], (default["fix95_ci"],
                                                           paper["fix95_ci"])


# -- bench hardware: through the real drivers and emulators -----------------------------------
HARDWARE_RUNS = 20
HARDWARE_SURVEY = 30


def _hardware_row(table: dict, label: str, method: str) -> dict:
    entry = next(c for c in table["conditions"] if c["condition"] == label)
    return next(r for r in entry["rows"] if r["start"] == "60 %" and r["method"] == method)


def test_hardware_headline_fix95_and_claims_at_snr_5():
    """bench hardware, SNR 5 from the paper's 60 % start, the default told only what a user
    knows: the runs in the zone by the stored fix95 (17 measurements in the stored table), the
    share that declares "focused" within the budget, and the claims right where the stage was
    left."""
    from find_plugin.bench.hardware import TYPICAL_TAU_S, conditions
    from find_plugin.bench.hardware_runs import focus_run
    from find_plugin.core.methods import method_info

    table = stored("hardware")
    row = _hardware_row(table, "SNR 5", DEFAULT_METHOD)
    c = next(c for c in conditions() if c.label == "SNR 5")
    runs = [focus_run(DEFAULT_METHOD, c, 1.01, 20261220 + 97 * j, settle_tau_s=TYPICAL_TAU_S,
                      stop_when_focused=True,
                      knowledge_kw=dict(give_snr=method_info(DEFAULT_METHOD).needs_snr))
            for j in range(HARDWARE_RUNS)]
    zone, grid = TargetZone(), np.arange(c.budget + 1)
    offsets = np.stack([r.at(grid)[0] for r in runs], axis=1)
    stay = stay_index(offsets, zone)  # = measurements from which the run stays in the zone
    assert_not_worse(int(np.sum(stay <= row["fix95"])), HARDWARE_RUNS,
                     fix95_bound(row["n"]), f"bench hardware SNR 5: runs in the zone from "
                     f"{row['fix95']} measurements on")
    decided = [r for r in runs if r.decided_at >= 0]
    n_decided = count_of(100 * row["decided"], row["n"])
    assert_not_worse(len(decided), HARDWARE_RUNS, lower_bound(n_decided, row["n"]),
                     "bench hardware SNR 5: runs that declare focused")
    wrong = sum(not bool(zone.contains(r.at(np.array([r.decided_at]))[0][0])) for r in decided)
    assert_not_more(wrong, len(decided), CLAIM_WRONG_RATE,
                    "bench hardware SNR 5: 'focused' claims not in the zone")


def test_hardware_headline_survey_of_the_papers_emitters():
    """bench hardware's survey of the paper's emitters (brightness unknown per emitter): the
    share focused (declared and truly in the zone) within 156 measurements."""
    from find_plugin.bench.hardware import survey_runs

    table = stored("hardware")
    row = next(s for s in table["survey"] if s["method"] == DEFAULT_METHOD)
    key = "within 156 measurements"
    got = survey_runs(HARDWARE_SURVEY, 20261220, DEFAULT_METHOD)
    assert_not_worse(count_of(100 * got[key], HARDWARE_SURVEY), HARDWARE_SURVEY,
                     lower_bound(count_of(100 * row[key], row["n"]), row["n"]),
                     f"bench hardware survey: focused {key}")


# -- bench survey: unattended surveys through the real drivers --------------------------------
@pytest.fixture
def small_fields(monkeypatch):
    """bench survey's fields, shrunk to ``SMALL_FIELDS[n_emitters of the quick run]``."""
    from find_plugin.sim import scenarios

    field = scenarios.field_scenario

    def smaller(seed, **kw):
        n, region = SMALL_FIELDS.get(kw.get("n_emitters"), (None, None))
        if n is not None:
            kw = {**kw, "n_emitters": n, "region_um": region}
        return field(seed, **kw)

    monkeypatch.setattr(scenarios, "field_scenario", smaller)


#: the quick run's emitters -> (emitters, region (µm)) at about the same density
SMALL_FIELDS = {
    38: (16, ((40.0, 53.0), (40.0, 53.0))),   # discovery: 38 in 20 x 20 µm
    60: (30, ((20.0, 37.9), (20.0, 37.9))),   # drift: 60 in 25.3 x 25.3 µm
    40: (24, ((40.0, 55.5), (40.0, 55.5))),   # recovery: 40 in 20 x 20 µm
}
SURVEY_SEED = 3


def focused_rows(csv_path: Path) -> int:
    """The rows of a survey CSV that claim "focused"."""
    from find_plugin.loops import columns as C
    from find_plugin.loops.survey import read_survey_rows

    return sum(r[C.OUTCOME] == "focused" for r in read_survey_rows(csv_path))


def test_survey_headline_discovery(small_fields, tmp_path):
    """Discovery of a field with no list: the emitters discovered, no false candidate, the
    isolated discovered ones focused on their own emitter, and no "focused" claim wrong."""
    from find_plugin.bench import survey as bench

    ref = stored("survey")["discovery"]
    got = bench.run_discovery(SURVEY_SEED, tmp_path, quick=True)
    n_ref, n = ref["emitters"], got["emitters"]
    assert n == SMALL_FIELDS[38][0]
    assert_not_worse(count_of(got["discovered %"], n), n,
                     lower_bound(count_of(ref["discovered %"], n_ref), n_ref),
                     "bench survey: emitters discovered")
    assert_not_more(got["false candidates"], got["candidates"],
                    upper_bound(ref["false candidates"], ref["candidates"]),
                    "bench survey: false candidates")
    alone_ref, alone = ref["isolated discovered"], got["isolated discovered"]
    key = "focused % of isolated discovered"
    assert_not_worse(count_of(got[key], alone), alone,
                     lower_bound(count_of(ref[key], alone_ref), alone_ref),
                     "bench survey: isolated discovered emitters focused")
    assert_not_more(got["false claims"], focused_rows(tmp_path / "discovery_survey.csv"),
                    CLAIM_WRONG_RATE,
                    "bench survey discovery: 'focused' rows not on an emitter")


def test_survey_headline_drift_following(small_fields, tmp_path):
    """A listed field surveyed with drift following: the isolated emitters focused (stored:
    97.9 % of 469 over ~1.3 simulated hours), and no "focused" claim wrong."""
    from find_plugin.bench import survey as bench

    ref = next(r for r in stored("survey")["drift"]
               if r["follow drift"] and r["reference every (s)"] == "-")
    got = bench.run_drift(SURVEY_SEED, tmp_path, follow=True, quick=True)
    assert got["emitters"] == SMALL_FIELDS[60][0]
    key = "focused % of isolated"
    assert_not_worse(count_of(got[key], got["isolated"]), got["isolated"],
                     lower_bound(count_of(ref[key], ref["isolated"]), ref["isolated"]),
                     "bench survey: isolated emitters focused with drift following")
    assert_not_more(got["false claims"], focused_rows(tmp_path / "drift_on.csv"),
                    CLAIM_WRONG_RATE,
                    "bench survey drift: 'focused' rows not on their emitter")


def test_survey_headline_lost_start_recovery(small_fields, tmp_path):
    """Starts 3-5 sigma off: the share of searches that recover the emitter."""
    from find_plugin.bench import survey as bench

    ref = next(r for r in stored("survey")["recovery"] if r["search"])
    got = bench.run_recovery(SURVEY_SEED, tmp_path, search=True, quick=True)
    assert got["emitters"] == SMALL_FIELDS[40][0] and got["searches"] > 0
    key = "recovered by the search %"
    assert_not_worse(count_of(got[key], got["searches"]), got["searches"],
                     lower_bound(count_of(ref[key], ref["searches"]), ref["searches"]),
                     "bench survey: lost starts recovered by the search")
