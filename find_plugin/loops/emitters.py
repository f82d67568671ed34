"""Emitter lists: CSV files of named coarse emitter positions (µm), read strictly.

Format: a header line ``name,x_um,y_um,z_um`` (``x,y,z`` also accepted; column order free, extra
columns ignored), then one emitter per line (LF, CR LF or CR line ends). Blank lines and lines
starting with ``#`` are skipped. Numbers are plain decimals (``12.5``, ``-3``, ``1e-2``); names are
at most 100 characters without commas, double quotes or control characters and do not start with
``#`` (they go unquoted into PyMeasure CSV rows). Every problem raises :class:`EmitterListError`
naming the line number and the field.
"""

from __future__ import annotations

import csv
import io
import math
import re
import stat
import unicodedata
from dataclasses import dataclass
from pathlib import Path

import numpy as np

_AXIS_FIELDS = {"x": ("x_um", "x"), "y": ("y_um", "y"), "z": ("z_um", "z")}
_NAME_FIELD = "name"
_NUMBER = re.compile(r"[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?")
MAX_NAME_LENGTH = 100


class EmitterListError(ValueError):
    """A malformed emitter list; ``line`` (1-based, 0 for the whole file) and ``field``."""

    def __init__(self, path: str, line: int, field: str, message: str) -> None:
        self.path = path
        self.line = line
        self.field = field
        where = f"line {line}" if line else "file"
        super().__init__(f"{path}: {where}, field {field!r}: {message}")


@dataclass(frozen=True, slots=True)
class EmitterTarget:
    """A named coarse emitter position (µm) to survey."""

    name: str
    position_um: tuple[float, float, float]
    line: int = 0  # line number in the list it came from
    #: the coarse map merged two maxima into this candidate (a likely close pair): the survey
    #: tests its shape with more rounds
    close_pair: bool = False

    @property
    def position(self) -> np.ndarray:
        """Get the (3,) position in µm."""
        return np.array(self.position_um, dtype=float)


def read_emitter_list(path: str | Path, limits_um=None) -> list[EmitterTarget]:
    """Read an emitter list (see the module docstring) from ``path``.

    ``limits_um``: optional ((x_lo, y_lo, z_lo), (x_hi, y_hi, z_hi)) travel range in µm; a
    position outside it is rejected. Raises EmitterListError (no such or unreadable file, not
    UTF-8, binary junk, not CSV, missing column, empty, non-numeric or non-finite value, bad or
    duplicate name, position outside travel, no emitters).
    """
    label = str(path)
    key = _cache_key(path)
    if key is not None and _LAST_READ.get("key") == key:  # e.g. a pipe, read once already
        targets = _LAST_READ["targets"]
        if limits_um is not None:
            check_in_travel(targets, limits_um, label)
        return list(targets)
    try:
        with open(path, encoding="utf-8-sig", newline="") as fh:  # streamed, line by line
            targets = _parse_records(_iter_records(_lines(fh, label), label), None, label)
    except FileNotFoundError:
        raise EmitterListError(label, 0, "file", "no such file") from None
    except UnicodeDecodeError as exc:
        raise EmitterListError(label, 0, "file", f"not UTF-8 text ({exc.reason})") from None
    except OSError as exc:  # a directory, no permission, an I/O error
        raise EmitterListError(label, 0, "file",
                               f"cannot be read ({exc.strerror or exc})") from None
    key = _cache_key(path)  # after the read: a pipe's times change as it is read
    if key is not None:
        _LAST_READ.clear()
        _LAST_READ.update(key=key, targets=targets)
    if limits_um is not None:
        check_in_travel(targets, limits_um, label)
    return list(targets)


#: the last list read (a pipe can be read only once: its later reads are served from here)
_LAST_READ: dict = {}


def _cache_key(path: str | Path) -> tuple | None:
    """Return what identifies the list at ``path`` as read (None: do not keep it)."""
    try:
        st = Path(path).stat()
    except OSError:
        return None
    if not stat.S_ISREG(st.st_mode):  # a pipe: the same one (it cannot be read twice)
        return (str(path), st.st_dev, st.st_ino, st.st_mode)
    return (str(path), st.st_dev, st.st_ino, st.st_mtime_ns, st.st_size, st.st_mode)


def check_in_travel(targets: list[EmitterTarget], limits_um, label: str) -> None:
    """Refuse (EmitterListError naming the line and field) a target outside ``limits_um``
    ((x_lo, y_lo, z_lo), (x_hi, y_hi, z_hi)) µm."""
    lower = np.asarray(limits_um[0], dtype=float).reshape(3)
    upper = np.asarray(limits_um[1], dtype=float).reshape(3)
    for t in targets:
        for k, axis in enumerate("xyz"):
            value = t.position_um[k]
            if not lower[k] <= value <= upper[k]:
                raise EmitterListError(
                    label, t.line, f"{axis}_um",
                    f"{value:g} µm outside the travel [{lower[k]:g}, {upper[k]:g}] µm")


def _lines(fh, label: str):
    """Yield the lines of ``fh``; EmitterListError at a NUL byte (binary junk)."""
    for line in fh:
        if "\x00" in line:
            raise EmitterListError(label, 0, "file", "contains NUL bytes (not a CSV text file)")
        yield line


def _name_problem(name: str) -> str | None:
    """Return why ``name`` cannot be an emitter name, or None when it can."""
    if len(name) > MAX_NAME_LENGTH:
        return f"name longer than {MAX_NAME_LENGTH} characters"
    if "," in name or '"' in name:
        return f"name {name!r} contains a comma or a double quote"
    if any(unicodedata.category(c) == "Cc" for c in name):
        return f"name {name!r} contains a control character"
    if name.startswith("#"):
        return f"name {name!r} starts with '#' (a comment in CSV files)"
    return None


def _number(raw: str) -> float | str:
    """Return ``raw`` as a finite float, or the text of the problem."""
    if not _NUMBER.fullmatch(raw):
        try:
            value = float(raw)
        except (ValueError, OverflowError):
            return f"not a number: {raw!r}"
        return f"not finite: {raw!r}" if not math.isfinite(value) else f"not a number: {raw!r}"
    value = float(raw)
    return value if math.isfinite(value) else f"not finite: {raw!r}"


def _iter_records(lines, label: str):
    """Yield the (line number, cells) of non-blank, non-comment CSV records of ``lines``."""
    reader = csv.reader(lines)
    while True:
        try:
            row = next(reader)
        except StopIteration:
            return
        except csv.Error as exc:
            raise EmitterListError(label, reader.line_num, "file",
                                   f"not a readable CSV line ({exc})") from None
        line = reader.line_num
        if row and any(c.strip() for c in row) and not row[0].lstrip().startswith("#"):
            yield line, row


def parse_emitter_list(text: str, limits_um=None, label: str = "<emitter list>"
                       ) -> list[EmitterTarget]:
    """Parse emitter-list CSV ``text`` (see :func:`read_emitter_list`)."""
    if "\x00" in text:
        raise EmitterListError(label, 0, "file", "contains NUL bytes (not a CSV text file)")
    records = _iter_records(io.StringIO(text, newline=""), label)
    return _parse_records(records, limits_um, label)


def _parse_records(records, limits_um, label: str) -> list[EmitterTarget]:
    """Parse the records (an iterator: the list is streamed, read once)."""
    first = next(records, None)
    if first is None:
        raise EmitterListError(label, 0, "header", "empty file (expected name,x_um,y_um,z_um)")
    header_line, header = first
    rows = _Rows(label, header, _column_index(label, header_line, header), limits_um)
    targets = [rows.target(line, row) for line, row in records]
    if not targets:
        raise EmitterListError(label, 0, "rows", "no emitters after the header")
    return targets


def _column_index(label: str, header_line: int, header: list[str]) -> dict[str, int]:
    """The column of the name and of each axis (by any of its aliases), or EmitterListError."""
    keys = [h.strip().lower() for h in header]
    index: dict[str, int] = {}
    for field_name, aliases in [(_NAME_FIELD, (_NAME_FIELD,)), *_AXIS_FIELDS.items()]:
        found = [k for k in aliases if k in keys]
        if not found:
            raise EmitterListError(label, header_line, " or ".join(aliases),
                                   f"missing column (header is {','.join(header)[:200]!r})")
        index[field_name] = keys.index(found[0])
    return index


class _Rows:
    """Turns an emitter list's rows into targets: names unique, positions numbers inside the
    travel ``limits_um`` ((lower, upper) µm per axis, or None)."""

    def __init__(self, label: str, header: list[str], index: dict[str, int],
                 limits_um) -> None:
        self.label, self.header, self.index = label, header, index
        self.lower = self.upper = None
        if limits_um is not None:
            self.lower = np.asarray(limits_um[0], dtype=float).reshape(3)
            self.upper = np.asarray(limits_um[1], dtype=float).reshape(3)
        self.seen: dict[str, int] = {}

    def _cell(self, line: int, row: list[str], key: str) -> str:
        i = self.index[key]
        if i >= len(row) or not row[i].strip():
            raise EmitterListError(self.label, line, self.header[i].strip(), "empty value")
        return row[i].strip()

    def target(self, line: int, row: list[str]) -> EmitterTarget:
        name = self._cell(line, row, _NAME_FIELD)
        problem = _name_problem(name)
        if problem:
            raise EmitterListError(self.label, line, "name", problem)
        if name in self.seen:
            raise EmitterListError(self.label, line, "name",
                                   f"duplicate name {name!r} (first on line {self.seen[name]})")
        x, y, z = (self._coordinate(line, row, k, axis) for k, axis in enumerate("xyz"))
        self.seen[name] = line
        return EmitterTarget(name, (x, y, z), line)

    def _coordinate(self, line: int, row: list[str], k: int, axis: str) -> float:
        field_label = self.header[self.index[axis]].strip()
        value = _number(self._cell(line, row, axis)[:100])
        if isinstance(value, str):
            raise EmitterListError(self.label, line, field_label, value)
        if self.lower is not None and not self.lower[k] <= value <= self.upper[k]:
            raise EmitterListError(
                self.label, line, field_label,
                f"{value:g} µm outside the travel [{self.lower[k]:g}, {self.upper[k]:g}] µm")
        return value


def write_emitter_list(path: str | Path, targets: list[EmitterTarget]) -> Path:
    """Write ``targets`` as ``name,x_um,y_um,z_um`` and return the path."""
    path = Path(path)
    lines = ["name,x_um,y_um,z_um"]
    lines += [f"{t.name},{t.position_um[0]:.6f},{t.position_um[1]:.6f},{t.position_um[2]:.6f}"
              for t in targets]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path
