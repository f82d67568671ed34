"""Emitter lists: CSV files of named coarse emitter positions (µm), read strictly.

Format: a header line ``name,x_um,y_um,z_um`` (``x,y,z`` also accepted; column order free, extra
columns ignored), then one emitter per line. Blank lines and lines starting with ``#`` are
skipped. Every problem raises :class:`EmitterListError` naming the line number and the field.
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

_AXIS_FIELDS = {"x": ("x_um", "x"), "y": ("y_um", "y"), "z": ("z_um", "z")}
_NAME_FIELD = "name"


class EmitterListError(ValueError):
    """A malformed emitter list; ``line`` (1-based, 0 for the whole file) and ``field``."""

    def __init__(self, path: str, line: int, field: str, message: str) -> None:
        self.path = path
        self.line = line
        self.field = field
        where = f"line {line}" if line else "file"
        super().__init__(f"{path}: {where}, field {field!r}: {message}")


@dataclass(frozen=True)
class EmitterTarget:
    """A named coarse emitter position (µm) to survey."""

    name: str
    position_um: tuple[float, float, float]
    line: int = 0  # line number in the list it came from

    @property
    def position(self) -> np.ndarray:
        """Get the (3,) position in µm."""
        return np.array(self.position_um, dtype=float)


def read_emitter_list(path: str | Path, limits_um=None) -> list[EmitterTarget]:
    """Read an emitter list (see the module docstring) from ``path``.

    ``limits_um``: optional ((x_lo, y_lo, z_lo), (x_hi, y_hi, z_hi)) travel range in µm; a
    position outside it is rejected. Raises EmitterListError (missing column, empty or
    non-numeric value, duplicate name, position outside travel, no emitters).
    """
    label = str(path)
    try:
        text = Path(path).read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise EmitterListError(label, 0, "file", "no such file") from None
    except UnicodeDecodeError as exc:
        raise EmitterListError(label, 0, "file", f"not UTF-8 text ({exc.reason})") from None
    return parse_emitter_list(text, limits_um, label)


def parse_emitter_list(text: str, limits_um=None, label: str = "<emitter list>"
                       ) -> list[EmitterTarget]:
    """Parse emitter-list CSV ``text`` (see :func:`read_emitter_list`)."""
    if "\x00" in text:
        raise EmitterListError(label, 0, "file", "contains NUL bytes (not a CSV text file)")
    lower = upper = None
    if limits_um is not None:
        lower = np.asarray(limits_um[0], dtype=float).reshape(3)
        upper = np.asarray(limits_um[1], dtype=float).reshape(3)
    rows = [(n, r) for n, r in enumerate(csv.reader(io.StringIO(text)), start=1)
            if r and any(c.strip() for c in r) and not r[0].lstrip().startswith("#")]
    if not rows:
        raise EmitterListError(label, 0, "header", "empty file (expected name,x_um,y_um,z_um)")
    header_line, header = rows[0]
    keys = [h.strip().lower() for h in header]
    index: dict[str, int] = {}
    for field_name, aliases in [(_NAME_FIELD, (_NAME_FIELD,)), *_AXIS_FIELDS.items()]:
        found = [k for k in aliases if k in keys]
        if not found:
            want = " or ".join(aliases)
            raise EmitterListError(label, header_line, want,
                                   f"missing column (header is {','.join(header)!r})")
        index[field_name] = keys.index(found[0])
    targets: list[EmitterTarget] = []
    seen: dict[str, int] = {}
    for line, row in rows[1:]:
        def cell(key: str, row=row, line=line) -> str:
            i = index[key]
            if i >= len(row) or not row[i].strip():
                raise EmitterListError(label, line, header[index[key]].strip(), "empty value")
            return row[i].strip()

        name = cell(_NAME_FIELD)
        if name in seen:
            raise EmitterListError(label, line, "name",
                                   f"duplicate name {name!r} (first on line {seen[name]})")
        if "," in name or "\n" in name:
            raise EmitterListError(label, line, "name", f"name {name!r} contains a comma")
        values = []
        for k, axis in enumerate("xyz"):
            raw = cell(axis)
            field_label = header[index[axis]].strip()
            try:
                value = float(raw)
            except ValueError:
                raise EmitterListError(label, line, field_label,
                                       f"not a number: {raw!r}") from None
            if not math.isfinite(value):
                raise EmitterListError(label, line, field_label, f"not finite: {raw!r}")
            if lower is not None and not lower[k] <= value <= upper[k]:
                raise EmitterListError(
                    label, line, field_label,
                    f"{value:g} µm outside the travel [{lower[k]:g}, {upper[k]:g}] µm")
            values.append(value)
        seen[name] = line
        targets.append(EmitterTarget(name, (values[0], values[1], values[2]), line))
    if not targets:
        raise EmitterListError(label, 0, "rows", "no emitters after the header")
    return targets


def write_emitter_list(path: str | Path, targets: list[EmitterTarget]) -> Path:
    """Write ``targets`` as ``name,x_um,y_um,z_um`` and return the path."""
    path = Path(path)
    lines = ["name,x_um,y_um,z_um"]
    lines += [f"{t.name},{t.position_um[0]:.6f},{t.position_um[1]:.6f},{t.position_um[2]:.6f}"
              for t in targets]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path
