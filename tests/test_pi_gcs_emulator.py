"""The E-727 emulator byte for byte, and the GCS driver against it in process
(find_plugin.sim.adapter.EmulatorAdapter) and over a real loopback TCP socket
(find_plugin.sim.server.EmulatorServer + pyserial ``socket://``; a few also over pyvisa-py
``TCPIP::127.0.0.1::PORT::SOCKET``)."""

from __future__ import annotations

import math
import os
import re
import select
import threading
import time

import numpy as np
import pytest

from find_plugin.instruments.gcs_stage import GCSStage
from find_plugin.instruments.pi_gcs import (
    GCSConnectionError,
    GCSError,
    GCSReplyError,
    GCSTimeoutError,
    PIGCSController,
    open_gcs,
)
from find_plugin.sim.adapter import EmulatorAdapter
from find_plugin.sim.clock import SimClock
from find_plugin.sim.e727 import DEFAULT_IDN, E727Emulator
from find_plugin.sim.server import EmulatorServer

TIMEOUT_S = 0.25  # driver read timeout (s, real time) in these tests
NUM = r"-?\d\.\d{9}e[+-]\d\d"


# -- raw bytes ---------------------------------------------------------------------------------
def make_emulator(**kwargs) -> tuple[E727Emulator, SimClock]:
    clock = SimClock()
    return E727Emulator(clock, **kwargs), clock


def exchange(emu: E727Emulator, data: bytes, wait_s: float = 0.0) -> bytes:
    emu.feed(data)
    return emu.take(-1, wait_s)


def test_pos_reply_format_multiline():
    emu, _ = make_emulator()
    reply = exchange(emu, b"POS? 1 2 3\n").decode("latin-1")
    assert re.fullmatch(rf"1={NUM} \n2={NUM} \n3={NUM}\n", reply), reply
    single = exchange(emu, b"POS? 2\n").decode()
    assert re.fullmatch(rf"2={NUM}\n", single) and abs(float(single[2:]) - 50) < 0.02


def test_several_lines_in_one_write_and_case_insensitive():
    emu, _ = make_emulator()
    assert exchange(emu, b"CSV?\nsai?\n*idn?\n") == (
        b"2.0\n" + b"1 \n2 \n3\n" + DEFAULT_IDN.encode() + b"\n")
    assert exchange(emu, b"mov 1 10\nmov? 1\nerr?\n") == b"1=1.000000000e+01\n0\n"
    assert exchange(emu, b"SAI? ALL\n") == b"1 \n2 \n3\n"


def test_set_commands_never_reply():
    emu, _ = make_emulator()
    assert exchange(emu, b"MOV 1 10\nSVO 1 1\nVEL 1 500\nMVR 1 1\nHLT\nSTP\n") == b""


def test_control_bytes_without_lf():
    emu, _ = make_emulator()
    assert exchange(emu, b"\x07") == b"\xb1\n"
    assert exchange(emu, b"\x05") == b"0\n"
    assert exchange(emu, b"\x18") == b""
    assert exchange(emu, b"ERR?\n") == b"10\n"
    # a control byte inside a partial line acts at once
    assert exchange(emu, b"CSV") == b""
    assert exchange(emu, b"\x07?\n") == b"\xb1\n" + b"2.0\n"
    assert emu.command_log[-2:] == [b"\x07", b"CSV?\n"]


def test_motion_mask_hex_of_moving_axes():
    emu, clock = make_emulator()
    exchange(emu, b"MOV 1 10 3 60\n")
    assert exchange(emu, b"\x05") == b"5\n"
    clock.advance(0.1)
    assert exchange(emu, b"\x05") == b"0\n"


def test_refused_query_gets_no_reply_and_latches():
    emu, _ = make_emulator()
    assert exchange(emu, b"POS? 9\n", wait_s=0.02) == b""
    assert exchange(emu, b"ERR?\n") == b"15\n"
    assert exchange(emu, b"ERR?\n") == b"0\n"


def test_first_error_wins_until_read():
    emu, _ = make_emulator()
    exchange(emu, b"FOO\nMOV 1 200\n")
    assert exchange(emu, b"ERR?\nERR?\n") == b"2\n0\n"


def test_all_or_nothing_mov():
    emu, _ = make_emulator()
    exchange(emu, b"MOV 1 10 2 120\n")
    assert exchange(emu, b"ERR?\n") == b"7\n"
    assert emu.target_um().tolist() == [50.0, 50.0, 50.0]
    assert emu.moves_log == []


def test_settling_law_and_on_target_window():
    emu, clock = make_emulator(sensor_noise_um=0.0)
    exchange(emu, b"MOV 1 60\n")
    t0, targets = emu.moves_log[-1]
    assert targets == {"1": 60.0}
    tau = emu.settle_tau_s
    clock.advance(t0 + tau - clock.now())
    assert emu.true_position_um()[0] == pytest.approx(60 - 10 / math.e, abs=1e-12)
    # |p - T| = 10 exp(-dt/tau) < 0.01 µm only after dt > tau ln(1000)
    dt_on = tau * math.log(10 / 0.01)
    latency = emu.command_latency_s
    clock.advance(t0 + dt_on - 3 * latency - clock.now())
    assert exchange(emu, b"ONT? 1\n") == b"1=0\n"
    clock.advance(4 * latency)
    assert exchange(emu, b"ONT? 1 2\n") == b"1=1 \n2=1\n"


def test_sensor_noise_statistics():
    emu, _ = make_emulator(sensor_noise_um=0.003, seed=3)
    readings = []
    for _ in range(400):
        reply = exchange(emu, b"POS? 1 2 3\n").decode()
        readings.append([float(line.split("=")[1]) for line in reply.split("\n")[:3]])
    values = np.array(readings) - 50.0
    assert np.std(values) == pytest.approx(0.003, rel=0.08)
    assert abs(np.mean(values)) < 4 * 0.003 / math.sqrt(values.size)


def test_every_command_advances_simulated_clock():
    emu, clock = make_emulator(command_latency_s=1e-3)
    exchange(emu, b"POS? 1\nONT? 1\n\x05MOV 1 10\n")
    assert clock.now() == pytest.approx(4e-3)


def test_realtime_clock_is_not_advanced():
    class Wall:
        realtime = True

        def now(self):
            return 0.0

        def advance(self, dt):
            raise AssertionError("a real-time clock must not be advanced")

    emu = E727Emulator(Wall())
    assert exchange(emu, b"CSV?\n") == b"2.0\n"


def test_mvr_is_relative_to_last_target():
    emu, _ = make_emulator()
    exchange(emu, b"MOV 1 60\nMVR 1 1 1 0.5\n")
    assert emu.target_um()[0] == 61.5
    assert emu.true_position_um()[0] < 55  # still settling: relative to target, not position
    exchange(emu, b"MVR 1 50\n")
    assert exchange(emu, b"ERR?\n") == b"7\n"
    assert [m[1] for m in emu.moves_log] == [{"1": 60.0}, {"1": 61.5}]


def test_halt_freezes_and_latches_10():
    emu, clock = make_emulator(sensor_noise_um=0.0)
    exchange(emu, b"MOV 2 90\n")
    clock.advance(0.5 * emu.settle_tau_s)
    exchange(emu, b"HLT 2\n")
    held = emu.true_position_um()[1]
    assert 55 < held < 80
    clock.advance(1.0)
    assert emu.true_position_um()[1] == held
    assert emu.target_um()[1] == held
    assert exchange(emu, b"ERR?\n") == b"10\n"


def test_servo_off_refuses_moves_with_5():
    emu, _ = make_emulator()
    exchange(emu, b"SVO 3 0\n")
    assert exchange(emu, b"SVO? 1 3\n") == b"1=1 \n3=0\n"
    exchange(emu, b"MOV 1 10 3 10\n")
    assert exchange(emu, b"ERR?\n") == b"5\n"
    assert emu.target_um().tolist() == [50, 50, 50]


def test_velocity_range():
    emu, _ = make_emulator()
    exchange(emu, b"VEL 1 500\n")
    assert exchange(emu, b"VEL? 1\nERR?\n") == b"1=5.000000000e+02\n0\n"
    for bad in (b"0", b"-1", b"1e6"):
        exchange(emu, b"VEL 1 " + bad + b"\n")
        assert exchange(emu, b"ERR?\n") == b"8\n"


def test_queries_of_static_items():
    emu, _ = make_emulator(limits_um=((0, 100), (-5, 95), (0, 200)), start_um=(1, 2, 3))
    assert exchange(emu, b"TMN? 2\nTMX? 3\nCST? 1\n") == (
        b"2=-5.000000000e+00\n3=2.000000000e+02\n1=P-561.3CD\n")


def test_configurable_axis_names():
    emu, _ = make_emulator(axes=("A", "B", "C"))
    assert exchange(emu, b"SAI?\n") == b"A \nB \nC\n"
    assert exchange(emu, b"ont? a c\n") == b"A=1 \nC=1\n"
    exchange(emu, b"MOV 1 10\n")
    assert exchange(emu, b"ERR?\n") == b"15\n"


@pytest.mark.parametrize("kwargs, match", [
    ({"axes": ("1", "1", "2")}, "axes"),
    ({"limits_um": ((0, 100),) * 2}, "limits_um"),
    ({"limits_um": ((10, 0),) * 3}, "low < high"),
    ({"start_um": (50, 50, 150)}, "start_um"),
    ({"settle_tau_s": 0}, "settle_tau_s"),
    ({"sensor_noise_um": -1}, "sensor_noise_um"),
])
def test_constructor_validation(kwargs, match):
    with pytest.raises(ValueError, match=match):
        E727Emulator(SimClock(), **kwargs)


def test_fault_helpers_validate():
    emu, _ = make_emulator()
    with pytest.raises(ValueError, match="axis"):
        emu.set_servo("9", False)
    with pytest.raises(ValueError, match="code"):
        emu.inject_error(0)


# -- the driver on both transports -----------------------------------------------------------
class Link:
    """A driver connected to a fresh emulator over one transport."""

    def __init__(self, transport: str, **emu_kwargs) -> None:
        self.clock = SimClock()
        self.emu = E727Emulator(self.clock, **emu_kwargs)
        self.server = None
        if transport == "inprocess":
            self.ctrl = PIGCSController(EmulatorAdapter(self.emu, timeout_s=TIMEOUT_S))
        elif transport == "socket":
            self.server = EmulatorServer(self.emu)
            self.ctrl = open_gcs(self.server.url, timeout_s=TIMEOUT_S)
        elif transport == "visa":
            self.server = EmulatorServer(self.emu)
            self.ctrl = open_gcs(f"TCPIP::127.0.0.1::{self.server.port}::SOCKET",
                                 timeout_s=TIMEOUT_S, visa_library="@py")
        else:  # pragma: no cover
            raise ValueError(transport)

    def stage(self, **kwargs) -> GCSStage:
        return GCSStage(self.ctrl, sleep=self.clock.sleep, monotonic=self.clock.now, **kwargs)

    def close(self) -> None:
        try:
            self.ctrl.adapter.close()
        finally:
            if self.server is not None:
                self.server.close()


@pytest.fixture(params=["inprocess", "socket"])
def link(request):
    made = []

    def factory(**emu_kwargs) -> Link:
        made.append(Link(request.param, **emu_kwargs))
        return made[-1]

    yield factory
    for item in made:
        item.close()


def test_driver_identity_and_axes(link):
    lk = link()
    assert lk.ctrl.id == DEFAULT_IDN
    assert lk.ctrl.syntax_version == "2.0"
    assert lk.ctrl.connect() == ("1", "2", "3")
    assert lk.ctrl.axis_1.stage_type == "P-561.3CD"
    assert lk.ctrl.axis_2.limits == (0.0, 100.0)
    assert (lk.ctrl.axis_3.low_limit, lk.ctrl.axis_3.high_limit) == (0.0, 100.0)
    assert lk.ctrl.ready() is True
    assert lk.ctrl.error == 0


def test_driver_moves_and_settles(link):
    lk = link()
    ctrl = lk.ctrl
    ctrl.move_all({"1": 10, "2": 20.5, "3": 70})
    assert lk.emu.command_log[-2:] == [b"MOV 1 10 2 20.5 3 70\n", b"ERR?\n"]
    assert ctrl.motion_status() == {"1": True, "2": True, "3": True}
    assert ctrl.on_target_all() is False
    t0 = lk.clock.now()
    assert ctrl.wait_until_on_target(1.0, sleep=lk.clock.sleep, monotonic=lk.clock.now)
    # settling from 40 µm away to a 0.01 µm window takes tau ln(4000) ≈ 8.3 ms (simulated)
    assert 8e-3 < lk.clock.now() - t0 < 12e-3
    pos = ctrl.positions()
    assert pos == pytest.approx({"1": 10, "2": 20.5, "3": 70}, abs=0.03)
    assert ctrl.targets() == {"1": 10.0, "2": 20.5, "3": 70.0}
    assert ctrl.axis_2.target == 20.5
    assert ctrl.axis_2.position == pytest.approx(20.5, abs=0.03)
    ctrl.axis_2.move_relative(-0.5)
    assert ctrl.axis_2.target == 20.0
    ctrl.axis_1.target = 11
    assert lk.emu.target_um().tolist() == [11.0, 20.0, 70.0]
    assert ctrl.motion_mask() == 0b011  # axis 1 just commanded, axis 2 still settling
    assert ctrl.axis_1.on_target is False


def test_driver_servo_and_velocity(link):
    lk = link()
    ctrl = lk.ctrl
    ctrl.axis_3.servo = False
    assert ctrl.axis_3.servo is False
    assert ctrl.servo_states() == {"1": True, "2": True, "3": False}
    ctrl.set_servo(True)
    assert all(ctrl.servo_states().values())
    ctrl.axis_1.velocity = 250.5
    assert ctrl.axis_1.velocity == 250.5


def test_driver_halt_stop_clear_error_10(link):
    lk = link()
    ctrl = lk.ctrl
    for stop in (ctrl.halt, ctrl.stop, ctrl.stop_all, lambda: ctrl.halt(["2"])):
        ctrl.move_all({"2": 90})
        stop()
        assert lk.emu.latched_error() == 0
        assert lk.emu.true_position_um()[1] < 90 - 1
    ctrl.move_all({"2": 10})  # no stale error 10 surfaces on the next set


def test_driver_with_letter_axes_and_axis_map(link):
    lk = link(axes=("A", "B", "C"))
    assert lk.ctrl.axis_ids == ("A", "B", "C")
    stage = lk.stage(axis_map={"x": "C", "y": "A", "z": "B"})
    stage.move_to_um([1.0, 2.0, 3.0])
    assert lk.emu.target_um().tolist() == [2.0, 3.0, 1.0]
    assert lk.emu.command_log[-2] == b"MOV C 1 A 2 B 3\n"


def test_stage_protocol_cycle(link):
    lk = link()
    stage = lk.stage()
    lower, upper = stage.limits_um()
    assert lower.tolist() == [0, 0, 0] and upper.tolist() == [100, 100, 100]
    assert stage.servo_on() is True
    n_before = len(lk.emu.command_log)
    stage.move_to_um(np.array([12.0, 34.0, 56.0]))
    assert [c for c in lk.emu.command_log[n_before:] if c.startswith(b"MOV")] == [
        b"MOV 1 12 2 34 3 56\n"]
    assert stage.wait_on_target(1.0) is True
    assert stage.position_um() == pytest.approx([12, 34, 56], abs=0.03)
    assert stage.target_um().tolist() == [12, 34, 56]
    with pytest.raises(ValueError, match="axis '2'"):
        stage.move_to_um([12, 101, 56])
    assert lk.emu.moves_log[-1][1] == {"1": 12.0, "2": 34.0, "3": 56.0}
    stage.move_to_um([80, 80, 80])
    stage.halt()
    assert lk.emu.latched_error() == 0
    assert stage.wait_on_target(0.01) is True  # halted: on target where it stopped
    stop_calls = []
    stage.move_to_um([10, 10, 10])
    assert stage.wait_on_target(1.0, should_stop=lambda: stop_calls.append(1) or True) is False
    assert stop_calls == [1]
    stage.close()


def test_every_commanded_position_is_inside_limits(link):
    lk = link()
    stage = lk.stage()
    rng = np.random.default_rng(1)
    for target in rng.uniform(-20, 120, size=(40, 3)):
        try:
            stage.move_to_um(target)
        except ValueError:
            pass
    assert lk.emu.moves_log, "some moves must have been accepted"
    for _, targets in lk.emu.moves_log:
        assert all(0.0 <= v <= 100.0 for v in targets.values())


# -- every emulator error code surfaces as GCSError with that code ----------------------------
def _servo_off_move(ctrl):
    ctrl.axis_1.servo = False
    ctrl.axis_1.target = 10


ERROR_CASES = {
    1: lambda c: c.send("SVO 1 x"),
    2: lambda c: c.send("FOO 1 2"),
    5: _servo_off_move,
    7: lambda c: c.send("MOV 1 10 2 120"),
    8: lambda c: setattr(c.axis_1, "velocity", -1),
    10: lambda c: c.send("STP"),
    15: lambda c: c.send("MOV 9 10"),
    17: lambda c: c.send("SVO 1 2"),
    24: lambda c: c.send("MOV 1"),
    25: lambda c: c.send("MOV 1 abc"),
}


@pytest.mark.parametrize("code", sorted(ERROR_CASES))
def test_error_code_surfaces(link, code):
    lk = link()
    with pytest.raises(GCSError) as info:
        ERROR_CASES[code](lk.ctrl)
    assert info.value.code == code
    assert lk.emu.latched_error() == 0  # read and cleared by the driver
    assert lk.ctrl.syntax_version == "2.0"  # and the link is still in step


@pytest.mark.parametrize("query, code", [("FOO?", 2), ("POS? 9", 15), ("CSV? 1", 24)])
def test_failed_query_timeout_asks_err(link, query, code):
    lk = link()
    start = time.monotonic()
    with pytest.raises(GCSError) as info:
        lk.ctrl.query(query)
    assert (info.value.code, info.value.command) == (code, query)
    assert time.monotonic() - start < TIMEOUT_S + 0.5


def test_misconfigured_axis_query_surfaces_15(link):
    lk = link()
    ctrl = PIGCSController(lk.ctrl.adapter, axes=("1", "2", "4"))
    with pytest.raises(GCSError) as info:
        _ = ctrl.axis_4.position
    assert info.value.code == 15


# -- injected faults end in a clear exception within a bounded time ---------------------------
def _bounded(fn, bound_s):
    start = time.monotonic()
    with pytest.raises(GCSError) as info:
        fn()
    elapsed = time.monotonic() - start
    assert elapsed < bound_s, f"took {elapsed:.2f} s"
    return info.value


def test_fault_dropped_reply(link):
    lk = link()
    lk.ctrl.connect()
    lk.emu.faults.drop_reply = 1.0
    err = _bounded(lk.ctrl.positions, 2 * TIMEOUT_S + 0.5)
    assert isinstance(err, GCSTimeoutError) and err.command == "POS? 1 2 3"


def test_fault_garbled_reply(link):
    lk = link()
    lk.ctrl.connect()
    lk.emu.faults.garble = 1.0
    for _ in range(5):
        err = _bounded(lk.ctrl.positions, 2 * TIMEOUT_S + 0.5)
        assert isinstance(err, (GCSReplyError, GCSTimeoutError))


def test_fault_delayed_reply_beyond_timeout(link):
    lk = link()
    lk.ctrl.connect()
    lk.emu.faults.delay_s = 3 * TIMEOUT_S
    err = _bounded(lk.ctrl.positions, 2 * TIMEOUT_S + 0.5)
    assert isinstance(err, GCSTimeoutError)
    # recovery: once the late replies are in, the next exchange discards them first
    lk.emu.faults.delay_s = 0.0
    time.sleep(3 * TIMEOUT_S)
    lk.ctrl.move_all({"1": 42})
    assert lk.ctrl.targets(["1"]) == {"1": 42.0}


def test_fault_spurious_error(link):
    lk = link()
    stage = lk.stage()
    stage.limits_um()
    lk.emu.inject_error(307)
    err = _bounded(lambda: stage.move_to_um([1, 2, 3]), 0.5)
    assert err.code == 307 and err.text == "timeout while receiving command"


def test_fault_servo_switched_off(link):
    lk = link()
    stage = lk.stage()
    stage.limits_um()
    lk.emu.set_servo("2", False)
    err = _bounded(lambda: stage.move_to_um([1, 2, 3]), 0.5)
    assert err.code == 5
    assert lk.emu.target_um().tolist() == [50, 50, 50]
    assert stage.servo_on() is False


def test_fault_disconnect(link):
    lk = link()
    lk.ctrl.connect()
    lk.emu.faults.disconnect_after = 0
    err = _bounded(lk.ctrl.positions, 2 * TIMEOUT_S + 0.5)
    assert isinstance(err, (GCSConnectionError, GCSTimeoutError))
    err = _bounded(lk.ctrl.positions, 2 * TIMEOUT_S + 0.5)
    assert isinstance(err, (GCSConnectionError, GCSTimeoutError))


# -- pyvisa-py TCPIP SOCKET --------------------------------------------------------------------
def test_visa_tcpip_socket_transport():
    pytest.importorskip("pyvisa_py")  # the ``visa`` extra
    lk = Link("visa")
    try:
        ctrl = lk.ctrl
        assert ctrl.connect() == ("1", "2", "3")
        ctrl.move_all({"1": 10, "2": 20, "3": 30})
        assert ctrl.wait_until_on_target(1.0, sleep=lk.clock.sleep, monotonic=lk.clock.now)
        assert ctrl.ready() is True
        ctrl.stop_all()
        with pytest.raises(GCSError) as info:
            ctrl.query("POS? 9")
        assert info.value.code == 15
        assert ctrl.positions(["1"]) == pytest.approx({"1": 10}, abs=0.03)
    finally:
        lk.close()


def test_open_gcs_validates_arguments():
    with pytest.raises(ValueError, match="timeout_s"):
        open_gcs("socket://127.0.0.1:1", timeout_s=0)
    with pytest.raises(ValueError, match="address"):
        open_gcs("")


# -- RS-232 path: a pseudo-terminal stands in for /dev/ttyUSB0 -------------------------------
@pytest.fixture
def pty_emulator():
    tty = pytest.importorskip("tty")  # POSIX only
    if not hasattr(os, "openpty"):
        pytest.skip("no pseudo-terminals on this platform")
    clock = SimClock()
    emu = E727Emulator(clock)
    master, slave = os.openpty()
    tty.setraw(slave)
    stop = threading.Event()

    def pump():
        while not stop.is_set():
            ready, _, _ = select.select([master], [], [], 0.01)
            if ready:
                emu.feed(os.read(master, 4096))
            out = emu.take(-1, 0.0)
            if out:
                os.write(master, out)

    thread = threading.Thread(target=pump, daemon=True)
    thread.start()
    yield emu, os.ttyname(slave)
    stop.set()
    thread.join(timeout=1.0)
    os.close(master)
    os.close(slave)


@pytest.mark.parametrize("form", ["device", "visa"])
def test_serial_device_path_and_asrl_resource(pty_emulator, form):
    emu, path = pty_emulator
    if form == "device":
        ctrl = open_gcs(path, timeout_s=TIMEOUT_S)
        assert ctrl.adapter.connection.baudrate == 115200
    else:
        pytest.importorskip("pyvisa_py")  # the ``visa`` extra
        ctrl = open_gcs(f"ASRL{path}::INSTR", timeout_s=TIMEOUT_S, visa_library="@py")
        assert ctrl.adapter.connection.baud_rate == 115200
    try:
        assert ctrl.connect() == ("1", "2", "3")
        assert ctrl.ready() is True
        ctrl.move_all({"1": 10, "2": 20, "3": 30})
        assert emu.target_um().tolist() == [10, 20, 30]
        with pytest.raises(GCSError) as info:
            ctrl.query("POS? 9")
        assert info.value.code == 15
    finally:
        ctrl.adapter.close()
