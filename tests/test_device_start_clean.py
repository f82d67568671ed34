"""Devices start clean and failures say what they are.

Opening clears the state an earlier session left latched (the SR400's status and
command-error bits, the E-727's ``ERR?``) and says so; a device that closes the link at once
(another client holds it) is reported busy, not as a wrong device; a controller without the
three axes is refused naming ``--stage``, the axes found and the axes needed. Byte-exact with
``expected_protocol`` and over the emulators on loopback TCP.
"""

from __future__ import annotations

import logging
import socket
import time

import pytest
from pymeasure.test import expected_protocol

from find_plugin.cli.commands import FLAGS
from find_plugin.cli.errors import EXIT_BAD_INPUT, explain
from find_plugin.hardware import OpenError, open_hardware
from find_plugin.instruments.gcs_stage import clear_latched_error
from find_plugin.instruments.pi_gcs import PIGCSController
from find_plugin.instruments.sr400 import SR400
from find_plugin.sim.clock import SimClock
from find_plugin.sim.e727 import E727Emulator
from find_plugin.sim.microscope import SimulatedMicroscope
from find_plugin.sim.server import EmulatorServer, serve_microscope

STANDARD = [("CM0", None), ("SS", "0"), ("CI0,1", None), ("SS", "0"), ("CI2,0", None),
            ("SS", "0"), ("CP2,1E5", None), ("SS", "0"), ("NP1", None), ("SS", "0"),
            ("NE0", None), ("SS", "0")]


def test_sr400_connect_clears_a_latched_command_error(caplog):
    """A command error left by an earlier session (status 128) is read and cleared before
    SW0, so SW0 is not blamed for it; the warning says what was cleared."""
    with caplog.at_level(logging.WARNING), expected_protocol(
            SR400, [("", None), ("SS", "128"), ("SW0", None), ("SS", "0"), *STANDARD]) as inst:
        assert inst.connect(0.01) == pytest.approx(0.01)
    assert any("command error" in r.getMessage() and "earlier session" in r.getMessage()
               for r in caplog.records), caplog.text


def test_gcs_open_drains_a_latched_error(caplog):
    with caplog.at_level(logging.WARNING), expected_protocol(
            PIGCSController, [(b"ERR?\n", b"5\n")]) as ctrl:
        assert clear_latched_error(ctrl, "socket://x:1") == 5
    assert "cleared the error 5" in caplog.text
    with expected_protocol(PIGCSController, [(b"ERR?\n", b"0\n")]) as ctrl:
        assert clear_latched_error(ctrl, "socket://x:1") == 0


@pytest.fixture
def servers():
    microscope = SimulatedMicroscope("default", seed=1, realtime=True)
    stage, counter = serve_microscope(microscope, 0, 0)
    try:
        yield microscope, stage, counter
    finally:
        stage.close()
        counter.close()


def _line(exc: BaseException) -> str:
    problem = explain(exc, FLAGS)
    assert problem.code == EXIT_BAD_INPUT, problem
    return problem.line


def test_swapped_addresses_then_the_right_ones_open_at_once(servers, caplog):
    """The swapped run is refused; its junk left the SR400's command-error bit set; the
    corrected run opens at the first try (it did not before: a third try was needed)."""
    microscope, stage, counter = servers
    with pytest.raises(OpenError):
        open_hardware(counter.url, stage.url).close()
    time.sleep(0.1)
    with caplog.at_level(logging.WARNING):
        hw = open_hardware(stage.url, counter.url)
    try:
        assert hw.counter.rate_cps(0.01) >= 0
    finally:
        hw.close()


def test_a_busy_link_is_reported_busy(servers):
    microscope, stage, counter = servers
    holder = socket.create_connection(("127.0.0.1", stage.port))
    try:
        deadline = time.monotonic() + 2
        while not stage.has_client and time.monotonic() < deadline:
            time.sleep(0.01)
        with pytest.raises(OpenError) as info:
            open_hardware(stage.url, counter.url)
    finally:
        holder.close()
    line = _line(info.value)
    assert line.startswith("--stage") and "busy" in line, line
    assert "not a PI GCS controller" not in line, line


def test_a_controller_with_one_axis_names_stage_and_the_axes(servers):
    microscope, _, counter = servers
    single = E727Emulator(SimClock(), axes=("1",), limits_um=((0.0, 100.0),), start_um=(50.0,))
    with EmulatorServer(single, 0) as one:
        with pytest.raises(OpenError) as info:
            open_hardware(one.url, counter.url)
    line = _line(info.value)
    assert line.startswith("--stage"), line
    assert "1 axis (1)" in line and "needs 3" in line and "z on axis 3" in line, line
    assert "axis_map" not in line, line
