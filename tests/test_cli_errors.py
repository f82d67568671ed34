"""What a user meets when things go wrong, through the real command line (a subprocess)
and, where a device is needed, the real emulator server socket.

Each test asserts the exit code (README "Exit codes": 2 bad input or a device that cannot be
opened, 3 a hardware fault during a run, 130 interrupted), the one-line message (it names the
cause and the flag), no traceback on stderr, and no leftover file.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from find_plugin.loops import columns as C
from find_plugin.loops.survey import read_survey_rows
from find_plugin.sim.microscope import SimulatedMicroscope
from find_plugin.sim.scenarios import make_scenario
from find_plugin.sim.server import serve_microscope

COMMAND = [sys.executable, "-m", "find_plugin"]


def find_plugin(*args: str, timeout: float = 120, prelude: str = "") -> subprocess.CompletedProcess:
    """Run ``find-plugin ARGS`` (``prelude``: Python run first, in the same process)."""
    if prelude:
        command = [sys.executable, "-c",
                   f"{prelude}; import sys; from find_plugin.cli import main; sys.exit(main())"]
    else:
        command = COMMAND
    return subprocess.run([*command, *args], capture_output=True, text=True, timeout=timeout)


def assert_one_line_error(proc: subprocess.CompletedProcess, code: int, *words: str) -> str:
    """The exit code, one ``error:`` line on stderr containing ``words``, no traceback."""
    assert proc.returncode == code, (proc.returncode, proc.stdout, proc.stderr)
    assert "Traceback" not in proc.stderr, proc.stderr
    errors = [ln for ln in proc.stderr.splitlines() if ln.startswith("error: ")]
    assert len(errors) == 1, proc.stderr
    for word in words:
        assert word in errors[0], (word, errors[0])
    return errors[0]


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@pytest.fixture
def servers():
    """The simulated microscope's E-727 and SR400 emulators on loopback TCP (real time)."""
    microscope = SimulatedMicroscope("drift", seed=1, realtime=True)
    stage, counter = serve_microscope(microscope, 0, 0)
    try:
        yield microscope, stage, counter
    finally:
        stage.close()
        counter.close()


@pytest.fixture
def mute_port():
    """A TCP port that accepts connections and never replies."""
    listener = socket.socket()
    listener.bind(("127.0.0.1", 0))
    listener.listen(8)
    accepted = []
    done = threading.Event()

    def accept() -> None:
        listener.settimeout(0.2)
        while not done.is_set():
            try:
                accepted.append(listener.accept()[0])
            except OSError:
                continue

    thread = threading.Thread(target=accept, daemon=True)
    thread.start()
    try:
        yield f"socket://127.0.0.1:{listener.getsockname()[1]}"
    finally:
        done.set()
        thread.join(2)
        for conn in accepted:
            conn.close()
        listener.close()


# -- 2. hardware that cannot be opened ------------------------------------------------------------
@pytest.mark.parametrize("case", ["nothing listening", "unresolvable host", "swapped",
                                  "accepts but never replies (stage)",
                                  "accepts but never replies (counter)", "no such port",
                                  "same address"])
def test_a_device_that_cannot_be_opened_is_named_with_its_cause(case, servers, mute_port,
                                                                tmp_path):
    _, stage, counter = servers
    closed = f"socket://127.0.0.1:{free_port()}"
    stage_addr, counter_addr, flag, cause = {
        "nothing listening": (closed, counter.url, "--stage", "connection refused"),
        "unresolvable host": ("socket://no-such-host.invalid:50000", counter.url, "--stage",
                              "cannot resolve the host"),
        "swapped": (counter.url, stage.url, "--stage", "no reply to *IDN?"),
        "accepts but never replies (stage)": (mute_port, counter.url, "--stage",
                                              "not a PI GCS controller"),
        "accepts but never replies (counter)": (stage.url, mute_port, "--counter",
                                                "not an SR400"),
        "no such port": (stage.url, "/dev/ttyUSB9", "--counter", "no such serial port"),
        "same address": (stage.url, stage.url, "--counter", "the same address"),
    }[case]
    out = tmp_path / "out"
    out.mkdir()
    proc = find_plugin("focus", "--stage", stage_addr, "--counter", counter_addr,
                       "--output", str(out / "f.csv"), "--quiet")
    assert_one_line_error(proc, 2, flag, cause)
    assert not list(out.iterdir()) and proc.stdout == ""


def test_a_visa_address_without_pyvisa_py_names_the_extra(tmp_path):
    proc = find_plugin("track", "--stage", "TCPIP::127.0.0.1::50000::SOCKET", "--counter",
                       "GPIB0::23::INSTR", "--output", str(tmp_path / "t.csv"), "--quiet",
                       prelude="import sys; sys.modules['pyvisa_py'] = None")
    assert_one_line_error(proc, 2, "--stage", "pyvisa-py is needed", "find-plugin[visa]")
    assert not list(tmp_path.iterdir())


# -- 3. an emitter outside the stage travel ------------------------------------------------------
def test_an_emitter_outside_the_travel_is_refused_with_line_and_field(tmp_path):
    listed = tmp_path / "far.csv"
    listed.write_text("name,x_um,y_um,z_um\nA,50,50,50\nB,50,50,130\n", encoding="utf-8")
    out = tmp_path / "out"
    proc = find_plugin("survey", "--emitters", str(listed), "--output", f"{out}/", "--quiet")
    assert_one_line_error(proc, 2, "--emitters", "line 3, field 'z_um'",
                          "130 µm outside the travel [0, 100]")
    assert not out.exists()


def test_travel_refuses_a_list_before_connecting(tmp_path):
    listed = tmp_path / "list.csv"
    listed.write_text("name,x_um,y_um,z_um\nA,50,50,50\nB,70,50,50\n", encoding="utf-8")
    # nothing listens there: the list is refused before anything is connected
    proc = find_plugin("survey", "--emitters", str(listed), "--travel", "0,60",
                       "--stage", f"socket://127.0.0.1:{free_port()}",
                       "--counter", f"socket://127.0.0.1:{free_port()}",
                       "--output", str(tmp_path / "s.csv"), "--quiet")
    assert_one_line_error(proc, 2, "line 3, field 'x_um'", "outside the travel [0, 60]")
    assert "connection refused" not in proc.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["list.csv"]


# -- 4. bad output paths ---------------------------------------------------------------------------
@pytest.mark.parametrize("case", ["under a regular file", "/dev/null", "/proc", "deep",
                                  "unwritable"])
def test_a_bad_output_path_is_one_line_and_creates_nothing(case, tmp_path):
    (tmp_path / "plain").write_text("x", encoding="utf-8")
    if case == "unwritable":
        if os.geteuid() == 0:
            pytest.skip("root may write into any directory")
        locked = tmp_path / "locked"
        locked.mkdir(mode=0o500)
    output, words = {
        "under a regular file": (str(tmp_path / "plain" / "f.csv"), "is a file"),
        "/dev/null": ("/dev/null", "not a regular file"),
        "/proc": ("/proc/find.csv", "cannot create a file in /proc"),
        "deep": (str(tmp_path / "a" / "b" / "c" / "f.csv"), "does not exist"),
        "unwritable": (str(tmp_path / "locked" / "f.csv"), "no permission"),
    }[case]
    before = sorted(tmp_path.rglob("*"))
    proc = find_plugin("focus", "--output", output, "--quiet")
    assert_one_line_error(proc, 2, "--output", words)
    assert sorted(tmp_path.rglob("*")) == before
    assert not Path("/dev/null.csv").exists()


# -- 5. resume from the latest progress ---------------------------------------------------------
def _rows(path: Path) -> int:
    if not path.exists():
        return 0
    return sum(1 for ln in path.read_text(encoding="utf-8").splitlines()[1:]
               if ln and not ln.startswith("#"))


def _kill_when(argv: list[str], path: Path, rows: int) -> None:
    child = subprocess.Popen([*COMMAND, *argv], stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        while _rows(path) < rows and time.monotonic() < deadline and child.poll() is None:
            time.sleep(0.02)
        assert child.poll() is None, "the survey ended before it could be killed"
        child.send_signal(signal.SIGKILL)
    finally:
        child.wait(10)


def test_a_survey_killed_twice_continues_from_all_the_work_done(tmp_path):
    lines = make_scenario("field", 0).emitter_list_csv().strip().splitlines()[:41]
    listed = tmp_path / "emitters.csv"
    listed.write_text("\n".join(lines) + "\n", encoding="utf-8")
    names = [ln.split(",")[0] for ln in lines[1:]]
    out = tmp_path / "k.csv"
    argv = ["survey", "--emitters", str(listed), "--output", str(out), "--quiet",
            "--trace-periods", "10"]
    _kill_when(argv, out, 8)
    first = read_survey_rows(out)
    _kill_when(argv, tmp_path / "k_1.csv", len(first) + 8)
    second = read_survey_rows(tmp_path / "k_1.csv")
    assert len(second) > len(first) + 4  # the second run did new work
    proc = subprocess.run([*COMMAND, *argv], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert f"resuming the survey of {out}, {tmp_path / 'k_1.csv'}" in proc.stdout
    assert f"{len(second)} of 40 emitters done" in proc.stdout
    final = read_survey_rows(tmp_path / "k_2.csv")
    assert sorted(r[C.NAME] for r in final) == sorted(names)  # every emitter exactly once
    kept = {r[C.NAME]: r[C.T_FOCUS_MEASUREMENTS] for r in second}
    assert all(kept[r[C.NAME]] == r[C.T_FOCUS_MEASUREMENTS] for r in final if r[C.NAME] in kept)


# -- 6. a lost link --------------------------------------------------------------------------
def _wait_rows(path: Path, rows: int, child: subprocess.Popen, timeout: float = 60) -> None:
    deadline = time.monotonic() + timeout
    while _rows(path) < rows and time.monotonic() < deadline and child.poll() is None:
        time.sleep(0.05)
    assert _rows(path) >= rows, "the run wrote no rows"


def test_a_lost_link_is_one_line_with_the_cause_and_exit_3(servers, tmp_path):
    _, stage, counter = servers
    out = tmp_path / "t.csv"
    child = subprocess.Popen([*COMMAND, "track", "--stage", stage.url, "--counter", counter.url,
                              "--duration", "100000", "--output", str(out), "--quiet"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _wait_rows(out, 10, child)
    stage.close()  # the sim-server goes away
    counter.close()
    stdout, stderr = child.communicate(timeout=60)
    proc = subprocess.CompletedProcess(child.args, child.returncode, stdout, stderr)
    line = assert_one_line_error(proc, 3, "hardware fault", "stage", f"data in {out}")
    assert "connection lost" in line or "Connection refused" in line
    assert len(stderr.splitlines()) <= 4, stderr  # not pages of chained tracebacks
    summary = [ln for ln in stdout.splitlines() if ln.startswith("tracking ended")]
    assert summary and summary[0].startswith("tracking ended error (") and "stage" in summary[0]
    text = out.read_text(encoding="utf-8")
    assert text.endswith("\n")
    data = [ln for ln in text.splitlines() if not ln.startswith("#")]
    assert all(len(ln.split(",")) == len(data[0].split(",")) for ln in data)
    last = dict(zip(data[0].split(","), data[-1].split(","), strict=True))
    assert last[C.STATUS] == "error" and "hardware fault" in last[C.REASON]


# -- 7. SIGTERM, SIGHUP and Ctrl-C stop cleanly ---------------------------------------------------
@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGHUP, signal.SIGINT],
                         ids=lambda s: signal.Signals(s).name)
def test_a_stop_signal_stops_tracking_cleanly_with_exit_130(signum, servers, tmp_path):
    microscope, stage, counter = servers
    out = tmp_path / "t.csv"
    child = subprocess.Popen([*COMMAND, "track", "--stage", stage.url, "--counter", counter.url,
                              "--duration", "100000", "--output", str(out), "--quiet"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _wait_rows(out, 10, child)
    child.send_signal(signum)
    stdout, stderr = child.communicate(timeout=60)
    proc = subprocess.CompletedProcess(child.args, child.returncode, stdout, stderr)
    name = signal.Signals(signum).name
    assert_one_line_error(proc, 130, f"interrupted by {name}", "stopped cleanly")
    assert "tracking ended stopped" in stdout
    last = [ln for ln in out.read_text(encoding="utf-8").splitlines()
            if not ln.startswith("#")][-1]
    assert last.split(",")[-1] == "stopped"  # the summary row
    motion = [c for c in microscope.stage_emulator.log
              if c.split(b" ")[0].strip() in (b"MOV", b"HLT")]
    assert motion[-1].startswith(b"HLT")  # halted
    assert not microscope.stage_emulator.moving_mask()


# -- 9. the flags a user typed; sigma and auto-calibration from the command line ------------------
def test_messages_name_the_flags_and_sigma_and_auto_calibration_can_be_set(tmp_path):
    proc = find_plugin("focus", "--box", "500", "--output", str(tmp_path), "--quiet")
    assert_one_line_error(proc, 2, "--box = 500.0", "[0.01, 100] um")
    assert "box_half_size" not in proc.stderr
    proc = find_plugin("focus", "--seed", "-4", "--output", str(tmp_path), "--quiet")
    assert_one_line_error(proc, 2, "--seed = -4", "[0, 2147483647]")
    out = tmp_path / "cal.csv"
    proc = find_plugin("focus", "--sigma", "0.11,0.1,0.35", "--auto-calibrate", "--seed", "2",
                       "--output", str(out), "--quiet")
    assert proc.returncode == 0, proc.stderr
    header = out.read_text(encoding="utf-8").split("#Data:")[0]
    assert "Sigma x: 0.11 um" in header and "Sigma z: 0.35 um" in header
    assert "Auto-calibrate: True" in header


def test_verbose_shows_the_traceback_and_a_log_file_keeps_it(tmp_path):
    closed = f"socket://127.0.0.1:{free_port()}"
    other = f"socket://127.0.0.1:{free_port()}"
    log = tmp_path / "run.log"
    quiet = find_plugin("focus", "--stage", closed, "--counter", other, "--output",
                        str(tmp_path / "a.csv"), "--quiet", "--log-file", str(log))
    assert_one_line_error(quiet, 2, "--stage", "connection refused")
    assert "Traceback" in log.read_text(encoding="utf-8")
    loud = find_plugin("focus", "--stage", closed, "--counter", other, "--output",
                       str(tmp_path / "a.csv"), "--quiet", "--verbose")
    assert loud.returncode == 2 and "Traceback" in loud.stderr
    assert loud.stderr.splitlines()[-1].startswith("error: --stage")
    assert not list(tmp_path.glob("*.csv"))
    bad_log = find_plugin("focus", "--log-file", "/proc/find.log", "--output", str(tmp_path),
                          "--quiet")
    assert_one_line_error(bad_log, 2, "--log-file /proc/find.log")
    assert not list(tmp_path.glob("*.csv"))
