"""``find-plugin bench startup``: how long a newcomer waits for the command line.

Wall times of fresh processes (``sys.executable``, the same interpreter and environment),
median of ``--repeat`` runs, the commands interleaved so that a busy machine slows all alike:

- ``python -c "import numpy"``: the yardstick (the floor of any scientific Python tool);
- ``python -c "import find_plugin"``;
- ``find-plugin --help`` and ``find-plugin focus --help``;
- ``find-plugin focus`` on the simulator (default method and scenario, a temporary output);
- the focus's own work: a second ``focus`` in a process that has run one already (imports
  done), i.e. what the run costs once nothing is left to import.

Goals: ``--help`` within 3x of ``import numpy``; ``focus`` within 1 s of ``--help``
plus its work. A second table runs every command's ``--help`` once and lists the heavy
libraries it imported (scipy, pint, PyMeasure's experiment machinery, pandas, Qt): ``--help``
should import none of them.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from .report import add_output_arguments, markdown_table, publish

#: Top-level modules whose import makes a ``--help`` slow.
HEAVY = ("scipy", "pint", "pymeasure.experiment", "pandas", "IPython", "PySide6", "pyqtgraph",
         "matplotlib")

#: Run in a fresh interpreter: the command's ``main(argv)``, then the heavy modules it
#: imported, as JSON on the last line of stdout.
_PROBE = """
import contextlib, io, json, sys
from find_plugin.cli import main
buffer = io.StringIO()
with contextlib.redirect_stdout(buffer):
    try:
        code = main(sys.argv[1:])
    except SystemExit as exc:
        code = exc.code
heavy = %r
print(json.dumps({"code": code, "heavy": sorted(h for h in heavy if h in sys.modules)}))
"""

#: Run in a fresh interpreter: two focus runs, the second one timed.
_WORK = """
import contextlib, io, sys, time
from find_plugin.cli import main
with contextlib.redirect_stdout(io.StringIO()):
    main(sys.argv[1:])
    t0 = time.perf_counter()
    code = main(sys.argv[1:])
print(time.perf_counter() - t0 if code == 0 else -1.0)
"""


def child_env(pycache: Path) -> dict[str, str]:
    """Return the environment of the timed processes: this one's, with bytecode caching on as
    on a user's machine (where ``pip install`` and the first run leave ``.pyc`` files). An
    environment that turns it off (``PYTHONDONTWRITEBYTECODE``, e.g. a test farm) would make
    every run compile the package's sources again; the cache then goes to ``pycache`` (a
    temporary directory) rather than into the source tree."""
    env = dict(os.environ)
    if env.pop("PYTHONDONTWRITEBYTECODE", None) or sys.dont_write_bytecode:
        env["PYTHONPYCACHEPREFIX"] = str(pycache)
    return env


def _timed(argv: list[str], env: dict[str, str]) -> tuple[float, float]:
    """Return the wall time and the CPU time (user + system, s) of running ``argv``;
    RuntimeError when it fails."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=600, env=env)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(argv[1:])} failed ({proc.returncode}): "
                           f"{proc.stderr.strip()[-300:]}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu


def _work(focus_args: list[str], env: dict[str, str] | None = None) -> float:
    proc = subprocess.run([sys.executable, "-c", _WORK, *focus_args], capture_output=True,
                          text=True, timeout=600, env=env)
    value = float(proc.stdout.strip().splitlines()[-1]) if proc.returncode == 0 else -1.0
    if value < 0:
        raise RuntimeError(f"the in-process focus failed: {proc.stderr.strip()[-300:]}")
    return value


def help_commands() -> list[list[str]]:
    """Return every command's and benchmark's ``--help`` argv (the top level first)."""
    from ..cli import BENCHMARKS, COMMANDS

    return [["--help"], *([c, "--help"] for c in COMMANDS), ["bench", "--help"],
            *(["bench", b, "--help"] for b in BENCHMARKS)]


def help_imports(argv: list[str]) -> dict:
    """Run ``find-plugin ARGV`` in a fresh interpreter: its wall time and heavy imports."""
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", _PROBE % (HEAVY,), *argv],
                          capture_output=True, text=True, timeout=600)
    wall = time.perf_counter() - t0
    try:
        probe = json.loads(proc.stdout.strip().splitlines()[-1])
    except (IndexError, ValueError):
        probe = {"code": proc.returncode, "heavy": ["(failed: " + proc.stderr[-200:] + ")"]}
    return {"command": "find-plugin " + " ".join(argv), "exit code": probe["code"],
            "wall (s)": wall, "heavy imports": ", ".join(probe["heavy"]) or "none"}


def measure(repeat: int, output: Path) -> dict:
    """Return the median wall and CPU times (s) and the goals' figures, ``repeat`` runs each
    after one round not counted (it fills the bytecode cache, see :func:`child_env`)."""
    py = sys.executable
    env = child_env(output / "pycache")
    focus_args = ["focus", "--output", f"{output}/", "--quiet"]
    probes = {
        "python -c 'import numpy'": [py, "-c", "import numpy"],
        "python -c 'import find_plugin'": [py, "-c", "import find_plugin"],
        "find-plugin --help": [py, "-m", "find_plugin", "--help"],
        "find-plugin focus --help": [py, "-m", "find_plugin", "focus", "--help"],
        "find-plugin focus": [py, "-m", "find_plugin", *focus_args],
    }
    work = "focus work (in process, imports done)"
    times: dict[str, list[float]] = {name: [] for name in probes}
    cpus: dict[str, list[float]] = {name: [] for name in probes}
    times[work] = []
    for counted in [False] + [True] * repeat:
        for name, argv in probes.items():
            wall, cpu = _timed(argv, env)
            if counted:
                times[name].append(wall)
                cpus[name].append(cpu)
        if counted:
            times[work].append(_work(focus_args, env))
    median = {name: statistics.median(values) for name, values in times.items()}
    numpy_s, help_s = median["python -c 'import numpy'"], median["find-plugin --help"]
    focus_s = median["find-plugin focus"]
    work_s = median[work]
    goals = {
        "--help / import numpy": help_s / numpy_s,
        "--help / import numpy goal": 3.0,
        "focus - (--help + work) (s)": focus_s - help_s - work_s,
        "focus - (--help + work) goal (s)": 1.0,
        "focus / import numpy": focus_s / numpy_s,
        "focus - (--help + work) / import numpy": (focus_s - help_s - work_s) / numpy_s,
    }
    rows = [{"command": name, "median (s)": median[name], "min (s)": min(values),
             "max (s)": max(values),
             "CPU median (s)": statistics.median(cpus[name]) if cpus.get(name) else "-",
             "runs": len(values)} for name, values in times.items()]
    return {"repeat": repeat, "rows": rows, "goals": goals,
            "bytecode": "cached in a temporary directory (PYTHONPYCACHEPREFIX; this "
                        "environment turns caching off)"
                        if env.get("PYTHONPYCACHEPREFIX") == str(output / "pycache")
                        else "cached as usual"}


def render(payload: dict) -> str:
    """Return the payload as markdown."""
    g = payload["goals"]
    lines = [
        "# `find-plugin bench startup`", "",
        f"Command: `{payload['command']}`; {payload['python']}; wall {payload['wall_s']} s; "
        f"load average {payload.get('load', '?')} on {os.cpu_count()} cores at the start (a "
        "busy machine slows every row: the CPU column, user + system time of the process, is "
        "less sensitive to it than wall time). Fresh processes, commands interleaved, one "
        f"round not counted, median of each; bytecode {payload.get('bytecode', '?')}.", "",
        markdown_table(payload["rows"]), "",
        f"- `--help` takes {g['--help / import numpy']:.2f}x `import numpy` (goal <= 3x): "
        + ("met" if g["--help / import numpy"] <= 3.0 else "NOT met"),
        f"- `focus` takes {g['focus - (--help + work) (s)']:.2f} s more than `--help` plus its "
        "work (goal <= 1 s): " + ("met" if g["focus - (--help + work) (s)"] <= 1.0
                                  else "NOT met")
        + (f"; `focus` takes {g['focus / import numpy']:.2f}x `import numpy` and the gap is "
           f"{g['focus - (--help + work) / import numpy']:.2f}x `import numpy` (on a busy "
           "machine every row is slower: scale by the time `import numpy` takes on yours)"
           if "focus - (--help + work) / import numpy" in g else ""), ""]
    if payload.get("help"):
        lines += ["Every `--help`, once, and the heavy libraries it imported "
                  f"({', '.join(HEAVY)}):", "", markdown_table(payload["help"])]
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``bench startup`` options."""
    add_output_arguments(parser)
    parser.add_argument("--repeat", type=int, default=5, metavar="N",
                        help="runs of each command, the median reported (default 5)")
    parser.add_argument("--quick", action="store_true",
                        help="2 runs of each and no per-command --help table (smoke run)")


def run(args: argparse.Namespace) -> int:
    """Run ``bench startup`` from parsed arguments."""
    if args.repeat < 1:
        raise ValueError("--repeat must be >= 1")
    t0 = time.perf_counter()
    load = ", ".join(f"{v:.1f}" for v in os.getloadavg()) if hasattr(os, "getloadavg") else "?"
    with tempfile.TemporaryDirectory(prefix="find-startup-") as tmp:
        payload = measure(2 if args.quick else args.repeat, Path(tmp))
    payload["help"] = [] if args.quick else [help_imports(a) for a in help_commands()]
    payload["command"] = "find-plugin bench startup" + (" --quick" if args.quick else "")
    payload["python"] = f"Python {sys.version.split()[0]}"
    payload["load"] = load
    payload["wall_s"] = round(time.perf_counter() - t0, 1)
    publish(render(payload), payload, args.json, args.markdown)
    return 0
