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


def test_tracking_holds_intensity_under_drift():
    rows = paper.track_table(300, np.random.default_rng(303), iterations=300)
    for row in rows:
        if row["size (sigma/iteration)"] <= 0.03:
            assert row["mean intensity"] >= 0.98, row


def test_force_table_monte_carlo_agrees():
    rows = paper.force_table(20_000, np.random.default_rng(404))
    for row in rows:
        if row["table"] == "monte-carlo":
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
    n = data["N"]["snr"]
    fig3e = proc.stdout.split("Fig. 3e", 1)[1].splitlines()
    for snr, row in by_snr.items():
        line = next(ln for ln in fig3e if ln.startswith(f"| {snr:g} |"))
        assert f"| {row['t_focus median']:g} |" in line
    assert by_snr[5]["t_focus median"] <= 3
    assert by_snr[5]["success within 60"] >= 1 - 3 * math.sqrt(0.01 * 0.99 / n) - 0.01
    assert by_snr[20]["t_focus median"] <= 2
    optimum = [row for row in data["force"] if row["table"] == "optimum"]
    assert all(1.0 <= row["delta*"] <= 1.07 for row in optimum)  # the paper's delta_opt 1.03
    # the survey's design learning rate (SNR 10): the paper's 1.48
    assert data["survey"][0]["lambda design"] == pytest.approx(1.48, abs=0.005)
