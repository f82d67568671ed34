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

import errno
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


class _FillingFile:
    """A binary append file that takes ``rows`` writes, then half a row and ENOSPC."""

    def __init__(self, path: Path, rows: int) -> None:
        self._fh = open(path, "ab", buffering=0)  # noqa: SIM115 - closed by close()
        self._left = rows

    def write(self, data) -> int:
        if self._left <= 0:
            self._fh.write(bytes(data[: len(data) // 2]))
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        self._left -= 1
        return self._fh.write(data)

    def flush(self) -> None:
        self._fh.flush()

    def fileno(self) -> int:
        return self._fh.fileno()

    def close(self) -> None:
        self._fh.close()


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


# -- signals: subprocesses on Qt's offscreen platform ------------------------------------------
def _env() -> dict:
    return {**os.environ, "QT_QPA_PLATFORM": "offscreen"}


def _read_lines(proc: subprocess.Popen) -> tuple[list[str], threading.Thread]:
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(proc.stderr), daemon=True)
    reader.start()
    return lines, reader


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGHUP],
                         ids=lambda s: signal.Signals(s).name)
def test_find_plugin_gui_closes_on_a_stop_signal(signum):
    proc = subprocess.Popen([sys.executable, "-m", "find_plugin", "--verbose", "gui", "focus"],
                            env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True)
    lines, reader = _read_lines(proc)
    try:
        deadline = time.monotonic() + 60  # the window is up once PyMeasure logs it
        while (time.monotonic() < deadline and proc.poll() is None
               and not any("ManagedWindow connected to logging" in ln for ln in lines)):
            time.sleep(0.05)
        time.sleep(0.5)  # into the event loop
        assert proc.poll() is None, "".join(lines)[-2000:]
        proc.send_signal(signum)
        proc.wait(20)
    finally:
        if proc.poll() is None:
            proc.kill()
    reader.join(5)
    stderr = "".join(lines)
    assert proc.returncode == 130, stderr[-2000:]
    assert "Traceback" not in stderr and "closing the window" in stderr


#: A track window running a long track through the emulators at argv[1], argv[2]; the Qt event
#: loop of ``find-plugin gui`` (its signal handling); the run's end as JSON on stdout.
_RUNNING = r"""
import json, logging, sys
logging.basicConfig(level=logging.INFO)
from pymeasure.display.Qt import QtWidgets
from find_plugin.gui.windows import TrackWindow, _exec_until_signal
from find_plugin.procedures.track import TrackProcedure

app = QtWidgets.QApplication(sys.argv[:1])
window = TrackWindow(None, directory=sys.argv[3], enable_file_input=False)
window.show()
procedure = TrackProcedure()
procedure.set_parameters({"stage_address": sys.argv[1], "counter_address": sys.argv[2],
                          "duration": 100000.0, "seed": 1})
experiment = window.queue(procedure=procedure)
code = _exec_until_signal(app)
print(json.dumps({"code": code, "status": int(experiment.procedure.status),
                  "csv": experiment.data_filename}), flush=True)
sys.exit(code)
"""


def test_ctrl_c_aborts_the_running_procedure_keeping_its_rows(tmp_path):
    signum = signal.SIGINT  # the same handler as SIGTERM and SIGHUP (the test above)
    microscope = SimulatedMicroscope("drift", seed=1, realtime=True)
    stage, counter = serve_microscope(microscope, 0, 0)
    try:
        proc = subprocess.Popen([sys.executable, "-c", _RUNNING, stage.url, counter.url,
                                 str(tmp_path)], env=_env(), stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
        lines, reader = _read_lines(proc)
        try:
            deadline = time.monotonic() + 60
            before = 0
            while time.monotonic() < deadline and proc.poll() is None and before < 5:
                csvs = list(tmp_path.glob("track_*.csv"))
                before = data_rows_on_disk(csvs[0]) if csvs else 0
                time.sleep(0.05)
            assert before >= 5, "".join(lines)[-2000:]
            proc.send_signal(signum)
            stdout, _ = proc.communicate(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
        reader.join(5)
        stderr = "".join(lines)
        assert proc.returncode == 130, stderr[-2000:]
        assert "Traceback" not in stderr and "closing the window" in stderr
        end = json.loads(stdout.strip().splitlines()[-1])
        assert end["status"] == FocusProcedure.ABORTED
        path = Path(end["csv"])
        assert data_rows_on_disk(path) >= before  # the rows emitted before the signal kept
        assert path.read_bytes().endswith(b"\n")
        assert not lock_path_for(path).exists()
        motion = [c for c in microscope.stage_emulator.log
                  if c.split(b" ")[0].strip() in (b"MOV", b"HLT")]
        assert motion[-1].startswith(b"HLT")  # halted
        assert not microscope.stage_emulator.moving_mask()
    finally:
        stage.close()
        counter.close()
