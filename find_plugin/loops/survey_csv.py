"""A survey CSV without PyMeasure: the Results layout ('#' header lines, the column line, one
line per row), each row written and flushed as it is produced, never truncated.

For scripts and benchmarks that call :func:`~.survey.survey` directly; the procedures write the
same columns through PyMeasure's Results. :func:`~.survey.read_survey_rows` and
:func:`~find_plugin.reports.read_survey_csv` read both.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from . import columns as C
from .survey import clean_text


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
