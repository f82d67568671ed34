"""The backend registry: addresses by scheme, and a new counter backend in one module + one line.

The recipe of docs/architecture.md, proved here: a small counter backend defined in this file
(it counts photons straight from a simulated sample, no wire protocol), registered by scheme,
runs a focus through the command line's own code path against the E-727 emulator over TCP.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from find_plugin import cli
from find_plugin.hardware import HardwareError, check_address
from find_plugin.instruments import backends
from find_plugin.instruments.errors import OpenFailed
from find_plugin.loops import columns as C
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


def test_a_new_counter_backend_runs_a_focus_through_the_command_line(sample_backend, tmp_path,
                                                                     capsys):
    microscope, server, made = sample_backend
    code = cli.main(["focus", "--stage", server.url, "--counter", "sample://nv0",
                     "--output", str(tmp_path / "focus.csv"), "--quiet"])
    out = capsys.readouterr().out
    assert code == 0, out
    assert "focus ended focused" in out
    assert made and made[0].calls >= 3  # the photons came through the new backend
    lines = (tmp_path / "focus.csv").read_text().splitlines()
    header = next(ln for ln in lines if not ln.startswith("#")).split(",")
    last = dict(zip(header, lines[-1].split(","), strict=True))
    truth = microscope.true_emitter_position_um(0)
    final = np.array([float(last[C.X]), float(last[C.Y]), float(last[C.Z])])
    assert np.linalg.norm((final - truth) / microscope.sample.emitters[0].sigma_um) < 0.6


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
