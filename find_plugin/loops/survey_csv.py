"""A survey CSV without PyMeasure: the Results layout ('#' header lines, the column line, one
line per row), each row written and flushed as it is produced, never truncated.

For scripts and benchmarks that call :func:`~.survey.survey` directly; the procedures write the
same columns through PyMeasure's Results. :func:`read_survey_rows` (also importable from
:mod:`.survey`; a resume's rows) and :func:`~find_plugin.reports.read_survey_csv` read both.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

from . import columns as C
from .survey_rows import clean_text


def _cell(value: Any) -> str:
    if isinstance(value, bool):
        return str(int(value))
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return "nan" if math.isnan(value) else repr(value)
    return clean_text(value) or "-"


class SurveyCsv:
    """Append survey rows (dicts keyed by ``columns``) to ``path``.

    A new file gets ``metadata`` as '#' lines (``key: value``; a ``scan_time_s`` value is
    written as the :data:`~.columns.META_SCAN_TIME` line the report reads) and the column line;
    an existing file (a resume) must have the same column line, or that of the files written
    before the focusing's duration was recorded apart from its moment
    (:data:`~.columns.PREVIOUS_SURVEY_COLUMNS`: its rows are then appended in that file's own
    layout, the moment focused under its "Focus time (s)"), and is appended to,
    after the fragment of a row a crash cut short (if any) is removed. A missing key is written
    as ``nan``.
    """

    def __init__(self, path: str | Path, columns: Sequence[str] = C.SURVEY_COLUMNS,
                 metadata: Mapping[str, Any] | None = None) -> None:
        self.path = Path(path)
        self.columns = list(columns)
        if self.path.exists() and self.path.stat().st_size:
            self._resume()
        else:
            self._start(metadata or {})

    def _resume(self) -> None:
        """Check an existing file's column line (taking an older file's layout) and drop the
        fragment of a row a crash cut short."""
        header = ",".join(self.columns)
        lines = [ln for ln in self.path.read_text(encoding="utf-8").splitlines()
                 if not ln.startswith("#")]
        if (self.columns == C.SURVEY_COLUMNS and lines
                and lines[0] == ",".join(C.PREVIOUS_SURVEY_COLUMNS)):
            self.columns, header = list(C.PREVIOUS_SURVEY_COLUMNS), lines[0]
        if not lines or lines[0] != header:
            older = bool(lines) and C.NAME in lines[0].split(",")
            raise ValueError(
                f"{self.path}: not a survey CSV with the columns {header!r}" + (
                    " (its columns differ, e.g. written before t_focus was counted in "
                    "measurements: write to a new file)" if older else ""))
        data = self.path.read_bytes()
        if not data.endswith(b"\n"):  # a row cut short by a crash: drop the fragment
            with self.path.open("rb+") as fh:
                fh.truncate(data.rfind(b"\n") + 1)

    def _start(self, metadata: Mapping[str, Any]) -> None:
        """Write a new file's '#' lines and column line."""
        out = ["#Survey (find_plugin.loops.survey)"]
        for key, value in metadata.items():
            if key == "scan_time_s":
                out.append(f"#\t{C.META_SCAN_TIME}: {float(value):.6g} s")
            else:
                out.append(f"#\t{clean_text(key)}: {clean_text(value)}")
        out += ["#Data:", ",".join(self.columns)]
        self.path.write_text("\n".join(out) + "\n", encoding="utf-8")

    def write(self, row: Mapping[str, Any]) -> None:
        """Append one row and flush it to disk."""
        legacy = C.legacy_focus_time(self.columns)  # its "Focus time (s)" is the moment
        keys = [C.FOCUSED_AT if legacy and c == C.LEGACY_FOCUS_TIME else c for c in self.columns]
        line = ",".join(_cell(row.get(k, math.nan)) for k in keys) + "\n"
        with self.path.open("a", encoding="utf-8") as fh:
            fh.write(line)
            fh.flush()

    __call__ = write


# -- resume ---------------------------------------------------------------------------------
def read_survey_rows(path: str | Path) -> list[dict]:
    """Return the complete data rows of a survey CSV (PyMeasure Results format) as dicts.

    '#' header lines are skipped; a final line cut short by a crash (wrong number of fields)
    is ignored. Values stay strings except the numeric survey columns (floats/ints). A file
    written before a column existed has no key for it (written again, it is NaN); in an older
    file (no ``Focused at (s)`` column), "Focus time (s)" was the moment focused: it is read as
    ``Focused at (s)`` (and the duration, not recorded then, is absent).
    """
    return list(iter_survey_rows(path))


def iter_survey_rows(path: str | Path) -> Iterator[dict]:
    """Yield the rows :func:`read_survey_rows` returns, reading the file line by line (a
    ValueError for a file that is not a survey CSV when its column line is read)."""
    with open(path, encoding="utf-8", errors="replace") as fh:  # line ends as read_text's
        data = (ln for ln in _lines(fh) if not ln.startswith("#"))
        first = next(data, None)
        if first is None:
            return
        header = first.rstrip("\r\n").split(",")
        if C.NAME not in header:
            raise ValueError(f"{path}: not a survey CSV (no {C.NAME!r} column in {header!r})")
        legacy = C.legacy_focus_time(header)
        for ln in data:
            cells = ln.rstrip("\r\n").split(",")
            if not ln.endswith("\n") or len(cells) != len(header):
                continue  # a partial last line, or a line of another layout
            row: dict = dict(zip(header, cells, strict=True))
            if legacy:
                row[C.FOCUSED_AT] = row.pop(C.LEGACY_FOCUS_TIME)
            yield _typed(row)


def _lines(fh) -> Iterator[str]:
    """Yield the lines of ``fh`` split as str.splitlines(keepends=True) splits them."""
    for chunk in fh:
        yield from chunk.splitlines(keepends=True)


def _typed(row: dict) -> dict:
    """Turn the numeric survey columns of a row read from a CSV into floats (ints for the
    integer columns; NaN for a cell that is no number), in place; return ``row``."""
    for key in C.SURVEY_COLUMNS:
        if key in C.SURVEY_TEXT_COLUMNS or key not in row:
            continue
        try:
            value = float(row[key])
        except ValueError:
            row[key] = math.nan
            continue
        row[key] = int(value) if key in C.SURVEY_INT_COLUMNS and math.isfinite(value) else value
    return row


def done_names_from_csv(path: str | Path) -> set[str]:
    """Return the emitter names already recorded in the survey CSV at ``path``."""
    return {row[C.NAME] for row in read_survey_rows(path)}
