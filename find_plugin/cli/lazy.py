"""Import PyMeasure's experiment machinery for a command, without what a headless run never uses.

A headless job (``focus``, ``track``, ``survey``) needs PyMeasure's Procedure, Results and
Worker: the CSV they write is PyMeasure's. Three things the package does at import or at a
Procedure's creation cost a command's start-up over a second and are never used there:

- ``pymeasure.experiment`` imports ``pymeasure.experiment.experiment``, which imports IPython
  (0.3-0.9 s) for the notebook plots of its ``Experiment`` class. It is held back (PyMeasure
  itself treats a missing IPython as optional) and importable normally again afterwards.
- ``pymeasure.experiment.results`` imports pandas (~0.5 s), used only to read a CSV back
  (``Results.data``). Its ``pd`` is a :class:`_Deferred` module that imports pandas on the first
  attribute asked for; ``sys.modules`` never holds the stand-in, so everyone else imports pandas
  as usual.
- every Procedure and every Results checks its ``DATA_COLUMNS`` units (``"X (um)"``) with pint's
  unit registry, whose set-up parses pint's definitions file (~0.5 s). For the units in
  :data:`CHECKED_UNITS` (those of this package's procedures; ``tests/test_startup.py`` checks
  each against pint's registry) :func:`_parse_columns` gives the unit text instead of pint's
  Unit object; PyMeasure uses it only to convert a pint Quantity written into that column,
  which pint does as well from the text. Any other unit goes to PyMeasure's own check. The CSV
  is byte for byte the same (``tests/test_startup.py``).

Only the command line calls :func:`import_experiment`; the windows and user scripts import
PyMeasure as it is.
"""

from __future__ import annotations

import importlib
import logging
import re
import sys
import threading
import types

#: Unit texts of ``DATA_COLUMNS`` known to parse in pint's registry (checked by a test).
CHECKED_UNITS = frozenset({"um", "um/s", "s", "cps", "sigma"})

#: PyMeasure's pattern for a column's unit (``Procedure.parse_columns``).
_UNITS = re.compile(r"\((?P<units>[\w/\(\)\*\t]+)\)")


class _Deferred(types.ModuleType):
    """Stands for module ``name`` and imports it on the first attribute asked for (thread-safe;
    then every attribute is the real module's)."""

    def __init__(self, name: str) -> None:
        super().__init__(name)
        self.__dict__["_deferred_lock"] = threading.Lock()
        self.__dict__["_deferred_real"] = None

    def __getattr__(self, attribute: str):
        if attribute.startswith("__") and attribute.endswith("__"):
            raise AttributeError(attribute)  # no import for introspection (copy, pickle, ...)
        real = self.__dict__["_deferred_real"]
        if real is None:
            with self.__dict__["_deferred_lock"]:
                real = self.__dict__["_deferred_real"]
                if real is None:
                    real = importlib.import_module(self.__name__)
                    self.__dict__["_deferred_real"] = real
        return getattr(real, attribute)


def _parse_columns(columns) -> dict:
    """PyMeasure's ``Procedure.parse_columns`` without pint's registry for the checked units:
    column -> unit text (PyMeasure's own check for any other unit)."""
    units = {}
    for column in columns:
        match = _UNITS.search(column)
        if match is None:
            continue
        text = match.group("units")
        if text not in CHECKED_UNITS:
            return _PYMEASURE_PARSE_COLUMNS(columns)
        units[column] = text
    return units


_PYMEASURE_PARSE_COLUMNS = None


def import_experiment() -> None:
    """Import ``pymeasure.experiment`` as described above (nothing if it is already in)."""
    global _PYMEASURE_PARSE_COLUMNS
    if "pymeasure.experiment" in sys.modules:
        return
    quiet = logging.getLogger("pymeasure.experiment.experiment")  # "IPython could not be ..."
    was_disabled = quiet.disabled
    quiet.disabled = True
    held = {}
    if "IPython" not in sys.modules:
        held["IPython"] = None  # makes "from IPython import display" an ImportError
    if "pandas" not in sys.modules:
        held["pandas"] = _Deferred("pandas")
    sys.modules.update(held)
    try:
        import pymeasure.experiment
        from pymeasure.experiment.procedure import Procedure
    finally:
        for name, stand_in in held.items():
            if name in sys.modules and sys.modules[name] is stand_in:
                del sys.modules[name]
        quiet.disabled = was_disabled
    _PYMEASURE_PARSE_COLUMNS = Procedure.parse_columns
    Procedure.parse_columns = staticmethod(_parse_columns)
    del pymeasure
