"""The emulators driven by clients that are not ours, over a real loopback socket.

- PI's own Python library, PIPython (``pipython``: PISocket + GCSMessages + GCSCommands), talks
  GCS 2.0 to the E-727 emulator exactly as it talks to a controller on port 50000.
- pyvisa-py with a raw ``TCPIP::127.0.0.1::PORT::SOCKET`` resource sends the SR400 counting
  sequence of its manual by hand (no driver of ours involved).

Both clients come with the optional ``interop`` extra; each test skips cleanly without its
client (``pip install -e ".[test]"`` alone runs the rest of the suite).
"""

import time

import numpy as np
import pytest

from find_plugin.sim.clock import SimClock
from find_plugin.sim.e727 import E727Emulator
from find_plugin.sim.server import EmulatorServer
from find_plugin.sim.sr400 import SR400Emulator


@pytest.fixture
def pipython():
    """PI's PIPython (the optional ``interop`` extra: PI's licence); the test skips without."""
    return pytest.importorskip("pipython")


@pytest.fixture
def pi_device(pipython):
    from pipython.pidevice.gcscommands import GCSCommands
    from pipython.pidevice.gcsmessages import GCSMessages
    from pipython.pidevice.interfaces.pisocket import PISocket

    emulator = E727Emulator(SimClock(), seed=1)
    with EmulatorServer(emulator) as server:
        with PISocket(host="127.0.0.1", port=server.port) as gateway:
            messages = GCSMessages(gateway)
            messages.timeout = 500  # ms
            # as a context manager, GCSCommands unregisters its (class-level) gateway callback
            with GCSCommands(messages) as device:
                yield device, emulator


def test_pipython_identifies_and_reads_the_axes(pi_device):
    dev, _ = pi_device
    assert "E-727" in dev.qIDN()
    assert dev.qCSV() == 2.0
    assert dev.qSAI() == ["1", "2", "3"]
    assert dict(dev.qCST()) == {"1": "P-561.3CD", "2": "P-561.3CD", "3": "P-561.3CD"}
    assert all(dev.qSVO().values())
    assert dict(dev.qTMN()) == {"1": 0.0, "2": 0.0, "3": 0.0}
    assert dict(dev.qTMX()) == {"1": 100.0, "2": 100.0, "3": 100.0}


def test_pipython_moves_waits_and_reads_back(pi_device):
    dev, emulator = pi_device
    dev.MOV({"1": 51.0, "2": 49.5, "3": 50.2})
    deadline = time.monotonic() + 5
    while not all(dev.qONT().values()):
        assert time.monotonic() < deadline
    assert dict(dev.qMOV()) == {"1": 51.0, "2": 49.5, "3": 50.2}
    pos = dev.qPOS()
    np.testing.assert_allclose([pos["1"], pos["2"], pos["3"]], [51.0, 49.5, 50.2], atol=0.03)
    assert not any(dev.IsMoving().values())
    assert dev.IsControllerReady() is True


def test_pipython_sees_the_controller_errors(pi_device, pipython):
    dev, emulator = pi_device
    with pytest.raises(pipython.GCSError) as err:
        dev.MOV("1", 150.0)  # outside TMX: all-or-nothing, nothing moves
    assert err.value.val == 7
    assert dev.qMOV()["1"] == pytest.approx(50.0)
    with pytest.raises(pipython.GCSError) as err:
        dev.HLT()
    assert err.value.val == 10
    dev.SVO("1", False)
    with pytest.raises(pipython.GCSError) as err:
        dev.MOV("1", 20.0)
    assert err.value.val == 5
    dev.SVO("1", True)
    assert dev.qERR() == 0


def test_pyvisa_raw_session_counts_on_the_sr400_emulator():
    pyvisa = pytest.importorskip("pyvisa")
    pytest.importorskip("pyvisa_py")  # the ``visa`` / ``interop`` extra
    clock = SimClock()
    rng = np.random.default_rng(4)
    emulator = SR400Emulator(clock, lambda t0, dt: int(rng.poisson(50e3 * dt)))
    with EmulatorServer(emulator) as server:
        rm = pyvisa.ResourceManager("@py")
        inst = rm.open_resource(f"TCPIP::127.0.0.1::{server.port}::SOCKET",
                                read_termination="\r", write_termination="\r", timeout=1000)
        try:
            for command in ("SW0", "CM0", "CI0,1", "CI2,0", "CP2,1E5", "NP1", "NE0"):
                inst.write(command)
            assert int(inst.query("SS")) & 0x80 == 0  # no command error
            assert inst.query("CP2") in ("1E5", "1E+5", "100000")
            counts = []
            for _ in range(20):
                inst.write("CR")
                inst.write("CS")
                while not int(inst.query("SS")) & 0x02:
                    pass
                counts.append(int(inst.query("QA")))
            # 50 kcps for 10 ms: Poisson(500); mean within 4 standard errors
            assert abs(np.mean(counts) - 500) < 4 * np.sqrt(500 / 20)
            inst.write("XX")  # not a command: no reply, status bit 7
            assert int(inst.query("SS")) & 0x80
        finally:
            inst.close()
            rm.close()
