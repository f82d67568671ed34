"""Resume validates what it resumes: the columns, their units and the header's parameters.

A survey CSV is resumed by copying its rows into the new file. That is only honest when the
file is one this survey wrote: a column renamed in a spreadsheet would otherwise be dropped
(its values written again as ``nan``), and rows measured with another dwell or method would be
mixed with this run's under one header. :func:`check_resumable` refuses, with one line:

- a column that is not a survey column, or one whose unit differs (``x (nm)`` for
  ``x (um)``), and a file without the ``Name`` column; columns of the current or the previous
  layout are accepted (a missing one is written again as ``nan``: nothing is dropped);
- a parameter in the ``#Parameters:`` header whose value differs from this run's, parsed the
  way the parameter parses it (so ``0.01 s`` equals ``0.01``; float parameters are compared to
  the 6 significant digits PyMeasure writes); ``Resume from`` itself is not compared.
"""

from __future__ import annotations

import copy
import math
import re
from pathlib import Path

from ..loops import columns as C

#: every column a resumable survey file may have
KNOWN_COLUMNS = frozenset(C.SURVEY_COLUMNS) | frozenset(C.PREVIOUS_SURVEY_COLUMNS)
#: parameters a resumed run may change (where the resume comes from)
NOT_COMPARED = frozenset({"Resume from"})
_UNIT = re.compile(r"^(.*?)\s*\(([^()]*)\)\s*$")


class ResumeMismatch(ValueError):
    """The file ``path`` is not one this run can resume; ``why`` says what differs."""

    def __init__(self, path: str | Path, why: str) -> None:
        self.path = Path(path)
        self.why = why
        super().__init__(f"{path}: {why}")


def read_header(path: str | Path) -> tuple[dict[str, str], list[str]]:
    """Return the ``#Parameters:`` entries (name -> text) and the column names of a CSV,
    reading only up to the column line."""
    parameters: dict[str, str] = {}
    section = ""
    with open(path, encoding="utf-8", errors="replace") as fh:
        for line in fh:
            text = line.rstrip("\r\n")
            if text.startswith("#"):
                body = text[1:]
                if not body.startswith("\t"):
                    section = body.strip().rstrip(":")
                elif section == "Parameters":
                    name, sep, value = body[1:].partition(": ")
                    if sep:
                        parameters[name] = value
                continue
            if text.strip():
                return parameters, [c.strip() for c in text.split(",")]
    return parameters, []


def _column_problem(columns: list[str]) -> str | None:
    if C.NAME not in columns:
        return f"no {C.NAME!r} column: not a survey CSV"
    bases = {}
    for known in KNOWN_COLUMNS:
        match = _UNIT.match(known)
        if match:
            bases[match.group(1)] = known
    for column in columns:
        if column in KNOWN_COLUMNS:
            continue
        match = _UNIT.match(column)
        if match and match.group(1) in bases:
            return (f"its column {column!r} has the unit {match.group(2)!r}, this survey "
                    f"records {bases[match.group(1)]!r}")
        return (f"its column {column!r} is not a survey column (renamed or added by hand?); "
                "its values would be lost")
    if len(set(columns)) != len(columns):
        return "a column appears twice"
    return None


def _same_value(parameter, text: str) -> bool:
    shown = str(parameter).encode("unicode_escape").decode("utf-8")
    if shown == text:
        return True
    probe = copy.deepcopy(parameter)
    try:
        probe.value = text
        theirs, ours = probe.value, parameter.value
    except Exception:  # noqa: BLE001 - a value the parameter cannot parse differs
        return False
    if isinstance(ours, float) and isinstance(theirs, (int, float)):
        return math.isclose(float(theirs), ours, rel_tol=1e-5, abs_tol=1e-12)
    return theirs == ours


def check_resumable(path: str | Path, procedure) -> None:
    """Refuse (ResumeMismatch) the survey CSV ``path`` unless ``procedure`` can resume it (see
    the module docstring); reads only the header."""
    try:
        parameters, columns = read_header(path)
    except OSError as exc:
        raise ResumeMismatch(path, f"cannot be read ({exc.strerror or exc})") from None
    problem = _column_problem(columns)
    if problem:
        raise ResumeMismatch(path, problem)
    for parameter in procedure.parameter_objects().values():
        if parameter.name in NOT_COMPARED or parameter.name not in parameters:
            continue
        text = parameters[parameter.name]
        if not _same_value(parameter, text):
            ours = str(parameter).encode("unicode_escape").decode("utf-8")
            raise ResumeMismatch(path, f"it was written with {parameter.name} {text!r}, this "
                                       f"run has {ours!r}")
