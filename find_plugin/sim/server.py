"""Loopback TCP servers for the emulators, and the ``find-plugin sim-server`` command.

Each :class:`EmulatorServer` serves ONE emulator on 127.0.0.1 (never another interface), one
client at a time like the E-727: a second simultaneous client is accepted and closed at once,
so it reads nothing. Two background threads pump bytes socket -> ``emulator.feed`` and
``emulator.take`` -> socket. When the emulator drops the link (an injected disconnect) the
client socket is closed, as a cable pulled out would do.
"""

from __future__ import annotations

import argparse
import socket
import sys
import threading
import time
from typing import TYPE_CHECKING

from .emulator import ByteEmulator

if TYPE_CHECKING:
    from .microscope import SimulatedMicroscope

HOST = "127.0.0.1"
_POLL_S = 0.05  # how often blocked threads look at the stop flag (s)
#: How long a new client waits for a previous one that is hanging up right now (s).
HANDOVER_S = 0.2


class EmulatorServer:
    """Serve ``emulator`` on 127.0.0.1:``port`` (0: a free port, see :attr:`port`).

    Starts listening at construction. Use as a context manager or call :meth:`close`, which
    returns within about 1 s.
    """

    def __init__(self, emulator: ByteEmulator, port: int = 0, name: str | None = None) -> None:
        if not 0 <= int(port) <= 65535:
            raise ValueError(f"port must be in 0..65535, got {port!r}")
        self.emulator = emulator
        self.name = name or type(emulator).__name__
        self._stop = threading.Event()
        self._client: socket.socket | None = None
        self._client_lock = threading.Lock()
        self._threads: list[threading.Thread] = []
        self._done: threading.Event | None = None  # the current client's stop flag
        self.clients_served = 0
        self.clients_refused = 0
        self._listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self._listener.bind((HOST, int(port)))
        except OSError as exc:
            self._listener.close()
            raise OSError(f"{self.name}: cannot listen on {HOST}:{port}: {exc}") from exc
        self._listener.listen(2)
        self._listener.settimeout(_POLL_S)
        self.port: int = self._listener.getsockname()[1]
        self.host = HOST
        self._accept_thread = threading.Thread(
            target=self._accept_loop, name=f"{self.name}-accept", daemon=True)
        self._accept_thread.start()

    @property
    def address(self) -> str:
        """Get ``host:port`` the server listens on."""
        return f"{self.host}:{self.port}"

    @property
    def url(self) -> str:
        """Get the pyserial URL of this server (``socket://127.0.0.1:PORT``)."""
        return f"socket://{self.host}:{self.port}"

    @property
    def has_client(self) -> bool:
        """Get whether a client is connected now."""
        return self._client is not None

    # -- threads -------------------------------------------------------------------------
    def _accept_loop(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self._listener.accept()
            except TimeoutError:
                continue
            except OSError:
                break
            if getattr(self.emulator, "disconnected", False) or not self._hand_over():
                self.clients_refused += 1  # one client at a time: the second one gets nothing
                _close(conn)
                continue
            with self._client_lock:
                self._client = conn
            self.clients_served += 1
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            _quick_ack(conn)
            conn.settimeout(_POLL_S)
            self.emulator.clear_output()  # no stale replies from a previous client
            done = threading.Event()  # this client's own stop flag
            threads = [
                threading.Thread(target=self._rx_loop, args=(conn, done),
                                 name=f"{self.name}-rx", daemon=True),
                threading.Thread(target=self._tx_loop, args=(conn, done),
                                 name=f"{self.name}-tx", daemon=True),
            ]
            self._threads = threads
            self._done = done
            for t in threads:
                t.start()

    def _hand_over(self) -> bool:
        """Return True when no earlier client's thread is left (waiting for a client that is
        hanging up at this moment up to ``HANDOVER_S``): its transmit thread must have exited
        before a new client is served, or it could take the new client's first reply."""
        deadline = time.monotonic() + HANDOVER_S
        done = self._done
        if done is not None and not done.wait(timeout=HANDOVER_S):
            return False  # still a live client: refuse the newcomer
        for t in self._threads:
            t.join(timeout=max(0.0, deadline - time.monotonic()) + 2 * _POLL_S)
            if t.is_alive():
                return False
        return True

    def drop_client(self) -> bool:
        """Close the current client's connection from the server side (a network glitch; the
        emulator keeps its state and new clients are accepted). Returns whether one was open."""
        with self._client_lock:
            client, done = self._client, self._done
        if client is None:
            return False
        if done is not None:
            done.set()
        _close(client)
        return True

    def _rx_loop(self, conn: socket.socket, done: threading.Event) -> None:
        try:
            while not (self._stop.is_set() or done.is_set()):
                try:
                    data = conn.recv(4096)
                except TimeoutError:
                    continue
                except OSError:
                    break
                if not data:  # the client hung up
                    break
                _quick_ack(conn)
                if done.is_set():
                    break
                self.emulator.feed(data)
        finally:
            self._end_client(conn, done)

    def _tx_loop(self, conn: socket.socket, done: threading.Event) -> None:
        try:
            while not (self._stop.is_set() or done.is_set()):
                if getattr(self.emulator, "disconnected", False):
                    break
                data = self.emulator.take(-1, _POLL_S)
                if data:
                    try:
                        conn.sendall(data)
                    except OSError:
                        break
        finally:
            self._end_client(conn, done)

    def _end_client(self, conn: socket.socket, done: threading.Event) -> None:
        done.set()
        with self._client_lock:
            if self._client is conn:
                self._client = None
        _close(conn)

    # -- lifetime ------------------------------------------------------------------------
    def close(self) -> None:
        """Stop serving: close the client and the listening socket, join the threads (<~1 s)."""
        self._stop.set()
        _close(self._listener)
        with self._client_lock:
            client = self._client
        if client is not None:
            _close(client)
        deadline = time.monotonic() + 1.0
        for t in [self._accept_thread, *self._threads]:
            t.join(timeout=max(0.0, deadline - time.monotonic()))

    def __enter__(self) -> EmulatorServer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"<EmulatorServer {self.name} on {self.address}>"


def _quick_ack(sock: socket.socket) -> None:
    """Acknowledge received segments at once (Linux TCP_QUICKACK; it has to be re-armed after
    every receive). Without it, a client that writes two short commands back to back (``MOV``
    then ``ERR?``) waits ~40 ms for its second segment: Nagle on the client meets delayed ACK
    here. An embedded controller's stack does not delay its ACKs like this."""
    quickack = getattr(socket, "TCP_QUICKACK", None)
    if quickack is not None:
        try:
            sock.setsockopt(socket.IPPROTO_TCP, quickack, 1)
        except OSError:
            pass


def _close(sock: socket.socket) -> None:
    try:
        sock.shutdown(socket.SHUT_RDWR)
    except OSError:
        pass
    try:
        sock.close()
    except OSError:
        pass


# -- the simulated microscope on two ports -----------------------------------------------------
STAGE_BANNER = "E-727 (GCS 2.0) emulator"
COUNTER_BANNER = "SR400 emulator"


def serve_microscope(
    microscope: SimulatedMicroscope, gcs_port: int = 50000, counter_port: int = 50001
) -> tuple[EmulatorServer, EmulatorServer]:
    """Serve the microscope's stage emulator on ``gcs_port`` and its counter emulator on
    ``counter_port`` (127.0.0.1; 0 picks free ports). Returns the two running servers
    (stage, counter); close both when done."""
    stage = EmulatorServer(microscope.stage_emulator, gcs_port, name=STAGE_BANNER)
    try:
        counter = EmulatorServer(microscope.counter_emulator, counter_port, name=COUNTER_BANNER)
    except Exception:
        stage.close()
        raise
    return stage, counter


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``sim-server`` options to ``parser``."""
    from .scenarios import scenario_names

    parser.add_argument("--gcs-port", type=int, default=50000,
                        help="TCP port of the E-727 emulator (default 50000; 0: any free port)")
    parser.add_argument("--counter-port", type=int, default=50001,
                        help="TCP port of the SR400 emulator (default 50001; 0: any free port)")
    parser.add_argument("--scenario", default="default", choices=scenario_names(),
                        help="simulated sample (default: default)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--realtime", action="store_true",
                        help="run the simulation in real time (default: simulated time)")


def run(args: argparse.Namespace, stop: threading.Event | None = None) -> int:
    """Run ``find-plugin sim-server``: print one line per listening port, serve until
    interrupted (KeyboardInterrupt, or ``stop`` set), then close cleanly; returns 0 (2 when a
    port cannot be opened)."""
    from .microscope import SimulatedMicroscope

    microscope = SimulatedMicroscope(args.scenario, seed=args.seed, realtime=args.realtime)
    try:
        servers = serve_microscope(microscope, args.gcs_port, args.counter_port)
    except OSError as exc:  # e.g. the port is taken: say so plainly, no traceback
        print(f"find-plugin sim-server: {exc}", file=sys.stderr)
        return 2
    try:
        for server in servers:
            print(f"{server.name} listening on {server.address}", flush=True)
        while not (stop is not None and stop.is_set()):
            time.sleep(0.2)
    except KeyboardInterrupt:
        pass
    finally:
        for server in servers:
            server.close()
    return 0
