"""Robustness of the emulators and of ``find-plugin sim-server``: any bytes, huge lines
included, leave both emulators serving the next client; framing is linear in time; an over-long
line is answered as the device would; a second TCP client is turned away cleanly; bad
command-line values end in one error line and exit code 2; Ctrl-C stops a busy server at once."""

from __future__ import annotations

import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

import find_plugin
from find_plugin.sim.clock import SimClock
from find_plugin.sim.e727 import MAX_LINE_BYTES as GCS_MAX_LINE
from find_plugin.sim.e727 import E727Emulator
from find_plugin.sim.microscope import SimulatedMicroscope
from find_plugin.sim.server import EmulatorServer, serve_microscope
from find_plugin.sim.sr400 import COMMAND_ERROR, SR400Emulator
from find_plugin.sim.sr400 import MAX_LINE_BYTES as SR400_MAX_LINE

HOST = "127.0.0.1"
MB = 1 << 20
ANSWER_S = 1.0  # a fresh client must be answered within this (s)
JUNK_LIMIT_S = 15.0  # generous bound for the server to handle one example's junk (s)
LINEAR_LIMIT_S = 3.0  # a 10 MB line takes ~0.2 s here; the old quadratic framing took minutes
ROOT = Path(find_plugin.__file__).resolve().parents[1]


def _stage() -> E727Emulator:
    return E727Emulator(SimClock())


def _counter() -> SR400Emulator:
    return SR400Emulator(SimClock(), lambda t0_s, duration_s: 0)


# -- framing, in process ---------------------------------------------------------------------------
@pytest.mark.parametrize("make", [_stage, _counter], ids=["E-727", "SR400"])
def test_a_10_mb_line_is_handled_in_linear_time(make):
    """10 MB without a terminator, fed 1 KB at a time as a slow network would deliver it."""
    emulator = make()
    chunk = b"A" * 1024
    t0 = time.perf_counter()
    for _ in range(10 * 1024):
        emulator.feed(chunk)
        if time.perf_counter() - t0 > LINEAR_LIMIT_S:  # fail fast instead of taking minutes
            pytest.fail(f"10 MB line not handled within {LINEAR_LIMIT_S} s")
    emulator.feed(b"\n")
    assert time.perf_counter() - t0 < LINEAR_LIMIT_S
    assert emulator.log == []  # an over-long line is no command


def test_e727_discards_an_overlong_line_and_latches_error_3():
    emu = _stage()
    emu.feed(b"MOV 1 10" + b" " * GCS_MAX_LINE + b"\n")  # valid, but longer than the buffer
    emu.feed(b"ERR?\n")
    assert emu.take(-1, 0.1) == b"3\n"
    assert emu.target_um()[0] == 50.0  # nothing of the line was executed
    emu.feed(b"*IDN?\nERR?\n")
    assert emu.take(-1, 0.1).endswith(b"E-727, 0116044408, 13.21.00.09\n0\n")


def test_e727_line_cap_boundary_and_control_bytes_inside_an_overlong_line():
    emu = _stage()
    emu.feed(b"MOV 1 10".ljust(GCS_MAX_LINE) + b"\n")  # exactly the cap: executed
    emu.feed(b"ERR?\n")
    assert emu.take(-1, 0.1) == b"0\n"
    assert emu.target_um()[0] == 10.0
    emu.feed(b"MOV 1 20".ljust(GCS_MAX_LINE + 1) + b"\r\n")  # one byte more: discarded
    emu.feed(b"ERR?\n")
    assert emu.take(-1, 0.1) == b"3\n"
    assert emu.target_um()[0] == 10.0
    # a huge line in pieces: #7 inside it still answers, the error is latched once
    for piece in (b"X" * 5000, b"\x07", b"Y" * 5000, b"\n", b"ERR?\nERR?\n"):
        emu.feed(piece)
    assert emu.take(-1, 0.1) == b"\xb1\n3\n0\n"


def test_sr400_overlong_line_sets_command_error_and_drops_the_line():
    emu = _counter()
    emu.feed(b"NP7".ljust(SR400_MAX_LINE) + b"\r")  # exactly the cap: executed
    emu.feed(b"NP\rSS\r")
    assert emu.take(-1, 0.1) == b"7\r1\r"  # parameter changed, no command error
    emu.feed(b"NP9;".ljust(SR400_MAX_LINE + 1) + b"\r\n")
    emu.feed(b"SS\r")
    assert int(emu.take(-1, 0.1)) & COMMAND_ERROR
    emu.feed(b"NP\rSS\r")
    assert emu.take(-1, 0.1) == b"7\r0\r"  # NP9 never ran; SS cleared bit 7


@settings(max_examples=200, deadline=None, derandomize=True, database=None)
@given(st.lists(st.binary(max_size=300), max_size=8))
def test_any_bytes_in_process_leave_both_emulators_answering(chunks):
    for make, query, check in ((_stage, b"*IDN?\n", lambda r: b"E-727" in r),
                               (_counter, b"SS\r", lambda r: r.rstrip(b"\r").isdigit())):
        emulator = make()
        for chunk in chunks:
            emulator.feed(chunk)
        emulator.clear_input()  # as a new connection does
        emulator.clear_output()
        emulator.feed(query)
        assert check(emulator.take(-1, 0.1))


# -- over real TCP ---------------------------------------------------------------------------------
def _ask(port: int, command: bytes, terminator: bytes, timeout_s: float = ANSWER_S) -> bytes:
    """Send ``command`` as a fresh client; return the reply up to ``terminator`` (b"" at EOF).
    Raises TimeoutError when nothing complete came within ``timeout_s`` (s)."""
    deadline = time.monotonic() + timeout_s
    with socket.create_connection((HOST, port), timeout=timeout_s) as sock:
        sock.sendall(command)
        reply = b""
        while not reply.endswith(terminator):
            sock.settimeout(max(deadline - time.monotonic(), 1e-3))
            chunk = sock.recv(4096)
            if not chunk:
                break
            reply += chunk
    return reply


def _stream_junk(port: int, junk: bytes) -> float:
    """Send ``junk`` as one client, then half-close and read (dropping replies) until the server
    has handled it all and hung up; returns the time that took (s)."""
    t0 = time.monotonic()
    with socket.create_connection((HOST, port), timeout=JUNK_LIMIT_S) as sock:
        hung_up = threading.Event()

        def drain() -> None:
            try:
                while sock.recv(65536):
                    pass
            except OSError:
                pass
            hung_up.set()

        reader = threading.Thread(target=drain, daemon=True)
        reader.start()
        sock.sendall(junk)
        sock.shutdown(socket.SHUT_WR)
        assert hung_up.wait(JUNK_LIMIT_S), f"junk not handled within {JUNK_LIMIT_S} s"
    return time.monotonic() - t0


@pytest.fixture(scope="module")
def servers():
    gcs, counter = serve_microscope(SimulatedMicroscope("default", seed=0), 0, 0)
    yield gcs, counter
    gcs.close()
    counter.close()


#: A junk stream, as a short recipe (so that a failing example prints small): arbitrary bytes,
#: then a line of 1-10 MB of one filler byte with a few arbitrary bytes inserted at offsets,
#: then arbitrary bytes. The filler is never a GCS control byte: 10 MB of those are 10 million
#: real commands, slow for a good reason.
_JUNK = st.tuples(
    st.binary(max_size=200),
    st.integers(0, 255).filter(lambda b: b not in b"\x05\x07\x18"),
    st.integers(1 * MB, 10 * MB),
    st.lists(st.tuples(st.integers(0, 10 * MB), st.binary(min_size=1, max_size=16)), max_size=3),
    st.binary(max_size=200),
)


def _junk_bytes(recipe) -> bytes:
    head, filler, size, inserts, tail = recipe
    line = bytearray([filler]) * size
    for at, data in inserts:
        line[at:at] = data
    return head + bytes(line) + tail


@settings(max_examples=4, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(_JUNK)
@example((b"\x05\x07\x18\x00\xff", ord("A"), 10 * MB, [], b""))  # the 10 MB line
def test_a_fresh_client_is_answered_within_1_s_after_any_junk_over_tcp(servers, recipe):
    junk = _junk_bytes(recipe)
    gcs, counter = servers
    for server, query, check in ((gcs, b"*IDN?\n", lambda r: b"E-727" in r),
                                 (counter, b"SS\r", lambda r: r.rstrip(b"\r").isdigit())):
        _stream_junk(server.port, junk)
        reply = _ask(server.port, query, query[-1:])
        assert check(reply), (server.name, reply)


def test_second_client_is_turned_away_cleanly_and_served_after_the_first_leaves(caplog):
    caplog.set_level(logging.INFO, logger="find_plugin.sim.server")
    m = SimulatedMicroscope("default", seed=0)
    with EmulatorServer(m.stage_emulator, name="E-727 test") as server:
        first = socket.create_connection((HOST, server.port), timeout=ANSWER_S)
        try:
            first.sendall(b"*IDN?\n")
            assert b"E-727" in first.recv(4096)
            t0 = time.monotonic()
            with socket.create_connection((HOST, server.port), timeout=ANSWER_S) as second:
                second.sendall(b"*IDN?\n")
                assert second.recv(4096) == b""  # orderly EOF at once: no answer, no reset
                assert time.monotonic() - t0 < ANSWER_S
                second.sendall(b"*IDN?\n")  # writing on does not fail with "Broken pipe"
            turned_away = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
            assert len(turned_away) == 1
            assert "one client at a time" in turned_away[0]
            host, port = first.getsockname()
            assert f"{host}:{port} is connected" in turned_away[0]
            assert server.clients_refused == 1
            first.sendall(b"MOV 1 20\nMOV? 1\nERR?\n")  # the first session is unharmed
            reply = b""
            while not reply.endswith(b"\n0\n"):
                reply += first.recv(4096)
            assert reply == b"1=2.000000000e+01\n0\n"
        finally:
            first.close()
        assert b"E-727" in _ask(server.port, b"*IDN?\n", b"\n")  # the next one is served


def test_a_second_pipython_client_gets_the_devices_empty_answer_not_a_broken_pipe():
    pytest.importorskip("pipython")
    from pipython import GCSError
    from pipython.pidevice.gcscommands import GCSCommands
    from pipython.pidevice.gcsmessages import GCSMessages
    from pipython.pidevice.interfaces.pisocket import PISocket

    m = SimulatedMicroscope("default", seed=0)
    with EmulatorServer(m.stage_emulator) as server:
        with socket.create_connection((HOST, server.port), timeout=ANSWER_S) as first:
            first.sendall(b"*IDN?\n")
            assert b"E-727" in first.recv(4096)
            with PISocket(host=HOST, port=server.port) as gateway:  # closes without an error
                messages = GCSMessages(gateway)
                messages.timeout = 200  # ms
                with GCSCommands(messages) as second:
                    for _ in range(2):  # a read timeout each time, never "Broken pipe"
                        t0 = time.monotonic()
                        with pytest.raises(GCSError, match="-7"):
                            second.qIDN()
                        assert time.monotonic() - t0 < 0.2 + ANSWER_S
            first.sendall(b"ERR?\n")
            assert first.recv(4096) == b"0\n"


# -- the sim-server command ------------------------------------------------------------------------
def _sim_server(*args: str, background: bool = False):
    """Run ``python -m find_plugin sim-server ARGS`` from this tree: to completion, or in the
    background (a Popen) when ``background``."""
    env = dict(os.environ, PYTHONUNBUFFERED="1",
               PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    command = [sys.executable, "-m", "find_plugin", "sim-server", *args]
    if background:
        return subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True, env=env)
    return subprocess.run(command, capture_output=True, text=True, env=env, timeout=60)


@pytest.mark.parametrize("flag, value, message", [
    ("--gcs-port", "70000", "invalid port '70000': allowed 1-65535, or 0 for any free port"),
    ("--gcs-port", "-1", "invalid port '-1': allowed 1-65535, or 0 for any free port"),
    ("--seed", "-1", "invalid seed '-1': allowed an integer >= 0"),
])
def test_sim_server_rejects_bad_values_in_one_line_with_exit_code_2(flag, value, message):
    result = _sim_server(flag, value)
    assert result.returncode == 2
    assert "Traceback" not in result.stderr
    # argparse prints its usage first, then the one error line
    errors = [line for line in result.stderr.splitlines() if "error" in line]
    assert errors == [f"find-plugin sim-server: error: argument {flag}: {message}"]
    assert result.stderr.endswith(errors[0] + "\n")
    assert result.stdout == ""


def test_sim_server_reports_a_port_in_use_in_one_line_with_exit_code_2():
    with socket.socket() as taken:
        taken.bind((HOST, 0))
        taken.listen()
        port = taken.getsockname()[1]
        result = _sim_server("--gcs-port", str(port), "--counter-port", "0")
    assert result.returncode == 2
    assert result.stderr == (f"find-plugin sim-server: port {port} is in use; "
                             "pick another with --gcs-port\n")


def test_sim_server_arguments_checked_in_process(capsys):
    import argparse

    from find_plugin.sim import server as srv

    parser = argparse.ArgumentParser(prog="find-plugin sim-server")
    srv.add_arguments(parser)
    with pytest.raises(SystemExit) as exited:
        parser.parse_args(["--counter-port", "http"])
    assert exited.value.code == 2
    assert capsys.readouterr().err.splitlines()[-1] == (
        "find-plugin sim-server: error: argument --counter-port: invalid port 'http': allowed "
        "1-65535, or 0 for any free port")
    assert parser.parse_args(["--seed", str(2**70)]).seed == 2**70  # numpy takes any int >= 0
    with socket.socket() as taken:
        taken.bind((HOST, 0))
        taken.listen()
        port = taken.getsockname()[1]
        assert srv.run(parser.parse_args(["--gcs-port", "0", "--counter-port", str(port)])) == 2
    assert capsys.readouterr().err == (f"find-plugin sim-server: port {port} is in use; "
                                       "pick another with --counter-port\n")
    assert srv.run(parser.parse_args(["--gcs-port", "50123", "--counter-port", "50123"])) == 2
    assert capsys.readouterr().err == ("find-plugin sim-server: --gcs-port and --counter-port are "
                                       "both 50123; give them different ports\n")


def test_sim_server_stops_promptly_on_ctrl_c_while_clients_stream_junk():
    proc = _sim_server("--gcs-port", "0", "--counter-port", "0", background=True)
    watchdog = threading.Timer(30.0, proc.kill)  # never hang the test run
    watchdog.start()
    stop = threading.Event()
    try:
        ports = [int(proc.stdout.readline().rsplit(":", 1)[1]) for _ in range(2)]

        def flood(port: int) -> None:
            junk = b"\x00\xff\xc3(latin-1 \xb5 junk without a newline" * 30000  # ~1 MB
            with socket.create_connection((HOST, port), timeout=0.5) as sock:
                while not stop.is_set():
                    try:
                        sock.sendall(junk)
                    except TimeoutError:
                        continue
                    except OSError:  # the server has gone
                        return

        floods = [threading.Thread(target=flood, args=(p,), daemon=True) for p in ports]
        for t in floods:
            t.start()
        time.sleep(0.5)
        with socket.create_connection((HOST, ports[0]), timeout=2.0) as second:
            assert second.recv(100) == b""  # busy: turned away with EOF
        time.sleep(0.5)
        t0 = time.monotonic()
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=10.0) == 0
        assert time.monotonic() - t0 < 3.0
        stop.set()
        for t in floods:
            t.join(timeout=2.0)
        err = proc.stderr.read()
        assert "Traceback" not in err
        assert "turned away the client" in err and "one client at a time" in err
    finally:
        stop.set()
        watchdog.cancel()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
