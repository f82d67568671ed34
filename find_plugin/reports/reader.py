"""Readers for the survey report: the survey CSV, the coarse map and its candidate list.

Tolerant of what may legitimately vary (columns added over time, NaN cells, a last line cut
short by a crash), strict about what is broken: a malformed file raises ValueError naming the
file and the line.
"""

from __future__ import annotations

import csv
import math
import re
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import columns as C

_SCAN_TIME_RE = re.compile(
    re.escape(C.META_SCAN_TIME) + r"\s*[:=]\s*([-+0-9.eE]+)\s*s\b", re.IGNORECASE)


@dataclass
class SurveyTable:
    """The data rows of a survey CSV.

    ``columns``: the header's column names in file order; ``numbers``: numeric columns as float
    arrays (NaN for empty or "nan" cells); ``text``: the other columns as lists of strings;
    ``metadata``: the '#' header lines (without the '#'); ``notes``: what the reader skipped.
    """

    path: Path
    columns: list[str]
    numbers: dict[str, np.ndarray]
    text: dict[str, list[str]]
    metadata: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def __len__(self) -> int:
        """Return the number of data rows."""
        for values in (*self.numbers.values(), *self.text.values()):
            return len(values)
        return 0

    def has(self, *names: str) -> bool:
        """Return whether every column in ``names`` is present."""
        return all(n in self.numbers or n in self.text for n in names)

    def missing(self, *names: str) -> list[str]:
        """Return the columns of ``names`` that are absent."""
        return [n for n in names if not self.has(n)]

    def scan_time_s(self) -> float | None:
        """Return the coarse scan duration (s) stated in a '#' header line, if any."""
        for line in self.metadata:
            match = _SCAN_TIME_RE.search(line)
            if match:
                try:
                    value = float(match.group(1))
                except ValueError:
                    continue
                if math.isfinite(value) and value >= 0:
                    return value
        return None


def _read_lines(path: Path) -> list[str]:
    try:
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as exc:
        raise ValueError(
            f"{path}: not a UTF-8 text file ({exc.reason} at byte {exc.start})") from None
    except OSError as exc:
        raise ValueError(f"{path}: cannot read ({exc.strerror or exc})") from None
    return text.splitlines(keepends=True)


def _cells(line: str) -> list[str]:
    return [c.strip() for c in next(csv.reader([line.rstrip("\r\n")]))]


def _number(cell: str) -> float:
    """Return ``cell`` as a float (NaN for an empty cell); ValueError if it is not a number."""
    return math.nan if cell == "" else float(cell)


_PROCEDURE_RE = re.compile(r"Procedure:\s*<(?:[\w.]+\.)?(\w+)>")


def _check_survey(path: Path, header: list[str], line: int, metadata: list[str]) -> None:
    """Refuse (ValueError naming the file and why) a CSV that is not a survey's: another
    procedure's (a focus or tracking run: one row per iteration), or one without the survey's
    one row per named emitter."""
    for text in metadata:
        match = _PROCEDURE_RE.match(text.strip())
        if match and match.group(1) != "SurveyProcedure":
            raise ValueError(f"{path}: not a survey CSV: written by {match.group(1)} (one row "
                             f"per iteration), not by SurveyProcedure")
    if C.NAME not in header:
        known = sorted((C.NUMERIC_COLUMNS | C.TEXT_COLUMNS).intersection(header))
        has = (f"it has only {', '.join(map(repr, known))} of them" if known
               else "none of the survey columns")
        raise ValueError(f"{path}, line {line}: not a survey CSV (no {C.NAME!r} column, one "
                         f"row per emitter; {has})")


def sibling_files(csv_path: str | Path) -> tuple[Path, Path]:
    """Return (coarse map, candidate list) that a region survey wrote beside ``csv_path``
    (``<stem>_map.npz``, ``<stem>_candidates.csv``; for a resumed ``<stem>_<n>.csv`` those of
    ``<stem>`` when it has none of its own); the paths of ``csv_path``'s own stem when neither
    exists."""
    path = Path(csv_path)
    stems = [path.stem]
    match = re.fullmatch(r"(.+)_(\d+)", path.stem)
    if match:
        stems.append(match.group(1))
    for stem in stems:
        cmap = path.with_name(f"{stem}_map.npz")
        if cmap.is_file():
            return cmap, path.with_name(f"{stem}_candidates.csv")
    return path.with_name(f"{path.stem}_map.npz"), path.with_name(f"{path.stem}_candidates.csv")


def read_survey_csv(path: str | Path) -> SurveyTable:
    """Read a survey CSV (PyMeasure Results format: '#' header lines, a CSV header line, rows).

    '#' lines and blank lines are skipped anywhere; a last line without its line break that does
    not parse (a write cut short) is ignored with a note. Raises ValueError naming the file and
    line for a missing header, a duplicate or empty column name, a row with the wrong number of
    fields or a non-number in a numeric column, and for a CSV that is not a survey's (another
    procedure's, or one without the ``Name`` column). In a file written before the survey
    recorded the focusing's duration apart from its moment, the column "Focus time (s)" is the
    moment focused: it is read as ``Focused at (s)``.
    """
    path = Path(path)
    metadata, header, header_line, raw_rows = _split_lines(path, _read_lines(path))
    _check_header(path, header, header_line)
    _check_survey(path, header, header_line, metadata)
    notes: list[str] = []
    header = _read_legacy_header(header, notes)
    numeric = [name in C.NUMERIC_COLUMNS for name in header]
    values: list[list] = [[] for _ in header]
    for k, (number, cells, complete) in enumerate(raw_rows):
        try:
            row = _parse_row(path, header, numeric, number, cells)
        except ValueError:
            if k == len(raw_rows) - 1 and not complete:
                notes.append(f"ignored the partial last line {number} (cut short while "
                             f"writing)")
                break
            raise
        for column, value in zip(values, row, strict=True):
            column.append(value)
    columns = list(zip(header, values, numeric, strict=True))
    numbers = {n: np.asarray(v, dtype=float) for n, v, is_num in columns if is_num}
    text = {n: list(v) for n, v, is_num in columns if not is_num}
    return SurveyTable(path, list(header), numbers, text, metadata, notes)


def _split_lines(path: Path, lines: list[str]
                 ) -> tuple[list[str], list[str], int, list[tuple[int, list[str], bool]]]:
    """Return the '#' lines before the header, the header's cells and line number, and the data
    rows as (line number, cells, ends with a line break); ValueError without a header."""
    metadata: list[str] = []
    header: list[str] | None = None
    header_line = 0
    raw_rows: list[tuple[int, list[str], bool]] = []
    for number, line in enumerate(lines, start=1):
        if line.startswith("#"):
            if header is None:
                metadata.append(line[1:].rstrip("\r\n"))
        elif not line.strip():
            continue
        elif header is None:
            header, header_line = _cells(line), number
        else:
            raw_rows.append((number, _cells(line), line.endswith(("\n", "\r"))))
    if header is None:
        raise ValueError(f"{path}: no CSV header line (only '#' lines or nothing)")
    return metadata, header, header_line, raw_rows


def _check_header(path: Path, header: list[str], line: int) -> None:
    for name in header:
        if not name:
            raise ValueError(f"{path}, line {line}: empty column name in the header")
        if header.count(name) > 1:
            raise ValueError(f"{path}, line {line}: duplicate column {name!r}")


def _read_legacy_header(header: list[str], notes: list[str]) -> list[str]:
    """An older file's "Focus time (s)" is the moment focused: return the header naming it so."""
    if not C.legacy_focus_time(header):
        return header
    notes.append(f"an older file: its {C.LEGACY_FOCUS_TIME!r} is the moment each emitter "
                 f"was focused, read as {C.FOCUSED_AT!r} (the focusing's duration was not "
                 "recorded)")
    return [C.FOCUSED_AT if n == C.LEGACY_FOCUS_TIME else n for n in header]


def _parse_row(path: Path, header: list[str], numeric: list[bool], number: int,
               cells: list[str]) -> list:
    """Return one data row's values (floats in numeric columns); ValueError naming the line."""
    if len(cells) != len(header):
        raise ValueError(f"{path}, line {number}: expected {len(header)} fields, "
                         f"got {len(cells)}")
    row = []
    for name, cell, is_num in zip(header, cells, numeric, strict=True):
        if not is_num:
            row.append(cell)
            continue
        try:
            row.append(_number(cell))
        except ValueError:
            raise ValueError(f"{path}, line {number}: column {name!r}: {cell!r} is not "
                             f"a number") from None
    return row


@dataclass
class CoarseMap:
    """A coarse confocal scan: ``image_cps`` (ny, nx) counts/s on the grid ``x_um`` (nx,),
    ``y_um`` (ny,) µm, both increasing; ``scan_time_s`` the scan's duration (s) if stored."""

    path: Path
    image_cps: np.ndarray
    x_um: np.ndarray
    y_um: np.ndarray
    scan_time_s: float | None = None


def read_map(path: str | Path) -> CoarseMap:
    """Read a coarse map ``.npz`` with arrays ``image_cps`` (ny, nx), ``x_um`` (nx,), ``y_um``
    (ny,) and optionally a scalar ``scan_time_s``; a decreasing axis is flipped to increasing.
    Raises ValueError naming the file for a missing array or inconsistent shapes."""
    path = Path(path)
    arrays = _load_npz(path)
    image, x, y = _map_arrays(path, arrays)
    if x.size > 1 and np.all(np.diff(x) < 0):
        image, x = image[:, ::-1], x[::-1]
    if y.size > 1 and np.all(np.diff(y) < 0):
        image, y = image[::-1, :], y[::-1]
    for coords, name in ((x, C.MAP_X), (y, C.MAP_Y)):
        if not np.all(np.diff(coords) > 0):
            raise ValueError(f"{path}: {name} must be strictly monotonic")
    return CoarseMap(path, image, x, y, _map_scan_time(arrays))


def _load_npz(path: Path) -> dict[str, np.ndarray]:
    """Return the arrays of the ``.npz`` at ``path``; ValueError naming it when it is not one."""
    try:
        with path.open("rb") as fh:
            magic = fh.read(4)
    except OSError as exc:
        raise ValueError(f"{path}: cannot read the map ({exc.strerror or exc})") from None
    if magic != b"PK\x03\x04":
        raise ValueError(f"{path}: not an .npz archive (no zip signature)")
    try:
        with np.load(path, allow_pickle=False) as npz:
            return {k: np.asarray(npz[k]) for k in npz.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise ValueError(f"{path}: not a readable .npz map ({exc})") from None


def _map_arrays(path: Path, arrays: dict[str, np.ndarray]
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return the map's (image, x, y) as floats, checked present, numeric, finite and matching."""
    missing = [k for k in (C.MAP_IMAGE, C.MAP_X, C.MAP_Y) if k not in arrays]
    if missing:
        raise ValueError(f"{path}: missing array(s) {', '.join(missing)} (has "
                         f"{', '.join(sorted(arrays)) or 'none'})")
    try:
        image = arrays[C.MAP_IMAGE].astype(float)
        x = arrays[C.MAP_X].astype(float).reshape(-1)
        y = arrays[C.MAP_Y].astype(float).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{path}: arrays must be numeric ({exc})") from None
    if image.ndim != 2 or image.shape != (y.size, x.size) or image.size == 0:
        raise ValueError(f"{path}: {C.MAP_IMAGE} must have shape ({C.MAP_Y}, {C.MAP_X}) = "
                         f"({y.size}, {x.size}), got {image.shape}")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
        raise ValueError(f"{path}: {C.MAP_X} and {C.MAP_Y} must be finite")
    return image, x, y


def _map_scan_time(arrays: dict[str, np.ndarray]) -> float | None:
    st = arrays.get(C.MAP_SCAN_TIME)
    if st is not None and st.size == 1 and np.isfinite(float(st.reshape(-1)[0])):
        return float(st.reshape(-1)[0])
    return None


@dataclass
class Candidates:
    """An emitter list: ``names``; ``x_um``, ``y_um``, ``z_um`` positions (µm); ``edge`` and
    ``close_pair`` flags (False where the list has no such column)."""

    path: Path
    names: list[str]
    x_um: np.ndarray
    y_um: np.ndarray
    z_um: np.ndarray
    edge: np.ndarray
    close_pair: np.ndarray


_TRUE = {"1", "true", "yes", "y", "t"}
_FALSE = {"0", "false", "no", "n", "f", ""}


def _flag(cell: str, path: Path, number: int, name: str) -> bool:
    value = cell.strip().lower()
    if value in _TRUE:
        return True
    if value in _FALSE:
        return False
    try:
        return float(value) != 0.0
    except ValueError:
        raise ValueError(f"{path}, line {number}: column {name!r}: {cell!r} is not a flag "
                         f"(0/1, true/false)") from None


def read_candidates(path: str | Path) -> Candidates:
    """Read an emitter-list CSV ``name,x_um,y_um,z_um[,rate_cps,edge,close_pair]`` (header
    first; '#' and blank lines skipped). Raises ValueError naming the file and line."""
    path = Path(path)
    header: list[str] | None = None
    names: list[str] = []
    xyz: list[tuple[float, float, float]] = []
    edge: list[bool] = []
    pair: list[bool] = []
    for number, line in enumerate(_read_lines(path), start=1):
        if line.startswith("#") or not line.strip():
            continue
        cells = _cells(line)
        if header is None:
            header = [c.lower() for c in cells]
            missing = [c for c in (C.CAND_NAME, C.CAND_X, C.CAND_Y, C.CAND_Z) if c not in header]
            if missing:
                raise ValueError(f"{path}, line {number}: not an emitter list (no "
                                 f"{', '.join(missing)} column in {cells!r})")
            continue
        if len(cells) != len(header):
            if not line.endswith(("\n", "\r")):
                break  # a partial last line
            raise ValueError(f"{path}, line {number}: expected {len(header)} fields, got "
                             f"{len(cells)}")
        row = dict(zip(header, cells, strict=True))
        try:
            p = tuple(float(row[c]) for c in (C.CAND_X, C.CAND_Y, C.CAND_Z))
        except ValueError:
            raise ValueError(f"{path}, line {number}: x_um, y_um, z_um must be numbers, got "
                             f"{[row[c] for c in (C.CAND_X, C.CAND_Y, C.CAND_Z)]!r}") from None
        names.append(row[C.CAND_NAME])
        xyz.append(p)  # type: ignore[arg-type]
        edge.append(_flag(row.get(C.CAND_EDGE, ""), path, number, C.CAND_EDGE))
        pair.append(_flag(row.get(C.CAND_CLOSE_PAIR, ""), path, number, C.CAND_CLOSE_PAIR))
    if header is None:
        raise ValueError(f"{path}: no header line (expected name,x_um,y_um,z_um)")
    pos = np.asarray(xyz, dtype=float).reshape(-1, 3)
    return Candidates(path, names, pos[:, 0], pos[:, 1], pos[:, 2],
                      np.asarray(edge, dtype=bool), np.asarray(pair, dtype=bool))
