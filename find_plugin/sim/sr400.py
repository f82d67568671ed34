"""Byte-level emulator of the SRS SR400 photon counter (protocol of ``shared/reference/sr400.md``).

Framing: two-letter commands, parameters separated by commas, CR and/or LF ends a line, spaces
ignored, case-insensitive, ``;`` separates several commands on one line. A command without its
value is a query; replies end with CR. A bad command gives NO reply: status bit 7 is set and the
rest of the line is dropped. Input is framed in time linear in its length.

Counting: with T on the 10 MHz clock a period lasts ``preset × 100 ns``. Counts on A (and on B
when B ← INPUT 1) come from ``photon_source(t_start_s, duration_s)``; a counter on 10 MHz counts
``1e7 × duration``; INPUT 2 and TRIG have nothing connected (0 counts, and a T on them never
reaches its preset, so the period never ends). With a simulated clock (``clock.realtime`` False)
``CS`` advances the clock by the whole scan at once and ``FA`` by each period as it streams; with
a real clock time simply passes and periods complete when the clock reaches their end.

Choices where the reference is silent (documented, not verified on hardware):

* ``SS`` (and ``SS j``) clear the event bits read: parameter changed, data ready, overflow, rate
  error, recall error, command error. Scan finished stays until CR/CM/CL/CS.
* ``QA``/``QB`` return -1 until a period has completed since the last reset; reading ``SS``
  does not hide the last point.
* ``CH`` pauses: the partial period is discarded and ``CS`` resumes the scan with a new period.
* Mode 3 ("A for B preset") is accepted but periods are still ended by the T preset.
* ``DT 0`` (external trigger) is emulated as no dwell between periods.
* ``FA``/``FB``/``FT`` stream NP points (FT: A then B per period), also with NE1.
* A count above 10⁹−1 wraps modulo 10⁹ and sets status bit 3.
* A line longer than ``MAX_LINE_BYTES`` (256 bytes without its terminator, unverified) is
  treated as a bad command: status bit 7 is set, nothing of the line is executed, and input up
  to the next CR/LF is dropped.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from decimal import Decimal

from find_plugin.sim.clock import Clock
from find_plugin.sim.emulator import ByteEmulator

TICK_S = 100e-9
#: Longest command line accepted, bytes without its CR/LF (unverified: the manual gives no
#: input-buffer size, only that the last 254 characters received can be viewed on the display).
MAX_LINE_BYTES = 256
OVERFLOW_AT = 10**9
MAX_POINTS = 2000

PARAMETER_CHANGED, DATA_READY, SCAN_FINISHED, OVERFLOW = 1, 2, 4, 8
RATE_ERROR, RECALL_ERROR, COMMAND_ERROR = 16, 32, 128
_EVENT_BITS = PARAMETER_CHANGED | DATA_READY | OVERFLOW | RATE_ERROR | RECALL_ERROR | COMMAND_ERROR

# inputs: 0 = 10 MHz, 1 = INPUT 1, 2 = INPUT 2, 3 = TRIG; allowed per counter A, B, T
_ALLOWED_INPUTS = {0: (0, 1), 1: (1, 2), 2: (0, 2, 3)}

PhotonSource = Callable[[float, float], int]


class _CommandError(Exception):
    """Raised inside the parser for an invalid command; the rest of the line is dropped."""


def _msd(value: float) -> float:
    """Keep only the most significant digit (truncating), as the SR400 does with presets."""
    exact = Decimal(repr(float(value)))
    exponent = exact.adjusted()
    digit = int(exact.scaleb(-exponent))
    return float(Decimal(digit).scaleb(exponent))


def _fmt_msd(value: float) -> str:
    exact = Decimal(repr(float(value)))
    exponent = exact.adjusted()
    return f"{int(exact.scaleb(-exponent))}E{exponent}"


class SR400Emulator(ByteEmulator):
    """An SR400 speaking its RS-232 protocol, counting photons from ``photon_source``.

    :param clock: shared :class:`~find_plugin.sim.clock.SimClock` or ``RealClock``.
    :param photon_source: ``photon_source(t_start_s, duration_s) -> int``, counts detected on
        INPUT 1 during that window.
    :param command_latency_s: simulated time (s) each command takes (simulated clock only).
    :param seed: seed of the byte-fault generator (:attr:`faults`).
    """

    terminators = b"\r\n"
    max_line_bytes = MAX_LINE_BYTES

    def __init__(self, clock: Clock, photon_source: PhotonSource,
                 command_latency_s: float = 1e-3, seed: int = 0) -> None:
        super().__init__()
        if command_latency_s < 0:
            raise ValueError(f"command_latency_s must be >= 0 s, got {command_latency_s!r}")
        self.clock = clock
        self.photon_source = photon_source
        self.command_latency_s = float(command_latency_s)
        self.faults.seed = seed
        self.faults.rng.seed(seed)
        self._overflow_next = False
        self._error_next = False
        self._power_on()

    # -- state ------------------------------------------------------------------------------
    def _power_on(self) -> None:
        self.mode = 0
        self.inputs = {0: 1, 1: 2, 2: 0}
        self.presets = {1: 1e3, 2: 1e7}
        self.periods = 1
        self.end_of_scan = 0
        self.dwell_between_s = 2e-3
        self.slopes = {0: 0, 1: 0, 2: 0}
        self.levels = {0: -0.01, 1: -0.01, 2: -0.01}
        self.gates = {0: 0, 1: 0}
        self.rs232_wait = 6
        self.status = 0
        self._reset_counters()

    def _reset_counters(self) -> None:
        self.counting = False
        self.paused = False
        self.buffer_a: list[int] = []
        self.buffer_b: list[int] = []
        self.last_a = -1
        self.last_b = -1
        self._period_index = 0  # period index within the scan
        self._start = 0.0
        self._end = math.inf
        self.status &= ~(SCAN_FINISHED | DATA_READY | OVERFLOW)

    @property
    def period_s(self) -> float:
        """Get the count period in s (inf when T is not on the 10 MHz clock)."""
        if self.inputs[2] != 0:
            return math.inf
        return self.presets[2] * TICK_S

    # -- fault injection --------------------------------------------------------------------
    def inject_overflow(self) -> None:
        """Make the next completed period overflow (status bit 3, wrapped counts)."""
        self._overflow_next = True

    def inject_command_error(self) -> None:
        """Make the next command fail as invalid (no reply, status bit 7, line dropped)."""
        self._error_next = True

    # -- counting engine --------------------------------------------------------------------
    def _counts_on(self, source: int, t0: float, duration: float) -> int:
        if source == 1:
            return int(self.photon_source(t0, duration))
        if source == 0:
            return int(round(duration * 1e7))
        return 0

    def _begin_period(self, t0: float) -> None:
        self._start = t0
        self._end = t0 + self.period_s

    def _start_scan(self, t0: float, restart: bool = False) -> None:
        self.buffer_a, self.buffer_b = [], []
        self._period_index = 0
        if not restart:  # an automatic restart (NE1) leaves "scan finished" set
            self.status &= ~SCAN_FINISHED
        self.counting = True
        self.paused = False
        self._begin_period(t0)

    def _complete_period(self) -> None:
        duration = self._end - self._start
        a = self._counts_on(self.inputs[0], self._start, duration)
        b = self._counts_on(self.inputs[1], self._start, duration)
        if self._overflow_next:
            self._overflow_next = False
            a += OVERFLOW_AT
        if a >= OVERFLOW_AT or b >= OVERFLOW_AT:
            self.status |= OVERFLOW
            a %= OVERFLOW_AT
            b %= OVERFLOW_AT
        self.last_a, self.last_b = a, b
        if len(self.buffer_a) < MAX_POINTS:
            self.buffer_a.append(a)
            self.buffer_b.append(b)
        self.status |= DATA_READY
        self._period_index += 1
        end = self._end
        if self._period_index >= self.periods:
            self.status |= SCAN_FINISHED
            if self.end_of_scan == 1:
                self._start_scan(end + self.dwell_between_s, restart=True)
                return
            self.counting = False
            self._end = math.inf
            return
        self._begin_period(end + self.dwell_between_s)

    def _update(self) -> None:
        """Complete every period that has ended by ``clock.now()``."""
        now = self.clock.now()
        if self.counting and self.end_of_scan == 1 and self._period_index == 0:
            cycle = self.periods * (self.period_s + self.dwell_between_s)
            if 0 < cycle and now - self._start > 2 * cycle:  # skip whole scans nobody read
                self._begin_period(self._start + (math.floor((now - self._start) / cycle) - 1)
                                   * cycle)
        while self.counting and now >= self._end:
            self._complete_period()

    def _scan_duration_s(self) -> float:
        remaining = self.periods - self._period_index
        return remaining * self.period_s + max(remaining - 1, 0) * self.dwell_between_s

    # -- parsing ----------------------------------------------------------------------------
    def _on_overlong_line(self) -> None:
        self.status |= COMMAND_ERROR  # as for a bad command: the rest of the line is dropped

    def _on_line(self, line: bytes) -> None:
        for raw in line.split(b";"):
            text = raw.replace(b" ", b"").upper().decode("latin-1")  # bytes.upper: ASCII only
            if not text:
                continue
            self._count_command(raw)
            if self.disconnected:
                return
            if not self.clock.realtime:
                self.clock.advance(self.command_latency_s)
            self._update()
            try:
                if self._error_next:
                    self._error_next = False
                    raise _CommandError("injected")
                reply = self._execute(text)
            except _CommandError:
                self.status |= COMMAND_ERROR
                return  # the rest of the line is dropped
            if reply is not None:
                self._reply(reply.encode("ascii") + b"\r")

    @staticmethod
    def _numbers(args: str) -> list[float]:
        if not args:
            return []
        out = []
        for item in args.split(","):
            try:
                value = float(item)
            except ValueError:
                raise _CommandError(item) from None
            if not math.isfinite(value):
                raise _CommandError(item)
            out.append(value)
        return out

    @staticmethod
    def _index(value: float, allowed) -> int:
        if value != int(value) or int(value) not in allowed:
            raise _CommandError(value)
        return int(value)

    def _execute(self, text: str) -> str | None:
        name, args = text[:2], self._numbers(text[2:])
        if len(name) < 2 or not name.isalpha():
            raise _CommandError(text)
        handler = getattr(self, f"_cmd_{name.lower()}", None)
        if handler is None:
            raise _CommandError(text)
        return handler(args)

    # simple one-value settings -------------------------------------------------------------
    def _simple(self, args, attr: str, allowed, fmt=lambda v: str(int(v))) -> str | None:
        if not args:
            return fmt(getattr(self, attr))
        if len(args) != 1:
            raise _CommandError(args)
        setattr(self, attr, self._index(args[0], allowed))
        self.status |= PARAMETER_CHANGED
        return None

    def _indexed(self, args, table: dict, indices, check, fmt=lambda v: str(int(v))
                 ) -> str | None:
        if not args or len(args) > 2:
            raise _CommandError(args)
        i = self._index(args[0], indices)
        if len(args) == 1:
            return fmt(table[i])
        table[i] = check(i, args[1])
        self.status |= PARAMETER_CHANGED
        return None

    def _cmd_cm(self, args):
        reply = self._simple(args, "mode", range(4))
        if args:
            self._reset_counters()
        return reply

    def _cmd_np(self, args):
        return self._simple(args, "periods", range(1, MAX_POINTS + 1))

    def _cmd_ne(self, args):
        return self._simple(args, "end_of_scan", (0, 1))

    def _cmd_sw(self, args):
        return self._simple(args, "rs232_wait", range(26))

    def _cmd_ci(self, args):
        return self._indexed(args, self.inputs, (0, 1, 2),
                             lambda i, v: self._index(v, _ALLOWED_INPUTS[i]))

    def _cmd_ds(self, args):
        return self._indexed(args, self.slopes, (0, 1, 2), lambda i, v: self._index(v, (0, 1)))

    def _cmd_gm(self, args):
        return self._indexed(args, self.gates, (0, 1), lambda i, v: self._index(v, (0, 1, 2)))

    def _cmd_dl(self, args):
        def check(i, v):
            if not -0.3 <= v <= 0.3:
                raise _CommandError(v)
            return v
        return self._indexed(args, self.levels, (0, 1, 2), check, fmt=lambda v: f"{v:.4f}")

    def _cmd_cp(self, args):
        def check(i, v):
            if not 1 <= v <= 9e11:
                raise _CommandError(v)
            return _msd(v)
        return self._indexed(args, self.presets, (1, 2), check, fmt=_fmt_msd)

    def _cmd_dt(self, args):
        if not args:
            return "0" if self.dwell_between_s == 0 else _fmt_msd(self.dwell_between_s)
        if len(args) != 1:
            raise _CommandError(args)
        value = args[0]
        if value != 0 and not 2e-3 <= value <= 60:
            raise _CommandError(value)
        self.dwell_between_s = 0.0 if value == 0 else _msd(value)
        self.status |= PARAMETER_CHANGED
        return None

    # actions -------------------------------------------------------------------------------
    def _no_args(self, args) -> None:
        if args:
            raise _CommandError(args)

    def _cmd_cs(self, args):
        self._no_args(args)
        now = self.clock.now()
        if self.counting:
            return None
        if self.paused:
            self.counting, self.paused = True, False
            self._begin_period(now)
        else:
            self._reset_counters()
            self._start_scan(now)
        if not self.clock.realtime and math.isfinite(self.period_s):
            self.clock.advance(self._scan_duration_s())
            self._update()
        return None

    def _cmd_ch(self, args):
        self._no_args(args)
        if self.counting:
            self.counting, self.paused = False, True
            self._end = math.inf
        return None

    def _cmd_cr(self, args):
        self._no_args(args)
        self._reset_counters()
        return None

    def _cmd_cl(self, args):
        self._no_args(args)
        self._reset_counters()
        self.status = 0
        return None

    def _cmd_ss(self, args):
        if not args:
            value = self.status
            self.status &= ~_EVENT_BITS
            return str(value)
        if len(args) != 1:
            raise _CommandError(args)
        bit = 1 << self._index(args[0], range(8))
        value = 1 if self.status & bit else 0
        if bit & _EVENT_BITS:
            self.status &= ~bit
        return str(value)

    def _query_point(self, args, last: int, buffer: list[int]) -> str:
        if not args:
            return str(last)
        if len(args) != 1:
            raise _CommandError(args)
        m = self._index(args[0], range(1, MAX_POINTS + 1))
        return str(buffer[m - 1]) if m <= len(buffer) else "-1"

    def _cmd_qa(self, args):
        return self._query_point(args, self.last_a, self.buffer_a)

    def _cmd_qb(self, args):
        return self._query_point(args, self.last_b, self.buffer_b)

    def _current(self, source: int, last: int) -> str:
        if self.counting and self.clock.now() >= self._start:
            return str(self._counts_on(source, self._start, self.clock.now() - self._start))
        return str(max(last, 0))

    def _cmd_xa(self, args):
        self._no_args(args)
        return self._current(self.inputs[0], self.last_a)

    def _cmd_xb(self, args):
        self._no_args(args)
        return self._current(self.inputs[1], self.last_b)

    def _dump(self, args, columns) -> None:
        self._no_args(args)
        for row in zip(*columns, strict=True):
            for value in row:
                self._reply(f"{value}\r".encode("ascii"))
        return None

    def _cmd_ea(self, args):
        return self._dump(args, (self.buffer_a,))

    def _cmd_eb(self, args):
        return self._dump(args, (self.buffer_b,))

    def _cmd_et(self, args):
        return self._dump(args, (self.buffer_a, self.buffer_b))

    def _stream(self, args, which: str) -> None:
        """FA/FB/FT: start a scan from reset and send each point as its period completes."""
        self._no_args(args)
        if self.counting or self.paused or self.buffer_a:
            raise _CommandError("not from reset")
        if not math.isfinite(self.period_s):
            self._start_scan(self.clock.now())  # never completes: T has no clock
            return None
        self._start_scan(self.clock.now())
        while self.counting and not self.disconnected:
            wait = self._end - self.clock.now()
            if wait > 0:
                self.clock.advance(wait)  # a real clock sleeps: the host waits for the point
            self._complete_period()
            if "A" in which:
                self._reply(f"{self.last_a}\r".encode("ascii"))
            if "B" in which:
                self._reply(f"{self.last_b}\r".encode("ascii"))
            if self.status & SCAN_FINISHED:
                break
        if self.end_of_scan == 1 and self.counting:
            self.counting = False  # streaming stops after NP points
            self._end = math.inf
        return None

    def _cmd_fa(self, args):
        return self._stream(args, "A")

    def _cmd_fb(self, args):
        return self._stream(args, "B")

    def _cmd_ft(self, args):
        return self._stream(args, "AB")
