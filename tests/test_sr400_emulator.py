"""The SR400 driver against the SR400 emulator, in process and over a loopback TCP socket.

Transports are the shared :class:`find_plugin.sim.adapter.EmulatorAdapter` (in process) and
:class:`find_plugin.sim.server.EmulatorServer` reached through pyserial ``socket://``.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from find_plugin.instruments.interfaces import Counter
from find_plugin.instruments.sr400 import (
    SR400,
    CounterCommandError,
    CounterError,
    CounterOverflowError,
    CounterTimeoutError,
    Status,
    open_sr400,
)
from find_plugin.instruments.sr400_counter import SR400Counter
from find_plugin.sim.adapter import EmulatorAdapter
from find_plugin.sim.clock import RealClock, SimClock
from find_plugin.sim.server import EmulatorServer
from find_plugin.sim.sr400 import SR400Emulator

TIMEOUT_S = 0.2     # adapter read timeout in the fault tests (s)
MARGIN_S = 0.2      # driver's data-ready margin (s)
FAULT_BOUND_S = 2.0  # every fault must end in an exception well within this (s)


class PoissonSource:
    """Constant-rate Poisson photon source that records the windows it was asked for."""

    def __init__(self, rate_cps: float, seed: int = 7) -> None:
        self.rate_cps = rate_cps
        self.rng = np.random.default_rng(seed)
        self.windows: list[tuple[float, float]] = []

    def __call__(self, t_start_s: float, duration_s: float) -> int:
        self.windows.append((t_start_s, duration_s))
        return int(self.rng.poisson(self.rate_cps * duration_s))


class Rig:
    """An emulator plus a driver on one transport."""

    def __init__(self, transport: str, rate_cps: float = 1e5, clock=None,
                 timeout_s: float = 1.0) -> None:
        self.clock = clock or SimClock()
        self.source = PoissonSource(rate_cps)
        self.emulator = SR400Emulator(self.clock, self.source)
        self.server = None
        if transport == "inprocess":
            adapter = EmulatorAdapter(self.emulator, timeout_s, read_termination="\r",
                                      write_termination="\r")
            self.sr = SR400(adapter, timeout_margin_s=MARGIN_S)
        else:
            self.server = EmulatorServer(self.emulator)
            self.sr = open_sr400(self.server.url, timeout_s=timeout_s, timeout_margin_s=MARGIN_S)

    def close(self) -> None:
        try:
            self.sr.adapter.close()
        finally:
            if self.server is not None:
                self.server.close()


@pytest.fixture(params=["inprocess", "tcp"])
def transport(request):
    return request.param


@pytest.fixture
def rig(transport):
    r = Rig(transport)
    yield r
    r.close()


@pytest.fixture
def fault_rig(transport):
    r = Rig(transport, timeout_s=TIMEOUT_S)
    r.sr.connect(0.01)
    yield r
    r.close()


# -- the driver against the emulator -----------------------------------------------------------
def test_connect_and_read_back(rig):
    sr = rig.sr
    assert sr.connect(0.012) == pytest.approx(0.01)
    # SS first: it clears what an earlier session left set, then SW0
    assert rig.emulator.log[:4] == [b"SS", b"SW0", b"SS", b"CM0"]
    assert sr.counting_mode == "A,B"
    assert sr.counter_a.input == "INPUT1"
    assert sr.counter_t.input == "10MHz"
    assert sr.counter_t.preset == 100_000
    assert sr.dwell_s == pytest.approx(0.01)
    assert sr.number_of_periods == 1
    assert sr.end_of_scan == "stop"


def test_every_setting_round_trips(rig):
    sr = rig.sr
    sr.counting_mode = "A-B"
    assert sr.counting_mode == "A-B"
    sr.end_of_scan = "restart"
    assert sr.end_of_scan == "restart"
    sr.number_of_periods = 2000
    assert sr.number_of_periods == 2000
    sr.dwell_between = 0.05
    assert sr.dwell_between == pytest.approx(0.05)
    sr.dwell_between = 0
    assert sr.dwell_between == 0
    sr.counter_b.input = "INPUT1"
    assert sr.counter_b.input == "INPUT1"
    sr.counter_t.input = "TRIG"
    assert sr.counter_t.input == "TRIG"
    sr.counter_b.preset = 9e11
    assert sr.counter_b.preset == 900_000_000_000
    for ch in (sr.counter_a, sr.counter_b, sr.counter_t):
        ch.discriminator_slope = "fall"
        assert ch.discriminator_slope == "fall"
        ch.discriminator_level = -0.25
        assert ch.discriminator_level == pytest.approx(-0.25)
    sr.counter_a.gate_mode = "scan"
    assert sr.counter_a.gate_mode == "scan"
    sr.counter_b.gate_mode = "fixed"
    assert sr.counter_b.gate_mode == "fixed"
    sr.rs232_wait = 0
    sr.stop()
    sr.reset()
    sr.clear()
    assert Status.COMMAND_ERROR not in sr.status


def test_count_rate_and_clock(rig):
    sr = rig.sr
    sr.connect(0.01)
    t0 = rig.clock.now()
    counts = sr.count(0.012)                       # achieved 10 ms
    assert rig.source.windows[-1][1] == pytest.approx(0.01)
    assert rig.clock.now() - t0 >= 0.01            # counting took the period, in sim time
    assert 0 < counts < 2000
    rate = sr.rate(0.01)
    assert rate == pytest.approx(sr.counts_a / 0.01)
    assert sr.point_a(1) == sr.counts_a
    assert sr.counts_b >= 0                        # B ← INPUT 2: nothing connected
    assert sr.current_a == sr.counts_a             # idle counters hold the last period
    sent = [c for c in rig.emulator.log if c.startswith(b"CP2,")]
    assert sent == [b"CP2,1E5"]                    # preset sent once, reused for equal dwells


def _poisson_bounds(lam: float, n: int, k: float = 4.0):
    """k-sigma bounds on the sample mean and the sample variance of n Poisson(lam) draws."""
    se_mean = math.sqrt(lam / n)
    se_var = math.sqrt((lam + 2 * lam**2) / n)    # Var(s²) ≈ (μ4 − σ⁴)/n, μ4 = λ + 3λ²
    return k * se_mean, k * se_var


def test_count_statistics_are_poisson(rig):
    sr = rig.sr
    rig.source.rate_cps = 5e4
    sr.connect(0.01)
    n = 300
    counts = np.array([sr.count(0.01) for _ in range(n)])
    lam = 5e4 * 0.01
    tol_mean, tol_var = _poisson_bounds(lam, n)
    assert abs(counts.mean() - lam) < tol_mean
    assert abs(counts.var(ddof=1) - lam) < tol_var


def test_trace_statistics_and_windows(rig):
    sr = rig.sr
    rig.source.rate_cps = 2e5
    sr.connect(0.01)
    sr.dwell_between = 0.002
    t0 = rig.clock.now()
    n = 2000
    counts = sr.trace(n, 0.0012)                   # achieved 1 ms
    assert counts.shape == (n,)
    lam = 2e5 * 0.001
    tol_mean, tol_var = _poisson_bounds(lam, n)
    assert abs(counts.mean() - lam) < tol_mean
    assert abs(counts.var(ddof=1) - lam) < tol_var
    windows = np.array(rig.source.windows[-n:])
    assert np.allclose(windows[:, 1], 0.001)
    assert np.allclose(np.diff(windows[:, 0]), 0.001 + 0.002)   # period + dwell between
    assert rig.clock.now() - t0 >= n * 0.001 + (n - 1) * 0.002
    assert sr.point_a(n) == counts[-1]
    assert sr.count(0.0012) >= 0                   # back to one period per scan


def test_counter_protocol_adapter(rig):
    counter = SR400Counter(rig.sr, connect=True, dwell_s=0.01)
    assert isinstance(counter, Counter)
    assert counter.achieved_dwell_s(0.0015) == pytest.approx(0.002)
    rate = counter.rate_cps(0.012)
    assert rate == pytest.approx(rig.emulator.last_a / 0.01)
    assert 5e4 < rate < 2e5
    assert counter.counts(0.01) == rig.emulator.last_a
    trace = counter.trace_cps(5, 0.01)
    assert trace.shape == (5,) and np.all(trace > 0)
    cps = [c for c in rig.emulator.log if c.startswith(b"CP2,")]
    assert cps == [b"CP2,1E5"]                     # equal achieved dwells: no reconfiguration
    counter.counts(0.002)
    assert [c for c in rig.emulator.log if c.startswith(b"CP2,")][-1] == b"CP2,2E4"
    counter.close()
    assert rig.emulator.log[-1] == b"CH"


def test_open_sr400_over_pyvisa_socket():
    pytest.importorskip("pyvisa_py")  # the ``visa`` extra
    clock = SimClock()
    emulator = SR400Emulator(clock, PoissonSource(1e5))
    with EmulatorServer(emulator) as server:
        sr = open_sr400(f"TCPIP::127.0.0.1::{server.port}::SOCKET", timeout_s=1.0,
                        visa_library="@py")
        try:
            assert sr.connect(0.01) == pytest.approx(0.01)
            assert sr.count(0.01) > 0
        finally:
            sr.adapter.close()


def test_real_clock_counts_in_real_time():
    clock = RealClock()
    emulator = SR400Emulator(clock, PoissonSource(1e5))
    sr = SR400(EmulatorAdapter(emulator, 1.0, read_termination="\r", write_termination="\r"))
    sr.connect(0.02)
    start = time.monotonic()
    counts = sr.count(0.02)
    assert time.monotonic() - start >= 0.02
    assert 0 < counts < 10_000
    assert sr.trace(3, 0.02).shape == (3,)


# -- injected faults: a clear exception, in bounded time, never a hang -------------------------
def _raises_in_time(exc_type, func, bound_s: float = FAULT_BOUND_S):
    start = time.monotonic()
    with pytest.raises(exc_type) as info:
        func()
    elapsed = time.monotonic() - start
    assert elapsed < bound_s, f"{exc_type.__name__} took {elapsed:.2f} s"
    assert str(info.value)
    return info.value


def test_fault_overflow(fault_rig):
    fault_rig.emulator.inject_overflow()
    err = _raises_in_time(CounterOverflowError, lambda: fault_rig.sr.count(0.01))
    assert "overflow" in str(err)
    assert fault_rig.sr.count(0.01) > 0             # the next count is clean


def test_fault_command_error_on_set(fault_rig):
    fault_rig.emulator.inject_command_error()
    err = _raises_in_time(CounterCommandError, lambda: setattr(fault_rig.sr, "end_of_scan",
                                                                "stop"))
    assert "NE0" in str(err)


def test_fault_command_error_on_query(fault_rig):
    fault_rig.emulator.inject_command_error()
    err = _raises_in_time(CounterCommandError, lambda: fault_rig.sr.counts_a)
    assert "QA" in str(err)


def test_fault_command_error_during_count(fault_rig):
    fault_rig.emulator.inject_command_error()
    _raises_in_time(CounterCommandError, lambda: fault_rig.sr.count(0.01))


def test_fault_dropped_replies(fault_rig):
    fault_rig.emulator.faults.drop_reply = 1.0
    _raises_in_time(CounterTimeoutError, lambda: fault_rig.sr.count(0.01))


def test_fault_garbled_replies(fault_rig):
    fault_rig.emulator.faults.garble = 1.0
    _raises_in_time(CounterError, lambda: fault_rig.sr.counts_a)


def test_fault_delayed_replies(fault_rig):
    fault_rig.emulator.faults.delay_s = 3 * TIMEOUT_S
    _raises_in_time(CounterTimeoutError, lambda: fault_rig.sr.counts_a)


def test_fault_disconnect(fault_rig):
    fault_rig.emulator.faults.disconnect_after = 1
    _raises_in_time(CounterError, lambda: [fault_rig.sr.count(0.01) for _ in range(3)])


def test_fault_trace_dropped_stream(fault_rig):
    fault_rig.sr.trace(2, 0.01)                    # learn the dwell between first
    fault_rig.emulator.faults.drop_reply = 1.0
    _raises_in_time(CounterTimeoutError, lambda: fault_rig.sr.trace(2, 0.01))


def test_fault_period_never_ends(fault_rig):
    fault_rig.sr.counter_t.input = "TRIG"           # nothing on TRIG: T never reaches preset
    _raises_in_time(CounterTimeoutError, lambda: fault_rig.sr.count(0.01))


@pytest.mark.parametrize("fault", ["drop", "trig"])
def test_faults_bounded_with_the_driver_on_simulated_time(fault):
    """Wired as the simulator does (sleep/monotonic from the SimClock), waits still end."""
    clock = SimClock()
    emulator = SR400Emulator(clock, PoissonSource(1e5))
    sr = SR400(EmulatorAdapter(emulator, TIMEOUT_S, read_termination="\r",
                               write_termination="\r"),
               sleep=clock.sleep, monotonic=clock.now, timeout_margin_s=MARGIN_S)
    sr.connect(0.01)
    assert sr.trace(3, 0.01).shape == (3,)
    if fault == "drop":
        emulator.faults.drop_reply = 1.0
        _raises_in_time(CounterTimeoutError, lambda: sr.trace(3, 0.01))
    else:
        sr.counter_t.input = "TRIG"
        t0 = clock.now()
        _raises_in_time(CounterTimeoutError, lambda: sr.count(0.01))
        assert clock.now() - t0 >= 0.01 + MARGIN_S       # it waited in simulated time


# -- the emulator's protocol, byte for byte -----------------------------------------------------
def _emulator(rate_cps: float = 1e5, **kwargs):
    clock = SimClock()
    return clock, SR400Emulator(clock, PoissonSource(rate_cps), **kwargs)


def _say(emulator: SR400Emulator, data: bytes) -> bytes:
    emulator.feed(data)
    return emulator.take(-1, 0.0)


def test_emulator_framing():
    _, emu = _emulator()
    assert _say(emu, b"np\r") == b"1\r"                      # case-insensitive query, CR reply
    assert _say(emu, b" N P 5 \n") == b""                    # spaces ignored, LF ends a line
    assert _say(emu, b"NP\r\n") == b"5\r"                    # CR LF: one command
    assert _say(emu, b"NP7;NP;CM\r") == b"7\r0\r"            # ';' separates commands
    assert _say(emu, b"SS\r") == b"1\r"                      # parameter changed, then cleared
    assert _say(emu, b"SS\r") == b"0\r"
    assert emu.log[-1] == b"SS"


def test_emulator_errors_drop_the_rest_of_the_line():
    _, emu = _emulator()
    assert _say(emu, b"XX;NP\r") == b""                      # unknown: no reply, NP dropped
    assert _say(emu, b"SS7\r") == b"1\r"                     # bit 7 set, reading clears it
    assert _say(emu, b"SS7\r") == b"0\r"
    for bad in (b"NP0", b"NP2001", b"CI0,2", b"CI1,0", b"CI2,1", b"CP2,0", b"CP2,1E12",
                b"DT1E-3", b"DL0,0.5", b"GM2,0", b"CM4", b"NP1.5", b"QA2001", b"CS1", b"1A"):
        assert _say(emu, bad + b"\r") == b"", bad
        assert int(_say(emu, b"SS\r")) & 128, bad


def test_emulator_keeps_only_the_most_significant_digit():
    _, emu = _emulator()
    assert _say(emu, b"CP2,12;CP2\r") == b"1E1\r"
    assert _say(emu, b"CP2,199999;CP2\r") == b"1E5\r"
    assert _say(emu, b"CP1,9.9E10;CP1\r") == b"9E10\r"
    assert _say(emu, b"CP1,9.9E11;CP1\r") == b""               # above 9E11: refused
    assert _say(emu, b"DT0.0029;DT\r") == b"2E-3\r"
    assert _say(emu, b"DT0;DT\r") == b"0\r"


def test_emulator_count_cycle_and_status():
    clock, emu = _emulator(command_latency_s=1e-3)
    _say(emu, b"CI2,0;CP2,1E5;NP1;NE0;SS\r")
    assert _say(emu, b"QA\r") == b"-1\r"                     # nothing counted yet
    t0 = clock.now()
    _say(emu, b"CR;CS\r")
    assert clock.now() - t0 == pytest.approx(0.01 + 2e-3)    # period + two commands
    status = int(_say(emu, b"SS\r"))
    assert status & 2 and status & 4                         # data ready, scan finished
    assert int(_say(emu, b"SS\r")) & 2 == 0                  # reading cleared data ready
    counts = int(_say(emu, b"QA\r"))
    assert counts >= 0
    assert _say(emu, b"QA\r") == f"{counts}\r".encode()      # QA does not clear the data
    assert _say(emu, b"QA1\r") == f"{counts}\r".encode()
    assert _say(emu, b"QA2\r") == b"-1\r"
    _say(emu, b"CR\r")
    assert _say(emu, b"QA\r") == b"-1\r"


def test_emulator_counts_10mhz_on_a():
    _, emu = _emulator()
    _say(emu, b"CI0,0;CI2,0;CP2,1E4;CR;CS\r")
    assert _say(emu, b"QA\r") == b"10000\r"                  # A on the 10 MHz clock


def test_emulator_stream_only_from_reset_and_advances_per_period():
    clock, emu = _emulator(command_latency_s=0.0)
    _say(emu, b"CP2,1E4;NP3;DT2E-3;CR\r")
    t0 = clock.now()
    lines = _say(emu, b"FA\r").split(b"\r")
    assert len(lines) == 4 and lines[-1] == b""
    assert clock.now() - t0 == pytest.approx(3 * 1e-3 + 2 * 2e-3)
    assert _say(emu, b"FA\r") == b""                         # not from reset: error
    assert int(_say(emu, b"SS\r")) & 128
    assert _say(emu, b"EA\r") == b"\r".join(lines[:3]) + b"\r"
    assert len(_say(emu, b"ET\r").split(b"\r")) == 7


def test_emulator_overflow_above_1e9_minus_1():
    clock = SimClock()
    emu = SR400Emulator(clock, lambda t, d: 10**9)
    _say(emu, b"CR;CS\r")
    assert int(_say(emu, b"SS\r")) & 8
    emu2 = SR400Emulator(clock, lambda t, d: 10**9 - 1)
    _say(emu2, b"CR;CS\r")
    assert int(_say(emu2, b"SS\r")) & 8 == 0
    assert _say(emu2, b"QA\r") == b"999999999\r"


def test_emulator_pause_resume_and_restart():
    clock, emu = _emulator(command_latency_s=0.0)
    _say(emu, b"CP2,1E5;NP2;NE1;CR\r")
    _say(emu, b"CS\r")                                       # one whole scan at once
    assert int(_say(emu, b"SS2\r")) == 1                     # scan finished once
    clock.advance(1.0)                                       # keeps counting (NE1)
    assert int(_say(emu, b"XA\r")) >= 0
    _say(emu, b"CH\r")
    assert emu.counting is False and emu.paused is True
    _say(emu, b"CS\r")
    assert emu.paused is False


def test_emulator_latency_and_log():
    clock, emu = _emulator(command_latency_s=5e-3)
    _say(emu, b"NP;NE\r")
    assert clock.now() == pytest.approx(1e-2)
    assert emu.log == [b"NP", b"NE"]
    with pytest.raises(ValueError, match="command_latency_s"):
        SR400Emulator(clock, lambda t, d: 0, command_latency_s=-1)
