"""Byte-stream base class shared by the device emulators.

An emulator is fed the bytes a host writes (``feed``) and hands back the bytes the device would
send (``take``). It knows nothing about transports: the in-process PyMeasure adapter
(:mod:`find_plugin.sim.adapter`) and the loopback TCP server (:mod:`find_plugin.sim.server`)
both drive it through these two calls, so drivers meet exactly the same bytes either way.
"""

from __future__ import annotations

import random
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

    Subclasses implement :meth:`_handle_input`, which consumes bytes from ``self._inbuf``,
    calls :meth:`_count_command` once per complete command and :meth:`_reply` with complete
    reply bytes. Byte-level faults (:class:`ByteFaults`, attribute ``faults``) are applied in
    :meth:`_reply`. All public methods are thread-safe.
    """

    def __init__(self) -> None:
        self._inbuf = bytearray()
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
            self._inbuf.clear()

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

    def _handle_input(self) -> None:  # pragma: no cover - abstract
        raise NotImplementedError
