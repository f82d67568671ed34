"""Byte-stream base class shared by the device emulators.

An emulator is fed the bytes a host writes (``feed``) and hands back the bytes the device would
send (``take``). It knows nothing about transports: the in-process PyMeasure adapter
(:mod:`find_plugin.sim.adapter`) and the loopback TCP server (:mod:`find_plugin.sim.server`)
both drive it through these two calls, so drivers meet exactly the same bytes either way.
"""

from __future__ import annotations

import random
import re
import threading
import time
from collections import deque
from dataclasses import dataclass


@dataclass
class ByteFaults:
    """Byte-level faults injected into an emulator's replies, as a bad cable would.

    Probabilities are per reply; ``delay_s`` is real time before a reply becomes readable;
    ``disconnect_after`` drops the link after that many more commands (None: never).
    """

    drop_reply: float = 0.0
    garble: float = 0.0
    delay_s: float = 0.0
    disconnect_after: int | None = None
    seed: int | None = 0

    def __post_init__(self) -> None:
        for name in ("drop_reply", "garble"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{name} must be a probability in [0, 1], got {value!r}")
        if self.delay_s < 0:
            raise ValueError(f"delay_s must be >= 0 s, got {self.delay_s!r}")
        self.rng = random.Random(self.seed)


class ByteEmulator:
    """Base class: buffers input, splits it into commands, queues replies.

    :meth:`feed` appends the host's bytes to ``self._inbuf`` and calls :meth:`_handle_input`.
    The default :meth:`_handle_input` frames them as a device's input buffer would, in time
    linear in the number of bytes (each byte is scanned once):

    * a run of :attr:`terminators` ends a command line; the line (without terminator, never
      empty) goes to :meth:`_on_line`;
    * each of :attr:`control_bytes` is a complete command by itself and goes to
      :meth:`_on_control` at once, even in the middle of a line (it is not part of the line);
    * a line longer than :attr:`max_line_bytes` overflows the input buffer: what was received of
      it is discarded, :meth:`_on_overlong_line` is called once, and everything up to the next
      terminator is dropped. An over-long line is not recorded in :attr:`log`.

    Subclasses implement those hooks, call :meth:`_count_command` once per complete command and
    :meth:`_reply` with complete reply bytes; or they override :meth:`_handle_input` and consume
    ``self._inbuf`` themselves. Byte-level faults (:class:`ByteFaults`, attribute ``faults``) are
    applied in :meth:`_reply`. All public methods are thread-safe.
    """

    #: Bytes that end a command line.
    terminators: bytes = b"\n"
    #: Single bytes that are whole commands, acted on as soon as they arrive.
    control_bytes: bytes = b""
    #: Longest command line accepted (bytes, terminator excluded); a longer one is discarded.
    max_line_bytes: int = 1024

    def __init__(self) -> None:
        self._inbuf = bytearray()  # bytes fed and not framed yet
        self._line = bytearray()  # the command line being received (no terminator seen yet)
        self._discarding = False  # dropping the rest of an over-long line up to its terminator
        specials = b"[" + re.escape(self.terminators) + b"]+"
        if self.control_bytes:
            specials += b"|[" + re.escape(self.control_bytes) + b"]"
        self._specials = re.compile(specials)
        self._out: deque[bytes] = deque()
        self._lock = threading.RLock()
        self._ready = threading.Condition(self._lock)
        self.log: list[bytes] = []  # every complete command received, in order
        self.disconnected = False
        self.faults = ByteFaults()
        self._not_before = 0.0  # monotonic time before which queued replies stay hidden

    # -- host side -----------------------------------------------------------------------
    def feed(self, data: bytes) -> None:
        """Give the emulator bytes written by the host."""
        with self._lock:
            if self.disconnected:
                return
            self._inbuf.extend(data)
            self._handle_input()

    def take(self, max_bytes: int = -1, timeout_s: float = 0.0) -> bytes:
        """Return up to ``max_bytes`` (all when -1) of pending reply bytes, waiting at most
        ``timeout_s`` (s, real time) for some to appear; ``b""`` when none came."""
        deadline = time.monotonic() + timeout_s
        with self._ready:
            while True:
                visible = bool(self._out) and time.monotonic() >= self._not_before
                remaining = deadline - time.monotonic()
                if visible or remaining <= 0:
                    break
                if self._out:  # a delayed reply: wait until it becomes readable
                    remaining = min(remaining, self._not_before - time.monotonic())
                self._ready.wait(timeout=max(remaining, 1e-4))
            if not visible:
                return b""
            chunks = bytearray()
            while self._out and (max_bytes < 0 or len(chunks) < max_bytes):
                chunk = self._out.popleft()
                if max_bytes >= 0 and len(chunks) + len(chunk) > max_bytes:
                    cut = max_bytes - len(chunks)
                    chunks.extend(chunk[:cut])
                    self._out.appendleft(chunk[cut:])
                    break
                chunks.extend(chunk)
            return bytes(chunks)

    def pending(self) -> int:
        """Return the number of reply bytes waiting to be read."""
        with self._lock:
            return sum(len(c) for c in self._out)

    def clear_output(self) -> None:
        """Drop all pending reply bytes (as a host-side flush would)."""
        with self._lock:
            self._out.clear()

    def clear_input(self) -> None:
        """Forget input not acted on yet, the partial command line too (a new connection)."""
        with self._lock:
            self._inbuf.clear()
            self._line.clear()
            self._discarding = False

    # -- device side ---------------------------------------------------------------------
    def _count_command(self, command: bytes) -> None:
        """Record one complete host command (subclasses call this per command)."""
        self.log.append(bytes(command))
        faults = self.faults
        if faults.disconnect_after is not None:
            faults.disconnect_after -= 1
            if faults.disconnect_after < 0:
                self.disconnect()

    def disconnect(self) -> None:
        """Drop the link: pending replies are lost and further input is ignored."""
        with self._lock:
            self.disconnected = True
            self._out.clear()
            self.clear_input()

    def _reply(self, data: bytes) -> None:
        if not data or self.disconnected:
            return
        faults = self.faults
        if faults.drop_reply and faults.rng.random() < faults.drop_reply:
            return
        if faults.garble and faults.rng.random() < faults.garble:
            garbled = bytearray(data)
            i = faults.rng.randrange(len(garbled))
            garbled[i] = faults.rng.choice(b"#?%&!~\x00\xff")
            data = bytes(garbled)
        with self._ready:
            if faults.delay_s:
                self._not_before = time.monotonic() + faults.delay_s
            self._out.append(bytes(data))
            self._ready.notify_all()

    def _handle_input(self) -> None:
        """Frame the bytes in ``self._inbuf`` (see the class docstring) and empty it."""
        data = bytes(self._inbuf)
        self._inbuf.clear()
        pos = 0
        while pos < len(data) and not self.disconnected:
            special = self._specials.search(data, pos)
            end = len(data) if special is None else special.start()
            if not self._discarding:
                if len(self._line) + end - pos > self.max_line_bytes:
                    self._line.clear()
                    self._discarding = True
                    self._on_overlong_line()
                else:
                    self._line += data[pos:end]
            if special is None:
                return
            pos = special.end()
            if data[end] in self.control_bytes:
                self._on_control(data[end])
            elif self._discarding:
                self._discarding = False  # the over-long line ends here
            elif self._line:
                line = bytes(self._line)
                self._line.clear()
                self._on_line(line)

    def _on_line(self, line: bytes) -> None:  # pragma: no cover - abstract
        """Act on one complete command line (terminator stripped, not empty)."""
        raise NotImplementedError

    def _on_control(self, byte: int) -> None:  # pragma: no cover - abstract
        """Act on one of :attr:`control_bytes`."""
        raise NotImplementedError

    def _on_overlong_line(self) -> None:  # pragma: no cover - abstract
        """React to a line longer than :attr:`max_line_bytes` (it is being discarded)."""
        raise NotImplementedError
