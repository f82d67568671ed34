"""Emitter list files read once, streaming, into a survey's on-disk listing.

:func:`emitter_listing` reads an emitter list (:mod:`.emitters` gives the format and its
one-line errors) row by row into a :class:`~.survey_listing.SurveyListing`: each row is checked
as it is read (a position outside the travel on its own row), stored before the next is read,
and a name listed twice is refused by the listing's unique index, the error naming both lines.
Nothing per listed target stays in Python memory, whatever the list's length.

A list is often read more than once before a survey runs (the command line checks it, the
procedure validates it and checks it against the opened stage's travel), and a pipe
(``--emitters <(cat list.csv)``) can be read only once: the last listing read is kept (on disk)
with what identifies its file (path, device, inode and, for a regular file, its size and
modification time), and a later read of the same file is answered from it, the travel checked
with one query. The kept listing is shared: a survey run on it first clears what an earlier run
recorded there (:meth:`~.survey_listing.SurveyListing.clear_survey`).

Positions in µm.
"""

from __future__ import annotations

import io
import stat
from dataclasses import dataclass
from pathlib import Path

from .emitters import (
    EmitterListError,
    EmitterListReader,
    EmitterTarget,
    duplicate_problem,
    travel_bounds,
    travel_problem,
)
from .survey_listing import DuplicateName, SurveyListing


@dataclass(frozen=True)
class _Read:
    """The listing of the list last read: its file's identity and each axis's column label."""

    key: tuple
    listing: SurveyListing
    fields: dict[str, str]


#: the list read last (a pipe can be read only once: its later reads are answered from here)
_LAST: list[_Read] = []


def emitter_listing(path: str | Path, limits_um=None) -> SurveyListing:
    """Return the listing of the emitter list at ``path`` (read once, see the module
    docstring); ``limits_um`` ((x_lo, y_lo, z_lo), (x_hi, y_hi, z_hi)) µm refuses a position
    outside the travel. Raises EmitterListError naming the line and field. The listing is
    shared with later reads of the same file: do not close it."""
    label = str(path)
    kept = _kept(path)
    if kept is not None:
        if limits_um is not None:
            check_listing_travel(kept.listing, limits_um, label, kept.fields)
        return kept.listing
    listing, fields = _read(path, label, limits_um)
    key = _cache_key(path)  # after the read: a pipe's times change as it is read
    _LAST.clear()  # the earlier listing is removed when its last user drops it
    if key is not None:
        _LAST.append(_Read(key, listing, fields))
    return listing


def text_listing(text: str, limits_um=None, label: str = "<emitter list>") -> SurveyListing:
    """Return a new listing of emitter-list CSV ``text`` (the caller closes it)."""
    if "\x00" in text:
        raise EmitterListError(label, 0, "file", "contains NUL bytes (not a CSV text file)")
    listing, _ = _load(io.StringIO(text, newline=""), label, limits_um)
    return listing


def check_listing_travel(listing: SurveyListing, limits_um, label: str,
                         fields: dict[str, str] | None = None) -> None:
    """Refuse (EmitterListError naming the line and the axis's column ``fields[axis]``) the
    first listed target outside ``limits_um`` ((lower, upper) µm)."""
    lower, upper = travel_bounds(limits_um)
    target = listing.first_outside(lower, upper)
    if target is None:
        return
    for k, axis in enumerate("xyz"):
        problem = travel_problem(target.position_um[k], k, lower, upper)
        if problem:
            field = (fields or {}).get(axis, f"{axis}_um")
            raise EmitterListError(label, target.line, field, problem)


def _kept(path: str | Path) -> _Read | None:
    """Return the kept read of the file at ``path`` when it is that file, unchanged."""
    key = _cache_key(path)
    if key is None or not _LAST or _LAST[0].key != key or _LAST[0].listing.closed:
        return None
    return _LAST[0]


def _read(path: str | Path, label: str, limits_um) -> tuple[SurveyListing, dict[str, str]]:
    """Read the file at ``path`` into a new listing; the file's problems as EmitterListError."""
    try:
        with open(path, encoding="utf-8-sig", newline="") as fh:  # streamed, line by line
            return _load(fh, label, limits_um)
    except FileNotFoundError:
        raise EmitterListError(label, 0, "file", "no such file") from None
    except UnicodeDecodeError as exc:
        raise EmitterListError(label, 0, "file", f"not UTF-8 text ({exc.reason})") from None
    except OSError as exc:  # a directory, no permission, an I/O error
        raise EmitterListError(label, 0, "file",
                               f"cannot be read ({exc.strerror or exc})") from None


def _load(lines, label: str, limits_um) -> tuple[SurveyListing, dict[str, str]]:
    """Stream the list's ``lines`` into a new listing of unique names."""
    listing = SurveyListing(unique_names=True)
    reader = EmitterListReader(lines, label, limits_um, earlier_line=listing.first_line)
    try:
        listing.extend(reader)
    except DuplicateName as exc:
        listing.close()
        raise EmitterListError(label, exc.line, "name",
                               duplicate_problem(exc.name, exc.first_line)) from None
    except BaseException:
        listing.close()
        raise
    return listing, reader.fields


def _cache_key(path: str | Path) -> tuple | None:
    """Return what identifies the list at ``path`` as read (None: do not keep it)."""
    try:
        st = Path(path).stat()
    except OSError:
        return None
    if not stat.S_ISREG(st.st_mode):  # a pipe: the same one (it cannot be read twice)
        return (str(path), st.st_dev, st.st_ino, st.st_mode)
    return (str(path), st.st_dev, st.st_ino, st.st_mtime_ns, st.st_size, st.st_mode)


def read_emitter_list(path: str | Path, limits_um=None) -> list[EmitterTarget]:
    """Read an emitter list (see the module docstring) from ``path`` into a list.

    ``limits_um``: optional ((x_lo, y_lo, z_lo), (x_hi, y_hi, z_hi)) travel range in µm; a
    position outside it is rejected. Raises EmitterListError (no such or unreadable file, not
    UTF-8, binary junk, not CSV, missing column, empty, non-numeric or non-finite value, bad or
    duplicate name, position outside travel, no emitters). The file is read once, through
    :func:`emitter_listing` (so a pipe can be read again); a survey takes
    that listing itself and never holds the list in memory.
    """
    return list(emitter_listing(path, limits_um).targets())


def parse_emitter_list(text: str, limits_um=None, label: str = "<emitter list>"
                       ) -> list[EmitterTarget]:
    """Parse emitter-list CSV ``text`` (see :func:`read_emitter_list`) into a list."""
    with text_listing(text, limits_um, label) as listing:
        return list(listing.targets())
