"""The recipes of docs/architecture.md, followed literally: a counter backend and a focusing
method from another distribution, and the same two files inside this package.

The files are the recipes' own ``# file:`` blocks. A distribution is a ``*.dist-info`` with the
``entry_points.txt`` that pip writes from the recipe's ``pyproject.toml``, on a temporary path
given to a fresh interpreter (``PYTHONPATH``), so nothing is installed into this one. The focus
runs ``python -m find_plugin focus`` with the E-727 emulator as the stage (TCP), the new
``tcp-counter://`` backend counting the same simulated sample, and ``--method gentle``.
"""

from __future__ import annotations

import os
import re
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from find_plugin.loops import columns as C
from find_plugin.sim.microscope import SimulatedMicroscope
from find_plugin.sim.server import EmulatorServer

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    tomllib = pytest.importorskip("tomli")

ROOT = Path(__file__).resolve().parents[1]
RECIPES = (ROOT / "docs" / "architecture.md").read_text(encoding="utf-8")
BLOCK = re.compile(r"^( *)```\w+\n\1# file: (\S+)\n(.*?)^\1```", re.MULTILINE | re.DOTALL)


def recipe_files(title: str) -> dict[str, str]:
    """Return the ``# file:`` blocks of the recipe section ``title``: path -> text."""
    section = RECIPES.split(f"### {title}", 1)[1].split("\n### ", 1)[0]
    files = {}
    for indent, path, body in BLOCK.findall(section):
        files[path] = "".join(line[len(indent):] + "\n" for line in body.splitlines())
    return files


def install(files: dict[str, str], where: Path) -> None:
    """Write the recipe's modules into ``where`` and its pyproject.toml as the dist-info pip
    would make of it (METADATA and entry_points.txt)."""
    project = tomllib.loads(files["pyproject.toml"])["project"]
    for path, text in files.items():
        if path != "pyproject.toml":
            (where / path).write_text(text, encoding="utf-8")
    dist = where / f"{project['name'].replace('-', '_')}-{project['version']}.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {project['name']}\n"
                                   f"Version: {project['version']}\n", encoding="utf-8")
    lines = []
    for group, entries in project["entry-points"].items():
        lines += [f"[{group}]", *(f"{name} = {value}" for name, value in entries.items()), ""]
    (dist / "entry_points.txt").write_text("\n".join(lines), encoding="utf-8")


@pytest.fixture(scope="module")
def plugins(tmp_path_factory) -> Path:
    """Both recipes installed as two distributions on one temporary path."""
    where = tmp_path_factory.mktemp("site")
    for title in ("Add a counter backend", "Add a focusing method"):
        install(recipe_files(title), where)
    return where


def run_cli(where: Path, *argv: str, timeout: float = 120) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(where), str(ROOT)])}
    return subprocess.run([sys.executable, "-m", "find_plugin", *argv], capture_output=True,
                          text=True, env=env, timeout=timeout, cwd=where)


class CountingDevice:
    """The device the recipe's backend talks to: answers "COUNT <dwell>" with the photons the
    simulated sample gives at the stage's true position over that dwell (real time)."""

    def __init__(self, microscope: SimulatedMicroscope) -> None:
        self.microscope = microscope
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.port = self.listener.getsockname()[1]
        self.requests = 0
        threading.Thread(target=self._serve, daemon=True).start()

    def _serve(self) -> None:
        while True:
            try:
                conn, _ = self.listener.accept()
            except OSError:
                return
            with conn, conn.makefile("rw", encoding="ascii") as stream:
                for line in stream:
                    dwell = float(line.split()[1])
                    t0 = self.microscope.clock.now()
                    time.sleep(dwell)
                    self.requests += 1
                    stream.write(f"{int(self.microscope._photons(t0, dwell))}\n")
                    stream.flush()

    def close(self) -> None:
        self.listener.close()


def test_the_recipes_blocks_are_complete():
    assert set(recipe_files("Add a counter backend")) == {"tcp_counter.py", "pyproject.toml"}
    assert set(recipe_files("Add a focusing method")) == {"gentle.py", "pyproject.toml"}


def test_installed_plugins_are_listed_and_named_in_the_help(plugins):
    methods = run_cli(plugins, "methods")
    assert methods.returncode == 0, methods.stderr
    assert "gentle: FiND-6 gentle" in methods.stdout and "from gentle" in methods.stdout
    backends = run_cli(plugins, "backends")
    assert "counter tcp-counter: from tcp-counter-backend" in backends.stdout, backends.stdout
    text = " ".join(run_cli(plugins, "focus", "--help").stdout.split())
    assert "kalman, gentle (find-plugin methods" in text
    assert "schemes: socket, serial, visa, tcp-counter;" in text  # --counter
    assert "schemes: socket, serial, visa;" in text  # --stage: no stage backend was added


def test_a_focus_through_the_command_line_with_the_installed_backend_and_method(plugins,
                                                                                 tmp_path):
    microscope = SimulatedMicroscope("default", seed=3, realtime=True)
    stage = EmulatorServer(microscope.stage_emulator, port=0)
    device = CountingDevice(microscope)
    try:
        proc = run_cli(plugins, "focus", "--stage", stage.url, "--counter",
                       f"tcp-counter://127.0.0.1:{device.port}", "--method", "gentle",
                       "--output", str(tmp_path / "focus.csv"), "--quiet")
    finally:
        stage.close()
        device.close()
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "focus ended focused" in proc.stdout, proc.stdout
    assert device.requests >= 10  # the photons came through the new backend
    lines = (tmp_path / "focus.csv").read_text().splitlines()
    assert any("gentle" in line for line in lines if line.startswith("#"))
    header = next(ln for ln in lines if not ln.startswith("#")).split(",")
    last = dict(zip(header, lines[-1].split(","), strict=True))
    final = np.array([float(last[C.X]), float(last[C.Y]), float(last[C.Z])])
    off = (final - microscope.true_emitter_position_um(0)) / microscope.sample.emitters[0].sigma_um
    assert np.linalg.norm(off) < 0.6


def test_the_same_files_inside_this_package(tmp_path):
    """The in-package form: the method module in core/methods/ plus its name in
    BUILTIN_MODULES, the backend module in instruments/ plus one register_counter line
    (here the two package directories are extended by a temporary one)."""
    method, backend = (recipe_files(t) for t in ("Add a focusing method",
                                                   "Add a counter backend"))
    (tmp_path / "gentle.py").write_text(method["gentle.py"], encoding="utf-8")
    (tmp_path / "tcp_counter.py").write_text(backend["tcp_counter.py"], encoding="utf-8")
    code = f"""
import find_plugin.core.methods as methods, find_plugin.instruments as instruments
from find_plugin.core.methods import registry
from find_plugin.instruments.backends import backend_for, register_counter
methods.__path__.append({str(tmp_path)!r}); instruments.__path__.append({str(tmp_path)!r})
registry.BUILTIN_MODULES += ("gentle",)
register_counter("tcp-counter", "find_plugin.instruments.tcp_counter:open_counter",
                 "photon counter over TCP")
print(registry.method_names()[-1], registry.method_info("gentle").origin)
print(backend_for("counter", "tcp-counter://127.0.0.1:9").opener)
"""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=60, env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == ["gentle", "find_plugin.core.methods.gentle",
                                   "find_plugin.instruments.tcp_counter:open_counter"]


def test_the_in_package_recipes_followed_literally_in_a_copy_of_the_package(tmp_path):
    """Literally: a copy of the package with the two files added where the recipes put them,
    ``gentle`` appended to BUILTIN_MODULES and the one register_counter line appended to
    backends.py, and no other edit; ``--help`` and ``find-plugin methods`` / ``backends`` list
    both at once."""
    import shutil

    method, backend = (recipe_files(t) for t in ("Add a focusing method",
                                                   "Add a counter backend"))
    copy = tmp_path / "find_plugin"
    shutil.copytree(ROOT / "find_plugin", copy, ignore=shutil.ignore_patterns("__pycache__"))
    (copy / "core" / "methods" / "gentle.py").write_text(method["gentle.py"], encoding="utf-8")
    (copy / "instruments" / "tcp_counter.py").write_text(backend["tcp_counter.py"],
                                                         encoding="utf-8")
    registry = copy / "core" / "methods" / "registry.py"
    text = registry.read_text(encoding="utf-8")
    listing = re.search(r"^BUILTIN_MODULES = \(([^)]*)\)", text, re.MULTILINE)
    registry.write_text(text[:listing.end(1)] + ', "gentle"' + text[listing.end(1):],
                        encoding="utf-8")
    line = re.search(r"`(register_counter\(\"tcp-counter\".*?\))`\.", RECIPES, re.DOTALL)
    with open(copy / "instruments" / "backends.py", "a", encoding="utf-8") as fh:
        fh.write(" ".join(line.group(1).split()) + "\n")
    env = {**os.environ, "PYTHONPATH": str(tmp_path)}

    def cli(*argv: str) -> str:
        proc = subprocess.run([sys.executable, "-m", "find_plugin", *argv], capture_output=True,
                              text=True, env=env, timeout=120, cwd=tmp_path)
        assert proc.returncode == 0, proc.stderr
        return proc.stdout

    help_text = " ".join(cli("focus", "--help").split())
    assert "gentle" in help_text and "tcp-counter" in help_text
    assert "gentle" in cli("methods") and "tcp-counter" in cli("backends")
