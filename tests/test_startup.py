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

#: ``--help`` of these imports nothing heavy (their modules are the command line's own).
LIGHT = [["--help"], ["focus", "--help"], ["track", "--help"], ["survey", "--help"],
         ["gui", "--help"], ["bench", "--help"], ["bench", "io", "--help"],
         ["bench", "soak", "--help"], ["bench", "startup", "--help"], ["methods", "--help"],
         ["backends", "--help"]]

#: Their modules import the algorithm (core, whose package imports scipy) at module level; the
#: fix is in those modules and in the core / sim / loops package __init__s.
HEAVY_MODULES = [a for a in help_commands() if a not in LIGHT]


def _importtime(argv: list[str]) -> tuple[int, set[str]]:
    """Run ``python -X importtime -m find_plugin ARGV``: exit code and every module imported."""
    proc = subprocess.run([sys.executable, "-X", "importtime", "-m", "find_plugin", *argv],
                          capture_output=True, text=True, timeout=120)
    names = set(re.findall(r"^import time:\s+\d+ \|\s+\d+ \|\s*(\S+)\s*$", proc.stderr,
                           re.MULTILINE))
    return proc.returncode, names


def _heavy(names: set[str]) -> list[str]:
    return sorted(n for n in names if any(n == h or n.startswith(h + ".") for h in HEAVY))


@pytest.mark.parametrize("argv", LIGHT, ids=" ".join)
def test_help_imports_neither_scipy_nor_the_experiment_machinery_nor_pint(argv):
    code, names = _importtime(argv)
    assert code == 0
    assert "find_plugin.cli" in names  # the check sees the imports
    assert not _heavy(names), _heavy(names)[:10]
    probe = help_imports(argv)  # and sys.modules at the end agrees
    assert probe["exit code"] == 0 and probe["heavy imports"] == "none", probe


@pytest.mark.parametrize("argv", HEAVY_MODULES, ids=" ".join)
@pytest.mark.xfail(reason="the command's module imports core/loops/sim at module level, and "
                          "their package __init__s import scipy (others' files)", strict=False)
def test_help_of_the_other_commands_is_light_too(argv):
    assert help_imports(argv)["heavy imports"] == "none"


def test_import_find_plugin_is_light():
    proc = subprocess.run([sys.executable, "-c", "import sys, find_plugin; print(sorted("
                           "m for m in sys.modules if m.split('.')[0] in ('numpy', 'scipy', "
                           "'pymeasure', 'pint')))"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0 and proc.stdout.strip() == "[]", proc.stdout + proc.stderr


def test_a_job_imports_the_experiment_machinery_without_ipython():
    code = ("import sys; from find_plugin.cli.lazy import import_experiment; "
            "import_experiment(); import pymeasure.experiment as e; "
            "print(e.Procedure.__name__, 'IPython' in sys.modules)")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == ["Procedure", "False"]
    assert "IPython" not in proc.stderr  # PyMeasure's "could not be imported" is not shown
    later = ("import sys; from find_plugin.cli.lazy import import_experiment; "
             "import_experiment(); import importlib.util; "
             "print(sys.modules.get('IPython', 'absent'))")
    proc = subprocess.run([sys.executable, "-c", later], capture_output=True, text=True,
                          timeout=120)
    assert proc.stdout.strip() == "absent"  # held back only while PyMeasure was imported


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
