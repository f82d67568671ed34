"""Fault injection for the soak benchmark: a byte-link proxy that drops, garbles or delays one
reply, or runs a device-side fault action, at a chosen command count. Times in s."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import numpy as np

#: Fault kinds and their relative weights.
FAULT_WEIGHTS: dict[str, float] = {
    "gcs reply dropped": 1.0, "gcs reply garbled": 1.0, "gcs reply delayed": 1.0,
    "gcs spurious error": 1.0, "servo off": 0.6, "sr400 reply dropped": 1.0,
    "sr400 reply garbled": 1.0, "sr400 reply delayed": 1.0, "counter overflow": 1.0,
    "sr400 command error": 0.6, "bleaching": 1.0,
}
LINK_TIMEOUT_S = 0.05  # adapter read timeout (real time); in-process replies are immediate
DELAY_SHORT_S = 0.01  # a late reply that still arrives within the timeout
DELAY_LONG_S = 0.12  # a reply that arrives after the timeout (the driver must resync)


# -- fault injection between adapter and emulator ----------------------------------------------
class FaultyLink:
    """A transport-side proxy of a ByteEmulator that injects one armed fault.

    ``arm(kind, after_commands, action=None)``: after that many more commands, either apply
    ``kind`` ("drop", "garble", "delay_short", "delay_long") to the next reply, or call
    ``action()`` (device-side faults). ``fired`` tells whether it happened.
    """

    def __init__(self, emulator, rng: np.random.Generator) -> None:
        self.emulator = emulator
        self.rng = rng
        self._lock = threading.RLock()
        self._kind: str | None = None
        self._countdown = 0
        self._action: Callable[[], object] | None = None
        self._reply_fault_due = False
        self._held = b""
        self._release_at = 0.0
        self.fired = False
        self.commands = 0  # commands fed so far (all of them, armed or not)

    @property
    def disconnected(self) -> bool:
        """Get whether the emulator dropped the link."""
        return bool(getattr(self.emulator, "disconnected", False))

    def arm(self, kind: str, after_commands: int, action: Callable[[], object] | None = None
            ) -> None:
        """Arm one fault ``after_commands`` commands from now."""
        with self._lock:
            self._kind, self._countdown, self._action = kind, int(after_commands), action
            self._reply_fault_due = False
            self.fired = False

    def disarm(self) -> None:
        """Forget an armed fault that has not fired (and any held reply)."""
        with self._lock:
            self._kind, self._action, self._reply_fault_due = None, None, False

    def feed(self, data: bytes) -> None:
        """Pass host bytes to the emulator; count commands towards the armed fault."""
        self.emulator.feed(data)
        with self._lock:
            self.commands += 1
            if self._kind is None or self._reply_fault_due:
                return
            self._countdown -= 1
            if self._countdown > 0:
                return
            if self._action is not None:
                action, self._action, self._kind = self._action, None, None
                self.fired = True
                action()
            else:
                self._reply_fault_due = True

    def take(self, max_bytes: int = -1, timeout_s: float = 0.0) -> bytes:
        """Return reply bytes, after applying a due drop / garble / delay to the next reply."""
        with self._lock:
            if self._held:
                wait = self._release_at - time.monotonic()
                if wait > 0:
                    time.sleep(min(wait, timeout_s))
                    if time.monotonic() < self._release_at:
                        return b""
                data, self._held = self._held, b""
                return data + self.emulator.take(-1, 0.0)
        data = self.emulator.take(max_bytes, timeout_s)
        with self._lock:
            if not data or not self._reply_fault_due:
                return data
            kind, self._kind, self._reply_fault_due = self._kind, None, False
            self.fired = True
            if kind == "drop":
                return b""
            if kind == "garble":
                buf = bytearray(data)
                buf[int(self.rng.integers(len(buf)))] = int(self.rng.choice(list(b"#?%&!~\xff")))
                return bytes(buf)
            delay = DELAY_SHORT_S if kind == "delay_short" else DELAY_LONG_S
            self._held, self._release_at = data, time.monotonic() + delay
            return b""

    def pending(self) -> int:
        """Return the number of reply bytes waiting (held ones included)."""
        return len(self._held) + self.emulator.pending()

    def clear_output(self) -> None:
        """Drop pending reply bytes (a host flush): held ones too."""
        with self._lock:
            self._held = b""
        self.emulator.clear_output()
