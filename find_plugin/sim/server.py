"""Loopback TCP servers for the emulators, and the ``find-plugin sim-server`` command.

Each :class:`EmulatorServer` serves ONE emulator on 127.0.0.1 (never another interface), one
client at a time like the E-727, whose second TCP client gets an empty answer. A second
simultaneous client is turned away within ``HANDOVER_S``, cleanly: the server logs one warning
naming both clients (logger ``find_plugin.sim.server``; ``find-plugin sim-server`` prints it on
stderr), sends nothing, and half-closes the connection: the client reads end-of-file at once
(not a reset, and never a hang), and what it sends is read and dropped until it hangs up, so it
never meets a reset either (PIPython, for one, sees the device's "empty answer": a read timeout,
GCS error -7). At most ``MAX_LINGERING`` such clients are kept; older ones are closed. Queueing
a second client instead would leave its commands unanswered until the first one leaves, which
looks like a hang. Once the first client has disconnected, the next one is served, with empty
input and output buffers.

Two background threads per client pump bytes socket -> ``emulator.feed`` (4096 bytes at a time)
and ``emulator.take`` -> socket, looking at the stop flag every ``_POLL_S`` and between chunks,
so :meth:`EmulatorServer.close` takes effect at once whatever a client streams. When the
emulator drops the link (an injected disconnect) the client socket is closed, as a cable pulled
out would do.
"""

from __future__ import annotations

import argparse
import errno
import logging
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
#: At most this many turned-away clients linger (half-closed, input dropped) at once; older ones
#: are closed.
MAX_LINGERING = 16

_log = logging.getLogger(__name__)


class PortInUseError(OSError):
    """The TCP port is already taken by another program (attribute ``port``)."""

    def __init__(self, message: str, port: int) -> None:
        super().__init__(errno.EADDRINUSE, message)
        self.port = port

    def __str__(self) -> str:
        return str(self.strerror)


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
        self._peer = ""  # host:port of the current client
        self._lingering: list[socket.socket] = []  # turned away, still connected
        self.clients_served = 0
        self.clients_refused = 0
        self._listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self._listener.bind((HOST, int(port)))
        except OSError as exc:
            self._listener.close()
            message = f"{self.name}: cannot listen on {HOST}:{port}"
            if exc.errno == errno.EADDRINUSE:
                raise PortInUseError(f"{message}: port {port} is in use", int(port)) from exc
            raise OSError(f"{message}: {exc}") from exc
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
        try:
            while not self._stop.is_set():
                self._drain_lingering()
                try:
                    conn, peer = self._listener.accept()
                except TimeoutError:
                    continue
                except OSError:
                    break
                self._serve(conn, f"{peer[0]}:{peer[1]}")
        finally:
            for conn in self._lingering:
                _close(conn)
            self._lingering.clear()

    def _serve(self, conn: socket.socket, peer: str) -> None:
        """Serve the new client ``conn`` (``peer`` = its host:port) or turn it away."""
        if getattr(self.emulator, "disconnected", False):
            self._turn_away(conn, peer, "the emulated link is down (an injected disconnect)")
            return
        busy = self._hand_over()
        if busy is not None:
            self._turn_away(conn, peer, busy)
            return
        with self._client_lock:
            self._client = conn
            self._peer = peer
        self.clients_served += 1
        _log.info("%s: client %s connected", self.name, peer)
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        _quick_ack(conn)
        conn.settimeout(_POLL_S)
        self.emulator.clear_output()  # no stale replies from a previous client,
        self.emulator.clear_input()  # nor the start of a line it did not finish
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

    def _turn_away(self, conn: socket.socket, peer: str, why: str) -> None:
        """Refuse ``conn`` cleanly: log why, send end-of-file at once, and keep it (its input
        read and dropped) until the client hangs up, so that it never meets a reset."""
        self.clients_refused += 1
        _log.warning("%s: turned away the client %s: %s", self.name, peer, why)
        try:
            conn.shutdown(socket.SHUT_WR)  # the client reads EOF: the device's empty answer
            conn.setblocking(False)
        except OSError:
            _close(conn)
            return
        self._lingering.append(conn)
        while len(self._lingering) > MAX_LINGERING:
            _close(self._lingering.pop(0))

    def _drain_lingering(self) -> None:
        """Drop what turned-away clients sent; close those that hung up."""
        keep = []
        for conn in self._lingering:
            if _drain(conn):
                keep.append(conn)
            else:
                _close(conn)
        self._lingering = keep

    def _hand_over(self) -> str | None:
        """Return None when no earlier client's thread is left (waiting up to ``HANDOVER_S`` for
        a client that is hanging up at this moment), else why the newcomer must be turned away:
        the earlier client's transmit thread must have exited before a new client is served, or
        it could take the new client's first reply."""
        deadline = time.monotonic() + HANDOVER_S
        done = self._done
        if done is not None and not done.wait(timeout=HANDOVER_S):
            return (f"it serves one client at a time, like the device, and {self._peer} is "
                    "connected; close that one first")
        for t in self._threads:
            t.join(timeout=max(0.0, deadline - time.monotonic()) + 2 * _POLL_S)
            if t.is_alive():
                return (f"the previous client {self._peer} has gone but its input is still "
                        "being handled; try again shortly")
        return None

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
            ending, peer = self._client is conn, self._peer
            if ending:
                self._client = None
        if ending:
            _log.info("%s: client %s disconnected", self.name, peer)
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


def _drain(sock: socket.socket, max_chunks: int = 64) -> bool:
    """Read and drop what a non-blocking ``sock`` has received (at most ``max_chunks`` reads of
    4096 bytes); return whether its peer may still send (False: EOF or an error)."""
    for _ in range(max_chunks):
        try:
            if not sock.recv(4096):
                return False
        except BlockingIOError:
            return True
        except OSError:
            return False
    return True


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


def _port_arg(text: str) -> int:
    """argparse type of a TCP port: 1-65535, or 0 for any free port."""
    try:
        port = int(text)
    except ValueError:
        port = -1
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(
            f"invalid port {text!r}: allowed 1-65535, or 0 for any free port")
    return port


def _seed_arg(text: str) -> int:
    """argparse type of a random seed: an integer >= 0 (numpy's rule)."""
    try:
        seed = int(text)
    except ValueError:
        seed = -1
    if seed < 0:
        raise argparse.ArgumentTypeError(f"invalid seed {text!r}: allowed an integer >= 0")
    return seed


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``sim-server`` options to ``parser``."""
    from .scenarios import scenario_names

    parser.add_argument("--gcs-port", type=_port_arg, default=50000, metavar="PORT",
                        help="TCP port of the E-727 emulator, 1-65535 (default 50000; 0: any "
                             "free port)")
    parser.add_argument("--counter-port", type=_port_arg, default=50001, metavar="PORT",
                        help="TCP port of the SR400 emulator, 1-65535 (default 50001; 0: any "
                             "free port)")
    parser.add_argument("--scenario", default="default", choices=scenario_names(),
                        help="simulated sample (default: default)")
    from .optics import DEFAULT_PSF, psf_names

    parser.add_argument("--psf", default=DEFAULT_PSF, metavar="NAME",
                        help="the PSF the sample is seen through: " + ", ".join(psf_names())
                             + f" (default {DEFAULT_PSF}: the scenario's Gaussian)")
    parser.add_argument("--seed", type=_seed_arg, default=0, metavar="SEED",
                        help="random seed, an integer >= 0 (default 0)")
    parser.add_argument("--realtime", action="store_true",
                        help="run the simulation in real time (default: simulated time)")


def run(args: argparse.Namespace, stop: threading.Event | None = None) -> int:
    """Run ``find-plugin sim-server``: print one line per listening port, serve until
    interrupted (KeyboardInterrupt, or ``stop`` set), then close cleanly; returns 0, or 2 after
    one line on stderr when a port cannot be opened. Connections and turned-away clients are
    logged on stderr."""
    from .microscope import SimulatedMicroscope

    if args.gcs_port and args.gcs_port == args.counter_port:
        print(f"find-plugin sim-server: --gcs-port and --counter-port are both {args.gcs_port}; "
              "give them different ports", file=sys.stderr)
        return 2
    try:  # an unknown --psf, or one that needs the missing psf extra: one line
        microscope = SimulatedMicroscope(args.scenario, seed=args.seed, realtime=args.realtime,
                                         psf=getattr(args, "psf", None))
    except ValueError as exc:
        print(f"find-plugin sim-server: --psf: {exc}", file=sys.stderr)
        return 2
    try:
        servers = serve_microscope(microscope, args.gcs_port, args.counter_port)
    except PortInUseError as exc:
        flag = "--gcs-port" if exc.port == args.gcs_port else "--counter-port"
        print(f"find-plugin sim-server: port {exc.port} is in use; pick another with {flag}",
              file=sys.stderr)
        return 2
    except OSError as exc:  # e.g. no permission for that port: say so plainly, no traceback
        print(f"find-plugin sim-server: {exc}", file=sys.stderr)
        return 2
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("find-plugin sim-server: %(message)s"))
    level, propagate = _log.level, _log.propagate
    _log.addHandler(handler)
    _log.setLevel(logging.INFO)
    _log.propagate = False  # printed once, here, even when the root logger has handlers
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
        _log.removeHandler(handler)
        _log.setLevel(level)
        _log.propagate = propagate
    return 0
