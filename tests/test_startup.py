"""Start-up: ``--help`` answers at once, a focus starts without what it never uses.

Every check runs a fresh interpreter: what a command imports is only visible there.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys

import pytest

from find_plugin.bench.startup import HEAVY, help_commands, help_imports

#: Every command's and every benchmark's ``--help`` (the top level first).
HELPS = help_commands()


def test_every_command_and_benchmark_has_its_help_checked():
    from find_plugin.cli import BENCHMARKS, COMMANDS

    commands = {a[0] for a in HELPS if a[0] != "bench" and len(a) == 2}
    benchmarks = {a[1] for a in HELPS if a[0] == "bench" and len(a) == 3}
    assert commands == set(COMMANDS) and {"methods", "backends", "report"} <= commands
    assert benchmarks == set(BENCHMARKS) and ["bench", "--help"] in HELPS


def _importtime(argv: list[str]) -> tuple[int, set[str]]:
    """Run ``python -X importtime -m find_plugin ARGV``: exit code and every module imported."""
    proc = subprocess.run([sys.executable, "-X", "importtime", "-m", "find_plugin", *argv],
                          capture_output=True, text=True, timeout=120)
    names = set(re.findall(r"^import time:\s+\d+ \|\s+\d+ \|\s*(\S+)\s*$", proc.stderr,
                           re.MULTILINE))
    return proc.returncode, names


def _heavy(names: set[str]) -> list[str]:
    return sorted(n for n in names if any(n == h or n.startswith(h + ".") for h in HEAVY))


@pytest.mark.parametrize("argv", HELPS, ids=" ".join)
def test_help_imports_neither_scipy_nor_the_experiment_machinery_nor_pint(argv):
    code, names = _importtime(argv)
    assert code == 0
    assert "find_plugin.cli" in names  # the check sees the imports
    assert not _heavy(names), _heavy(names)[:10]
    probe = help_imports(argv)  # and sys.modules at the end agrees
    assert probe["exit code"] == 0 and probe["heavy imports"] == "none", probe


def test_import_find_plugin_is_light():
    proc = subprocess.run([sys.executable, "-c", "import sys, find_plugin; print(sorted("
                           "m for m in sys.modules if m.split('.')[0] in ('numpy', 'scipy', "
                           "'pymeasure', 'pint')))"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0 and proc.stdout.strip() == "[]", proc.stdout + proc.stderr


def test_a_job_imports_the_experiment_machinery_without_ipython():
    code = ("import sys; from find_plugin.cli.lazy import import_experiment; "
            "import_experiment(); import pymeasure.experiment as e; "
            "print(e.Procedure.__name__, 'IPython' in sys.modules, 'pandas' in sys.modules)")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == ["Procedure", "False", "False"]
    assert "IPython" not in proc.stderr  # PyMeasure's "could not be imported" is not shown
    later = ("import sys; from find_plugin.cli.lazy import import_experiment; "
             "import_experiment(); import importlib.util; "
             "print(sys.modules.get('IPython', 'absent'), sys.modules.get('pandas', 'absent'))")
    proc = subprocess.run([sys.executable, "-c", later], capture_output=True, text=True,
                          timeout=120)
    assert proc.stdout.split() == ["absent", "absent"]  # held back only while importing


def test_the_units_the_command_line_takes_without_pint_are_pints():
    """Every unit the fast path accepts parses in pint's own registry, and every unit of the
    procedures' columns is one of them (else that procedure would pay for the registry)."""
    import pint
    from pymeasure.experiment import Procedure

    from find_plugin.cli.lazy import _UNITS, CHECKED_UNITS
    from find_plugin.procedures import FocusProcedure, SurveyProcedure, TrackProcedure

    registry = pint.UnitRegistry()
    for text in CHECKED_UNITS:
        assert isinstance(registry.Quantity(text).units, pint.Unit), text
    for procedure in (FocusProcedure, SurveyProcedure, TrackProcedure):
        for column in procedure.DATA_COLUMNS:
            match = _UNITS.search(column)
            assert match is None or match.group("units") in CHECKED_UNITS, column
        assert set(Procedure.parse_columns(procedure.DATA_COLUMNS)) == {
            c for c in procedure.DATA_COLUMNS if _UNITS.search(c)}


#: A focus run by the command line in a fresh interpreter; ``plain`` first imports PyMeasure
#: as it is (its own unit check, pandas and pint's registry). Prints what was imported.
_FOCUS = """
import sys
if sys.argv[1] == "plain":
    import pymeasure.experiment
from find_plugin.cli import main
assert main(["focus", "--output", sys.argv[2], "--quiet"]) == 0
import pint
print(sorted(m for m in ("pandas", "scipy.stats", "scipy.special", "scipy.optimize",
                         "IPython", "PySide6") if m in sys.modules),
      type(pint.get_application_registry()._registry).__name__)
from pymeasure.experiment import Results
from find_plugin.procedures.focus import FocusProcedure
print(len(Results.load(sys.argv[2], FocusProcedure).data))
"""


def test_a_focus_writes_pymeasures_csv_without_pints_registry_pandas_or_scipy(tmp_path):
    runs = {}
    for kind in ("fast", "plain"):
        out = tmp_path / f"{kind}.csv"
        proc = subprocess.run([sys.executable, "-c", _FOCUS, kind, str(out)],
                              capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr
        runs[kind] = (out.read_bytes(), proc.stdout.splitlines())
    fast, plain = runs["fast"], runs["plain"]
    assert fast[1][-2] == "[] LazyRegistry"  # nothing heavy, the registry never set up
    assert "'pandas'" in plain[1][-2] and plain[1][-2].endswith(" UnitRegistry")  # control
    assert fast[0] == plain[0]  # the same CSV, byte for byte
    assert int(fast[1][-1]) > 3  # and PyMeasure reads it back (pandas imported then)


def test_bench_startup_measures_the_goals(tmp_path):
    out = tmp_path / "startup.json"
    proc = subprocess.run([sys.executable, "-m", "find_plugin", "bench", "startup", "--quick",
                           "--json", str(out)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    payload = json.loads(out.read_text())
    names = [row["command"] for row in payload["rows"]]
    assert names[0] == "python -c 'import numpy'" and "find-plugin focus" in names
    assert all(row["median (s)"] > 0 for row in payload["rows"])
    goals = payload["goals"]
    assert goals["--help / import numpy"] > 0 and goals["--help / import numpy goal"] == 3.0
    assert "goal <= 3x" in proc.stdout and "goal <= 1 s" in proc.stdout
