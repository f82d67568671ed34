"""Transports: the one place that parses addresses, opens links and re-opens lost ones.

Address forms (:func:`address_kind`):

- ``socket://host:port`` (any pyserial URL with ``://``): a TCP link through pyserial, with
  Nagle's algorithm switched off (a set command and its error check are two small writes
  without a reply in between; with Nagle the second waits ~40 ms for a delayed ACK);
- ``/dev/ttyUSB0``, ``COM3``: an RS-232 port through pyserial;
- ``TCPIP::host::port::SOCKET``, ``ASRL/dev/ttyUSB0::INSTR``, ``GPIB0::23::INSTR``: a VISA
  resource (needs pyvisa-py, the ``visa`` extra, or a vendor VISA);
- ``<scheme>://...`` with a scheme a backend registered (:mod:`~.backends`).

:class:`Link` is the transport-level recovery (flush, drain late bytes, re-open a lost TCP
link). Errors while opening become :class:`~.errors.OpenFailed` with the cause in one line.
Times in s.
"""

from __future__ import annotations

import errno
import importlib.util
import logging
import re
import socket
import time
from collections.abc import Callable
from typing import Any

import serial

from .errors import LinkLost, OpenFailed

log = logging.getLogger(__name__)

_SERIAL_PORT = re.compile(r"^(/dev/\S+|COM\d+)$", re.IGNORECASE)
_URL = re.compile(r"^([a-z][a-z0-9+.-]*)://\S+$", re.IGNORECASE)
_VISA = re.compile(r"^(ASRL|TCPIP|GPIB|USB)\S*::\S+$", re.IGNORECASE)

#: Wraps a freshly opened byte link (a pyserial port, or an emulator's feed/take link) before a
#: driver sees it; used to inject faults between a driver and its device (the soak benchmark).
LinkWrapper = Callable[[Any], Any]


#: The accepted address forms, for messages.
ADDRESS_FORMS = ("a pyserial URL ('socket://host:port'), a serial port ('/dev/ttyUSB0', 'COM3') "
                 "or a VISA resource ('TCPIP::192.168.0.5::50000::SOCKET')")


class AddressError(ValueError):
    """An address is not in any accepted form."""


def address_kind(address: str) -> str:
    """Return "serial", "visa" or the URL scheme ("socket", ...) of ``address``; AddressError
    naming the accepted forms otherwise."""
    text = address.strip() if isinstance(address, str) else ""
    if _SERIAL_PORT.match(text):
        return "serial"
    if _VISA.match(text):
        return "visa"
    match = _URL.match(text)
    if match:
        return match.group(1).lower()
    raise AddressError(f"{address!r} is not an address: use {ADDRESS_FORMS}")


def set_nodelay(sock: Any) -> None:
    """Switch Nagle's algorithm off on ``sock`` if it is a TCP socket (best effort)."""
    if isinstance(sock, socket.socket):
        try:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        except OSError as exc:  # not a TCP socket
            log.debug("TCP_NODELAY not set: %s", exc)


def set_nodelay_visa(adapter: Any) -> None:
    """Best effort: switch Nagle's algorithm off on a pyvisa-py TCPIP SOCKET session (pyvisa-py
    0.8 refuses VI_ATTR_TCPIP_NODELAY, so the session's socket is reached directly)."""
    connection = getattr(adapter, "connection", None)
    try:
        session = connection.visalib.sessions[connection.session]
        set_nodelay(getattr(session, "interface", None))
    except Exception:  # noqa: BLE001 - other VISA libraries: leave their defaults
        pass


def _open_failure(address: str, exc: BaseException, timeout_s: float) -> OpenFailed:
    """Return the one-line OpenFailed for an exception raised while opening ``address``."""
    cause = exc.__context__ if exc.__context__ is not None else exc
    code = getattr(exc, "errno", None) or getattr(cause, "errno", None)
    if isinstance(cause, ConnectionRefusedError) or code == errno.ECONNREFUSED:
        return OpenFailed(address, f"connection refused at {address}",
                          "is the device on, the address right, and no other program connected?")
    if isinstance(cause, socket.gaierror):
        return OpenFailed(address, f"cannot resolve the host of {address}",
                          "check the host name or use its IP address")
    if isinstance(cause, TimeoutError):
        return OpenFailed(address, f"no connection to {address} within {timeout_s:g} s",
                          "check the network and the device's IP address")
    if code == errno.ENOENT:
        return OpenFailed(address, f"no such serial port {address}",
                          "check the cable and the port name (ls /dev/tty*)")
    if code in (errno.EACCES, errno.EPERM):
        return OpenFailed(address, f"permission denied on {address}",
                          "add your user to the 'dialout' group, then log in again")
    if code == errno.EBUSY:
        return OpenFailed(address, f"{address} is busy", "close the program that holds it")
    text = " ".join(str(cause).split()) or type(cause).__name__
    return OpenFailed(address, f"cannot open {address}: {text}")


def open_serial(address: str, *, timeout_s: float, baudrate: int = 9600, bytesize: int = 8,
                parity: str = serial.PARITY_NONE, stopbits: float = serial.STOPBITS_ONE
                ) -> serial.SerialBase:
    """Open a pyserial link to ``address`` (a URL such as ``socket://host:port`` or a serial
    port with these settings); reads and writes time out after ``timeout_s`` s. Raises
    OpenFailed naming the cause."""
    kind = address_kind(address)
    try:
        if kind == "serial":
            return serial.serial_for_url(address, baudrate=baudrate, bytesize=bytesize,
                                         parity=parity, stopbits=stopbits, timeout=timeout_s,
                                         write_timeout=timeout_s)
        port = serial.serial_for_url(address, timeout=timeout_s, write_timeout=timeout_s)
    except (serial.SerialException, OSError, ValueError) as exc:
        raise _open_failure(address, exc, timeout_s) from exc
    set_nodelay(getattr(port, "_socket", None))
    return port


def peer_closed(adapter: Any) -> bool:
    """Return whether the far end of ``adapter``'s TCP link has closed it (end of file waiting
    to be read): a device that serves one client at a time turns a second one away like this.
    False for any other link (serial, VISA) or when that cannot be told."""
    connection = getattr(adapter, "connection", None)
    sock = getattr(connection, "_socket", None)
    if not isinstance(sock, socket.socket):
        return False
    try:
        return sock.recv(1, socket.MSG_PEEK | socket.MSG_DONTWAIT) == b""
    except BlockingIOError:
        return False
    except OSError:  # reset by the peer: closed as well
        return True


def busy_cause(address: str) -> str:
    """Return what a user is told when the device at ``address`` closed the link at once
    (:func:`peer_closed`)."""
    return (f"the device at {address} is busy: it closed the connection at once without "
            "answering (another program, or another find-plugin run, holds its link)")


BUSY_HINT = "it serves one client at a time: close that program or its connection first"


def require_visa() -> None:
    """Raise OpenFailed when no VISA implementation for Python (pyvisa-py) is installed."""
    if importlib.util.find_spec("pyvisa_py") is None:
        raise OpenFailed("VISA", "pyvisa-py is needed for VISA addresses",
                         "pip install 'find-plugin[visa]' (or use socket:// or /dev/tty...)")


def link_lost(exc: BaseException | None) -> bool:
    """Return whether ``exc`` (or an exception it was raised from) is a lost connection."""
    seen = 0
    while exc is not None and seen < 5:
        if isinstance(exc, LinkLost):
            return True
        if isinstance(exc, OSError) and not isinstance(exc, TimeoutError):
            return True
        exc = exc.__cause__ or exc.__context__
        seen += 1
    return False


class Link:
    """Transport-level recovery on a PyMeasure adapter: flush, drain late bytes, re-connect.

    Re-connecting is possible for a pyserial ``socket://`` connection (a SerialAdapter on a TCP
    link); other transports (RS-232, VISA, the in-process emulator adapter) report
    ``reconnectable`` False. ``flush_hook`` also drops a driver's own receive buffer.
    """

    def __init__(self, adapter: Any, drain_s: float = 0.05, connect_timeout_s: float = 0.5,
                 flush_hook: Callable[[], object] | None = None) -> None:
        self.adapter = adapter
        self.drain_s = float(drain_s)
        self.connect_timeout_s = float(connect_timeout_s)
        self.flush_hook = flush_hook
        self.reconnects = 0

    @property
    def url(self) -> str | None:
        """Get the ``socket://host:port`` URL of the connection, None when not a TCP link."""
        port = getattr(getattr(self.adapter, "connection", None), "portstr", None)
        return port if isinstance(port, str) and port.startswith("socket://") else None

    @property
    def reconnectable(self) -> bool:
        """Get whether :meth:`reconnect` can re-open this link."""
        return self.url is not None

    def restore(self, exc: BaseException, drain_s: float | None = None) -> list[str]:
        """Re-open the link if ``exc`` says it was lost (and it can be), then flush (waiting
        ``drain_s`` for late bytes; default the link's); return what was done, for the
        recovery report."""
        seen = []
        if link_lost(exc) and self.reconnectable:
            self.reconnect()
            seen.append(f"re-opened {self.url}")
        self.flush(drain_s)
        seen.append("flushed")
        return seen

    def flush(self, drain_s: float | None = None) -> None:
        """Drop pending input now, wait ``drain_s`` (default: the link's) for late bytes, and
        drop them too."""
        drain = self.drain_s if drain_s is None else float(drain_s)
        for k in range(2):
            if self.flush_hook is not None:
                self.flush_hook()
            try:
                self.adapter.flush_read_buffer()
            except Exception as exc:  # noqa: BLE001 - reported by the next exchange
                log.debug("flush_read_buffer failed: %s", exc)
            if k == 0 and drain > 0:
                time.sleep(drain)

    def reconnect(self) -> None:
        """Close the TCP connection and open a new one to the same address (at most
        ``connect_timeout_s`` to connect). Raises ConnectionError when that fails."""
        url = self.url
        if url is None:
            raise ConnectionError("this transport cannot be re-opened")
        conn = self.adapter.connection
        host, _, port = url[len("socket://"):].partition(":")
        old = getattr(conn, "_socket", None)
        if old is not None:
            try:
                old.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            old.close()
        try:
            sock = socket.create_connection((host, int(port.split("/")[0])),
                                            timeout=self.connect_timeout_s)
        except OSError as exc:
            conn._socket = None
            conn.is_open = False
            raise ConnectionError(f"could not re-open {url}: {exc}") from exc
        sock.setblocking(False)  # pyserial's socket:// handler works on a non-blocking socket
        set_nodelay(sock)
        conn._socket = sock
        conn.is_open = True
        self.reconnects += 1
        log.warning("re-opened the connection %s", url)
