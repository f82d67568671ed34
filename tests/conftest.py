"""Shared test configuration.

- Qt runs headless: ``QT_QPA_PLATFORM=offscreen`` is set here, at import time, before any test
  module imports Qt (an explicit setting in the environment wins).
- After every test that used pytest-qt's ``qtbot``, PyMeasure windows are torn down the way
  PyMeasure 0.16 itself does not: running managers are aborted and waited for, every
  ``ManagedWindowBase``'s estimator thread is stopped (otherwise PySide6 aborts the interpreter
  at exit with "QThread: Destroyed while thread is still running"), and PyMeasure ``LogHandler`` s
  are removed from the root logger (otherwise later log records reach deleted widgets). Tests
  that do not use ``qtbot`` are not touched and never create a QApplication.
- Python's cyclic garbage collector is paused while a GUI test runs and run at its start instead.
  Otherwise it may free the wrappers of an earlier test's widgets at any moment, and PySide6 then
  destroys those QObjects in the main thread while a running experiment's monitor thread holds a
  Qt lock and waits for the GIL: a deadlock (seen as a hung GUI test).
"""

from __future__ import annotations

import gc
import logging
import os
import time

import pytest

os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")

#: Seconds the cleanup waits for an aborted procedure to return.
ABORT_WAIT_S = 15.0


def _cleanup_pymeasure_gui() -> None:
    """Abort/wait managers, stop estimator threads and drop LogHandlers (see module docstring)."""
    from pymeasure.display.log import LogHandler
    from pymeasure.display.Qt import QtCore, QtWidgets
    from pymeasure.display.windows.managed_window import ManagedWindowBase

    app = QtWidgets.QApplication.instance()
    if app is not None:
        windows = [w for w in app.topLevelWidgets() if isinstance(w, ManagedWindowBase)]
        for window in windows:
            manager = window.manager
            if manager.is_running():
                try:
                    manager.abort()
                except Exception:  # noqa: BLE001 - teardown must go on
                    logging.getLogger(__name__).exception("abort during cleanup failed")
            deadline = time.monotonic() + ABORT_WAIT_S
            while manager.is_running() and time.monotonic() < deadline:
                app.processEvents(QtCore.QEventLoop.ProcessEventsFlag.AllEvents, 50)
                time.sleep(0.01)
            estimator = getattr(window, "estimator", None)
            if getattr(window, "use_estimator", False) and estimator is not None:
                estimator.update_thread.stop()
                estimator.update_thread.wait(5000)
        app.processEvents()
    root = logging.getLogger()
    for handler in list(root.handlers):
        if isinstance(handler, LogHandler):
            root.removeHandler(handler)


@pytest.fixture(autouse=True)
def pymeasure_gui_cleanup(request):
    """Tear down PyMeasure windows after tests that use ``qtbot`` (before qtbot closes them)."""
    if "qtbot" not in request.fixturenames:
        yield
        return
    # Requesting qtbot here makes this fixture's teardown run before qtbot's.
    request.getfixturevalue("qtbot")
    gc.collect()  # earlier tests' widgets go now, while no experiment thread runs
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        _cleanup_pymeasure_gui()
        if enabled:
            gc.enable()
