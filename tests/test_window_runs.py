"""The windows' runs hold against what the command line holds against (offscreen Qt).

- one writer per output: a window's run holds ``<csv>.lock`` for its lifetime; a run whose
  output another run holds is not started (Failed, the holder named in the log and the status
  bar) and the next one starts;
- every row checked: a failed write (ENOSPC injected) ends the run Failed with one logged line
  naming the file and the rows on disk, no traceback, no row cut short;
- Ctrl-C (SIGINT) and SIGHUP close ``find-plugin gui`` cleanly (exit 130; SIGTERM: under Xvfb
  in test_gui_xvfb.py), and Ctrl-C during a run aborts it: the rows emitted before it are in
  the CSV, the stage halted.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from test_disk_full import _FillingFile  # a file that takes N rows, then ENOSPC

from find_plugin.gui.windows import FocusWindow
from find_plugin.io import checked
from find_plugin.io.checked import data_rows_on_disk
from find_plugin.io.output_lock import OutputLock, lock_path_for
from find_plugin.procedures.focus import FocusProcedure
from find_plugin.sim.microscope import SimulatedMicroscope
from find_plugin.sim.server import serve_microscope

RUN_TIMEOUT_MS = 30_000


def _window(qtbot, tmp_path) -> FocusWindow:
    window = FocusWindow(None, directory=tmp_path, enable_file_input=False)
    qtbot.addWidget(window)
    return window


def _procedure(**values) -> FocusProcedure:
    procedure = FocusProcedure()
    procedure.set_parameters({"seed": 3, **values})
    return procedure


def test_a_window_run_holds_its_output_and_a_held_output_is_refused(qtbot, tmp_path, caplog):
    window = _window(qtbot, tmp_path)
    held = tmp_path / "focus_held.csv"
    window.new_filename = lambda procedure: str(held)  # the name another run is writing
    with OutputLock(held, "find-plugin focus"):
        with qtbot.waitSignal(window.manager.refused, timeout=5000) as blocker:
            experiment = window.queue(procedure=_procedure())
    message = blocker.args[1]
    assert "being written by another run" in message and "find-plugin focus" in message
    assert experiment.procedure.status == FocusProcedure.FAILED
    assert not window.manager.is_running()
    assert message in window.statusBar().currentMessage()
    assert any(message in r.getMessage() and r.levelno == logging.ERROR for r in caplog.records)
    assert data_rows_on_disk(held) == 0  # nothing written into it

    del window.new_filename  # a free name: the run holds its lock while it runs
    seen: list[bool] = []
    window.manager.running.connect(
        lambda e: seen.append(lock_path_for(e.data_filename).exists()))
    with qtbot.waitSignal(window.manager.finished, timeout=RUN_TIMEOUT_MS) as blocker:
        window.queue(procedure=_procedure())
    done = blocker.args[0]
    assert seen == [True]
    assert done.procedure.status == FocusProcedure.FINISHED
    assert data_rows_on_disk(done.data_filename) > 1
    assert not lock_path_for(done.data_filename).exists()  # released when the run ended


def test_a_failed_write_stops_a_window_run_with_one_line(qtbot, tmp_path, monkeypatch, caplog):
    window = _window(qtbot, tmp_path)
    monkeypatch.setattr(checked, "_open_append", lambda path: _FillingFile(path, 2))
    with qtbot.waitSignal(window.manager.failed, timeout=RUN_TIMEOUT_MS) as blocker:
        window.queue(procedure=_procedure())
    experiment = blocker.args[0]
    path = Path(experiment.data_filename)
    assert experiment.procedure.status == FocusProcedure.FAILED
    assert data_rows_on_disk(path) == 2 and path.read_bytes().endswith(b"\n")
    lines = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
    stopped = [m for m in lines if m.startswith("the run stopped: cannot write")]
    assert len(stopped) == 1, lines
    assert str(path) in stopped[0] and "No space left on device" in stopped[0]
    assert "2 data rows safely on disk" in stopped[0]
    assert not [r for r in caplog.records if r.exc_info], "a traceback was logged"
    assert not lock_path_for(path).exists()



def test_a_second_end_signal_of_a_run_is_dropped(qtbot, tmp_path, monkeypatch):
    """A run ends once. An abort that returns after its run had failed already (seen under
    load: the worker's last status crossing the abort) sends the run's Monitor a second end
    signal; PyMeasure's clean-up then met no worker and raised in the slot. The second end
    must be dropped: the window handled the run's end once, and runs the next one."""
    window = _window(qtbot, tmp_path)
    manager = window.manager
    monitors: list = []
    manager.running.connect(lambda e: monitors.append(manager._monitor))
    ends: list[str] = []
    for name in ("failed", "abort_returned", "finished"):
        getattr(manager, name).connect(lambda e, name=name: ends.append(name))
    monkeypatch.setattr(checked, "_open_append", lambda path: _FillingFile(path, 2))
    with qtbot.waitSignal(manager.failed, timeout=RUN_TIMEOUT_MS):
        window.queue(procedure=_procedure())
    monkeypatch.undo()
    assert len(monitors) == 1 and ends == ["failed"]
    monitors[0].worker_abort_returned.emit()  # the late ends of the same run
    monitors[0].worker_finished.emit()
    qtbot.wait(100)
    assert ends == ["failed"]
    with qtbot.waitSignal(manager.finished, timeout=RUN_TIMEOUT_MS) as blocker:
        window.queue(procedure=_procedure())
    assert blocker.args[0].procedure.status == FocusProcedure.FINISHED
    assert ends == ["failed", "finished"]
    assert not lock_path_for(blocker.args[0].data_filename).exists()

# -- signals: subprocesses on Qt's offscreen platform ------------------------------------------
def _env() -> dict:
    return {**os.environ, "QT_QPA_PLATFORM": "offscreen"}


def stop_when(proc: subprocess.Popen, ready, signum: int) -> tuple[str, str]:
    """Send ``signum`` to ``proc`` once ``ready(stderr lines)`` (within 60 s; the process
    still running); return its stdout and stderr once it ended (killed after 30 s)."""
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(proc.stderr), daemon=True)
    reader.start()
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and proc.poll() is None and not ready(lines):
            time.sleep(0.05)
        assert proc.poll() is None and ready(lines), "".join(lines)[-2000:]
        proc.send_signal(signum)
        proc.wait(30)
        stdout = proc.stdout.read() if proc.stdout is not None else ""  # a line or two
    finally:
        if proc.poll() is None:
            proc.kill()
    reader.join(5)
    stderr = "".join(lines)
    assert proc.returncode == 130, stderr[-2000:]
    assert "Traceback" not in stderr and "closing the window" in stderr, stderr[-2000:]
    return stdout, stderr


def window_up_for(seconds: float):
    """Return a ``ready(stderr lines)`` for :func:`stop_when`: the window is up (PyMeasure
    logs it) and has been for ``seconds`` (into the event loop)."""
    up: list[float] = []

    def ready(lines: list[str]) -> bool:
        if not up and any("ManagedWindow connected to logging" in ln for ln in lines):
            up.append(time.monotonic())
        return bool(up) and time.monotonic() > up[0] + seconds

    return ready


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGHUP],
                         ids=lambda s: signal.Signals(s).name)
def test_find_plugin_gui_closes_on_a_stop_signal(signum):
    proc = subprocess.Popen([sys.executable, "-m", "find_plugin", "--verbose", "gui", "focus"],
                            env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True)
    stop_when(proc, window_up_for(0.5), signum)


#: A track window running a long track through the emulators at argv[1], argv[2]; the Qt event
#: loop of ``find-plugin gui`` (its signal handling); the run's end as JSON on stdout.
_RUNNING = r"""
import json, logging, sys
logging.basicConfig(level=logging.INFO)
from pymeasure.display.Qt import QtWidgets
from find_plugin.gui.signals import SignalsClose
from find_plugin.gui.windows import TrackWindow
from find_plugin.procedures.track import TrackProcedure

with SignalsClose() as signals:
    app = QtWidgets.QApplication(sys.argv[:1])
    window = TrackWindow(None, directory=sys.argv[3], enable_file_input=False)
    window.show()
    procedure = TrackProcedure()
    procedure.set_parameters({"stage_address": sys.argv[1], "counter_address": sys.argv[2],
                              "duration": 100000.0, "seed": 1})
    experiment = window.queue(procedure=procedure)
    code = signals.exec(app)
print(json.dumps({"code": code, "status": int(experiment.procedure.status),
                  "csv": experiment.data_filename}), flush=True)
sys.exit(code)
"""


#: A SIGTERM that comes while the window is being made (before the event loop runs).
_EARLY = r"""
import os, signal, sys
from pymeasure.display.Qt import QtWidgets
from find_plugin.gui.signals import SignalsClose
from find_plugin.gui.windows import FocusWindow

with SignalsClose() as signals:
    app = QtWidgets.QApplication(sys.argv[:1])
    os.kill(os.getpid(), signal.SIGTERM)
    window = FocusWindow()
    window.show()
    sys.exit(signals.exec(app))
"""


def test_a_stop_signal_while_the_window_is_made_is_not_lost():
    proc = subprocess.run([sys.executable, "-c", _EARLY], env=_env(), capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 130, proc.stderr[-2000:]


def test_ctrl_c_aborts_the_running_procedure_keeping_its_rows(tmp_path):
    signum = signal.SIGINT  # the same handler as SIGTERM and SIGHUP (the test above)
    microscope = SimulatedMicroscope("drift", seed=1, realtime=True)
    stage, counter = serve_microscope(microscope, 0, 0)
    rows = []  # the rows on disk when the signal is sent

    def ready(lines: list[str]) -> bool:
        csvs = list(tmp_path.glob("track_*.csv"))
        rows[:] = [data_rows_on_disk(csvs[0]) if csvs else 0]
        return rows[0] >= 5

    try:
        proc = subprocess.Popen([sys.executable, "-c", _RUNNING, stage.url, counter.url,
                                 str(tmp_path)], env=_env(), stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
        stdout, _ = stop_when(proc, ready, signum)
        end = json.loads(stdout.strip().splitlines()[-1])
        assert end["status"] == FocusProcedure.ABORTED
        path = Path(end["csv"])
        assert data_rows_on_disk(path) >= rows[0]  # the rows emitted before the signal kept
        assert path.read_bytes().endswith(b"\n")
        assert not lock_path_for(path).exists()
        motion = [c for c in microscope.stage_emulator.log
                  if c.split(b" ")[0].strip() in (b"MOV", b"HLT")]
        assert motion[-1].startswith(b"HLT")  # halted
        assert not microscope.stage_emulator.moving_mask()
    finally:
        stage.close()
        counter.close()
