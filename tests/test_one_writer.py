"""One writer per output.

A run holds an exclusive lock on its output (``<output>.lock``) for its lifetime; a second run
on the same output is refused with exit 2 naming the holder; two runs given one directory never
get the same unique name; a killed run's lock does not block the next run. Real subprocesses.
"""

from __future__ import annotations

import contextlib
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from find_plugin.io.output_lock import OutputBusy, OutputLock, lock_path_for
from find_plugin.procedures.focus import FocusProcedure
from find_plugin.procedures.output_files import create_results

COMMAND = [sys.executable, "-m", "find_plugin"]


def _data_rows(path: Path) -> int:
    if not path.exists():
        return 0
    lines = [ln for ln in path.read_text(encoding="utf-8").splitlines() if not ln.startswith("#")]
    return max(0, len(lines) - 1)


def _start_tracking(out: Path) -> subprocess.Popen:
    child = subprocess.Popen([*COMMAND, "track", "--duration", "100000", "--output", str(out),
                              "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             text=True)
    deadline = time.monotonic() + 60
    while _data_rows(out) < 2 and time.monotonic() < deadline and child.poll() is None:
        time.sleep(0.05)
    assert child.poll() is None, child.communicate()
    return child


def test_a_second_lock_is_refused_and_names_the_holder(tmp_path):
    out = tmp_path / "k.csv"
    with OutputLock(out, "find-plugin survey"):
        assert lock_path_for(out).exists()
        with pytest.raises(OutputBusy) as info:
            OutputLock(out).acquire()
        assert "pid" in info.value.holder and "find-plugin survey" in info.value.holder
    assert not lock_path_for(out).exists()  # released and removed
    with OutputLock(out):
        pass


def test_a_second_run_on_the_same_output_is_refused_with_exit_2(tmp_path):
    out = tmp_path / "t.csv"
    holder = _start_tracking(out)
    try:
        second = subprocess.run([*COMMAND, "focus", "--output", str(out), "--quiet"],
                                capture_output=True, text=True, timeout=120)
    finally:
        holder.send_signal(signal.SIGTERM)
        _, err = holder.communicate(timeout=30)
    assert second.returncode == 2, second.stderr
    assert "Traceback" not in second.stderr
    errors = [ln for ln in second.stderr.splitlines() if ln.startswith("error: ")]
    assert len(errors) == 1 and "--output" in errors[0], second.stderr
    assert f"pid {holder.pid}" in errors[0] and "started" in errors[0], errors[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.csv"]  # nothing written
    assert holder.returncode == 130, err


def test_a_killed_runs_lock_does_not_block_the_next_run(tmp_path):
    out = tmp_path / "t.csv"
    holder = _start_tracking(out)
    holder.send_signal(signal.SIGKILL)
    holder.communicate(timeout=30)
    assert lock_path_for(out).exists()  # left behind, but no longer locked
    proc = subprocess.run([*COMMAND, "focus", "--output", str(out), "--quiet"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "t_1.csv").is_file()
    assert not lock_path_for(out).exists()


def test_one_directory_never_gives_two_runs_the_same_name(tmp_path):
    paths: list[Path] = []
    errors: list[BaseException] = []
    start = threading.Barrier(8)

    def claim() -> None:
        try:
            start.wait()
            with contextlib.ExitStack() as stack:
                procedure = FocusProcedure()
                create_results(procedure, tmp_path, stack)
                paths.append(Path(procedure.output_path))
        except BaseException as exc:  # noqa: BLE001 - reported below
            errors.append(exc)

    with contextlib.ExitStack() as stack:  # PyMeasure's unit registry is built lazily, and
        create_results(FocusProcedure(), tmp_path / "warm", stack)  # not thread-safe
    threads = [threading.Thread(target=claim) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    assert not errors, errors
    assert len(set(paths)) == 8 and all(p.parent == tmp_path for p in paths)
    for path in paths:
        assert path.read_text(encoding="utf-8").startswith("#Procedure: <")
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary file
    assert not list(tmp_path.glob("*.lock"))  # released


def test_two_runs_started_together_in_one_directory_write_two_files(tmp_path):
    runs = [subprocess.Popen([*COMMAND, "focus", "--output", f"{tmp_path}/", "--quiet",
                              "--seed", str(k)], stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True) for k in range(2)]
    results = [run.communicate(timeout=120) for run in runs]
    assert [run.returncode for run in runs] == [0, 0], results
    written = sorted(p for p in tmp_path.iterdir() if p.suffix == ".csv")
    assert len(written) == 2
    for path in written:  # one header each: no run wrote into the other's file
        assert path.read_text(encoding="utf-8").count("#Procedure:") == 1
