"""The paper's acceptance figures, with fixed seeds and tolerances from the sample size.

For a claimed rate p measured on n runs the observed fraction must clear p minus three binomial
standard errors, sqrt(p (1 - p) / n).
"""

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from find_plugin.bench import paper


def binomial_floor(p: float, n: int) -> float:
    return p - 3 * math.sqrt(p * (1 - p) / n)


@pytest.fixture(scope="module")
def snr_rows():
    return {row["SNR"]: row for row in paper.snr_table(2000, np.random.default_rng(101))}


def test_snr5_focuses_in_three_iterations(snr_rows):
    row = snr_rows[5]
    assert row["t_focus median"] <= 3
    assert row["success within 60"] >= binomial_floor(0.99, 2000)


def test_snr20_median_two(snr_rows):
    assert snr_rows[20]["t_focus median"] <= 2


def test_snr1_enters_within_200(snr_rows):
    assert snr_rows[1]["entered <= 200"] >= binomial_floor(0.95, 2000)


def test_survey_isotropic_and_anisotropic():
    rows = {r["PSF"]: r for r in paper.survey_table(4000, np.random.default_rng(202))}
    assert rows["isotropic"]["focused <= 26"] >= binomial_floor(0.99, 4000)
    aniso = rows["anisotropic, one delta"]["focused <= 26"]
    assert 0.80 <= aniso <= 0.97


def rows_where(rows: list[dict], expected: int, **match) -> list[dict]:
    """Return the rows whose fields equal ``match`` (a callable value: a test of the field),
    insisting there are ``expected`` of them: a renamed row or column fails, never passes."""
    def fits(row, key, want):
        assert key in row, f"no column {key!r} in {sorted(row)}"
        return want(row[key]) if callable(want) else row[key] == want

    chosen = [r for r in rows if all(fits(r, k, v) for k, v in match.items())]
    assert len(chosen) == expected, (match, len(chosen), rows)
    return chosen


def test_tracking_holds_intensity_under_drift():
    rows = paper.track_table(300, np.random.default_rng(303), iterations=300)
    # no drift, and random walk / constant velocity of 0.01 and 0.03 sigma per iteration
    for row in rows_where(rows, 5, **{"size (sigma/iteration)": lambda s: s <= 0.03}):
        assert row["mean intensity"] >= 0.98, row


def test_force_table_monte_carlo_agrees():
    rows = paper.force_table(20_000, np.random.default_rng(404))
    for row in rows_where(rows, 7, table="monte-carlo"):
        assert row["deviation / (3 s.e. + 2 %)"] <= 1.0, row


def test_bench_paper_command_writes_json(tmp_path):
    out = tmp_path / "paper.json"
    proc = subprocess.run([sys.executable, "-m", "find_plugin", "bench", "paper", "--quick",
                           "--seed", "5", "--json", str(out)], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "Fig. 3e" in proc.stdout
    data = json.loads(out.read_text())
    assert data["seed"] == 5 and data["quick"] is True
    # the JSON holds the figures the tables print, and they say what the paper says (quick
    # run: N = 1000 per SNR, so the 3-sigma binomial floor of a 100 % rate is ~99 %)
    by_snr = {row["SNR"]: row for row in data["snr"]}
    assert {1, 5, 20} <= set(by_snr), sorted(by_snr)
    n = data["N"]["snr"]
    fig3e = proc.stdout.split("Fig. 3e", 1)[1].splitlines()
    for snr, row in by_snr.items():
        line = next(ln for ln in fig3e if ln.startswith(f"| {snr:g} |"))
        assert f"| {row['t_focus median']:g} |" in line
    assert by_snr[5]["t_focus median"] <= 3
    assert by_snr[5]["success within 60"] >= 1 - 3 * math.sqrt(0.01 * 0.99 / n) - 0.01
    assert by_snr[20]["t_focus median"] <= 2
    optimum = rows_where(data["force"], 5, table="optimum")  # SNR 1, 5, 20, 26, 100
    assert all(1.0 <= row["delta*"] <= 1.07 for row in optimum)  # the paper's delta_opt 1.03
    # the survey's design learning rate (SNR 10): the paper's 1.48
    assert data["survey"][0]["lambda design"] == pytest.approx(1.48, abs=0.005)
