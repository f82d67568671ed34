"""An in-process PyMeasure adapter that connects an Instrument to a :class:`ByteEmulator`.

No sockets: ``write`` feeds the emulator, ``read`` takes its reply bytes. The semantics mirror
:class:`pymeasure.adapters.SerialAdapter` (``write_termination`` appended on write,
``read_termination`` stripped from ``read``; ``read_bytes(count, break_on_termchar)``), with
two deliberate differences that make faults visible instead of silent:

* a read that is not complete within ``timeout_s`` (s, real time) raises
  :class:`EmulatorTimeoutError` (a :class:`TimeoutError`) carrying the partial bytes, where
  pyserial would return them silently;
* ``read_bytes(-1)`` without a termination returns what is pending as soon as anything is
  (waiting at most ``timeout_s`` for the first byte), instead of always waiting for the timeout.

Bytes are text as latin-1 (the GCS controllers' cp1252 bytes survive unchanged).
"""

from __future__ import annotations

import logging
import threading
import time

from pymeasure.adapters import Adapter

from .emulator import ByteEmulator

ENCODING = "latin-1"


class EmulatorTimeoutError(TimeoutError):
    """A read from an emulator did not complete in time; ``partial`` holds the bytes received."""

    def __init__(self, message: str, partial: bytes = b"", timeout_s: float = 0.0) -> None:
        super().__init__(message)
        self.partial = partial
        self.timeout_s = timeout_s


class EmulatorDisconnectedError(ConnectionError):
    """The emulator dropped the link (an injected disconnect) or the adapter was closed."""


class _EmulatorConnection:
    """The adapter's ``connection`` object: the emulator plus an open/closed flag."""

    def __init__(self, emulator: ByteEmulator) -> None:
        self.emulator = emulator
        self.is_open = True

    def close(self) -> None:
        self.is_open = False


class EmulatorAdapter(Adapter):
    """PyMeasure adapter talking to ``emulator`` in process.

    :param emulator: the device emulator (anything with ``feed(bytes)`` and
        ``take(max_bytes, timeout_s)``).
    :param timeout_s: read timeout in s (real time); a read never blocks longer.
    :param read_termination: string ending a reply (None or "": no framing, ``read`` returns
        what is pending). Instruments constructed with an adapter object may also set the
        attribute ``read_termination`` on the adapter.
    :param write_termination: string appended by ``write``.
    """

    def __init__(
        self,
        emulator: ByteEmulator,
        timeout_s: float = 1.0,
        read_termination: str | None = None,
        write_termination: str = "",
        log: logging.Logger | None = None,
    ) -> None:
        super().__init__(log=log)
        if not timeout_s >= 0:
            raise ValueError(f"timeout_s must be >= 0 s, got {timeout_s!r}")
        self.emulator = emulator
        self.connection = _EmulatorConnection(emulator)
        self.timeout_s = float(timeout_s)
        self.read_termination = read_termination or ""
        self.write_termination = write_termination
        self._rx = bytearray()  # bytes taken from the emulator but not yet returned
        self._lock = threading.RLock()

    # -- helpers -------------------------------------------------------------------------
    def _check_link(self) -> None:
        if not self.connection.is_open:
            raise EmulatorDisconnectedError("the emulator adapter is closed")
        if getattr(self.emulator, "disconnected", False) and not self._rx:
            raise EmulatorDisconnectedError(
                f"{type(self.emulator).__name__} dropped the connection")

    def _frame_end(self, count: int, terminator: bytes) -> int:
        """Return the length of a complete read in ``_rx``, or -1 while incomplete."""
        if terminator:
            idx = self._rx.find(terminator)
            if idx >= 0:
                end = idx + len(terminator)
                return min(end, count) if count > 0 else end
            return count if 0 < count <= len(self._rx) else -1
        if count >= 0:
            return count if len(self._rx) >= count else -1
        return len(self._rx) if self._rx else -1

    # -- Adapter interface ---------------------------------------------------------------
    def _write(self, command: str, **kwargs) -> None:
        """Write ``command`` plus ``write_termination`` (latin-1)."""
        self._write_bytes((command + self.write_termination).encode(ENCODING), **kwargs)

    def _write_bytes(self, content: bytes, **kwargs) -> None:
        """Write raw bytes to the emulator."""
        with self._lock:
            if not self.connection.is_open:
                raise EmulatorDisconnectedError("the emulator adapter is closed")
            if getattr(self.emulator, "disconnected", False):
                raise EmulatorDisconnectedError(
                    f"{type(self.emulator).__name__} dropped the connection")
            self.emulator.feed(bytes(content))

    def _read(self, **kwargs) -> str:
        """Read up to and excluding ``read_termination`` (or everything pending when none)."""
        term = self.read_termination
        data = self._read_bytes(-1, break_on_termchar=True, **kwargs).decode(ENCODING)
        return data.removesuffix(term) if term else data

    def _read_bytes(self, count: int, break_on_termchar: bool, **kwargs) -> bytes:
        """Read ``count`` bytes (-1: whatever is pending, at least one byte), stopping after the
        termination when ``break_on_termchar``; raise :class:`EmulatorTimeoutError` when this is
        not complete within ``timeout_s``."""
        if count == 0:
            return b""
        terminator = (self.read_termination.encode(ENCODING)
                      if break_on_termchar and self.read_termination else b"")
        with self._lock:
            deadline = time.monotonic() + self.timeout_s
            while True:
                end = self._frame_end(count, terminator)
                if end >= 0:
                    if count < 0 and not terminator:  # also collect what is already queued
                        self._rx.extend(self.emulator.take(-1, 0.0))
                        end = len(self._rx)
                    data = bytes(self._rx[:end])
                    del self._rx[:end]
                    return data
                self._check_link()
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    partial = bytes(self._rx)
                    self._rx.clear()
                    what = (f"termination {self.read_termination!r}" if terminator
                            else f"{count} bytes" if count > 0 else "a reply")
                    raise EmulatorTimeoutError(
                        f"no complete reply from {type(self.emulator).__name__} within "
                        f"{self.timeout_s:g} s (waiting for {what}; got {partial!r})",
                        partial, self.timeout_s)
                self._rx.extend(self.emulator.take(-1, remaining))

    def flush_read_buffer(self) -> None:
        """Flush and discard pending reply bytes (the adapter's and the emulator's)."""
        with self._lock:
            self._rx.clear()
            self.emulator.clear_output()

    def __repr__(self) -> str:
        return f"<EmulatorAdapter({type(self.emulator).__name__})>"
