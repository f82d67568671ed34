"""Headless runs of the FiND procedures: Results + Worker and a text progress bar.

``run_headless(procedure, output)`` does things in the order that leaves nothing behind when
something is wrong:

1. checks the output path (:func:`check_output`: no file or directory is made; a bad path is an
   :class:`OutputError`);
2. ``procedure.prepare()`` when the procedure has it (a FiND procedure: validate the parameters,
   open the hardware, check positions against the stage travel; each failure raises its own
   one-line error and closes what was opened);
3. only then makes the fresh CSV (a new file: PyMeasure silently reloads an existing one
   instead of writing; :func:`~.output_files.create_results` gives it a name no other run
   gets) and runs a Worker, polling it (a bare ``Worker.join()`` aborts the run).

One writer per output: a file output's lock (:func:`~.output_files.lock_output`,
``<output>.lock``) is taken before step 2 and held until the run ends (or, with ``hold``, until
the caller has written its side files): a second run on it is refused with
:class:`~find_plugin.io.output_lock.OutputBusy` naming the holder. Every row is written and
checked on its own (:class:`~.output_files.CheckedWorker`): a failed write (a full disk) stops the
run, and :class:`HeadlessRunError` carries the :class:`~find_plugin.io.checked.WriteFailed`
(the file and the rows safely on disk) as its ``cause``.

Ctrl-C, SIGTERM and SIGHUP stop the run cleanly (like the window's Abort: the procedure halts
the stage and writes its summary row); :class:`HeadlessRunError` then says which signal. The
exception that failed a run is kept (``HeadlessRunError.cause``). The command line
(:mod:`find_plugin.cli`) and the soak benchmark run procedures through it.
"""

from __future__ import annotations

import contextlib
import logging
import os
import queue
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TextIO

from pymeasure.experiment import Procedure, Results

from .output_files import PREFIX as _PREFIX
from .output_files import CheckedWorker, create_results, lock_output

log = logging.getLogger(__name__)

#: Signals that stop a headless run cleanly, like Ctrl-C (a service manager, a closed terminal).
STOP_SIGNALS = tuple(getattr(signal, name) for name in ("SIGINT", "SIGTERM", "SIGHUP")
                     if hasattr(signal, name))


class Interrupted(KeyboardInterrupt):
    """A stop signal arrived (``signum``; SIGINT is Ctrl-C)."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


class OutputError(ValueError):
    """The output path cannot take a CSV: ``path``, ``cause`` and ``hint`` (what to try)."""

    def __init__(self, path: str | Path, cause: str, hint: str = "") -> None:
        self.path = str(path)
        self.cause = cause
        self.hint = hint
        super().__init__(f"{path}: {cause}" + (f"; {hint}" if hint else ""))


class HeadlessRunError(RuntimeError):
    """A headless run failed or was aborted; ``path`` is the (valid) CSV written so far.

    ``status`` is the PyMeasure status, ``cause`` the exception that failed the run (None when
    aborted) and ``signal_name`` the stop signal that interrupted it ("SIGINT", "SIGTERM",
    "SIGHUP"; None otherwise).
    """

    def __init__(self, message: str, path: Path, status: int,
                 cause: BaseException | None = None, signal_name: str | None = None) -> None:
        super().__init__(message)
        self.path = path
        self.status = status
        self.cause = cause
        self.signal_name = signal_name


def _is_directory_output(output: str | Path) -> bool:
    return Path(output).is_dir() or str(output).endswith(("/", "\\"))


def check_output(output: str | Path) -> None:
    """Refuse (OutputError) an output path a CSV cannot be written to; creates nothing.

    ``output`` is a directory (existing, or given with a trailing separator) or a file (a new
    one, or an existing regular file: a numbered name is made beside it); at most the last
    directory of the path is made, when its parent exists. Refused: a non-regular file
    (``/dev/null``, a FIFO), a path under a regular file, a deeper missing directory (not made
    silently) and a directory without write permission.
    """
    text = str(output)
    if not text.strip():
        raise OutputError(text, "empty path", "give a file or a directory")
    path = Path(output)
    if _is_directory_output(output):
        directory = path
        if path.exists() and not path.is_dir():
            raise OutputError(text, "not a directory", "give a directory or a .csv file")
    else:
        if path.exists() and not path.is_file():
            raise OutputError(text, "not a regular file or a directory",
                              "give a .csv file or a directory")
        directory = path.parent
    target = directory if directory.exists() else directory.parent
    for parent in [target, *target.parents]:
        if parent.exists() and not parent.is_dir():
            raise OutputError(text, f"{parent} is a file, not a directory",
                              "choose a path in a directory")
    if not target.exists():
        raise OutputError(text, f"the directory {target} does not exist",
                          f"create it first (mkdir -p {directory}) or choose another path")
    if not os.access(target, os.W_OK | os.X_OK):
        raise OutputError(text, f"no permission to write in {target}",
                          "choose a directory you can write to")


def _bar(fraction: float, width: int = 30) -> str:
    filled = int(round(max(0.0, min(1.0, fraction)) * width))
    return "[" + "#" * filled + "-" * (width - filled) + f"] {100 * fraction:5.1f} %"


def _raise_interrupted(signum, frame) -> None:
    raise Interrupted(signum)


@contextlib.contextmanager
def stop_signals_interrupt() -> Iterator[None]:
    """While inside: SIGINT, SIGTERM and SIGHUP raise :class:`Interrupted` in the main thread
    (elsewhere, or where signals cannot be set, nothing changes)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    saved = {}
    try:
        for signum in STOP_SIGNALS:
            saved[signum] = signal.signal(signum, _raise_interrupted)
        yield
    finally:
        for signum, handler in saved.items():
            signal.signal(signum, handler)


def _lock_output(procedure: Procedure, output: str | Path, stack: contextlib.ExitStack) -> None:
    """Take the output's lock into ``stack``; OutputBusy when another run holds it, OutputError
    (bad input, exit 2) when the system refuses the lock file (e.g. a directory such as /proc
    that takes no new files): nothing was made."""
    command = "find-plugin " + _PREFIX.get(type(procedure).__name__, "run_").rstrip("_")
    try:
        lock_output(output, stack, command)
    except OSError as exc:
        where = Path(exc.filename).parent if getattr(exc, "filename", None) else output
        raise OutputError(output, f"cannot create a file in {where} ({exc.strerror or exc})",
                          "choose another path") from None


def _make_results(procedure: Procedure, output: str | Path,
                  stack: contextlib.ExitStack) -> Results:
    """Create the fresh CSV (after prepare()); OutputError when the system refuses it (no
    partial file is left: it is written under a temporary name first)."""
    try:
        return create_results(procedure, output, stack)
    except OSError as exc:
        where = Path(exc.filename).parent if getattr(exc, "filename", None) else output
        raise OutputError(output, f"cannot create a file in {where} ({exc.strerror or exc})",
                          "choose another path") from None


def run_headless(procedure: Procedure, output: str | Path, progress: bool = True,
                 stream: TextIO | None = None, timeout_s: float | None = None,
                 stop_after_s: float | None = None,
                 on_start: Callable[[Path], object] | None = None,
                 hold: contextlib.ExitStack | None = None) -> Path:
    """Run ``procedure`` in a PyMeasure Worker, writing a fresh CSV under ``output``.

    Before any file is made: :func:`check_output`, then ``procedure.prepare()`` if it has one
    (their errors propagate: OutputError, ParameterError, OpenError, EmitterListError, ...).
    ``on_start(path)`` is called once the CSV exists. Prints a progress bar on ``stream``
    (default stderr) when ``progress``, and returns the CSV path. Raises HeadlessRunError if the
    run FAILED or was ABORTED (the CSV stays valid). ``timeout_s`` aborts a run that takes
    longer (wall clock, s); ``stop_after_s`` requests a clean stop after that many wall-clock
    seconds (like the window's Abort). Ctrl-C, SIGTERM and SIGHUP stop the run cleanly.
    The output's locks are held until the run ends, or in ``hold`` (until the caller closes
    it: e.g. after writing a report beside the CSV); OutputBusy when another run holds them.
    """
    stream = stream if stream is not None else sys.stderr
    check_output(output)
    with contextlib.ExitStack() as own:
        stack = hold if hold is not None else own
        with stop_signals_interrupt():
            _lock_output(procedure, output, stack)
            prepare = getattr(procedure, "prepare", None)
            if callable(prepare):
                prepare()
            try:
                results = _make_results(procedure, output, stack)
            except BaseException:
                release = getattr(procedure, "release_hardware", None)
                if callable(release):
                    release()
                raise
            path = Path(procedure.output_path)
            worker = CheckedWorker(results)
            worker.start()
            signal_name = _wait(worker, procedure, progress, stream, timeout_s, stop_after_s,
                                (lambda: on_start(path)) if on_start is not None else None)
    failed = worker.write_failed
    if failed is not None:
        raise HeadlessRunError(f"run stopped: {failed.line()}", path, Procedure.FAILED,
                               cause=failed, signal_name=None)
    status = procedure.status
    if status != Procedure.FINISHED:
        strings = getattr(Procedure, "STATUS_STRINGS", {})
        label = str(strings.get(status, status)).lower()
        if signal_name is not None:
            label = f"interrupted by {signal_name}"
        raise HeadlessRunError(f"run {label}; data so far in {path}", path, status,
                               cause=worker.error, signal_name=signal_name)
    return path


def _wait(worker: CheckedWorker, procedure: Procedure, progress: bool, stream: TextIO,
          timeout_s: float | None, stop_after_s: float | None,
          first: Callable[[], object] | None = None) -> str | None:
    """Poll ``worker`` until it ends (progress bar, time limits, stop signals); return the name
    of the stop signal that interrupted the run, if any. ``first()`` is called at once."""
    watch = _Watch(worker, progress, stream, timeout_s, stop_after_s)
    signal_name: str | None = None
    while worker.is_alive() or first is not None:
        try:
            if first is not None:
                call, first = first, None
                call()
            watch.poll()
        except KeyboardInterrupt as exc:  # Ctrl-C, SIGTERM, SIGHUP: stop cleanly, keep waiting
            name = exc.args[0] if isinstance(exc, Interrupted) else "SIGINT"
            if signal_name is None:
                watch.say(f"{name}: stopping the run cleanly ...")
            signal_name = signal_name or name
            worker.stop()
    worker.join(timeout=5.0)  # already finished: returns at once (never a bare join())
    watch.end(procedure.status == Procedure.FINISHED)
    return signal_name


class _Watch:
    """A running worker's progress bar (redrawn every 0.2 s) and time limits (s)."""

    def __init__(self, worker: CheckedWorker, progress: bool, stream: TextIO,
                 timeout_s: float | None, stop_after_s: float | None) -> None:
        self.worker, self.progress, self.stream = worker, progress, stream
        self.timeout_s, self.stop_after_s = timeout_s, stop_after_s
        self.t0 = time.monotonic()
        self.fraction, self.last_print = 0.0, 0.0

    def poll(self) -> None:
        """Take one message from the worker (waiting at most 50 ms), redraw, check the limits."""
        try:
            item = self.worker.monitor_queue.get(timeout=0.05)
        except queue.Empty:
            item = ("tick", None)
        if item is None:
            return
        topic, record = item
        if topic == "progress":
            self.fraction = float(record) / 100.0
        elapsed = time.monotonic() - self.t0
        if self.progress and elapsed - self.last_print >= 0.2:
            self.stream.write("\r" + _bar(self.fraction) + f"  {elapsed:6.1f} s")
            self.stream.flush()
            self.last_print = elapsed
        if self.timeout_s is not None and elapsed > self.timeout_s:
            log.warning("headless run exceeded %s s; aborting", self.timeout_s)
            self.worker.stop()
        if self.stop_after_s is not None and elapsed > self.stop_after_s:
            self.worker.stop()

    def say(self, text: str) -> None:
        """Write one line (after the bar, on a line of its own)."""
        self.stream.write(("\n" if self.progress else "") + text + "\n")
        self.stream.flush()

    def end(self, finished: bool) -> None:
        if self.progress:
            self.stream.write("\r" + _bar(1.0 if finished else self.fraction) + "\n")
            self.stream.flush()
