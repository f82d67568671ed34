"""A survey's list on disk: the listed targets, their positions and the peaks its rows ended on.

A survey needs every listed position before it focuses the first emitter (a focus that ends
nearer another listed position is that neighbour's), the listed names (a resolved pair's
partner gets a name no listed emitter has), the names already surveyed, and the peaks earlier
rows ended on. :class:`SurveyListing` keeps all of them in a private temporary SQLite database
(stdlib ``sqlite3``), so that the memory a survey holds does not grow with the length of its
list: the targets are streamed in once and read back in their listed order, a page at a time.
The positions are indexed on the lateral grid of :class:`~.survey_place.ListedPositions` (a
B-tree on the cell, then the order added), which answers its lookups in its order and loads a
long list faster than an R*Tree (200 000 random positions: 2.4 s against 8 s on a loaded
machine). The database file is made by
:mod:`tempfile` in the system's temporary directory and removed by :meth:`SurveyListing.close`
(the listing is a context manager; a listing dropped unclosed is removed when collected, and at
the latest when the interpreter exits).

The lookups answer as :class:`~.survey_place.ListedPositions` and
:class:`~.survey_place.PeakRegistry` do, in the same order (lateral grid cell of
:data:`~.survey_place.CELL_UM`, then the order added), so that a survey's verdicts do not depend
on where its list is kept.

Positions in µm.
"""

from __future__ import annotations

import json
import math
import shutil
import sqlite3
import tempfile
import weakref
from collections.abc import Iterable, Iterator, Mapping
from itertools import islice
from pathlib import Path

import numpy as np

from .columns import (
    DRIFT_COLUMNS,
    FINAL_X,
    FINAL_Y,
    FINAL_Z,
    LIST_OFFSET_COLUMNS,
    NAME,
    OUTCOME,
)
from .emitters import EmitterTarget
from .outcome import Status
from .row_names import listed_root
from .survey_place import CELL_UM, same_peak_in

#: Targets streamed into the database per insert, and read back per page.
BATCH = 2000
#: The statuses of rows that ended on an emitter's peak: a later focus ending there is on that
#: row's peak.
PEAK_STATUSES = (Status.FOCUSED, Status.PAIR_UNRESOLVED, Status.NEIGHBOUR)
#: The most memory (KiB) SQLite's page cache of the listing may take.
CACHE_KIB = 2048

_SCHEMA = (
    "create table target (id integer primary key, cx integer not null, cy integer not null, "
    "name text not null, x real not null, y real not null, z real not null, "
    "line integer not null, close_pair integer not null, listed_time real)",
    "create table peak (id integer primary key, cx integer not null, cy integer not null, "
    "name text not null, x real not null, y real not null, z real not null)",
    "create index peak_cell on peak (cx, cy)",
    "create table claim (id integer primary key, cx integer not null, cy integer not null, "
    "name text not null, x real not null, y real not null, z real not null)",
    "create index claim_cell on claim (cx, cy)",
    "create table surveyed (name text primary key) without rowid",
    "create table resumed (id integer primary key, name text not null unique, row text not null)",
)
#: made after the list is loaded (one sorted build instead of an insert per target)
_CELL_INDEX = "create index target_cell on target (cx, cy)"
#: the names' index: unique (made before the load: a name listed twice is refused as it comes)
#: or not (made after it)
_NAME_INDEX = {True: "create unique index target_name on target (name)",
               False: "create index target_name on target (name)"}
#: the per-survey tables (:meth:`SurveyListing.clear_survey`)
_SURVEY_TABLES = ("surveyed", "peak", "claim", "resumed")


class DuplicateName(ValueError):
    """A listing of unique names was given ``name`` again: on ``line``, first on
    ``first_line`` (the lines the targets came from)."""

    def __init__(self, name: str, line: int, first_line: int) -> None:
        self.name, self.line, self.first_line = name, line, first_line
        super().__init__(f"duplicate name {name!r} on line {line} (first on line {first_line})")


def _remove(directory: str) -> None:
    shutil.rmtree(directory, ignore_errors=True)


class _Positions:
    """Named positions (µm) in one table of the listing, indexed on the lateral grid of
    :data:`~.survey_place.CELL_UM` (the columns ``cx``, ``cy``)."""

    def __init__(self, db: sqlite3.Connection, table: str, columns: int) -> None:
        self._db, self._table = db, table
        self._insert = f"insert into {table} values (null{', ?' * columns})"

    def insert(self, rows: Iterable[tuple]) -> None:
        """Insert ``(name, x, y, z, *extra)`` rows (µm), one at a time as they come (each row
        is in the table before the next is asked for). A row refused by a unique index
        raises :class:`_Refused` with that row."""
        last: list[tuple] = []

        def cells() -> Iterator[tuple]:
            for r in rows:
                last[:] = [r]
                yield (*_cell(r[1], r[2]), *r)

        try:
            self._db.executemany(self._insert, cells())
        except sqlite3.IntegrityError:
            raise _Refused(last[0]) from None

    def near(self, p, radius_um: float) -> list[tuple[str, np.ndarray]]:
        """Return the (name, (3,) position µm) within ``radius_um`` laterally of ``p`` (µm), in
        the order of :meth:`~.survey_place.ListedPositions.near` (cell by cell, then the order
        added)."""
        px, py, r = float(p[0]), float(p[1]), float(radius_um)
        cx, cy = _cell(px, py)
        k = int(math.ceil(r / CELL_UM))
        query = (f"select name, x, y, z from {self._table} where cx = ? and cy between ? and ? "
                 "order by cy, id")
        out = []
        for ix in range(cx - k, cx + k + 1):
            for name, x, y, z in self._db.execute(query, (ix, cy - k, cy + k)):
                if math.hypot(x - px, y - py) <= r:
                    out.append((name, np.array([x, y, z])))
        return out


class _Refused(Exception):
    """A row a unique index refused (``row``)."""

    def __init__(self, row: tuple) -> None:
        super().__init__(row[0])
        self.row = row


def _cell(x: float, y: float) -> tuple[int, int]:
    """The lateral grid cell of (x, y) µm."""
    return int(math.floor(x / CELL_UM)), int(math.floor(y / CELL_UM))


class SurveyPeaks:
    """The peaks earlier rows of a survey ended on (:class:`~.survey_place.PeakRegistry`'s
    lookups, kept in the listing's database)."""

    def __init__(self, positions: _Positions) -> None:
        self._positions = positions

    def add(self, name: str, final_um, drift_um) -> None:
        """Record that ``name``'s row ended at ``final_um`` with the drift ``drift_um`` (µm)."""
        p = np.asarray(final_um, dtype=float) - np.asarray(drift_um, dtype=float)
        self._positions.insert([(name, float(p[0]), float(p[1]), float(p[2]))])

    def near(self, p, radius_um: float) -> list[tuple[str, np.ndarray]]:
        """The (name, position without its drift, µm) of the rows' peaks within ``radius_um``
        laterally of ``p`` (µm, without its drift)."""
        return self._positions.near(p, radius_um)

    def same_peak(self, final_um, drift_um, sigma_um) -> str:
        """Return the name of an earlier row that ended on the same peak ("" if none):
        nearer than :data:`~.survey_place.SAME_PEAK` calibrated sigmas after the drift."""
        return same_peak_in(self._positions, final_um, drift_um, sigma_um)


class SurveyListing:
    """A survey's listed targets in a temporary on-disk database (see the module docstring).

    ``targets`` are streamed in once (any iterable: a list, or a generator reading a file:
    each target is stored before the next is asked for). ``unique_names``: a name listed again
    raises :class:`DuplicateName` (with both lines) as it comes; without, names may repeat.
    :meth:`add` and :meth:`near` answer as :class:`~.survey_place.ListedPositions`;
    :meth:`targets` reads them back in the listed order; :meth:`has_name` tells a listed name;
    :meth:`mark_surveyed` and :meth:`surveyed` keep the names surveyed so far (a resume's
    too); :meth:`keep_resumed` an earlier run's rows; :attr:`peaks` the peaks earlier rows
    ended on, :attr:`claims` those of the rows claimed focused. The memory held in Python is a
    page of :data:`BATCH` targets, whatever the
    list's length, plus SQLite's page cache (at most :data:`CACHE_KIB`).
    """

    def __init__(self, targets: Iterable[EmitterTarget] = (), *,
                 unique_names: bool = False) -> None:
        self._dir = tempfile.mkdtemp(prefix="find-survey-listing-")
        self._finalizer = weakref.finalize(self, _remove, self._dir)
        try:
            self._db = sqlite3.connect(Path(self._dir) / "listing.sqlite",
                                       isolation_level=None, check_same_thread=False)
            self._db.execute("pragma journal_mode = off")
            self._db.execute("pragma synchronous = off")
            self._db.execute(f"pragma cache_size = -{CACHE_KIB}")
            for statement in _SCHEMA:
                self._db.execute(statement)
            self._listed = _Positions(self._db, "target", 9)
            self.peaks = SurveyPeaks(_Positions(self._db, "peak", 6))
            self.claims = SurveyPeaks(_Positions(self._db, "claim", 6))
            if unique_names:
                self._db.execute(_NAME_INDEX[True])
            self.extend(targets)
            self._db.execute(_CELL_INDEX)
            if not unique_names:
                self._db.execute(_NAME_INDEX[False])
        except BaseException:
            self.close()
            raise

    def extend(self, targets: Iterable[EmitterTarget]) -> None:
        """Stream ``targets`` in (one transaction), after those listed already; a name a
        unique listing has already raises :class:`DuplicateName` (nothing of ``targets``
        is kept then)."""
        self._db.execute("begin")
        try:
            self._listed.insert(
                (t.name, *map(float, t.position_um), int(t.line), int(bool(t.close_pair)),
                 None if t.listed_time_s is None else float(t.listed_time_s))
                for t in targets)
        except _Refused as refused:
            name, line = refused.row[0], refused.row[4]
            first = self.first_line(name)
            self._db.execute("rollback")
            raise DuplicateName(name, line, -1 if first is None else first) from None
        except BaseException:
            self._db.execute("rollback")
            raise
        self._db.execute("commit")

    def add(self, name: str, position_um) -> None:
        """Add one named position (µm) to the listing."""
        self.extend([EmitterTarget(name, tuple(float(v) for v in position_um))])

    def near(self, p, radius_um: float) -> list[tuple[str, np.ndarray]]:
        """Return the listed (name, (3,) position µm) within ``radius_um`` laterally of ``p``."""
        return self._listed.near(p, radius_um)

    def __len__(self) -> int:
        """Return the number of listed targets."""
        return self._db.execute("select count(*) from target").fetchone()[0]

    def targets(self) -> Iterator[EmitterTarget]:
        """Yield the listed targets in their listed order, one page at a time."""
        last = 0
        while True:
            page = self._db.execute(
                f"select id, {_TARGET_COLUMNS} from target where id > ? order by id limit ?",
                (last, BATCH)).fetchall()
            if not page:
                return
            last = page[-1][0]
            for row in page:
                yield _target(row[1:])
            page = row = None  # not held while the next page is read: one page at a time

    def first_outside(self, lower, upper) -> EmitterTarget | None:
        """Return the first listed target (in listed order) outside the box ``lower`` to
        ``upper`` ((3,) µm each), or None."""
        lo = [float(v) for v in lower]
        hi = [float(v) for v in upper]
        row = self._db.execute(
            f"select {_TARGET_COLUMNS} from target where not (x between ? and ? and "
            "y between ? and ? and z between ? and ?) order by id limit 1",
            (lo[0], hi[0], lo[1], hi[1], lo[2], hi[2])).fetchone()
        return None if row is None else _target(row)

    def first_line(self, name: str) -> int | None:
        """Return the line ``name`` was first listed on (None: not listed)."""
        row = self._db.execute("select line from target where name = ? order by id limit 1",
                               (name,)).fetchone()
        return None if row is None else int(row[0])

    def has_name(self, name: str) -> bool:
        """Return whether ``name`` is listed."""
        return self._db.execute("select 1 from target where name = ? limit 1",
                                (name,)).fetchone() is not None

    __contains__ = has_name

    def latest_listed_time_s(self) -> float | None:
        """Return the latest listing time of a target (s; None: none has one)."""
        value = self._db.execute("select max(listed_time) from target").fetchone()[0]
        return None if value is None else float(value)

    def mark_surveyed(self, name: str) -> None:
        """Record that ``name`` has been surveyed (its rows made)."""
        self._db.execute("insert or ignore into surveyed values (?)", (name,))

    def surveyed(self, name: str) -> bool:
        """Return whether ``name`` has been surveyed by this survey (or the run it resumes)."""
        return self._db.execute("select 1 from surveyed where name = ?",
                                (name,)).fetchone() is not None

    def keep_resumed(self, rows: Iterable[Mapping]) -> None:
        """Keep an earlier run's rows (dicts of numbers and text, streamed) to copy into a
        resumed run: the first row of each listed name and of each name derived from a listed
        one (a pair partner's ``<name>.b``, a queued neighbour's ``<name>.n``:
        :func:`~.row_names.listed_root`; the rows of other names are dropped), its name marked
        surveyed, and the peak a row ended on (focused, pair, neighbour) kept as this run's
        own rows' peaks are, so that a resumed focus ending there is that row's peak, not a
        second claim on it."""
        keep = ("insert or ignore into resumed (name, row) select ?, ? where exists "
                "(select 1 from target where name = ? or name = ?)")
        self._db.execute("begin")
        try:
            for chunk in _chunks(rows, BATCH):
                for r in chunk:
                    name = str(r[NAME])
                    cursor = self._db.execute(keep, (name, json.dumps(dict(r)), name,
                                                     listed_root(name)))
                    if cursor.rowcount == 1 and r.get(OUTCOME) in PEAK_STATUSES:
                        self._resumed_peak(name, r)
            self._db.execute("insert or ignore into surveyed select name from resumed")
        except BaseException:
            self._db.execute("rollback")
            raise
        self._db.execute("commit")

    def _resumed_peak(self, name: str, row: Mapping) -> None:
        """Keep the peak a resumed ``row`` ended on, in the listing's frame: its final
        position less the start's correction then (the drift since listing plus the list's
        offset, which the row records)."""
        try:
            final = np.array([float(row[k]) for k in (FINAL_X, FINAL_Y, FINAL_Z)])
            correction = np.array([float(row[d]) + float(row[o]) for d, o in
                                   zip(DRIFT_COLUMNS, LIST_OFFSET_COLUMNS, strict=True)])
        except (KeyError, TypeError, ValueError):
            return
        correction[~np.isfinite(correction)] = 0.0
        if np.all(np.isfinite(final)):
            self.peaks.add(name, final, correction)
            if row.get(OUTCOME) == Status.FOCUSED:
                self.claims.add(name, final, correction)

    def resumed_rows(self) -> Iterator[dict]:
        """Yield the rows kept by :meth:`keep_resumed`, in the order they were read."""
        last = 0
        while True:
            page = self._db.execute("select id, row from resumed where id > ? order by id "
                                    "limit ?", (last, BATCH)).fetchall()
            if not page:
                return
            last = page[-1][0]
            for _, row in page:
                yield json.loads(row)
            page = row = None  # not held while the next page is read

    @property
    def n_resumed(self) -> int:
        """Get the number of rows kept by :meth:`keep_resumed`."""
        return self._db.execute("select count(*) from resumed").fetchone()[0]

    @property
    def n_resumed_listed(self) -> int:
        """Get the number of listed targets :meth:`keep_resumed` kept a row of (its partners'
        and queued neighbours' rows not counted)."""
        return self._db.execute("select count(*) from resumed where exists (select 1 from "
                                "target where target.name = resumed.name)").fetchone()[0]

    def clear_survey(self) -> None:
        """Forget what a survey on this listing recorded (surveyed names, peaks, resumed rows):
        the listing of a file read once serves each run of it."""
        for table in _SURVEY_TABLES:
            self._db.execute(f"delete from {table}")

    @property
    def closed(self) -> bool:
        """Get whether :meth:`close` has removed the listing."""
        return getattr(self, "_db", None) is None

    @property
    def path(self) -> Path:
        """Get the directory of the database (removed by :meth:`close`)."""
        return Path(self._dir)

    def close(self) -> None:
        """Close the database and remove its file (idempotent)."""
        db = getattr(self, "_db", None)
        if db is not None:
            db.close()
            self._db = None
        self._finalizer()

    def __enter__(self) -> SurveyListing:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


_TARGET_COLUMNS = "name, x, y, z, line, close_pair, listed_time"


def _target(row: tuple) -> EmitterTarget:
    """The target of a ``_TARGET_COLUMNS`` row."""
    name, x, y, z, line, close_pair, listed_time = row
    return EmitterTarget(name, (x, y, z), line, bool(close_pair), listed_time)


def _chunks(rows: Iterable[tuple], size: int) -> Iterator[list[tuple]]:
    """Yield lists of at most ``size`` of ``rows``."""
    it = iter(rows)
    while chunk := list(islice(it, size)):
        yield chunk
