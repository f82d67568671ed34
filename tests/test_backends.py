"""The backend registry: addresses by scheme, checked before anything opens, and one-line
open failures. (The recipe of docs/architecture.md, a new counter backend from another
distribution focusing through the command line, is tests/test_recipes.py.)"""

from __future__ import annotations

import time

import numpy as np
import pytest

from find_plugin.hardware import HardwareError, check_address
from find_plugin.instruments import backends
from find_plugin.instruments.errors import OpenFailed
from find_plugin.sim.microscope import SimulatedMicroscope
from find_plugin.sim.server import EmulatorServer


class SampleCounter:
    """A Counter that integrates the photons of a simulated sample at the stage's true focus."""

    def __init__(self, microscope: SimulatedMicroscope) -> None:
        self.microscope = microscope
        self.calls = 0

    def achieved_dwell_s(self, dwell_s: float) -> float:
        return float(dwell_s)

    def counts(self, dwell_s: float) -> int:
        self.calls += 1
        t0 = self.microscope.clock.now()
        time.sleep(dwell_s)
        return int(self.microscope._photons(t0, dwell_s))

    def rate_cps(self, dwell_s: float) -> float:
        return self.counts(dwell_s) / dwell_s

    def trace_cps(self, n_periods: int, dwell_s: float) -> np.ndarray:
        return np.array([self.rate_cps(dwell_s) for _ in range(int(n_periods))])

    def close(self) -> None:
        pass


@pytest.fixture
def sample_backend():
    """A microscope on real time behind a TCP E-727 emulator, and the 'sample' scheme."""
    microscope = SimulatedMicroscope("default", seed=2, realtime=True)
    server = EmulatorServer(microscope.stage_emulator, port=0)
    made: list[SampleCounter] = []

    def open_sample_counter(address: str, *, timeout_s: float, wrap_link=None) -> SampleCounter:
        made.append(SampleCounter(microscope))
        return made[-1]

    backends.register_counter("sample", open_sample_counter, "photons from a simulated sample")
    try:
        yield microscope, server, made
    finally:
        backends.unregister("counter", "sample")
        server.close()


def test_a_scheme_is_any_rfc_3986_scheme():
    """``ni-daqmx`` (a hyphen), ``x+y.z``: schemes as ``transport.address_kind`` reads them;
    the recipe's focus through the command line with a new backend is tests/test_recipes.py."""
    try:
        backend = backends.register_counter("ni-daqmx", "nidaq:open", "NI-DAQmx counter")
        assert backends.backend_for("counter", "ni-daqmx://Dev1/ctr0") is backend
        assert "ni-daqmx" in backends.schemes("counter")
        backends.register_stage("x+y.z", "xyz:open", "a stage")
        assert backends.backend_for("stage", "X+Y.Z://a").scheme == "x+y.z"
    finally:
        backends.unregister("counter", "ni-daqmx")
        backends.unregister("stage", "x+y.z")
    for bad in ("1daq", "ni daq", "ni_daq", ""):
        with pytest.raises(ValueError, match="scheme must be a letter"):
            backends.register_counter(bad, "nidaq:open", "refused")
    with pytest.raises(ValueError, match="role must be one of stage, counter"):
        backends._register("laser", "ni-daqmx", "nidaq:open", "refused")


def test_installed_backends_are_registered_by_role_and_scheme_without_an_import(caplog):
    from importlib import metadata

    group = backends.ENTRY_POINT_GROUP
    try:
        backends._add_entry_point(metadata.EntryPoint("counter.tc-x", "no_such_mod:open", group))
        backends._add_entry_point(metadata.EntryPoint("laser.tc-x", "no_such_mod:open", group))
        backends._add_entry_point(metadata.EntryPoint("stage.socket", "no_such_mod:open", group))
        backend = backends.backend_for("counter", "tc-x://a")
        assert backend.opener == "no_such_mod:open"  # a string: imported only when opened
        assert "tc-x" not in backends.schemes("stage")
        assert backends.backend_for("stage", "socket://h:1").opener != "no_such_mod:open"
        assert "name it <role>.<scheme>" in caplog.text and "already registered" in caplog.text
    finally:
        backends.unregister("counter", "tc-x")


def test_addresses_are_checked_by_scheme_before_anything_opens(sample_backend):
    assert check_address("--counter", "sample://x", "counter") == "sample://x"
    with pytest.raises(HardwareError, match="--stage 'sample://x': no stage backend for sample"):
        check_address("--stage", "sample://x", "stage")
    with pytest.raises(HardwareError, match="is not 'simulated', a pyserial URL"):
        check_address("--stage", "192.168.0.5", "stage")
    assert backends.backend_for("stage", "/dev/ttyUSB0").scheme == "serial"
    assert backends.backend_for("counter", "GPIB0::23::INSTR").scheme == "visa"
    assert set(backends.schemes("stage")) >= {"socket", "serial", "visa"}


def test_nothing_listening_is_one_line_with_the_cause():
    with pytest.raises(OpenFailed, match="connection refused at socket://127.0.0.1:9"):
        backends.open_stage("socket://127.0.0.1:9", timeout_s=0.5)
    with pytest.raises(OpenFailed, match="no such serial port /dev/ttyUSB_does_not_exist"):
        backends.open_counter("/dev/ttyUSB_does_not_exist")


def test_stage_and_counter_swapped_are_named(sample_backend):
    """The counter opener on the E-727's port: not an SR400 (no valid reply to SS)."""
    _, server, _ = sample_backend
    with pytest.raises(OpenFailed, match="not an SR400"):
        backends.open_counter(server.url, timeout_s=0.2)
