"""Transports to the emulators: the in-process EmulatorAdapter and the loopback EmulatorServer
(pyserial ``socket://``), with a trivial echo emulator; then the assembled SimulatedMicroscope
through both transports and the real drivers."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import serial
from pymeasure.adapters import SerialAdapter
from pymeasure.instruments import Instrument

from find_plugin.sim.adapter import (
    EmulatorAdapter,
    EmulatorDisconnectedError,
    EmulatorTimeoutError,
)
from find_plugin.sim.clock import SimClock
from find_plugin.sim.emulator import ByteEmulator
from find_plugin.sim.server import EmulatorServer, serve_microscope

MARGIN_S = 0.5  # allowed lateness of a timeout on a loaded 2-core machine


class EchoEmulator(ByteEmulator):
    """Echoes each LF-terminated line back upper-cased; ``DROP`` gets no reply, ``TWO`` two
    lines, ``HALF`` a reply without its LF, ``BYE`` disconnects."""

    def _handle_input(self) -> None:
        while True:
            end = self._inbuf.find(b"\n")
            if end < 0:
                return
            line = bytes(self._inbuf[:end])
            del self._inbuf[: end + 1]
            self._count_command(line)
            if line == b"DROP":
                continue
            if line == b"TWO":
                self._reply(b"ONE \nTWO\n")
            elif line == b"HALF":
                self._reply(b"HAL")
            elif line == b"BYE":
                self.disconnect()
            else:
                self._reply(line.upper() + b"\n")


class EchoInstrument(Instrument):
    """A minimal non-SCPI instrument for the adapter tests."""

    def __init__(self, adapter, name="echo", **kwargs):
        super().__init__(adapter, name, includeSCPI=False, **kwargs)

    value = Instrument.measurement("v 42", """Measure a number echoed back.""",
                                   preprocess_reply=lambda r: r.split()[-1])


# -- in-process adapter -----------------------------------------------------------------------
def test_adapter_round_trip_with_termination():
    adapter = EmulatorAdapter(EchoEmulator(), 0.5, read_termination="\n",
                              write_termination="\n")
    adapter.write("hello")
    assert adapter.read() == "HELLO"
    inst = EchoInstrument(adapter)
    assert inst.ask("abc") == "ABC"
    assert inst.value == 42.0


def test_adapter_without_termination_returns_whole_pending_reply():
    emulator = EchoEmulator()
    adapter = EmulatorAdapter(emulator, 0.5)
    adapter.write_bytes(b"TWO\n")
    assert adapter.read() == "ONE \nTWO\n"


def test_read_bytes_semantics_mirror_serial_adapter():
    adapter = EmulatorAdapter(EchoEmulator(), 0.5, read_termination="\n")
    adapter.write_bytes(b"TWO\nabc\n")
    assert adapter.read_bytes(-1, break_on_termchar=True) == b"ONE \n"  # up to the first LF
    assert adapter.read_bytes(3) == b"TWO"
    assert adapter.read_bytes(1) == b"\n"
    assert adapter.read_bytes(2, break_on_termchar=True) == b"AB"  # count caps the frame
    assert adapter.read_bytes(-1) == b"C\n"  # all that is pending
    assert adapter.read_bytes(0) == b""


def test_latin1_bytes_survive():
    adapter = EmulatorAdapter(EchoEmulator(), 0.5, read_termination="\n")
    adapter.write_bytes("µ\xb1\n".encode("latin-1"))
    assert adapter.read() == "µ\xb1"  # bytes.upper() leaves 0xB5 / 0xB1 alone


def test_flush_read_buffer_discards_pending_replies():
    emulator = EchoEmulator()
    adapter = EmulatorAdapter(emulator, 0.2, read_termination="\n")
    adapter.write_bytes(b"a\nb\n")
    assert adapter.read() == "A"
    adapter.flush_read_buffer()
    assert emulator.pending() == 0
    adapter.write("c\n")
    assert adapter.read() == "C"


@pytest.mark.parametrize("command, partial", [(b"DROP\n", b""), (b"HALF\n", b"HAL")])
def test_missing_reply_raises_within_the_timeout(command, partial):
    adapter = EmulatorAdapter(EchoEmulator(), 0.2, read_termination="\n")
    adapter.write_bytes(command)
    t0 = time.monotonic()
    with pytest.raises(EmulatorTimeoutError, match="within 0.2 s") as info:
        adapter.read()
    elapsed = time.monotonic() - t0
    assert 0.2 <= elapsed < 0.2 + MARGIN_S
    assert info.value.partial == partial
    assert isinstance(info.value, TimeoutError)
    adapter.write("next\n")  # the partial bytes were discarded with the exception
    assert adapter.read() == "NEXT"


def test_read_bytes_count_times_out_instead_of_hanging():
    adapter = EmulatorAdapter(EchoEmulator(), 0.1)
    adapter.write_bytes(b"x\n")
    with pytest.raises(EmulatorTimeoutError):
        adapter.read_bytes(10)  # only 2 bytes will ever come


def test_delayed_reply_arrives_within_timeout():
    emulator = EchoEmulator()
    emulator.faults.delay_s = 0.1
    adapter = EmulatorAdapter(emulator, 1.0, read_termination="\n")
    t0 = time.monotonic()
    adapter.write("late\n")
    assert adapter.read() == "LATE"
    assert 0.09 <= time.monotonic() - t0 < 0.1 + MARGIN_S


def test_disconnect_and_close_raise_connection_errors_at_once():
    emulator = EchoEmulator()
    adapter = EmulatorAdapter(emulator, 5.0, read_termination="\n")
    adapter.write("BYE\n")
    t0 = time.monotonic()
    with pytest.raises(EmulatorDisconnectedError):
        adapter.read()
    with pytest.raises(EmulatorDisconnectedError):
        adapter.write("again\n")
    assert time.monotonic() - t0 < 0.5  # not the 5 s timeout
    other = EmulatorAdapter(EchoEmulator(), 1.0)
    other.close()
    with pytest.raises(ConnectionError):
        other.write("x\n")


def test_adapter_rejects_bad_timeout():
    with pytest.raises(ValueError, match="timeout_s"):
        EmulatorAdapter(EchoEmulator(), -1.0)


# -- loopback TCP server ----------------------------------------------------------------------
def _serial(server: EmulatorServer, timeout_s: float = 0.5) -> serial.SerialBase:
    return serial.serial_for_url(server.url, timeout=timeout_s)


def test_server_binds_loopback_only_and_picks_a_free_port():
    with EmulatorServer(EchoEmulator()) as server:
        assert server.host == "127.0.0.1" and server.port > 0
        assert server._listener.getsockname()[0] == "127.0.0.1"
        assert server.url == f"socket://127.0.0.1:{server.port}"


def test_server_round_trip_over_pyserial_socket_url():
    with EmulatorServer(EchoEmulator()) as server:
        port = _serial(server)
        try:
            port.write(b"hello\n")
            assert port.read_until(b"\n") == b"HELLO\n"
            port.write(b"TWO\n")
            assert port.read_until(b"TWO\n") == b"ONE \nTWO\n"
            # the same driver code through pymeasure's SerialAdapter
            inst = EchoInstrument(SerialAdapter(port, read_termination="\n",
                                                write_termination="\n"))
            assert inst.ask("abc") == "ABC"
            assert inst.value == 42.0
        finally:
            port.close()


def test_dropped_reply_over_tcp_returns_nothing_within_the_timeout():
    with EmulatorServer(EchoEmulator()) as server:
        port = _serial(server, timeout_s=0.3)
        try:
            port.write(b"DROP\n")
            t0 = time.monotonic()
            assert port.read_until(b"\n") == b""
            assert 0.25 <= time.monotonic() - t0 < 0.3 + MARGIN_S
            port.write(b"ok\n")
            assert port.read_until(b"\n") == b"OK\n"
        finally:
            port.close()


def test_second_client_gets_nothing_while_the_first_is_served():
    with EmulatorServer(EchoEmulator()) as server:
        first = _serial(server)
        try:
            first.write(b"one\n")
            assert first.read_until(b"\n") == b"ONE\n"
            second = socket.create_connection(("127.0.0.1", server.port), timeout=1.0)
            try:
                try:
                    second.sendall(b"two\n")
                except OSError:
                    pass
                try:
                    data = second.recv(100)
                except (ConnectionResetError, TimeoutError):
                    data = b""
                assert data == b""  # closed at once, no answer
            finally:
                second.close()
            first.write(b"still\n")
            assert first.read_until(b"\n") == b"STILL\n"
            assert server.clients_refused == 1
        finally:
            first.close()
        # once the first client has gone, a new one is served
        deadline = time.monotonic() + 2.0
        while server.has_client and time.monotonic() < deadline:
            time.sleep(0.01)
        third = _serial(server)
        try:
            third.write(b"three\n")
            assert third.read_until(b"\n") == b"THREE\n"
        finally:
            third.close()


def test_injected_disconnect_closes_the_socket():
    emulator = EchoEmulator()
    with EmulatorServer(emulator) as server:
        port = _serial(server, timeout_s=1.0)
        try:
            port.write(b"BYE\n")
            t0 = time.monotonic()
            with pytest.raises(serial.SerialException):
                while time.monotonic() - t0 < 2.0:  # EOF is reported as an exception
                    port.read(1)
            assert time.monotonic() - t0 < 1.0
        finally:
            port.close()


def test_server_closes_cleanly_within_a_second():
    server = EmulatorServer(EchoEmulator())
    port = _serial(server)
    port.write(b"x\n")
    assert port.read_until(b"\n") == b"X\n"
    t0 = time.monotonic()
    server.close()
    assert time.monotonic() - t0 < 1.2
    assert not any(t.is_alive() for t in [server._accept_thread, *server._threads])
    with pytest.raises(OSError):
        socket.create_connection(("127.0.0.1", server.port), timeout=0.5).close()
    port.close()


def test_server_refuses_a_busy_port():
    with EmulatorServer(EchoEmulator()) as first:
        with pytest.raises(OSError, match="cannot listen"):
            EmulatorServer(EchoEmulator(), first.port)


# -- the assembled microscope -------------------------------------------------------------------
pytest.importorskip("find_plugin.sim.e727")
pytest.importorskip("find_plugin.sim.sr400")

from find_plugin.sim.microscope import SimulatedMicroscope  # noqa: E402


def test_microscope_emulators_answer_through_the_adapter():
    m = SimulatedMicroscope("default", seed=0)
    assert isinstance(m.clock, SimClock)
    stage = m.stage_adapter(0.5)
    stage.write_bytes(b"*IDN?\n")
    assert "E-727" in stage.read()
    counter = m.counter_adapter(0.5)
    counter.write("SS")
    assert counter.read().strip().isdigit()
    counter.write("CP2")
    assert float(counter.read()) == pytest.approx(1e7)
    assert np.allclose(m.focus_position_um(), m.scenario.start_um)
    assert np.allclose(m.true_emitter_position_um(0), [50.0, 50.0, 50.0])


def test_microscope_options_are_checked_and_routed():
    with pytest.raises(ValueError, match="unknown SimulatedMicroscope option"):
        SimulatedMicroscope(bogus=1)
    with pytest.raises(ValueError, match="axis_map"):
        SimulatedMicroscope(axis_map={"x": "1", "y": "2"})
    m = SimulatedMicroscope("default", stage_axes=("A", "B", "C"),
                            axis_map={"x": "C", "y": "A", "z": "B"},
                            stage_start_um=(10.0, 20.0, 30.0))
    assert m.stage_emulator.axis_names == ("A", "B", "C")
    assert np.allclose(m.stage_emulator.true_position_um(), [20.0, 30.0, 10.0])
    assert np.allclose(m.focus_position_um(), [10.0, 20.0, 30.0])


def _drivers(m: SimulatedMicroscope, stage_adapter, counter_adapter):
    from find_plugin.instruments.pi_gcs import PIGCSController
    from find_plugin.instruments.sr400 import SR400

    stage = PIGCSController(stage_adapter)
    stage.connect()
    counter = SR400(counter_adapter, sleep=m.clock.sleep, monotonic=m.clock.now)
    counter.connect(0.01)
    return stage, counter


def _scan_sigma(m, stage, counter, axis: int, dwell_s: float) -> float:
    from scipy.optimize import curve_fit

    emitter = m.true_emitter_position_um(0)
    sigma = m.scenario.emitters[0].sigma_um[axis]
    offsets = np.linspace(-3 * sigma, 3 * sigma, 25)
    counts = []
    for dx in offsets:
        target = emitter.copy()
        target[axis] += dx
        stage.move_all({m.axis_map[k]: target[j] for j, k in enumerate("xyz")})
        assert stage.wait_until_on_target(1.0, sleep=m.clock.sleep, monotonic=m.clock.now)
        counts.append(counter.count(dwell_s))

    def gauss(x, a, x0, s, c):
        return a * np.exp(-0.5 * ((x - x0) / s) ** 2) + c

    y = np.array(counts, dtype=float)
    popt, _ = curve_fit(gauss, offsets, y, p0=(y.max(), 0.0, sigma, y.min()))
    return popt[2] / sigma


def test_emitter_scanned_through_the_real_drivers_in_process_is_the_configured_gaussian():
    m = SimulatedMicroscope("default", seed=2)
    stage, counter = _drivers(m, m.stage_adapter(1.0), m.counter_adapter(1.0))
    for axis in range(3):
        assert abs(_scan_sigma(m, stage, counter, axis, 0.1) - 1) < 0.05


def test_microscope_over_tcp_with_the_real_drivers():
    m = SimulatedMicroscope("default", seed=3)
    gcs, cnt = serve_microscope(m, 0, 0)
    try:
        stage_port = serial.serial_for_url(gcs.url, timeout=1.0)
        counter_port = serial.serial_for_url(cnt.url, timeout=1.0)
        stage, counter = _drivers(
            m, SerialAdapter(stage_port, read_termination="\n"),
            SerialAdapter(counter_port, read_termination="\r", write_termination="\r"))
        assert "E-727" in stage.id
        assert abs(_scan_sigma(m, stage, counter, 0, 0.1) - 1) < 0.05
        # a dropped reply ends in the driver's own timeout error, bounded in time
        from find_plugin.instruments.pi_gcs import GCSError

        stage_port.timeout = 0.2
        m.stage_emulator.faults.drop_reply = 1.0
        t0 = time.monotonic()
        with pytest.raises(GCSError):
            stage.positions()
        assert time.monotonic() - t0 < 3 * 0.2 + MARGIN_S
        stage_port.close()
        counter_port.close()
    finally:
        gcs.close()
        cnt.close()


def test_sim_server_command_prints_one_line_per_port_and_exits_0_on_interrupt():
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        [sys.executable, "-m", "find_plugin.cli", "sim-server", "--gcs-port", "0",
         "--counter-port", "0", "--scenario", "default", "--seed", "1"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        lines = []
        timer = threading.Timer(20.0, proc.kill)  # never hang the test run
        timer.start()
        for _ in range(2):
            lines.append(proc.stdout.readline().strip())
        assert lines[0].startswith("E-727 (GCS 2.0) emulator listening on 127.0.0.1:")
        assert lines[1].startswith("SR400 emulator listening on 127.0.0.1:")
        gcs_port = int(lines[0].rsplit(":", 1)[1])
        counter_port = int(lines[1].rsplit(":", 1)[1])
        with serial.serial_for_url(f"socket://127.0.0.1:{gcs_port}", timeout=1.0) as p:
            p.write(b"*IDN?\n")
            assert b"E-727" in p.read_until(b"\n")
        with serial.serial_for_url(f"socket://127.0.0.1:{counter_port}", timeout=1.0) as p:
            p.write(b"SS\r")
            assert p.read_until(b"\r").strip().isdigit()
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=5.0) == 0
        timer.cancel()
        assert proc.stdout.read().strip() == ""  # exactly one line per port
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_counts_through_the_real_drivers_are_poisson():
    m = SimulatedMicroscope("default", seed=4)
    stage, counter = _drivers(m, m.stage_adapter(1.0), m.counter_adapter(1.0))
    target = m.true_emitter_position_um(0) + [0.05, 0.0, 0.1]  # on the flank, not the top
    stage.move_all({m.axis_map[k]: target[j] for j, k in enumerate("xyz")})
    assert stage.wait_until_on_target(1.0, sleep=m.clock.sleep, monotonic=m.clock.now)
    n, dwell = 1500, 2e-3
    c = np.array([counter.count(dwell) for _ in range(n)], dtype=float)
    mu = m.sample.expected_rate_cps(m.focus_position_um(), m.clock.now()) * dwell
    assert abs(c.mean() - mu) < 4 * np.sqrt(mu / n) + 0.01 * mu  # 1 %: sensor-noise servo jitter
    assert abs(c.var(ddof=1) / c.mean() - 1) < 4 * np.sqrt(2 / n)


def test_microscope_over_pyvisa_py_tcpip_socket():
    pytest.importorskip("pyvisa_py")
    from find_plugin.instruments.pi_gcs import PIGCSController
    from find_plugin.instruments.sr400 import SR400

    m = SimulatedMicroscope("default", seed=5)
    gcs, cnt = serve_microscope(m, 0, 0)
    try:
        stage = PIGCSController(f"TCPIP::127.0.0.1::{gcs.port}::SOCKET", visa_library="@py",
                                timeout=500)
        counter = SR400(f"TCPIP::127.0.0.1::{cnt.port}::SOCKET", visa_library="@py",
                        timeout=500, sleep=m.clock.sleep, monotonic=m.clock.now)
        try:
            assert stage.connect() == ("1", "2", "3")
            pos = stage.positions()
            assert np.allclose([pos[a] for a in "123"], m.focus_position_um(), atol=0.02)
            assert counter.connect(0.01) == pytest.approx(0.01)
            assert counter.count(0.01) > 0
        finally:
            stage.adapter.close()
            counter.adapter.close()
    finally:
        gcs.close()
        cnt.close()


def test_realtime_microscope_uses_a_real_clock():
    from find_plugin.sim.clock import RealClock

    m = SimulatedMicroscope("drift", seed=0, realtime=True)
    assert isinstance(m.clock, RealClock)
    t0 = m.clock.now()
    time.sleep(0.02)
    assert m.clock.now() - t0 >= 0.02
    assert m.true_emitter_position_um(0, t=100.0)[0] == pytest.approx(50.0 + 0.3, abs=0.05)


def test_sim_server_run_reports_a_busy_port_and_serves_until_stopped(capsys):
    import argparse

    from find_plugin.sim import server as srv

    parser = argparse.ArgumentParser()
    srv.add_arguments(parser)
    with EmulatorServer(EchoEmulator()) as busy:
        args = parser.parse_args(["--gcs-port", str(busy.port), "--counter-port", "0"])
        assert srv.run(args) == 2
        assert capsys.readouterr().err == (f"find-plugin sim-server: port {busy.port} is in use; "
                                           "pick another with --gcs-port\n")
    stop = threading.Event()
    args = parser.parse_args(["--gcs-port", "0", "--counter-port", "0", "--scenario", "field"])
    runner = threading.Thread(target=lambda: srv.run(args, stop))
    runner.start()
    deadline = time.monotonic() + 5.0
    out = ""
    while out.count("\n") < 2 and time.monotonic() < deadline:
        time.sleep(0.02)
        out += capsys.readouterr().out
    stop.set()
    runner.join(timeout=2.0)
    assert not runner.is_alive()
    assert out.count("listening on 127.0.0.1:") == 2
