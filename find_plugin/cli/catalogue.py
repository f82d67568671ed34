"""What ``find-plugin --help`` says, known without importing the algorithm or PyMeasure.

``--help`` must answer at once, so it cannot import the method registry (``core`` pulls in
scipy), the PSF presets (``sim``) or the Procedures (PyMeasure's experiment machinery and pint).
This module holds the names and defaults the help shows; ``tests/test_help_defaults.py``
checks every one of them against the registries and the Procedures' parameters, so they cannot
drift. The built-in methods and address schemes are read from the registering modules' sources
(:func:`builtin_methods`, :func:`builtin_schemes`: a new method module or backend line is listed
at once, with no edit here). A value typed on the command line is still checked against the
real registry when the command runs (:func:`registered`). The argparse types of the job options
(:func:`floats`, :func:`travel_limits`) live here too, for the same reason.
"""

from __future__ import annotations

import argparse
import functools
import os
import re
import sys
from collections.abc import Callable
from pathlib import Path

#: The defaults of focus / survey and of track.
DEFAULT_METHOD = "ml-placed"
DEFAULT_TRACKING_METHOD = "kalman"

#: The entry-point groups of other distributions' methods and backends
#: (``core.methods.registry.ENTRY_POINT_GROUP``, ``instruments.backends.ENTRY_POINT_GROUP``).
METHOD_GROUP = "find_plugin.methods"
BACKEND_GROUP = "find_plugin.backends"

#: ``sim.optics.psf_names()``: the Gaussian and the vectorial presets (grouped for the help).
DEFAULT_PSF = "gaussian"
PSFS = (DEFAULT_PSF, "air-0.8", "air-0.95",
        *(f"oil-{na}-water-{depth}um" for na in ("1.3", "1.4", "1.45") for depth in (0, 5, 10, 20)),
        *(f"air-0.95-cover{d:+d}um" for d in (-40, -20, 20, 40)))
PSF_SUMMARY = ("gaussian, air-0.8, air-0.95, oil-NA-water-Dum (NA 1.3, 1.4, 1.45; depth D 0, "
               "5, 10, 20 µm), air-0.95-coverDum (D -40, -20, +20, +40 µm)")

#: ``sim.scenarios.scenario_names()``.
SCENARIOS = ("default", "dim", "blinking", "bleaching", "drift", "field", "paper-field")

#: The calibration real hardware gets when a value is not given (``procedures.base``).
HARDWARE_SIGMA_UM = (0.12, 0.10, 0.37)
HARDWARE_PEAK_RATE_CPS = 200000.0
HARDWARE_BACKGROUND_CPS = 1100.0

#: Each job command's defaults: the values of its Procedure's parameters.
_SHARED = {"dwell": 0.002, "eps": 0.1, "snr": 0.0, "delta": 0.0, "learning_rate": 0.0,
           "box": 2.0, "max_step": 0.5}
JOB_DEFAULTS = {
    "focus": {**_SHARED, "scenario": "default", "method": DEFAULT_METHOD, "max_iterations": 60},
    "track": {**_SHARED, "scenario": "drift", "method": DEFAULT_TRACKING_METHOD, "box": 10.0,
              "duration": 60.0, "decimate": 1},
    "survey": {**_SHARED, "scenario": "field", "method": DEFAULT_METHOD, "dwell": 0.01,
               "max_iterations": 30, "trace_periods": 100, "pixel": (0.3, 0.25),
               "scan_dwell": 0.0015, "reference_every": 0.0, "search_budget": 0,
               "max_scan_hours": 2.0},
}

#: Where a job writes when ``--output`` is not given: a directory made in the current one
#: (``/data/`` is in the repository's .gitignore).
DEFAULT_OUTPUT = "data/"


@functools.cache
def _entry_point_names(group: str) -> tuple[str, ...]:
    """Return the names of the installed entry points of ``group`` (nothing is imported).

    Read as ``importlib.metadata.entry_points(group=...)`` finds them (the ``entry_points.txt``
    of every ``*.dist-info`` / ``*.egg-info`` on ``sys.path``, the first distribution of a name
    winning) without importing ``importlib.metadata``, which alone costs a third of a
    ``--help`` (tests/test_help_defaults.py checks that both agree)."""
    names: list[str] = []
    seen: set[str] = set()
    for folder in sys.path:
        try:
            entries = sorted(os.listdir(folder or "."))
        except OSError:
            continue
        for entry in entries:
            if not entry.endswith((".dist-info", ".egg-info")):
                continue
            dist = re.sub(r"[-_.]+", "_", entry.rpartition(".")[0].split("-")[0]).lower()
            if dist in seen:
                continue
            seen.add(dist)
            try:
                text = Path(folder or ".", entry, "entry_points.txt").read_text("utf-8")
            except OSError:
                continue
            names += _section_names(text, group)
    return tuple(names)


def _section_names(text: str, group: str) -> list[str]:
    """Return the names of section ``[group]`` of an ``entry_points.txt``."""
    names, inside = [], False
    for line in text.splitlines():
        line = line.strip()
        if line.startswith("["):
            inside = line == f"[{group}]"
        elif inside and "=" in line and not line.startswith(("#", ";")):
            names.append(line.split("=", 1)[0].strip())
    return names


_PACKAGE = Path(__file__).resolve().parents[1]


def _source(relative: str) -> str:
    return (_PACKAGE / relative).read_text(encoding="utf-8")


@functools.cache
def builtin_methods() -> tuple[str, ...]:
    """The built-in methods' names in the registry's order, read from the sources (the
    modules of ``core/methods/registry.py``'s ``BUILTIN_MODULES``, each name from its
    ``@register_method("name", ...)``), so that a new method module is listed without an
    edit here; importing the registry instead (scipy) when the sources are not readable."""
    try:
        listing = re.search(r"^BUILTIN_MODULES = \(([^)]*)\)", _source("core/methods/registry.py"),
                            re.MULTILINE)
        modules = re.findall(r'"(\w+)"', listing.group(1)) if listing else []
        names = tuple(name for module in modules for name in re.findall(
            r'@register_method\(\s*"([^"]+)"', _source(f"core/methods/{module}.py")))
    except OSError:
        names = ()
    if names:
        return names
    from ..core.methods import method_names  # pragma: no cover - an install without sources

    return tuple(method_names())  # pragma: no cover


@functools.cache
def builtin_schemes(role: str) -> tuple[str, ...]:
    """The address schemes ``instruments/backends.py`` registers for ``role`` ("stage",
    "counter"): its ``BUILTIN_SCHEMES`` and every ``register_<role>("scheme", ...)`` line at
    the module's top level, read from the source like :func:`builtin_methods`."""
    try:
        text = _source("instruments/backends.py")
    except OSError:  # pragma: no cover - an install without sources
        from ..instruments.backends import schemes

        return tuple(schemes(role))
    listing = re.search(r"^BUILTIN_SCHEMES = \(([^)]*)\)", text, re.MULTILINE)
    found = re.findall(r'"([^"]+)"', listing.group(1)) if listing else []
    found += re.findall(rf'^register_{role}\(\s*"([^"]+)"', text, re.MULTILINE)
    return tuple(dict.fromkeys(s.lower() for s in found))


def method_choices() -> list[str]:
    """Return the names ``--method`` takes: the built-in methods, then those other installed
    distributions declare (named by their entry points, none of them imported)."""
    builtin = builtin_methods()
    return [*builtin, *(n for n in _entry_point_names(METHOD_GROUP) if n not in builtin)]


def scheme_choices(role: str) -> list[str]:
    """Return the address schemes of ``role`` ("stage", "counter"): the built-in ones, then
    those other installed distributions declare (entry points ``<role>.<scheme>``)."""
    builtin = builtin_schemes(role)
    plugins = (name.partition(".")[2] for name in _entry_point_names(BACKEND_GROUP)
               if name.partition(".")[0] == role)
    return [*builtin, *(s.lower() for s in plugins if s and s.lower() not in builtin)]


#: What ``--stage`` / ``--counter`` take, before the list of schemes.
_ADDRESS_EXAMPLES = {"stage": "E-727 address, e.g. socket://192.168.0.5:50000",
                     "counter": "photon counter address, e.g. /dev/ttyUSB1"}


def address_help(role: str) -> str:
    """Return the help of ``--stage`` / ``--counter``: an example and every scheme a backend
    opens (installed ones too)."""
    return (f"{_ADDRESS_EXAMPLES[role]}, or SCHEME://... of a {role} backend (schemes: "
            f"{', '.join(scheme_choices(role))}; find-plugin backends lists them; default "
            "simulated)")


def method_help(default: str) -> str:
    """Return the help of ``--method``: every method name (installed ones too)."""
    return (f"focusing method: {', '.join(method_choices())} (find-plugin methods describes "
            f"them; default {default})")


def registered(kind: str) -> Callable[[str], str]:
    """An argparse type: a name of the ``kind`` ("method", "psf", "scenario") registry, looked
    up when a value is given (the registry is imported then, never for ``--help``)."""
    def names() -> list[str]:
        if kind == "method":
            from ..core.methods import method_names

            return list(method_names())
        if kind == "psf":
            from ..sim.optics import psf_names

            return list(psf_names())
        from ..sim.scenarios import scenario_names

        return list(scenario_names())

    def check(text: str) -> str:
        known = names()
        if text not in known:
            raise argparse.ArgumentTypeError(
                f"invalid choice: {text!r} (choose from {', '.join(known)})")
        return text
    check.__name__ = kind  # argparse names the type in its messages
    return check


def floats(count_options: tuple[int, ...], what: str) -> Callable[[str], tuple[float, ...]]:
    """An argparse type: comma-separated finite numbers, as many as one of ``count_options``."""
    def parse(text: str) -> tuple[float, ...]:
        try:
            values = tuple(float(v) for v in text.split(","))
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {what}") from None
        if len(values) not in count_options or not all(v == v and abs(v) < 1e300
                                                       for v in values):
            raise argparse.ArgumentTypeError(f"{text!r} is not {what}")
        return values
    return parse


def travel_limits(values: tuple[float, ...]) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Return ((x_lo, y_lo, z_lo), (x_hi, y_hi, z_hi)) µm from ``--travel`` values."""
    pairs = [values[0:2]] * 3 if len(values) == 2 else [values[0:2], values[2:4], values[4:6]]
    for (lo, hi), axis in zip(pairs, "xyz", strict=True):
        if not lo < hi:
            raise ValueError(f"--travel: the {axis} range [{lo:g}, {hi:g}] µm is empty "
                             "(give LO,HI with LO < HI)")
    return tuple(p[0] for p in pairs), tuple(p[1] for p in pairs)
