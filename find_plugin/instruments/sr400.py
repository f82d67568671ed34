"""SRS SR400 two-channel gated photon counter as a PyMeasure instrument.

Wire facts: ``shared/reference/sr400.md``. The driver counts SPAD pulses on INPUT 1 with counter A
and times the count period with counter T on the internal 10 MHz clock, so a period is
``preset × 100 ns``.

Choices where the SR400 leaves room:

* **Framing.** Commands are written without spaces (``CP2,1E5``) and terminated by CR
  (``write_termination="\\r"``; the SR400 accepts CR, LF or both). RS-232 replies end with CR
  (``read_termination="\\r"``); surrounding whitespace is stripped, so a GPIB CR LF reply also
  parses.
* **Serial line.** 9600 baud, 8 data bits, no parity, 2 stop bits (8N2). The baud rate is set by
  the SR400's rear-panel switches, so it is the ``baud_rate`` argument; the reference notes are
  silent on the serial framing, 8N2 at 9600 is the factory setting given in the SR400 manual.
* **Preset rule.** The SR400 keeps only the most significant digit of a preset. A dwell in s is
  turned into the one-significant-digit preset *nearest* to ``dwell / 100 ns`` (ties round up:
  1.5 ms → ``2E4`` = 2 ms; 12 ms → ``1E5`` = 10 ms). The achieved dwell is returned, stored in
  :attr:`SR400.configured_dwell_s` and logged when it differs; a preset or dwell given to a raw
  property that has more than one significant digit raises ``ValueError`` instead of being
  truncated by the instrument.
* **Errors.** The SR400 answers a bad command with silence and status bit 7. Set commands are
  followed by ``SS``; bit 7 raises :class:`CounterCommandError`, bit 3 raises
  :class:`CounterOverflowError`. A query that gets no reply asks ``SS`` once to tell a rejected
  command from a dead link.
"""

from __future__ import annotations

import logging
import math
import re
import time
from collections.abc import Callable
from decimal import ROUND_HALF_UP, Decimal
from enum import IntFlag

import numpy as np
import serial
from pymeasure.adapters import SerialAdapter
from pymeasure.instruments import Channel, Instrument
from pymeasure.instruments.validators import strict_discrete_set, strict_range
from pyvisa.constants import Parity, StopBits
from pyvisa.errors import VisaIOError

from . import transport
from .errors import CommunicationError, DetectorOverflow, OpenFailed
from .transport import LinkWrapper

log = logging.getLogger(__name__)
log.addHandler(logging.NullHandler())

TICK_S = 100e-9
"""Period of the SR400's internal 10 MHz time base (s): one T count."""
PRESET_MIN = 1
PRESET_MAX = 9e11
MAX_PERIODS = 2000
MAX_COUNTS = 10**9 - 1
"""Largest count a period holds before the overflow bit (status bit 3) is set."""
DWELL_BETWEEN_RANGE_S = (2e-3, 60.0)
DEFAULT_BAUD = 9600
READ_TERMINATION = "\r"
WRITE_TERMINATION = "\r"


# -- exceptions ---------------------------------------------------------------------------------
class CounterError(CommunicationError):
    """An SR400 operation failed (base class of the counter's errors)."""


class CounterCommandError(CounterError):
    """The SR400 rejected a command (status bit 7, "command error")."""


class CounterOverflowError(CounterError, DetectorOverflow):
    """A counter exceeded 10⁹−1 counts in one period (status bit 3)."""


class CounterTimeoutError(CounterError):
    """The SR400 did not answer, or data were not ready, within the allowed time."""


class Status(IntFlag):
    """The SR400 status byte (``SS``)."""

    PARAMETER_CHANGED = 1
    DATA_READY = 2
    SCAN_FINISHED = 4
    OVERFLOW = 8
    RATE_ERROR = 16
    RECALL_ERROR = 32
    COMMAND_ERROR = 128


# -- the one-significant-digit preset rule (pure functions) -------------------------------------
def _decimal(value: float, name: str) -> Decimal:
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(number) or number <= 0:
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    return Decimal(repr(number))


def nearest_one_digit(value: float | Decimal) -> Decimal:
    """Return the one-significant-digit number nearest to ``value`` > 0 (ties round up)."""
    exact = value if isinstance(value, Decimal) else _decimal(value, "value")
    exponent = exact.adjusted()
    digit = (exact.scaleb(-exponent)).quantize(Decimal(1), rounding=ROUND_HALF_UP)
    if digit == 10:
        digit, exponent = Decimal(1), exponent + 1
    return digit.scaleb(exponent)


def is_one_digit(value: float) -> bool:
    """Return True when ``value`` > 0 has a single significant decimal digit."""
    try:
        exact = _decimal(value, "value")
    except ValueError:
        return False
    return exact.scaleb(-exact.adjusted()) == exact.scaleb(-exact.adjusted()).to_integral_value()


def format_one_digit(value: float) -> str:
    """Format a one-significant-digit number the SR400 way, e.g. 100000 → ``"1E5"``."""
    exact = _decimal(value, "value")
    exponent = exact.adjusted()
    digit = exact.scaleb(-exponent)
    if digit != digit.to_integral_value():
        raise ValueError(f"{value!r} has more than one significant digit")
    return f"{int(digit)}E{exponent}"


def preset_for_dwell(dwell_s: float) -> int:
    """Return the T preset (counts of 100 ns) the SR400 will use for a dwell of ``dwell_s`` s.

    The preset is the one-significant-digit value nearest to ``dwell_s / 100 ns`` (ties round
    up). Raises ValueError when ``dwell_s`` is outside 100 ns … 90 000 s.
    """
    ticks = _decimal(dwell_s, "dwell_s") / Decimal("1E-7")
    preset = nearest_one_digit(ticks)
    if not PRESET_MIN <= preset <= Decimal(repr(PRESET_MAX)):
        raise ValueError(
            f"dwell_s={dwell_s!r} s needs a T preset of {ticks:.3g} × 100 ns; allowed presets "
            f"are {PRESET_MIN} … {PRESET_MAX:.0E}, i.e. dwell_s 1e-07 … 90000 s")
    return int(preset)


def achieved_dwell(dwell_s: float) -> float:
    """Return the count period (s) the SR400 really uses when ``dwell_s`` s is asked for.

    Pure function (no I/O), for planning: ``achieved_dwell(0.012) == 0.01``.
    """
    return float(Decimal(preset_for_dwell(dwell_s)) * Decimal("1E-7"))


def _strict_one_digit(value, values):
    """Validator: ``value`` within ``values`` and with one significant digit, never rounded."""
    low, high = values
    number = float(value)
    if not low <= number <= high:
        raise ValueError(f"value {value!r} is outside the allowed range {low:g} … {high:g}")
    if not is_one_digit(number):
        raise ValueError(
            f"value {value!r} has more than one significant digit; the SR400 would keep only "
            f"the first (nearest allowed: {float(nearest_one_digit(number)):g})")
    return number


def _dwell_between_validator(value, values):
    if float(value) == 0:
        return 0.0
    return _strict_one_digit(value, values)


def _format_dwell_between(value: float) -> str:
    return "0" if value == 0 else format_one_digit(value)


# -- channels ---------------------------------------------------------------------------------
_INPUTS = {"10MHz": 0, "INPUT1": 1, "INPUT2": 2, "TRIG": 3}


class _CounterChannel(Channel):
    """One of the SR400's counters (A = 0, B = 1, T = 2)."""

    allowed_inputs: tuple[str, ...] = ()

    input = Channel.control(
        "CI{ch}", "CI{ch},%d",
        """Control the counter input: '10MHz', 'INPUT1', 'INPUT2' or 'TRIG' (CI). Allowed:
        A ← 10MHz/INPUT1, B ← INPUT1/INPUT2, T ← 10MHz/INPUT2/TRIG.""",
        validator=strict_discrete_set, values=_INPUTS, map_values=True, dynamic=True,
        cast=int, check_set_errors=True)

    discriminator_slope = Channel.control(
        "DS{ch}", "DS{ch},%d",
        """Control the discriminator slope, 'rise' or 'fall' (DS).""",
        validator=strict_discrete_set, values={"rise": 0, "fall": 1}, map_values=True,
        cast=int, check_set_errors=True)

    discriminator_level = Channel.control(
        "DL{ch}", "DL{ch},%.4f",
        """Control the discriminator level in V, -0.3 … +0.3 V (DL).""",
        validator=strict_range, values=(-0.3, 0.3), check_set_errors=True)

    def __init__(self, parent, id, **kwargs):
        super().__init__(parent, id, **kwargs)
        self.input_values = {k: v for k, v in _INPUTS.items() if k in self.allowed_inputs}


class _GatedMixin:
    gate_mode = Channel.control(
        "GM{ch}", "GM{ch},%d",
        """Control the gate mode: 'cw', 'fixed' or 'scan' (GM).""",
        validator=strict_discrete_set, values={"cw": 0, "fixed": 1, "scan": 2},
        map_values=True, cast=int, check_set_errors=True)


class _PresetMixin:
    preset = Channel.control(
        "CP{ch}", "CP{ch},%s",
        """Control the counter preset, 1 … 9E11 with ONE significant digit (CP). With T on the
        10 MHz clock the count period is preset × 100 ns. A value with more digits raises
        ValueError (the SR400 would silently truncate it); use :meth:`SR400.set_dwell`.""",
        validator=_strict_one_digit, values=(PRESET_MIN, PRESET_MAX),
        set_process=format_one_digit, get_process=lambda v: int(v), check_set_errors=True)


class CounterA(_GatedMixin, _CounterChannel):
    """Counter A (id 0): inputs 10MHz or INPUT1, gate."""

    allowed_inputs = ("10MHz", "INPUT1")


class CounterB(_GatedMixin, _PresetMixin, _CounterChannel):
    """Counter B (id 1): inputs INPUT1 or INPUT2, gate, preset (mode 'A for B preset')."""

    allowed_inputs = ("INPUT1", "INPUT2")


class CounterT(_PresetMixin, _CounterChannel):
    """Counter T (id 2): inputs 10MHz, INPUT2 or TRIG; its preset ends a count period."""

    allowed_inputs = ("10MHz", "INPUT2", "TRIG")

    def _set_preset(self, value):  # keep the parent's dwell bookkeeping honest
        _PresetMixin.preset.fset(self, value)
        self.parent._forget_dwell()

    preset = property(_PresetMixin.preset.fget, _set_preset, doc=_PresetMixin.preset.__doc__)


# -- the instrument ---------------------------------------------------------------------------
_INT_REPLY = re.compile(r"^[+-]?\d+$")


def _checked_count(value, command: str) -> int:
    """get_process of count queries: PyMeasure keeps an uncastable reply as str; refuse it, and
    a count outside -1 (no data) … 10⁹−1, which no SR400 period can hold."""
    if isinstance(value, int) and -1 <= value <= MAX_COUNTS:
        return value
    raise CounterError(f"SR400: unexpected reply {value!r} to {command!r}")


class SR400(Instrument):
    """SRS SR400 gated photon counter.

    :param adapter: a PyMeasure adapter, or a VISA resource name (``"ASRL/dev/ttyUSB0::INSTR"``,
        ``"GPIB0::23::INSTR"``); see :func:`open_sr400` for pyserial ports and URLs.
    :param name: instrument name.
    :param baud_rate: RS-232 baud rate set on the SR400's rear panel (VISA serial only).
    :param sleep: callable ``sleep(s)`` used while waiting for data (injectable for tests).
    :param monotonic: callable returning s, used for the data-ready and trace deadlines.
    :param poll_interval_s: pause between status polls once the period should be over (s).
    :param timeout_margin_s: extra time (s) allowed on top of a dwell before giving up.
    :param kwargs: passed to the adapter (VISA) when ``adapter`` is a string.
    """

    counter_a = Instrument.ChannelCreator(CounterA, 0)
    counter_b = Instrument.ChannelCreator(CounterB, 1)
    counter_t = Instrument.ChannelCreator(CounterT, 2)

    def __init__(self, adapter, name: str = "SRS SR400 photon counter",
                 baud_rate: int = DEFAULT_BAUD,
                 sleep: Callable[[float], None] = time.sleep,
                 monotonic: Callable[[], float] = time.monotonic,
                 poll_interval_s: float = 1e-3,
                 timeout_margin_s: float = 1.0,
                 **kwargs) -> None:
        kwargs.setdefault("read_termination", READ_TERMINATION)
        kwargs.setdefault("write_termination", WRITE_TERMINATION)
        kwargs.setdefault("timeout", 2000)
        kwargs.setdefault("asrl", {"baud_rate": baud_rate, "data_bits": 8,
                                   "parity": Parity.none, "stop_bits": StopBits.two})
        super().__init__(adapter, name, includeSCPI=False, **kwargs)
        if poll_interval_s <= 0:
            raise ValueError(f"poll_interval_s must be > 0 s, got {poll_interval_s!r}")
        if timeout_margin_s <= 0:
            raise ValueError(f"timeout_margin_s must be > 0 s, got {timeout_margin_s!r}")
        self._sleep = sleep
        self._monotonic = monotonic
        self.poll_interval_s = float(poll_interval_s)
        self.timeout_margin_s = float(timeout_margin_s)
        self.configured_dwell_s: float | None = None
        """Achieved count period (s) last set through this driver; None when unknown."""
        self._preset_t: int | None = None
        self._periods: int | None = None
        self._dwell_between_s: float | None = None
        self._last_command = ""
        self._diagnosing = False

    # -- properties -------------------------------------------------------------------------
    counting_mode = Instrument.control(
        "CM", "CM%d",
        """Control the counting mode (CM): 'A,B' (A and B for T preset), 'A-B', 'A+B' or
        'A for B preset'. Setting it also resets the counters.""",
        validator=strict_discrete_set,
        values={"A,B": 0, "A-B": 1, "A+B": 2, "A for B preset": 3}, map_values=True,
        cast=int, check_set_errors=True)

    _number_of_periods = Instrument.control(
        "NP", "NP%d", """Control the number of periods per scan, 1 … 2000 (NP).""",
        validator=strict_discrete_set, values=range(1, MAX_PERIODS + 1), cast=int,
        check_set_errors=True)

    @property
    def number_of_periods(self) -> int:
        """Control the number of periods per scan, 1 … 2000 (NP)."""
        return self._number_of_periods

    @number_of_periods.setter
    def number_of_periods(self, value: int) -> None:
        self._periods = None
        self._number_of_periods = value
        self._periods = int(value)

    end_of_scan = Instrument.control(
        "NE", "NE%d", """Control what happens at the end of a scan: 'stop' or 'restart' (NE).""",
        validator=strict_discrete_set, values={"stop": 0, "restart": 1}, map_values=True,
        cast=int, check_set_errors=True)

    _dwell_between = Instrument.control(
        "DT", "DT%s",
        """Control the dwell between periods in s: 0 (external) or 2E-3 … 6E1 s with one
        significant digit (DT).""",
        validator=_dwell_between_validator, values=DWELL_BETWEEN_RANGE_S,
        set_process=_format_dwell_between, check_set_errors=True)

    @property
    def dwell_between(self) -> float:
        """Control the dwell between periods in s: 0 (external trigger) or 2E-3 … 6E1 s with one
        significant digit (DT). A value with more digits raises ValueError."""
        raw = self._dwell_between
        try:
            value = float(raw)
        except (TypeError, ValueError):
            raise CounterError(f"SR400: unexpected reply {raw!r} to 'DT'") from None
        low, high = DWELL_BETWEEN_RANGE_S
        if not (value == 0 or low <= value <= high):
            raise CounterError(f"SR400: dwell between {value!r} s from 'DT' is outside 0 or "
                               f"{low:g} … {high:g} s")
        self._dwell_between_s = value
        return value

    @dwell_between.setter
    def dwell_between(self, value: float) -> None:
        self._dwell_between_s = None
        self._dwell_between = value
        self._dwell_between_s = float(value)

    rs232_wait = Instrument.setting(
        "SW%d", """Set the RS-232 wait between transmitted characters, 0 … 25 (SW).""",
        validator=strict_discrete_set, values=range(0, 26), check_set_errors=True)

    @property
    def status(self) -> Status:
        """Measure the status byte (SS) as a :class:`Status` flag. Reading clears the event
        bits (data ready among them)."""
        return self._read_status("SS", raise_errors=False)

    counts_a = Instrument.measurement(
        "QA", """Measure the most recent complete count of A (QA); -1 when there is no data.""",
        cast=int, get_process=lambda v: _checked_count(v, "QA"))

    counts_b = Instrument.measurement(
        "QB", """Measure the most recent complete count of B (QB); -1 when there is no data.""",
        cast=int, get_process=lambda v: _checked_count(v, "QB"))

    current_a = Instrument.measurement(
        "XA", """Measure the present contents of counter A (XA), whatever the state.""",
        cast=int, get_process=lambda v: _checked_count(v, "XA"))

    current_b = Instrument.measurement(
        "XB", """Measure the present contents of counter B (XB), whatever the state.""",
        cast=int, get_process=lambda v: _checked_count(v, "XB"))

    @property
    def dwell_s(self) -> float:
        """Measure the count period in s from the T preset (CP2) × 100 ns (T on 10 MHz)."""
        preset = self.counter_t.preset
        return float(Decimal(preset) * Decimal("1E-7"))

    # -- communication ----------------------------------------------------------------------
    def write(self, command: str, **kwargs) -> None:
        """Write one command (the termination is added by the adapter)."""
        self._last_command = command
        try:
            super().write(command, **kwargs)
        except (serial.SerialException, OSError, VisaIOError) as exc:
            raise CounterError(f"SR400: could not send {command!r}: {exc}") from exc

    def _read_line(self) -> str | None:
        """Read one reply line, stripped; None when nothing came within the adapter timeout."""
        try:
            reply = super().read()
        except (TimeoutError, serial.SerialTimeoutException) as exc:
            partial = getattr(exc, "partial", b"")
            if partial:
                raise CounterError(f"SR400: incomplete reply {partial!r} to "
                                   f"{self._last_command!r} (no CR within the timeout)") from exc
            log.debug("read timed out: %s", exc)
            return None
        except VisaIOError as exc:
            if "TMO" in str(exc) or "Timeout" in str(exc):
                return None
            raise CounterError(f"SR400: read after {self._last_command!r} failed: {exc}") from exc
        except UnicodeDecodeError as exc:
            raise CounterError(
                f"SR400: garbled reply to {self._last_command!r}: {exc}") from exc
        except (serial.SerialException, OSError) as exc:
            raise CounterError(
                f"SR400: link lost while reading the reply to {self._last_command!r}: {exc}"
            ) from exc
        reply = reply.strip()
        return reply or None

    def read(self, **kwargs) -> str:
        """Read one reply line. No reply raises :class:`CounterCommandError` when the SR400 flags
        a command error (bit 7), otherwise :class:`CounterTimeoutError`."""
        command = self._last_command
        reply = self._read_line()
        if reply is None:
            self._raise_no_reply(command)
        return reply

    def _raise_no_reply(self, command: str):
        if not self._diagnosing:
            self._diagnosing = True
            try:
                self.adapter.flush_read_buffer()
                status = self._read_status(command, raise_errors=False)
            except CounterError:
                status = None
            finally:
                self._diagnosing = False
            if status is not None and Status.COMMAND_ERROR in status:
                raise CounterCommandError(
                    f"SR400 rejected {command!r} (status bit 7, command error; status "
                    f"{int(status)})")
        raise CounterTimeoutError(f"SR400: no reply to {command!r} within the read timeout")

    def _parse_int(self, reply: str, command: str) -> int:
        if not _INT_REPLY.match(reply):
            raise CounterError(f"SR400: unexpected reply {reply!r} to {command!r}")
        return int(reply)

    def _query_int(self, command: str) -> int:
        self.write(command)
        return self._parse_int(self.read(), command)

    def _read_status(self, context: str, raise_errors: bool = True, command: str = "SS"
                     ) -> Status:
        """Ask ``SS`` and decode it; with ``raise_errors`` raise on command error / overflow,
        naming ``context`` (the command the status refers to)."""
        value = self._query_int(command)
        if not 0 <= value <= 255:
            raise CounterError(f"SR400: status byte {value} out of 0 … 255 (after {context!r})")
        status = Status(value)
        if raise_errors:
            self._raise_for_status(status, context)
        return status

    @staticmethod
    def _raise_for_status(status: Status, context: str) -> None:
        if Status.COMMAND_ERROR in status:
            raise CounterCommandError(
                f"SR400 rejected {context!r} (status bit 7, command error; status {int(status)})")
        if Status.OVERFLOW in status:
            raise CounterOverflowError(
                f"SR400 counter overflow after {context!r}: more than {MAX_COUNTS} counts in "
                f"one period (status bit 3); shorten the dwell or attenuate the light")

    def check_errors(self) -> list:
        """Read the status byte; raise on command error (bit 7) or overflow (bit 3)."""
        self._read_status(self._last_command)
        return []

    def check_set_errors(self) -> list:
        """Check the status byte after a set command (see :meth:`check_errors`)."""
        return self.check_errors()

    def check_get_errors(self) -> list:
        """Check the status byte after a query (see :meth:`check_errors`)."""
        return self.check_errors()

    def _command(self, command: str) -> None:
        """Send a set command and check the status byte."""
        self.write(command)
        self.check_set_errors()

    # -- actions ----------------------------------------------------------------------------
    def status_bit(self, bit: int) -> bool:
        """Get one status bit (``SS j``); reading clears it when it is an event bit."""
        if bit not in range(8):
            raise ValueError(f"bit must be 0 … 7, got {bit!r}")
        return self._query_int(f"SS{bit}") == 1

    def point_a(self, m: int) -> int:
        """Get point ``m`` (1 … 2000) of the A scan buffer (``QA m``); -1 when absent."""
        return _checked_count(self._query_int(f"QA{self._point_index(m)}"), "QA")

    def point_b(self, m: int) -> int:
        """Get point ``m`` (1 … 2000) of the B scan buffer (``QB m``); -1 when absent."""
        return _checked_count(self._query_int(f"QB{self._point_index(m)}"), "QB")

    @staticmethod
    def _point_index(m: int) -> int:
        if int(m) != m or not 1 <= m <= MAX_PERIODS:
            raise ValueError(f"m must be an integer 1 … {MAX_PERIODS}, got {m!r}")
        return int(m)

    def start(self) -> None:
        """Start counting (CS). Not followed by a status check, so that the data-ready bit is
        left for the caller's poll; a rejected CS shows at the next status read."""
        self.write("CS")

    def stop(self) -> None:
        """Stop (pause) counting (CH)."""
        self._command("CH")

    def reset(self) -> None:
        """Reset the counters and the scan (CR)."""
        self._command("CR")

    def clear(self) -> None:
        """Clear the instrument (CL); the SR400 has no ``*RST``."""
        self._command("CL")
        self._forget_dwell()
        self._periods = None
        self._dwell_between_s = None

    def _forget_dwell(self) -> None:
        self._preset_t = None
        self.configured_dwell_s = None

    def set_dwell(self, dwell_s: float) -> float:
        """Set the count period to the allowed value nearest ``dwell_s`` (s) and return it.

        Sends ``CP2,n`` with n the one-significant-digit preset nearest ``dwell_s / 100 ns``
        (see :func:`preset_for_dwell`). The achieved period (s) is returned and stored in
        :attr:`configured_dwell_s`; it is never silently substituted for the request.
        """
        preset = preset_for_dwell(dwell_s)
        achieved = float(Decimal(preset) * Decimal("1E-7"))
        self._forget_dwell()
        self._command(f"CP2,{format_one_digit(preset)}")
        self._preset_t = preset
        self.configured_dwell_s = achieved
        if not math.isclose(achieved, dwell_s, rel_tol=1e-9):
            log.info("SR400: dwell %.6g s asked, %.6g s achieved (one-digit preset %s)",
                     dwell_s, achieved, format_one_digit(preset))
        return achieved

    def _ensure_dwell(self, dwell_s: float) -> float:
        preset = preset_for_dwell(dwell_s)
        if preset != self._preset_t or self.configured_dwell_s is None:
            return self.set_dwell(dwell_s)
        return self.configured_dwell_s

    def _ensure_periods(self, n_periods: int) -> None:
        if self._periods != n_periods:
            self.number_of_periods = n_periods

    def configure_counting(self, dwell_s: float) -> float:
        """Set the standard counting configuration and return the achieved dwell (s).

        A,B for T preset (CM0), A ← INPUT 1 (CI0,1), T ← 10 MHz (CI2,0), the T preset for
        ``dwell_s`` (CP2,n), one period per scan (NP1) and stop at the end of a scan (NE0).
        """
        preset_for_dwell(dwell_s)  # validate before touching the instrument
        self.counting_mode = "A,B"
        self.counter_a.input = "INPUT1"
        self.counter_t.input = "10MHz"
        achieved = self.set_dwell(dwell_s)
        self.number_of_periods = 1
        self.end_of_scan = "stop"
        return achieved

    def connect(self, dwell_s: float = 0.01) -> float:
        """Open the session: end any line an earlier client left unfinished, read and clear
        the status byte (``SS`` clears its event bits: a command error or an overflow an
        earlier session left set would otherwise be blamed on this session's first command;
        logged when one was set), then no RS-232 wait (SW0) and :meth:`configure_counting`.

        Returns the achieved dwell (s)."""
        self.clear_latched_status()
        self.rs232_wait = 0
        return self.configure_counting(dwell_s)

    def clear_latched_status(self) -> Status:
        """Terminate a partial line, then read the status byte (which clears its event bits)
        without raising on them; log the error bits found. Returns the status read."""
        self.write("")  # a bare terminator ends an unfinished line (the SR400 ignores it)
        status = self._read_status("connect", raise_errors=False)
        stale = status & (Status.COMMAND_ERROR | Status.OVERFLOW | Status.RATE_ERROR
                          | Status.RECALL_ERROR)
        if stale:
            log.warning("SR400: cleared the status bits %d an earlier session left set "
                        "(status byte %d: %s)", int(stale), int(status),
                        ", ".join(str(b.name).lower().replace("_", " ") for b in Status
                                  if b in stale))
        return status

    def _wait_data_ready(self, period_s: float, context: str) -> None:
        """Poll SS until data ready, raising on error bits or after period + margin (s)."""
        start = self._monotonic()
        expected_end = start + period_s
        deadline = expected_end + self.timeout_margin_s
        wall_deadline = time.monotonic() + period_s + self.timeout_margin_s
        while True:
            status = self._read_status(context)
            if Status.DATA_READY in status:
                return
            now = self._monotonic()
            if now > deadline or time.monotonic() > wall_deadline:
                raise CounterTimeoutError(
                    f"SR400: no data ready {now - start:.3g} s after {context!r} (count period "
                    f"{period_s:.3g} s, margin {self.timeout_margin_s:.3g} s; status "
                    f"{int(status)}). Is T on the 10 MHz clock?")
            self._sleep(max(expected_end - now, self.poll_interval_s))

    def count(self, dwell_s: float) -> int:
        """Measure the counts on A over one period of (achieved) ``dwell_s`` s.

        Sends CR, CS, polls SS until data ready (at most dwell + ``timeout_margin_s`` on the
        injected ``monotonic`` clock and on the wall clock, whichever ends first), then QA.
        The preset is only re-sent when the achieved dwell changes."""
        achieved = self._ensure_dwell(dwell_s)
        self._ensure_periods(1)
        self.write("CR")
        self.write("CS")
        self._wait_data_ready(achieved, "CR; CS")
        value = _checked_count(self._query_int("QA"), "QA")
        if value < 0:
            raise CounterError("SR400: QA returned -1 (no data) although data ready was set")
        return value

    def rate(self, dwell_s: float) -> float:
        """Measure the count rate in counts/s over one period: counts / achieved dwell."""
        achieved = self._ensure_dwell(dwell_s)
        return self.count(dwell_s) / achieved

    def trace(self, n_periods: int, dwell_s: float) -> np.ndarray:
        """Measure ``n_periods`` consecutive counts of A, each over (achieved) ``dwell_s`` s.

        Sets NP, resets (CR) and streams the scan with FA, reading one line per period; each
        line may take at most dwell + dwell between + ``timeout_margin_s``. Periods are
        separated by the instrument's dwell between (DT). Returns an int64 array of counts."""
        if int(n_periods) != n_periods or not 1 <= n_periods <= MAX_PERIODS:
            raise ValueError(f"n_periods must be an integer 1 … {MAX_PERIODS}, got {n_periods!r}")
        n_periods = int(n_periods)
        achieved = self._ensure_dwell(dwell_s)
        self._ensure_periods(n_periods)
        if self._dwell_between_s is None:
            _ = self.dwell_between
        per_line_s = achieved + (self._dwell_between_s or 0.0) + self.timeout_margin_s
        self.write("CR")
        self.write("FA")
        counts = np.empty(n_periods, dtype=np.int64)
        for i in range(n_periods):
            deadline = self._monotonic() + per_line_s
            wall_deadline = time.monotonic() + per_line_s  # also bounds a simulated clock
            line = self._read_line()
            while line is None:
                if self._monotonic() > deadline or time.monotonic() > wall_deadline:
                    self._raise_no_reply(f"FA (point {i + 1} of {n_periods})")
                line = self._read_line()
            context = f"FA (point {i + 1} of {n_periods})"
            value = self._parse_int(line, context)
            if not 0 <= value <= MAX_COUNTS:
                raise CounterError(f"SR400: unexpected count {value!r} in {context}")
            counts[i] = value
        self._read_status(f"FA ({n_periods} points)")
        return counts

    def shutdown(self) -> None:
        """Stop counting and close the connection."""
        try:
            if not self.isShutdown:
                self.write("CH")
        except CounterError as exc:
            log.warning("SR400 shutdown: %s", exc)
        finally:
            self.adapter.close()
            super().shutdown()


def open_sr400(address: str, timeout_s: float = 1.0, baud_rate: int = DEFAULT_BAUD,
               wrap_link: LinkWrapper | None = None, **kwargs) -> SR400:
    """Open an SR400 from an address string, with a read timeout of ``timeout_s`` s.

    * ``"socket://127.0.0.1:50001"`` (or any pyserial URL with ``://``): pyserial URL,
    * ``"/dev/ttyUSB1"``, ``"COM3"``: pyserial port at ``baud_rate``, 8N2,
    * ``"ASRL/dev/ttyUSB1::INSTR"``, ``"GPIB0::23::INSTR"``, ``"TCPIP::host::port::SOCKET"``:
      VISA resource (pass e.g. ``visa_library="@py"``).

    Further ``kwargs`` go to :class:`SR400` (``name``, ``sleep``, ``monotonic`` …) and, for VISA,
    to the adapter.
    """
    if not isinstance(address, str) or not address:
        raise ValueError(f"address must be a non-empty string, got {address!r}")
    if timeout_s <= 0:
        raise ValueError(f"timeout_s must be > 0 s, got {timeout_s!r}")
    kind = transport.address_kind(address)
    if kind == "visa":
        if "visa_library" not in kwargs:
            transport.require_visa()
        try:
            return SR400(address, baud_rate=baud_rate, timeout=int(round(timeout_s * 1000)),
                         **kwargs)
        except Exception as exc:  # noqa: BLE001 - pyvisa raises many kinds
            raise OpenFailed(address, f"cannot open the VISA resource {address}: {exc}") from exc
    connection = transport.open_serial(address, timeout_s=timeout_s, baudrate=baud_rate,
                                       bytesize=serial.EIGHTBITS, parity=serial.PARITY_NONE,
                                       stopbits=serial.STOPBITS_TWO)
    if wrap_link is not None:
        connection = wrap_link(connection)
    adapter = SerialAdapter(connection, read_termination=READ_TERMINATION,
                            write_termination=WRITE_TERMINATION)
    return SR400(adapter, baud_rate=baud_rate, **kwargs)
