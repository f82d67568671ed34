"""Stop signals for a window's Qt application: Ctrl-C, SIGTERM and SIGHUP close it cleanly
(exit code 130, the command line's "interrupted"), also when they come before its event loop
runs."""

from __future__ import annotations

import logging

from pymeasure.display.Qt import QtCore, QtWidgets

log = logging.getLogger(__name__)


class SignalsClose:
    """While active, SIGINT, SIGTERM and SIGHUP (main thread only) are recorded and close the
    application: at once when its event loop runs, else when it starts (a signal that came
    while the window was being made is not lost).

    Python sees a signal only when it runs, so a timer hands it control every 200 ms; the
    timer also closes the application for a signal that came before its loop ran."""

    def __init__(self) -> None:
        self.received: list[int] = []
        self._saved: dict = {}

    def __enter__(self) -> SignalsClose:
        import signal
        import threading

        if threading.current_thread() is threading.main_thread():
            for name in ("SIGINT", "SIGTERM", "SIGHUP"):
                if hasattr(signal, name):
                    self._saved[name] = signal.signal(getattr(signal, name), self._stop)
        return self

    def __exit__(self, *exc) -> None:
        import signal

        for name, handler in self._saved.items():
            signal.signal(getattr(signal, name), handler)

    def _stop(self, signum, frame) -> None:
        self.received.append(int(signum))
        self._close(QtWidgets.QApplication.instance())

    def _close(self, app) -> None:
        if app is not None and self.received:
            log.info("signal %s: closing the window", self.received[0])
            app.closeAllWindows()  # each FindWindow aborts its run and waits for it
            app.exit(130)

    def exec(self, app) -> int:
        """Run ``app``'s event loop until it ends or a signal closes it; its exit code."""
        if self.received:  # came while the window was being made
            self._close(app)
            return 130
        timer = QtCore.QTimer()
        timer.timeout.connect(lambda: self._close(app))
        timer.start(200)
        try:
            code = int(app.exec())
        finally:
            timer.stop()
        return 130 if self.received else code
