"""The layering rules of the package, enforced on its source (see docs/architecture.md).

- ``core`` imports only numpy, scipy, the standard library and itself;
- ``instruments`` never imports the loops, procedures, gui, cli, sim, bench or hardware;
- ``sim`` imports none of the loops, procedures, gui, cli, bench or hardware;
- ``io`` (file machinery: locks, checked writes, streamed maps) imports no other layer;
- ``loops`` imports neither PyMeasure's experiment machinery, the procedures, gui, cli, sim nor
  bench;
- only ``gui`` imports Qt or pyqtgraph (or PyMeasure's display package);
- the names of specific devices (``pi_gcs``, ``sr400``, ``GCSError``, ``SR400``) appear only in
  ``instruments`` (which holds the backend registry), ``sim`` and ``bench``;
- no module outside the two drivers and the emulators is longer than 500 lines.
"""

from __future__ import annotations

import ast
import re
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "find_plugin"
MODULES = sorted(PACKAGE.rglob("*.py"))
STDLIB = set(sys.stdlib_module_names)
QT = ("PySide6", "PyQt5", "PyQt6", "qtpy", "pyqtgraph", "pymeasure.display")
LONG_ALLOWED = {"instruments/pi_gcs.py", "instruments/sr400.py", "sim/e727.py", "sim/sr400.py"}


def _layer(path: Path) -> str:
    rel = path.relative_to(PACKAGE)
    return rel.parts[0] if len(rel.parts) > 1 else rel.stem


def _imports(path: Path) -> set[str]:
    """Return the absolute names of every module ``path`` imports (relative ones resolved)."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    package = ["find_plugin", *path.relative_to(PACKAGE).parent.parts]
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - node.level + 1]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module or ""
            names.add(module)
            names.update(f"{module}.{alias.name}" for alias in node.names)
    return names


def _uses(imports: set[str], prefixes) -> list[str]:
    return sorted(n for n in imports
                  if any(n == p or n.startswith(p + ".") for p in prefixes))


def _inner(*layers: str) -> list[str]:
    return [f"find_plugin.{layer}" for layer in layers]


@pytest.mark.parametrize("path", [p for p in MODULES if _layer(p) == "core"],
                         ids=lambda p: str(p.relative_to(PACKAGE)))
def test_core_imports_only_numpy_scipy_and_itself(path):
    bad = [n for n in _imports(path)
           if n.split(".")[0] not in STDLIB | {"numpy", "scipy", "__future__"}
           and not n.startswith("find_plugin.core")]
    assert not bad, bad


RULES = {
    "io": _inner("core", "instruments", "sim", "loops", "hardware", "procedures", "gui", "cli",
                 "bench", "reports"),
    "instruments": _inner("loops", "procedures", "gui", "cli", "sim", "bench", "hardware"),
    "sim": _inner("loops", "procedures", "gui", "cli", "bench", "hardware"),
    "loops": [*_inner("procedures", "gui", "cli", "sim", "bench", "hardware"),
              "pymeasure.experiment", "pymeasure"],
    "procedures": _inner("gui", "cli", "bench"),
}


@pytest.mark.parametrize("path", [p for p in MODULES if _layer(p) in RULES],
                         ids=lambda p: str(p.relative_to(PACKAGE)))
def test_layers_import_only_downwards(path):
    assert not _uses(_imports(path), RULES[_layer(path)])


@pytest.mark.parametrize("path", [p for p in MODULES if _layer(p) != "gui"],
                         ids=lambda p: str(p.relative_to(PACKAGE)))
def test_only_gui_imports_qt(path):
    assert not _uses(_imports(path), QT)


DEVICE_NAMES = re.compile(r"pi_gcs|sr400|GCSError|SR400")


@pytest.mark.parametrize("path", [p for p in MODULES
                                  if _layer(p) not in ("instruments", "sim", "bench")],
                         ids=lambda p: str(p.relative_to(PACKAGE)))
def test_device_names_stay_inside_instruments(path):
    lines = [f"{k}: {line.strip()}" for k, line in
             enumerate(path.read_text(encoding="utf-8").splitlines(), 1)
             if DEVICE_NAMES.search(line)]
    assert not lines, lines


@pytest.mark.parametrize("path", MODULES, ids=lambda p: str(p.relative_to(PACKAGE)))
def test_modules_stay_small(path):
    rel = str(path.relative_to(PACKAGE))
    n = len(path.read_text(encoding="utf-8").splitlines())
    assert rel in LONG_ALLOWED or n <= 500, f"{rel} has {n} lines"


def test_the_rules_see_the_real_imports():
    """The checker itself: it resolves relative imports and catches a forbidden one."""
    imports = _imports(PACKAGE / "loops" / "focus.py")
    assert "find_plugin.core.parameters" in imports and "find_plugin.loops.rig" in imports
    assert _uses({"find_plugin.sim.microscope"}, RULES["loops"])
    assert _uses({"pyqtgraph.graphicsItems"}, QT)
