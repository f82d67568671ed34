"""One writer per output: an exclusive lock on ``<output>.lock`` for a run's lifetime.

A run that writes ``k.csv`` (and its side files ``k_map.npz``, ``k_candidates.csv``,
``k_report.html``, and the numbered files ``k_<n>.csv`` a resume of it writes) first takes
:class:`OutputLock` on ``k.csv.lock``: ``fcntl.flock(LOCK_EX | LOCK_NB)``, and writes who holds
it (pid, host, start time, command) into that file. A second run on the same output gets
:class:`OutputBusy` at once, with the holder's line. The lock is stale-safe: the kernel drops a
killed run's ``flock`` with its process, so the next run (a resume) takes it although the file
is still there; the holder line of a dead process is simply overwritten.

The lock file is removed on release. That is safe against the classic unlink race because
:meth:`OutputLock.acquire` checks, after locking, that the path still names the inode it
locked (else it opens the new file and tries again).

Where ``fcntl`` does not exist (Windows) the lock is a no-op (logged once).
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import logging
import os
import socket
import sys
from pathlib import Path

try:
    import fcntl
except ImportError:  # pragma: no cover - Windows
    fcntl = None  # type: ignore[assignment]

log = logging.getLogger(__name__)

SUFFIX = ".lock"


class OutputBusy(RuntimeError):
    """Another run holds the output ``path`` (its lock ``lock_path``); ``holder`` says who
    (``pid <n> on <host>, started <time> (<command>)``, or "unknown")."""

    def __init__(self, path: Path, lock_path: Path, holder: str) -> None:
        self.path = Path(path)
        self.lock_path = Path(lock_path)
        self.holder = holder
        super().__init__(f"{path} is being written by another run ({holder}); wait for it to "
                         "end, or choose another output")


def lock_path_for(path: str | Path) -> Path:
    """Return the lock file of the output ``path`` (``<path>.lock`` beside it)."""
    path = Path(path)
    return path.with_name(path.name + SUFFIX)


def read_holder(lock_path: str | Path) -> str:
    """Return the holder line written in ``lock_path`` ("unknown" if empty or unreadable)."""
    try:
        text = Path(lock_path).read_text(encoding="utf-8", errors="replace").strip()
    except OSError:
        return "unknown"
    return " ".join(text.split()) or "unknown (it is starting)"


def _holder_line(command: str) -> str:
    started = _dt.datetime.now().astimezone().isoformat(timespec="seconds")
    line = f"pid {os.getpid()} on {socket.gethostname()}, started {started}"
    return line + (f" ({command})" if command else "")


class OutputLock:
    """An exclusive, non-blocking lock on the output ``path`` (see the module docstring).

    ``acquire()`` raises :class:`OutputBusy` when another run holds it; ``release()`` (also
    on ``__exit__``) unlocks and removes the lock file. ``command`` is written into the holder
    line (e.g. "find-plugin survey").
    """

    def __init__(self, path: str | Path, command: str = "") -> None:
        self.path = Path(path)
        self.lock_path = lock_path_for(self.path)
        self.command = command or " ".join(Path(sys.argv[0]).name.split()[:1])
        self._fd: int | None = None

    @property
    def held(self) -> bool:
        """Get whether this object holds the lock."""
        return self._fd is not None

    def acquire(self) -> OutputLock:
        """Take the lock (OutputBusy when another run holds it; OSError when the lock file
        cannot be made); return self."""
        if self._fd is not None:
            return self
        if fcntl is None:  # pragma: no cover - Windows
            log.warning("no file locking on this system: %s is not protected against a second "
                        "run", self.path)
            self._fd = -1
            return self
        for _ in range(20):
            fd = os.open(self.lock_path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                raise OutputBusy(self.path, self.lock_path,
                                 read_holder(self.lock_path)) from None
            except BaseException:
                os.close(fd)
                raise
            try:
                same = os.fstat(fd).st_ino == os.stat(self.lock_path).st_ino
            except FileNotFoundError:
                same = False
            if not same:  # the holder released (and removed) it meanwhile: lock the new one
                os.close(fd)
                continue
            try:
                os.ftruncate(fd, 0)
                os.write(fd, (_holder_line(self.command) + "\n").encode("utf-8"))
            except OSError:  # a full disk: the lock holds all the same, without its line
                pass
            self._fd = fd
            return self
        raise OSError(f"{self.lock_path}: could not be locked (it keeps being replaced)")

    def release(self) -> None:
        """Unlock and remove the lock file (nothing when not held)."""
        fd, self._fd = self._fd, None
        if fd is None or fd < 0:
            return
        with contextlib.suppress(OSError):
            os.unlink(self.lock_path)
        os.close(fd)

    def __enter__(self) -> OutputLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()
