"""The CSV of a headless run: one writer per output, a name no other run gets, every row checked.

- :func:`lock_output` takes the :class:`~find_plugin.io.output_lock.OutputLock` of a file
  output (``k.csv`` -> ``k.csv.lock``: it covers ``k.csv``, the numbered ``k_<n>.csv`` a resume
  writes and every side file beside them) before anything is opened or read;
  :class:`~find_plugin.io.output_lock.OutputBusy` when another run holds it.
- :func:`create_results` makes the fresh CSV (the header PyMeasure writes) under a name that
  did not exist: written first to a temporary name, then hard-linked to the final one, which
  fails when that name exists (like ``O_EXCL``); so two runs given one directory never get the
  same unique name. The run then holds the lock of its own CSV too.
  :func:`claim_results` does the same for one given name (a window's), None when it exists.
- :class:`CheckedRows` is what :class:`CheckedWorker` writes rows with: each row written and
  flushed on its own (:class:`~find_plugin.io.checked.RowFile`); the first failed write stops
  the run and is kept as :class:`~find_plugin.io.checked.WriteFailed` (the file and the rows
  safely on disk).
- :class:`CheckedWorker` is PyMeasure's Worker with those rows: the headless runner and the
  windows' Manager (:mod:`find_plugin.gui.checked_manager`) run every procedure in one. A failed
  write ends the run FAILED with one logged line (the file, the rows on disk), no traceback.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import os
import secrets
import sys
from collections.abc import Callable
from pathlib import Path

from pymeasure.experiment import Procedure, Results, Worker, unique_filename

from ..io.checked import RowFile, WriteFailed, data_rows_on_disk
from ..io.output_lock import OutputLock

log = logging.getLogger(__name__)

PREFIX = {"FocusProcedure": "focus_", "TrackProcedure": "track_", "SurveyProcedure": "survey_"}


def is_directory_output(output: str | Path) -> bool:
    """Return whether ``output`` names a directory (an existing one, or a trailing slash)."""
    return Path(output).is_dir() or str(output).endswith(("/", "\\"))


def csv_path(output: str | Path) -> Path:
    """Return the CSV path a file ``output`` means (``.csv`` added when it has no suffix)."""
    path = Path(output)
    return path if path.suffix else path.with_suffix(".csv")


def lock_output(output: str | Path, stack: contextlib.ExitStack, command: str = ""
                ) -> OutputLock | None:
    """Take the lock of a file ``output`` into ``stack`` (released when it closes); None for a
    directory output (its unique CSV is locked by :func:`create_results`)."""
    if is_directory_output(output):
        return None
    return stack.enter_context(OutputLock(csv_path(output), command))


def _numbered(path: Path, n: int) -> Path:
    return path if n == 0 else path.with_name(f"{path.stem}_{n}{path.suffix}")


def _candidates(output: str | Path, procedure: Procedure | None):
    """Yield CSV names to try, in order: the unique names of a directory, else ``k.csv``,
    ``k_1.csv``, ... (existing ones skipped)."""
    if is_directory_output(output):
        directory = Path(output)
        if not directory.exists():
            directory.mkdir()
        prefix = PREFIX.get(type(procedure).__name__, "find_") if procedure else "find_"
        while True:
            yield Path(unique_filename(str(directory), prefix=prefix))
    path = csv_path(output)
    if not path.parent.exists():
        path.parent.mkdir()
    n = 0
    while True:
        candidate = _numbered(path, n)
        if not candidate.exists():
            yield candidate
        n += 1


def _claim(tmp: Path, path: Path) -> bool:
    """Give the written ``tmp`` the name ``path`` unless it exists; return whether it did."""
    try:
        os.link(tmp, path)
        return True
    except FileExistsError:
        return False
    except OSError as exc:  # no hard links here (some network or FAT file systems)
        if exc.errno not in (errno.EPERM, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EXDEV,
                             errno.EMLINK):
            raise
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    except FileExistsError:
        return False
    try:
        os.write(fd, tmp.read_bytes())
    except BaseException:
        os.close(fd)
        os.unlink(path)
        raise
    os.close(fd)
    return True


def claim_results(procedure: Procedure, path: str | Path) -> Results | None:
    """Write the fresh CSV of ``procedure`` (PyMeasure's header) at ``path`` unless that name
    exists (then None: another run has it); return its Results. ``procedure.output_path`` is
    set to it. Written under a temporary name first, so no partial file is left (OSError)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.new")
    try:
        results = Results(procedure, str(tmp))  # writes the header into tmp
        claimed = _claim(tmp, path)
    finally:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
    if not claimed:
        return None
    results.data_filename = str(path)
    results.data_filenames = [str(path)]
    procedure.output_path = path
    return results


def create_results(procedure: Procedure, output: str | Path, stack: contextlib.ExitStack,
                   command: str = "") -> Results:
    """Make the fresh CSV of ``procedure`` under ``output`` (see the module docstring), hold
    its lock in ``stack`` and return the Results; ``procedure.output_path`` is set to it."""
    for path in _candidates(output, procedure):
        results = claim_results(procedure, path)
        if results is None:
            continue
        if is_directory_output(output):
            stack.enter_context(OutputLock(path, command))
        return results
    raise AssertionError("unreachable")  # pragma: no cover - _candidates never ends


class CheckedRows:
    """The rows of one run's CSV, each written and checked (see the module docstring).

    ``write(line)`` raises WriteFailed on the first failure (and calls ``on_failure`` with it,
    e.g. to stop the run); later rows are dropped without raising again (the run is stopping).
    """

    def __init__(self, path: str | Path,
                 on_failure: Callable[[WriteFailed], object] | None = None,
                 opener=None) -> None:
        self.file = RowFile(path, opener=opener)
        self.on_failure = on_failure

    @property
    def failed(self) -> WriteFailed | None:
        """Get the first failed write, if any."""
        return self.file.failed

    def write(self, line: str) -> None:
        """Write one data row (see the class docstring)."""
        if self.file.failed is not None:
            return
        try:
            self.file.write_row(line)
        except WriteFailed as exc:
            if self.on_failure is not None:
                self.on_failure(exc)
            raise

    def close(self) -> None:
        """Close the file."""
        self.file.close()


def _as_write_failed(exc: BaseException | None, path: str | Path) -> WriteFailed | None:
    """Return ``exc`` as the failed write of the CSV ``path`` (a WriteFailed, or an OSError
    naming that file, e.g. PyMeasure's metadata write), else None."""
    if isinstance(exc, WriteFailed):
        return exc
    if isinstance(exc, OSError) and exc.filename is not None and (
            os.path.abspath(str(exc.filename)) == os.path.abspath(str(path))):
        try:
            rows = data_rows_on_disk(path)
        except OSError:
            rows = 0
        return WriteFailed(path, exc, rows)
    return None


class CheckedWorker(Worker):
    """PyMeasure's Worker, writing each row itself through :class:`CheckedRows` (PyMeasure's
    Recorder would log a failed write as a traceback and carry on), stopping the run at the
    first failed write and ending it FAILED with one logged line (``write_failed``: the file
    and the rows safely on disk), and keeping the exception that failed a run (``error``)."""

    error: BaseException | None = None
    rows: CheckedRows | None = None

    def handle_record(self, record) -> None:
        if self.rows is None:
            self.rows = CheckedRows(self.results.data_filename,
                                    on_failure=lambda exc: self.stop())
        self.rows.write(self.results.formatter.format(record))

    def _fail_on_write(self, failed: WriteFailed) -> None:
        self.error = self.error or failed
        log.error("the run stopped: %s", failed.line())
        self.update_status(Procedure.FAILED)

    def handle_error(self) -> None:
        exc = sys.exc_info()[1]
        failed = self.write_failed or _as_write_failed(exc, self.results.data_filename)
        if failed is None:
            self.error = exc
            super().handle_error()
        elif self.procedure.status == Procedure.RUNNING:
            self._fail_on_write(failed)

    def shutdown(self) -> None:
        failed = self.write_failed
        if failed is not None and self.procedure.status == Procedure.RUNNING:
            self._fail_on_write(failed)  # FAILED, not the ABORTED of a stopped run
        try:
            super().shutdown()
        except WriteFailed as exc:  # a row written while the procedure shut down
            if self.procedure.status == Procedure.RUNNING:
                self._fail_on_write(exc)
            self.recorder.stop()
            self.monitor_queue.put(None)
        finally:
            if self.rows is not None:
                self.rows.close()

    @property
    def write_failed(self) -> WriteFailed | None:
        """Get the failed write that stopped the run, if any."""
        return self.rows.failed if self.rows is not None else None
