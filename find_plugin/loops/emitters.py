"""Emitter lists: CSV files of named coarse emitter positions (µm), read strictly.

Format: a header line ``name,x_um,y_um,z_um`` (``x,y,z`` also accepted; column order free, extra
columns ignored but for an optional ``close_pair``, 0 or 1: the coarse map merged two maxima
into this one, as a scan's candidate list writes it, and the survey tests its shape with more
rounds), then one emitter per line (LF, CR LF or CR line ends). Blank lines and lines
starting with ``#`` are skipped. Numbers are plain decimals (``12.5``, ``-3``, ``1e-2``); names are
at most 100 characters without commas, double quotes or control characters and do not start with
``#`` (they go unquoted into PyMeasure CSV rows). Every problem raises :class:`EmitterListError`
naming the line number and the field.

:class:`EmitterListReader` validates the rows as they are read, holding nothing per row; a
survey streams them into its on-disk listing (:mod:`.emitter_listing`, which refuses a name
listed twice), so its memory does not grow with the list's length. Its
:func:`~.emitter_listing.read_emitter_list` and :func:`~.emitter_listing.parse_emitter_list`
return the list as a Python list, for the short lists of scripts and windows.
"""

from __future__ import annotations

import csv
import math
import re
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

_AXIS_FIELDS = {"x": ("x_um", "x"), "y": ("y_um", "y"), "z": ("z_um", "z")}
_NAME_FIELD = "name"
#: the optional flag column (0 or 1) of a likely close pair
_CLOSE_PAIR_FIELD = "close_pair"
_FLAGS = {"0": False, "1": True}
_NUMBER = re.compile(r"[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?")
MAX_NAME_LENGTH = 100
#: the control characters (Unicode category Cc: U+0000-U+001F and U+007F-U+009F)
_CONTROL = re.compile("[\x00-\x1f\x7f-\x9f]")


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
    #: when its position was listed (s on the survey's clock, e.g. the moment a coarse scan
    #: passed it; None: at the survey's reference time)
    listed_time_s: float | None = None

    @property
    def position(self) -> np.ndarray:
        """Get the (3,) position in µm."""
        return np.array(self.position_um, dtype=float)


def check_in_travel(targets, limits_um, label: str) -> None:
    """Refuse (EmitterListError naming the line and field) a target outside ``limits_um``
    ((x_lo, y_lo, z_lo), (x_hi, y_hi, z_hi)) µm."""
    lower, upper = travel_bounds(limits_um)
    for t in targets:
        for k, axis in enumerate("xyz"):
            problem = travel_problem(t.position_um[k], k, lower, upper)
            if problem:
                raise EmitterListError(label, t.line, f"{axis}_um", problem)


def travel_bounds(limits_um) -> tuple[np.ndarray, np.ndarray]:
    """Return the (3,) lower and upper travel limits (µm) of ``limits_um``."""
    return (np.asarray(limits_um[0], dtype=float).reshape(3),
            np.asarray(limits_um[1], dtype=float).reshape(3))


def travel_problem(value: float, k: int, lower: np.ndarray, upper: np.ndarray) -> str | None:
    """Return why coordinate ``value`` (µm) of axis ``k`` is outside the travel, or None."""
    if lower[k] <= value <= upper[k]:
        return None
    return f"{value:g} µm outside the travel [{lower[k]:g}, {upper[k]:g}] µm"


def duplicate_problem(name: str, first_line: int) -> str:
    """Return the problem text of ``name`` listed again (first on ``first_line``)."""
    return f"duplicate name {name!r} (first on line {first_line})"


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
    if _CONTROL.search(name):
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


class EmitterListReader:
    """The targets of an emitter list's text ``lines``, yielded as they are read (iterate once).

    Each row is validated as it is read (EmitterListError naming the line and field; a position
    outside ``limits_um``, µm, is refused on its row). Duplicate names are not looked for here
    (the listing the targets go into refuses them), except on a row whose coordinates are bad:
    ``earlier_line(name)`` (the line the name was listed on before, or None) makes the duplicate
    that row's error, as a reader that checks the name first reports it. :attr:`fields` names
    each axis's column as the header writes it ("x" -> "x_um" or "x"), once it is read.
    """

    def __init__(self, lines: Iterable[str], label: str, limits_um=None,
                 earlier_line: Callable[[str], int | None] | None = None) -> None:
        if isinstance(lines, str):
            raise TypeError("lines must be an iterable of lines, not one string")
        self.lines, self.label, self.limits_um = lines, label, limits_um
        self.earlier_line = earlier_line
        self.fields: dict[str, str] = {axis: f"{axis}_um" for axis in "xyz"}

    def __iter__(self) -> Iterator[EmitterTarget]:
        label = self.label
        records = _iter_records(_lines(self.lines, label), label)
        first = next(records, None)
        if first is None:
            raise EmitterListError(label, 0, "header",
                                   "empty file (expected name,x_um,y_um,z_um)")
        header_line, header = first
        index = _column_index(label, header_line, header)
        self.fields = {axis: header[index[axis]].strip() for axis in "xyz"}
        rows = _Rows(label, header, index, self.limits_um, self.earlier_line)
        empty = True
        for line, row in records:
            yield rows.target(line, row)
            empty = False
        if empty:
            raise EmitterListError(label, 0, "rows", "no emitters after the header")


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
    if _CLOSE_PAIR_FIELD in keys:
        index[_CLOSE_PAIR_FIELD] = keys.index(_CLOSE_PAIR_FIELD)
    return index


class _Rows:
    """Turns an emitter list's rows into targets: names valid, positions numbers inside the
    travel ``limits_um`` ((lower, upper) µm per axis, or None); ``earlier_line`` as in
    :class:`EmitterListReader`. Holds nothing per row."""

    def __init__(self, label: str, header: list[str], index: dict[str, int], limits_um,
                 earlier_line: Callable[[str], int | None] | None = None) -> None:
        self.label, self.header, self.name_index = label, header, index[_NAME_FIELD]
        self.bounds = bounds = None if limits_um is None else travel_bounds(limits_um)
        #: per axis: its number, column, column label and travel (lower, upper) µm
        self.axes = [(k, index[axis], header[index[axis]].strip(),
                      (-math.inf, math.inf) if bounds is None
                      else (float(bounds[0][k]), float(bounds[1][k])))
                     for k, axis in enumerate("xyz")]
        self.earlier_line = earlier_line
        self.flag_index = index.get(_CLOSE_PAIR_FIELD)

    def _cell(self, line: int, row: list[str], i: int) -> str:
        """The stripped cell ``i`` of ``row``; EmitterListError when it is empty."""
        cell = row[i].strip() if i < len(row) else ""
        if not cell:
            raise EmitterListError(self.label, line, self.header[i].strip(), "empty value")
        return cell

    def target(self, line: int, row: list[str]) -> EmitterTarget:
        """Return the target of ``row`` (CSV cells) on ``line``; EmitterListError if bad."""
        name = self._cell(line, row, self.name_index)
        problem = _name_problem(name)
        if problem:
            raise EmitterListError(self.label, line, "name", problem)
        try:
            position = tuple([self._coordinate(line, row, *axis) for axis in self.axes])
        except EmitterListError:
            first = self.earlier_line(name) if self.earlier_line is not None else None
            if first is not None:  # the name is the row's first problem
                raise EmitterListError(self.label, line, "name",
                                       duplicate_problem(name, first)) from None
            raise
        return EmitterTarget(name, position, line, close_pair=self._close_pair(line, row))

    def _close_pair(self, line: int, row: list[str]) -> bool:
        """The row's ``close_pair`` flag (False without the column); EmitterListError unless
        it is 0 or 1."""
        if self.flag_index is None:
            return False
        cell = self._cell(line, row, self.flag_index)
        if cell not in _FLAGS:
            raise EmitterListError(self.label, line, self.header[self.flag_index].strip(),
                                   f"0 or 1, not {cell[:20]!r}")
        return _FLAGS[cell]

    def _coordinate(self, line: int, row: list[str], k: int, i: int, field_label: str,
                    travel: tuple[float, float]) -> float:
        """Coordinate ``k`` (µm) from cell ``i``: a finite number inside ``travel``."""
        raw = self._cell(line, row, i)[:100]
        value = float(raw) if _NUMBER.fullmatch(raw) else math.nan
        if travel[0] <= value <= travel[1]:  # the common case: a number inside the travel
            return value
        value = _number(raw)
        if isinstance(value, str):
            raise EmitterListError(self.label, line, field_label, value)
        assert self.bounds is not None  # a finite number outside a travel
        raise EmitterListError(self.label, line, field_label,
                               travel_problem(value, k, *self.bounds))


def write_emitter_list(path: str | Path, targets: list[EmitterTarget]) -> Path:
    """Write ``targets`` as ``name,x_um,y_um,z_um`` and return the path."""
    path = Path(path)
    lines = ["name,x_um,y_um,z_um"]
    lines += [f"{t.name},{t.position_um[0]:.6f},{t.position_um[1]:.6f},{t.position_um[2]:.6f}"
              for t in targets]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path
