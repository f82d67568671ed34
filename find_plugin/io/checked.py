"""Every write checked: a failed write says which file and how many rows are safely on disk.

- :class:`RowFile` appends data rows (text lines) to a CSV, each written and flushed on its
  own; a write that fails (a full disk, an I/O error, a removed medium) is cut back off the
  file (so its last line is complete) and raises :class:`WriteFailed`; after that the file
  takes no more rows.
- :func:`write_atomic` writes a side file (a candidate list, a map, a report) whole or not at
  all: into a temporary file beside it, then renamed over it; on failure the temporary file is
  removed and :class:`WriteFailed` raised (an earlier file of that name is left untouched).
- :func:`data_rows_on_disk` counts the complete data rows of a CSV as the disk holds them.
"""

from __future__ import annotations

import contextlib
import errno
import os
import secrets
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import BinaryIO


class WriteFailed(OSError):
    """Writing ``path`` failed (``errno``, ``strerror``); ``rows_on_disk`` data rows are safely
    in it (None for a side file, which is written whole or not at all)."""

    def __init__(self, path: str | Path, cause: OSError, rows_on_disk: int | None = None
                 ) -> None:
        self.path = Path(path)
        self.rows_on_disk = rows_on_disk
        self.cause = cause
        code = cause.errno if cause.errno is not None else errno.EIO
        reason = cause.strerror or str(cause) or type(cause).__name__
        super().__init__(code, reason, str(path))

    def line(self) -> str:
        """Return the one-line cause: the file, why, and the rows safely on disk."""
        text = f"cannot write {self.path}: {self.strerror} [Errno {self.errno}]"
        if self.rows_on_disk is not None:
            text += f"; {self.rows_on_disk} data row{'s' * (self.rows_on_disk != 1)} safely on disk"
        else:
            text += "; not written (no partial file left)"
        return text

    def __str__(self) -> str:
        return self.line()


def data_rows_on_disk(path: str | Path) -> int:
    """Return the complete data lines of a Results-style CSV (not '#' lines, not the column
    line, not a last line without its line break)."""
    count, header_seen = 0, False
    with open(path, "rb") as fh:
        for line in fh:
            if line.startswith(b"#") or not line.strip() or not line.endswith(b"\n"):
                continue
            if not header_seen:
                header_seen = True
                continue
            count += 1
    return count


def _open_append(path: Path) -> BinaryIO:
    """Open ``path`` for appending bytes, unbuffered (each write reaches the system at once)."""
    return open(path, "ab", buffering=0)


class RowFile:
    """Append text rows to the existing CSV ``path``, each flushed on its own (see the module
    docstring). ``rows`` counts the data rows on disk (those found when opened included);
    ``failed`` holds the WriteFailed once a write failed. ``opener(path)`` returns the binary
    append-mode file (tests inject faults through it)."""

    def __init__(self, path: str | Path,
                 opener: Callable[[Path], BinaryIO] | None = None) -> None:
        self.path = Path(path)
        self._opener = opener
        self._fh: BinaryIO | None = None
        self.rows: int | None = None
        self.failed: WriteFailed | None = None

    def _open(self) -> BinaryIO:
        if self._fh is None:
            try:
                self.rows = data_rows_on_disk(self.path)
                self._fh = (self._opener or _open_append)(self.path)
            except OSError as exc:
                self.failed = WriteFailed(self.path, exc, self.rows or 0)
                raise self.failed from None
        return self._fh

    def write_row(self, line: str) -> None:
        """Append ``line`` (a newline is added) and flush it; WriteFailed when it cannot be
        (the partial line removed; no later row is written)."""
        if self.failed is not None:
            raise self.failed
        fh = self._open()
        data = (line.rstrip("\r\n") + "\n").encode("utf-8")
        start = os.fstat(fh.fileno()).st_size
        try:
            view = memoryview(data)
            while view:
                n = fh.write(view)
                if n is None or n <= 0:
                    raise OSError(errno.EIO, "the file took no bytes")
                view = view[n:]
            fh.flush()
        except OSError as exc:
            with contextlib.suppress(OSError):
                os.truncate(self.path, start)  # truncating frees space: works on a full disk
            self.failed = WriteFailed(self.path, exc, self.rows or 0)
            self.close()
            raise self.failed from None
        self.rows = (self.rows or 0) + 1

    def close(self) -> None:
        """Close the file (nothing when not open)."""
        fh, self._fh = self._fh, None
        if fh is not None:
            with contextlib.suppress(OSError):
                fh.close()


def _temporary(path: Path) -> Path:
    return path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path`` to write; on leaving, rename it over ``path``.
    When the body or the rename fails the temporary file is removed and the error raised (as
    :class:`WriteFailed` for an OSError)."""
    path = Path(path)
    tmp = _temporary(path)
    try:
        yield tmp
        os.replace(tmp, path)
    except OSError as exc:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        if isinstance(exc, WriteFailed):
            raise
        raise WriteFailed(path, exc) from None
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def write_atomic(path: str | Path, data: bytes | str) -> Path:
    """Write ``data`` (text as UTF-8) to ``path`` whole or not at all; return the path."""
    path = Path(path)
    payload = data.encode("utf-8") if isinstance(data, str) else bytes(data)
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        fh.write(payload)
        fh.flush()
    return path
