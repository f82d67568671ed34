"""The windows' Manager: one writer per output and every row checked, as on the command line.

PyMeasure's ``Manager.next()`` runs each queued experiment in a plain ``Worker``, whose
``Recorder`` writes the rows through a ``logging.FileHandler``: a failed write (a full disk) is
a logging traceback and the run carries on, and nothing stops a second process from writing
the same file. :class:`CheckedManager` starts the experiments itself instead:

- before a run starts it takes the :class:`~find_plugin.io.output_lock.OutputLock` of its CSV
  (``<csv>.lock``, the lock ``find-plugin focus|track|survey --output <csv>`` takes) and, for a
  survey resuming a file (``resume_from``), that file's lock too; it holds them until the run
  has ended and the window has handled its end (a survey window writes its report first). A
  run whose output another run holds is not started: it is marked Failed, the window's log
  and status bar say who holds it (:attr:`CheckedManager.refused`), and the next queued run
  starts;
- the run goes in a :class:`~find_plugin.procedures.output_files.CheckedWorker`: each row
  written and checked on its own; a failed write stops the run, which ends Failed with one
  logged line naming the file and the rows safely on disk (no traceback).

Everything else (the queue, the browser, the curves, abort and resume) is PyMeasure's.
"""

from __future__ import annotations

import contextlib
import logging
from pathlib import Path

from pymeasure.display.listeners import Monitor
from pymeasure.display.manager import Manager
from pymeasure.display.Qt import QtCore
from pymeasure.experiment import Procedure

from ..io.output_lock import OutputBusy, OutputLock
from ..procedures.output_files import CheckedWorker

log = logging.getLogger(__name__)

#: The command named in the lock's holder line.
COMMAND = "find-plugin gui"


def output_paths(experiment) -> list[Path]:
    """Return the files a run writes or resumes: its CSV, and a survey's ``resume_from``."""
    paths = [Path(experiment.data_filename)]
    resumed = str(getattr(experiment.procedure, "resume_from", "") or "").strip()
    if resumed and Path(resumed) not in paths:
        paths.append(Path(resumed))
    return paths


class CheckedManager(Manager):
    """PyMeasure's Manager with the output locks and the checked Worker (module docstring).

    ``refused(experiment, message)`` is emitted for a run not started because its output is
    held by another run (or its lock file cannot be made).
    """

    refused = QtCore.Signal(object, str)

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._locks: dict[int, contextlib.ExitStack] = {}

    # -- starting a run -------------------------------------------------------------------------
    def next(self) -> None:
        """Start the next queued experiment whose outputs can be locked (see the class
        docstring); the ones that cannot are marked Failed and skipped."""
        if self.is_running():
            raise RuntimeError("Another procedure is already running")
        while self.experiments.has_next():
            experiment = self.experiments.next()
            locks = self._lock(experiment)
            if locks is not None:
                self._locks[id(experiment)] = locks
                self._start(experiment)
                return

    def _lock(self, experiment) -> contextlib.ExitStack | None:
        """Take the locks of ``experiment``'s outputs; None (the run refused) when one is
        held elsewhere or cannot be made."""
        stack = contextlib.ExitStack()
        try:
            for path in output_paths(experiment):
                stack.enter_context(OutputLock(path, COMMAND))
        except (OutputBusy, OSError) as exc:
            stack.close()
            self._refuse(experiment, exc)
            return None
        return stack

    def _refuse(self, experiment, exc: BaseException) -> None:
        if isinstance(exc, OutputBusy):
            message = f"not started: {exc}"
        else:
            message = f"not started: cannot lock the output {experiment.data_filename}: {exc}"
        log.error("%s", message)
        experiment.procedure.status = Procedure.FAILED
        experiment.browser_item.setStatus(Procedure.FAILED)
        self.refused.emit(experiment, message)

    def _start(self, experiment) -> None:
        """Run ``experiment`` in a CheckedWorker, its Monitor wired to the Manager's slots."""
        worker = CheckedWorker(experiment.results, port=self.port, log_level=self.log_level)
        worker.is_last = lambda: not self.experiments.has_next()
        monitor = Monitor(worker.monitor_queue)
        ended = [False]

        def once(handle) -> None:
            """A run ends once: its first end signal is handled; a second one (an abort
            returning after the run had failed already) finds the worker gone and is dropped."""
            if ended[0]:
                log.debug("a second end signal of a run ignored")
                return
            ended[0] = True
            handle()

        for signal, slot in ((monitor.worker_running, self._running),
                             (monitor.worker_failed, lambda *_: once(self._failed)),
                             (monitor.worker_abort_returned,
                              lambda *_: once(self._abort_returned)),
                             (monitor.worker_finished, lambda *_: once(self._finish)),
                             (monitor.progress, self._update_progress),
                             (monitor.status, self._update_status),
                             (monitor.log, self._update_log)):
            signal.connect(slot)
        self._running_experiment = experiment
        self._worker, self._monitor = worker, monitor
        monitor.start()
        worker.start()

    # -- a run's end: the locks are released once the window has handled it -------------------
    def _release(self, experiment) -> None:
        stack = self._locks.pop(id(experiment), None)
        if stack is not None:
            stack.close()

    def _ended(self, handle) -> None:
        """Run PyMeasure's slot ``handle`` for the run's end, then release its locks."""
        experiment = self._running_experiment
        try:
            handle()  # emits finished (a survey window writes its report); may start the next
        finally:
            self._release(experiment)

    def _finish(self) -> None:
        self._ended(super()._finish)

    def _failed(self) -> None:
        self._ended(super()._failed)

    def _abort_returned(self) -> None:
        self._ended(super()._abort_returned)

    def release_all(self) -> None:
        """Release every lock still held (a window closing)."""
        for key in list(self._locks):
            self._locks.pop(key).close()


def install_checked_manager(window) -> CheckedManager:
    """Put a CheckedManager in place of the plain Manager ``ManagedWindow._setup_ui`` made for
    ``window``, with the window's slots it connected; return it."""
    plain = window.manager
    window.manager = CheckedManager(window.widget_list, window.browser,
                                    log_level=window.log_level, parent=window)
    for name, slot in (("abort_returned", window.abort_returned), ("queued", window.queued),
                       ("running", window.running), ("finished", window.finished),
                       ("log", window.log.handle)):
        getattr(plain, name).disconnect(slot)
        getattr(window.manager, name).connect(slot)
    plain.deleteLater()
    return window.manager
