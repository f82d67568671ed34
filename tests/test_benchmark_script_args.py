"""``benchmarks/survey_aberrated.py`` refuses bad arguments with exit 2 and one error line,
before it runs a survey or writes a file."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "survey_aberrated.py"


@pytest.mark.parametrize("args, words", [
    (["air-0.8", "x"], "FIELD_SEED: a whole number"),
    (["air-0.8", "3", "--sigma-scale", "1,2"], "three positive numbers"),
    (["air-0.8", "3", "--sigma-scale", "1,nan,1"], "three positive numbers"),
    (["air-0.8", "3", "--sigma-scale", "1,-1,1"], "three positive numbers"),
    (["no-such-psf", "3"], "unknown PSF 'no-such-psf'"),
])
def test_bad_arguments_are_one_line_and_exit_2(tmp_path, args, words):
    out = tmp_path / "a.csv"
    proc = subprocess.run([sys.executable, str(SCRIPT), args[0], args[1], str(out), *args[2:]],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    errors = [line for line in proc.stderr.splitlines() if not line.startswith(("usage", " "))]
    assert len(errors) == 1 and words in errors[0], proc.stderr
    assert not out.exists()


def test_an_output_in_no_directory_is_refused(tmp_path):
    proc = subprocess.run([sys.executable, str(SCRIPT), "air-0.8", "3",
                           str(tmp_path / "nowhere" / "a.csv")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "no directory" in proc.stderr
