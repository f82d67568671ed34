"""PI GCS 2.0 piezo controllers (E-727 first; E-712/E-725 share the dialect) as a PyMeasure
Instrument with one Channel per axis.

Wire rules (see ``shared/reference/pi-gcs.md``):

* commands are LF-terminated lines; ``#5``/``#7``/``#24`` are single control bytes without LF;
* a reply is complete at an LF that is *not* preceded by a space (multi-line replies end every
  line but the last with ``" \\n"``); replies are decoded as latin-1;
* set commands never reply; errors are latched and read-and-cleared by ``ERR?``. This driver sends
  ``ERR?`` after every set command and raises :class:`GCSError` on a non-zero code;
* a query the controller cannot execute gets no reply: a read that times out makes the driver ask
  ``ERR?`` and raise that error (or :class:`GCSTimeoutError` when nothing is latched).

The driver owns its framing: it writes raw bytes (the LF is appended here, so the adapter's own
``write_termination`` is never used) and reads raw bytes, so it behaves identically over
pyserial (RS-232 or ``socket://``), pyvisa (``TCPIP::host::50000::SOCKET``), the in-process
emulator adapter and :func:`pymeasure.test.expected_protocol` (whose replies must therefore
include their LF).

Positions are in µm, velocities in µm/s, times in s. AutoZero (``ATZ``) sweeps the full range and
is deliberately not offered.

Thread safety: every compound operation of this driver (a query with its reply, a set command with
its ``ERR?``) holds :attr:`PIGCSController.lock`, an ``RLock``. PyMeasure property setters
(``servo``, ``velocity``) write and check ``ERR?`` in two steps; callers sharing one controller
between threads should wrap such accesses in ``with controller.lock:``.
"""

from __future__ import annotations

import math
import re
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any

import serial
from pymeasure.adapters import Adapter, SerialAdapter, VISAAdapter
from pymeasure.adapters.protocol import ProtocolAdapter
from pymeasure.instruments import Channel, Instrument
from pymeasure.instruments.validators import strict_discrete_set

from . import transport
from .errors import CommunicationError, LinkLost, OpenFailed
from .transport import LinkWrapper

try:  # pyvisa is a pymeasure dependency, but keep the driver importable without it
    from pyvisa.constants import StatusCode as _VisaStatus
    from pyvisa.errors import VisaIOError
except ImportError:  # pragma: no cover
    VisaIOError = None  # type: ignore[assignment,misc]
    _VisaStatus = None  # type: ignore[assignment]

#: Controller error texts for the codes of the GCS reference (positive: controller side).
#: Negative codes are this host library's own (no reply, unreadable reply, lost connection).
GCS_ERROR_TEXT: dict[int, str] = {
    0: "no error",
    1: "parameter syntax error",
    2: "unknown command",
    3: "command length out of limits",
    5: "unallowable move on unreferenced axis or servo off",
    7: "position out of limits",
    8: "velocity out of limits",
    10: "controller was stopped by command",
    15: "invalid axis identifier",
    17: "parameter out of range",
    23: "illegal axis or channel",
    24: "incorrect number of parameters",
    25: "invalid floating point number",
    26: "parameter missing",
    54: "unknown parameter",
    61: "not possible while AutoZero is running",
    73: "motion not allowed while wave generator active",
    79: "open-loop command with servo on",
    98: "AutoZero not successful",
    200: "no stage connected to axis",
    215: "connection between controller and stage may be broken",
    307: "timeout while receiving command",
    -1: "no reply within the timeout",
    -2: "unreadable reply",
    -3: "connection lost",
}

#: Error code the controller latches after HLT / STP / #24 (expected, not a failure).
STOPPED_BY_COMMAND = 10

_MAX_REPLY_LINES = 4096  # guards against an endless stream of continuation lines


class GCSError(CommunicationError):
    """An error reported by (or while talking to) a GCS controller.

    :ivar code: controller error code (positive) or a host-side code (negative:
        -1 no reply, -2 unreadable reply, -3 connection lost).
    :ivar text: the error text for ``code``.
    :ivar command: the GCS command after which the error was detected.
    """

    def __init__(self, code: int, command: str = "", detail: str = "") -> None:
        self.code = int(code)
        self.text = GCS_ERROR_TEXT.get(self.code, "unknown error code")
        self.command = command
        self.detail = detail
        message = f"GCS error {self.code} ({self.text})"
        if command:
            message += f" after {command!r}"
        if detail:
            message += f": {detail}"
        super().__init__(message)


class GCSTimeoutError(GCSError, TimeoutError):
    """No (complete) reply arrived within the adapter timeout and ``ERR?`` reported nothing."""

    def __init__(self, command: str = "", detail: str = "") -> None:
        super().__init__(-1, command, detail)


class GCSReplyError(GCSError):
    """A reply arrived but could not be parsed (garbled bytes, wrong axes, wrong format)."""

    def __init__(self, command: str = "", detail: str = "") -> None:
        super().__init__(-2, command, detail)


class GCSConnectionError(GCSError, LinkLost):
    """The transport failed (socket closed, serial port gone)."""

    def __init__(self, command: str = "", detail: str = "") -> None:
        super().__init__(-3, command, detail)


class _NoReply(Exception):
    """Internal: the adapter returned nothing (a timeout) before a complete line."""

    def __init__(self, partial: bytes = b"") -> None:
        super().__init__(partial)
        self.partial = partial


# -- reply parsing helpers (module level so property tables can use them) ----------------------
def _axis_value(reply: str) -> str:
    """Return ``value`` from a single-line ``axis=value`` reply; GCSReplyError otherwise."""
    if "\n" in reply or "=" not in reply:
        raise GCSReplyError(detail=f"expected one 'axis=value' line, got {reply!r}")
    return reply.split("=", 1)[1].strip()


_GCS_NUMBER = re.compile(r"[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?")


def _is_gcs_number(text: str) -> bool:
    """Return True for a finite decimal number as a controller sends it (``1.883e+01``); not
    ``nan``, ``inf``, ``1_0`` or an overflowing ``1e999``, which only a garbled reply holds."""
    return bool(_GCS_NUMBER.fullmatch(text)) and math.isfinite(float(text))


def _axis_float(reply: str) -> str:
    value = _axis_value(reply)
    if not _is_gcs_number(value):
        raise GCSReplyError(detail=f"not a number in reply {reply!r}")
    return value


def _axis_flag(reply: str) -> str:
    """Return ``"0"`` or ``"1"`` from a single-line ``axis=flag`` reply; GCSReplyError else."""
    value = _axis_value(reply)
    if value not in ("0", "1"):
        raise GCSReplyError(detail=f"not 0 or 1 in reply {reply!r}")
    return value


def _require_int(value: Any) -> int:
    if isinstance(value, int) and not isinstance(value, bool):
        return value
    raise GCSReplyError(detail=f"not an integer: {value!r}")


def _format_number(value: float) -> str:
    """Format a float for a GCS command (10 significant digits, e.g. ``20.5``, ``1000``)."""
    return format(float(value), ".10g")


def _finite(value: Any, values: Any = None) -> float:
    """Validator: a finite float."""
    number = float(value)
    if not math.isfinite(number):
        raise ValueError(f"value must be a finite number, got {value!r}")
    return number


def _is_timeout(exc: BaseException) -> bool:
    if isinstance(exc, TimeoutError):
        return True
    if VisaIOError is not None and isinstance(exc, VisaIOError):
        return exc.error_code == _VisaStatus.error_timeout
    return False


# -- channel ------------------------------------------------------------------------------------
class PIGCSAxis(Channel):
    """One closed-loop axis of a GCS 2.0 controller (positions in µm, velocity in µm/s).

    Created by :meth:`PIGCSController.connect` from ``SAI?`` (or from ``axes=``); reach it as
    ``controller.axis("1")`` or ``controller.axis_1``.
    """

    position = Channel.measurement(
        "POS? {ch}",
        """Measure the sensor position in µm (``POS?``).""",
        preprocess_reply=_axis_float,
    )

    servo = Channel.control(
        "SVO? {ch}", "SVO {ch} %d",
        """Control the closed-loop servo (``SVO``/``SVO?``), True is on.""",
        validator=strict_discrete_set,
        values={True: 1, False: 0},
        map_values=True,
        preprocess_reply=_axis_flag,
        cast=int,
        check_set_errors=True,
    )

    on_target = Channel.measurement(
        "ONT? {ch}",
        """Get whether the axis is on target within its settling window (``ONT?``).""",
        values={True: 1, False: 0},
        map_values=True,
        preprocess_reply=_axis_flag,
        cast=int,
    )

    velocity = Channel.control(
        "VEL? {ch}", "VEL {ch} %s",
        """Control the closed-loop velocity in µm/s (``VEL``/``VEL?``); the controller refuses
        values outside its limits with error 8.""",
        validator=_finite,
        set_process=_format_number,
        preprocess_reply=_axis_float,
        check_set_errors=True,
    )

    stage_type = Channel.measurement(
        "CST? {ch}",
        """Get the stage type connected to the axis (``CST?``), e.g. ``P-561.3CD``.""",
        preprocess_reply=_axis_value,
        cast=str,
        maxsplit=0,
    )

    low_limit = Channel.measurement(
        "TMN? {ch}",
        """Get the lower soft travel limit in µm (``TMN?``), read from the controller.""",
        preprocess_reply=_axis_float,
    )

    high_limit = Channel.measurement(
        "TMX? {ch}",
        """Get the upper soft travel limit in µm (``TMX?``), read from the controller.""",
        preprocess_reply=_axis_float,
    )

    def ask(self, command: str, query_delay: float | None = None) -> str:
        """Write ``command`` (``{ch}`` replaced by the axis id) and read the reply atomically."""
        with self.parent.lock:
            return super().ask(command, query_delay)

    @property
    def target(self) -> float:
        """Control the commanded absolute target in µm (``MOV?``/``MOV``).

        Setting refuses (ValueError naming axis, value and range) a target outside the
        ``TMN?``/``TMX?`` limits before anything is sent, then sends ``MOV`` and checks ``ERR?``.
        """
        with self.parent.lock:
            return float(self.values("MOV? {ch}", preprocess_reply=_axis_float)[0])

    @target.setter
    def target(self, value_um: float) -> None:
        self.parent.move_all({self.id: value_um})

    @property
    def limits(self) -> tuple[float, float]:
        """Get the (lower, upper) soft travel limits in µm (``TMN?``/``TMX?``), read once and
        cached by the controller (see :meth:`PIGCSController.travel_limits`)."""
        return self.parent.travel_limits([self.id])[self.id]

    def move_relative(self, delta_um: float) -> None:
        """Move by ``delta_um`` µm relative to the last commanded target (``MVR``).

        The resulting target is checked against the limits first (ValueError, nothing sent).
        """
        delta = _finite(delta_um)
        with self.parent.lock:
            new_target = self.target + delta
            self.parent.check_targets({self.id: new_target})
            self.write("MVR {ch} " + _format_number(delta))
            self.check_set_errors()


# -- controller ---------------------------------------------------------------------------------
class PIGCSController(Instrument):
    """A PI GCS 2.0 controller (E-727, E-712, E-725) with one :class:`PIGCSAxis` per axis.

    :param adapter: a PyMeasure Adapter or a VISA resource string (``kwargs`` go to the
        VISAAdapter; RS-232 defaults 115200 8N1). See :func:`open_gcs` for pyserial URLs.
    :param name: instrument name.
    :param axes: axis identifiers to use without asking ``SAI?`` (e.g. ``("1", "2", "3")`` on an
        E-727). When None, :meth:`connect` (called lazily on first use) reads ``SAI?``.

    No communication happens in ``__init__``.
    """

    id = Instrument.measurement(
        "*IDN?",
        """Get the identification string (``*IDN?``); the model is the second field.""",
        cast=str,
        maxsplit=0,
    )

    syntax_version = Instrument.measurement(
        "CSV?",
        """Get the GCS syntax version (``CSV?``), ``"2.0"`` for GCS 2.0.""",
        cast=str,
        maxsplit=0,
    )

    error = Instrument.measurement(
        "ERR?",
        """Get the latched error code and clear it (``ERR?``); 0 means no error.""",
        cast=int,
        get_process=_require_int,
    )

    def __init__(
        self,
        adapter: Adapter | str,
        name: str = "PI GCS 2.0 controller",
        axes: Sequence[str] | None = None,
        **kwargs: Any,
    ) -> None:
        kwargs.setdefault("timeout", 1000)  # ms, VISA
        kwargs.setdefault("read_termination", "\n")
        kwargs.setdefault("write_termination", "\n")
        kwargs.setdefault("asrl", {})
        asrl = dict(kwargs["asrl"])
        for key, value in (("baud_rate", 115200), ("data_bits", 8), ("parity", 0),
                           ("stop_bits", 10)):  # pyvisa: Parity.none = 0, StopBits.one = 10
            asrl.setdefault(key, value)
        kwargs["asrl"] = asrl
        self.lock = threading.RLock()
        self._rx = bytearray()
        self._last_command = ""
        self._stray_lf_possible = False
        self._flush_before_next = False
        self._axis_ids: tuple[str, ...] | None = None
        self._limits: dict[str, tuple[float, float]] = {}
        super().__init__(adapter, name, includeSCPI=False, **kwargs)
        self._configure_adapter_framing()
        if axes is not None:
            self._create_axes(axes)

    # -- framing -----------------------------------------------------------------------------
    def _configure_adapter_framing(self) -> None:
        """Make line reads stop at LF (the driver handles the GCS multi-line rule itself)."""
        adapter = self.adapter
        if isinstance(adapter, SerialAdapter) and not adapter.read_termination:
            adapter.read_termination = "\n"
        elif isinstance(adapter, VISAAdapter):
            connection = getattr(adapter, "connection", None)
            if hasattr(connection, "read_termination") and not connection.read_termination:
                connection.read_termination = "\n"

    def _send(self, data: bytes, label: str) -> None:
        if label.strip().upper() != "ERR?":
            self._last_command = label
        if self._flush_before_next:  # late bytes of a failed exchange must not become replies
            self._flush_before_next = False
            self._flush_input()
        try:
            self.adapter.write_bytes(data)
        except Exception as exc:
            if isinstance(exc, OSError) or (VisaIOError and isinstance(exc, VisaIOError)):
                raise GCSConnectionError(label, f"write failed: {exc}") from exc
            raise

    def write(self, command: str, **kwargs: Any) -> None:
        """Write one GCS command line; the LF is appended here (latin-1 encoded)."""
        self._send((command + "\n").encode("latin-1"), command)

    def _fetch(self) -> bytes:
        """Return the next chunk of reply bytes (up to an LF where the adapter can), b"" on
        timeout."""
        adapter = self.adapter  # one lookup: PyMeasure's attribute access is slow on hot paths
        try:
            if isinstance(adapter, ProtocolAdapter):
                return adapter.read_bytes(-1)
            return adapter.read_bytes(-1, break_on_termchar=True)
        except Exception as exc:
            if _is_timeout(exc):
                return b""
            if isinstance(exc, OSError) or (VisaIOError and isinstance(exc, VisaIOError)):
                raise GCSConnectionError(self._last_command, f"read failed: {exc}") from exc
            raise

    def _read_line_bytes(self) -> bytes:
        """Return one reply line including its LF, from the receive buffer or the adapter."""
        rx = self._rx
        while True:
            end = rx.find(b"\n")
            if end >= 0:
                line = bytes(rx[: end + 1])
                del rx[: end + 1]
                return line
            chunk = self._fetch()
            if not chunk:
                partial = bytes(rx)
                rx.clear()
                raise _NoReply(partial)
            rx.extend(chunk)

    def _read_lines(self) -> list[str]:
        """Read one complete reply by the space-before-LF rule; return its lines (latin-1,
        continuation spaces and LFs removed)."""
        lines: list[str] = []
        while len(lines) < _MAX_REPLY_LINES:
            text = self._read_line_bytes()[:-1].decode("latin-1")
            if self._stray_lf_possible:
                self._stray_lf_possible = False
                if text == "" and not lines:  # an LF after a #7 byte: tolerate it
                    continue
            if text.endswith(" "):
                lines.append(text[:-1])
                continue
            lines.append(text)
            return lines
        raise GCSReplyError(self._last_command, f"more than {_MAX_REPLY_LINES} reply lines")

    def _read_error_code(self) -> int:
        """Send ``ERR?`` and return the latched code (no exception for a non-zero code)."""
        self._send(b"ERR?\n", "ERR?")
        lines = self._read_lines()
        text = lines[0].strip() if len(lines) == 1 else ""
        if not (text.isdigit() or (text[:1] == "-" and text[1:].isdigit())):
            self._resync()
            raise GCSReplyError(self._last_command, f"unreadable ERR? reply {lines!r}")
        return int(text)

    def _flush_input(self) -> None:
        self._rx.clear()
        try:
            self.adapter.flush_read_buffer()
        except Exception:  # noqa: BLE001 - best effort; the next exchange will tell
            pass

    def _resync(self) -> None:
        """Drop buffered and pending input after a framing problem, now and again before the
        next command (bytes of the failed exchange may still be on their way)."""
        self._flush_input()
        self._flush_before_next = True

    def flush_input(self) -> None:
        """Drop every byte received but not yet read, now and again before the next command
        (for recovery after a timeout: late replies must not be taken for the next answer)."""
        with self.lock:
            self._resync()

    def _missing_reply(self, partial: bytes) -> GCSError:
        """Build the exception for a query that got no complete reply: ask ``ERR?``."""
        command = self._last_command
        detail = f"incomplete reply {partial!r}" if partial else "no reply within the timeout"
        try:
            code = self._read_error_code()
        except _NoReply:
            self._resync()
            return GCSTimeoutError(command, detail + "; no reply to ERR? either "
                                   "(controller off or connection lost?)")
        except GCSReplyError as exc:
            return GCSReplyError(command, f"{detail}; then {exc.detail}")
        if code:
            return GCSError(code, command)
        self._resync()  # a reply may still arrive late
        return GCSTimeoutError(command, detail + "; ERR? reports no error")

    def read(self, **kwargs: Any) -> str:
        """Read one complete reply (all lines of a multi-line reply joined by LF, without the
        continuation spaces); on a timeout ask ``ERR?`` and raise that :class:`GCSError`."""
        try:
            return "\n".join(self._read_lines())
        except _NoReply as missing:
            raise self._missing_reply(missing.partial) from None

    def _read_exact(self, count: int) -> bytes:
        """Read exactly ``count`` raw bytes (for the single-byte ``#7`` reply)."""
        data = bytearray(self._rx[:count])
        del self._rx[:count]
        while len(data) < count:
            try:
                chunk = self.adapter.read_bytes(count - len(data))
            except Exception as exc:
                if _is_timeout(exc):
                    chunk = b""
                elif isinstance(exc, OSError) or (VisaIOError and isinstance(exc, VisaIOError)):
                    raise GCSConnectionError(self._last_command, f"read failed: {exc}") from exc
                else:
                    raise
            if not chunk:
                raise self._missing_reply(bytes(data))
            data.extend(chunk)
        return bytes(data)

    def ask(self, command: str, query_delay: float | None = None) -> str:
        """Write ``command`` and read its complete reply, atomically."""
        with self.lock:
            return super().ask(command, query_delay)

    def check_errors(self) -> list:
        """Send ``ERR?``; raise :class:`GCSError` (code, text, the last command) on a non-zero
        code, otherwise return an empty list. Called after every set command."""
        with self.lock:
            command = self._last_command
            try:
                code = self._read_error_code()
            except _NoReply:
                raise GCSTimeoutError(command, "no reply to ERR?") from None
            if code:
                raise GCSError(code, command)
            return []

    def _clear_stop_error(self) -> None:
        """Read ``ERR?`` after HLT/STP/#24 and accept the expected code 10 (or 0)."""
        command = self._last_command
        try:
            code = self._read_error_code()
        except _NoReply:
            raise GCSTimeoutError(command, "no reply to ERR?") from None
        if code not in (0, STOPPED_BY_COMMAND):
            raise GCSError(code, command)

    # -- generic access ----------------------------------------------------------------------
    def send(self, command: str) -> None:
        """Send one GCS set command line as given and check ``ERR?`` (GCSError on failure)."""
        with self.lock:
            self.write(command)
            self.check_errors()

    def query(self, command: str) -> list[str]:
        """Send one GCS query line as given and return the reply lines (GCSError when the
        controller cannot execute it)."""
        with self.lock:
            self.write(command)
            return self.read().split("\n")

    # -- axes --------------------------------------------------------------------------------
    def _create_axes(self, axis_ids: Iterable[str]) -> None:
        ids = tuple(str(a).strip() for a in axis_ids)
        if not ids or any(not a or " " in a for a in ids) or len(set(ids)) != len(ids):
            raise ValueError(f"axes must be distinct non-empty identifiers, got {ids!r}")
        for axis_id in ids:
            self.add_child(PIGCSAxis, axis_id, collection="axis_channels", prefix="axis_")
        self._axis_ids = ids

    def connect(self) -> tuple[str, ...]:
        """Read the axis identifiers (``SAI?``) and create one :class:`PIGCSAxis` per axis, unless
        already done; return the axis ids."""
        with self.lock:
            if self._axis_ids is None:
                lines = self.query("SAI?")
                try:
                    self._create_axes(line.strip() for line in lines)
                except ValueError as exc:  # a garbled reply, not a caller error
                    self._resync()
                    raise GCSReplyError("SAI?", f"unusable axis list {lines!r}: {exc}") from None
            return self._axis_ids  # type: ignore[return-value]

    @property
    def axis_ids(self) -> tuple[str, ...]:
        """Get the axis identifiers in controller order (from ``SAI?`` on first use)."""
        return self.connect()

    def axis(self, axis_id: str) -> PIGCSAxis:
        """Return the channel of axis ``axis_id`` (ValueError for an unknown axis)."""
        ids = self.connect()
        if axis_id not in ids:
            raise ValueError(f"unknown axis {axis_id!r}; the controller has axes {ids}")
        return self.axis_channels[axis_id]

    def __getattr__(self, name: str) -> Any:
        # Lazy connection: ``controller.axis_1`` before connect() reads SAI? first.
        if name.startswith("axis_") and name != "axis_channels" and \
                self.__dict__.get("_axis_ids", ()) is None:
            self.connect()
            return getattr(self, name)
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    def _axes_or_all(self, axes: Iterable[str] | None) -> tuple[str, ...]:
        known = self.connect()
        if axes is None:
            return known
        chosen = tuple(str(a) for a in axes)
        for axis_id in chosen:
            if axis_id not in known:
                raise ValueError(f"unknown axis {axis_id!r}; the controller has axes {known}")
        if not chosen:
            raise ValueError("axes must name at least one axis")
        return chosen

    def _query_axes(self, mnemonic: str, axes: Iterable[str] | None) -> dict[str, str]:
        """Send ``"<mnemonic> a b c"`` and return {axis: value string} from the multi-line
        reply, checking that exactly the requested axes answered."""
        chosen = self._axes_or_all(axes)
        command = f"{mnemonic} {' '.join(chosen)}"
        with self.lock:
            lines = self.query(command)
            result: dict[str, str] = {}
            for line in lines:
                key, sep, value = line.partition("=")
                if not sep:
                    self._resync()
                    raise GCSReplyError(command, f"line {line!r} is not 'axis=value'")
                result[key.strip()] = value.strip()
            if sorted(result) != sorted(chosen) or len(lines) != len(chosen):
                self._resync()
                raise GCSReplyError(command, f"reply {lines!r} does not list axes {chosen}")
        return result

    def _query_axes_float(self, mnemonic: str, axes: Iterable[str] | None) -> dict[str, float]:
        raw = self._query_axes(mnemonic, axes)
        if not all(_is_gcs_number(v) for v in raw.values()):
            self._resync()
            raise GCSReplyError(mnemonic, f"not a number in {raw!r}")
        return {a: float(v) for a, v in raw.items()}

    def _query_axes_bool(self, mnemonic: str, axes: Iterable[str] | None) -> dict[str, bool]:
        raw = self._query_axes(mnemonic, axes)
        if any(v not in ("0", "1") for v in raw.values()):
            self._resync()
            raise GCSReplyError(mnemonic, f"not 0/1 in {raw!r}")
        return {a: v == "1" for a, v in raw.items()}

    # -- limits and moves --------------------------------------------------------------------
    def travel_limits(self, axes: Iterable[str] | None = None
                      ) -> dict[str, tuple[float, float]]:
        """Return {axis: (lower, upper)} soft travel limits in µm (``TMN?``/``TMX?``), read once
        per axis and cached (see :meth:`refresh_limits`)."""
        chosen = self._axes_or_all(axes)
        with self.lock:
            missing = [a for a in chosen if a not in self._limits]
            if missing:
                lows = self._query_axes_float("TMN?", missing)
                highs = self._query_axes_float("TMX?", missing)
                for a in missing:
                    self._limits[a] = (lows[a], highs[a])
            return {a: self._limits[a] for a in chosen}

    def refresh_limits(self) -> None:
        """Forget the cached travel limits; they are read again on next use."""
        with self.lock:
            self._limits.clear()

    def check_targets(self, targets_um: Mapping[str, float]) -> dict[str, float]:
        """Validate {axis: target µm} against the travel limits without sending a move; return
        the targets as floats. ValueError names axis, value and allowed range."""
        if not targets_um:
            raise ValueError("targets_um must name at least one axis")
        values = {str(a): float(v) for a, v in targets_um.items()}
        limits = self.travel_limits(values)
        for axis_id, value in values.items():
            low, high = limits[axis_id]
            if not (math.isfinite(value) and low <= value <= high):
                raise ValueError(
                    f"target for axis {axis_id!r} = {value!r} µm is outside the travel range "
                    f"[{low}, {high}] µm (TMN?/TMX?); nothing was sent")
        return values

    def move_all(self, targets_um: Mapping[str, float]) -> None:
        """Move several axes simultaneously with ONE ``MOV a v b v ...`` line, after checking
        every target against the limits (ValueError, nothing sent); then check ``ERR?``."""
        with self.lock:
            values = self.check_targets(targets_um)
            args = " ".join(f"{a} {_format_number(v)}" for a, v in values.items())
            self.write(f"MOV {args}")
            self.check_errors()

    def positions(self, axes: Iterable[str] | None = None) -> dict[str, float]:
        """Measure {axis: position µm} with one ``POS? a b c`` query (all axes by default)."""
        return self._query_axes_float("POS?", axes)

    def targets(self, axes: Iterable[str] | None = None) -> dict[str, float]:
        """Get {axis: commanded target µm} with one ``MOV? a b c`` query."""
        return self._query_axes_float("MOV?", axes)

    def servo_states(self, axes: Iterable[str] | None = None) -> dict[str, bool]:
        """Get {axis: servo on} with one ``SVO? a b c`` query."""
        return self._query_axes_bool("SVO?", axes)

    def set_servo(self, on: bool, axes: Iterable[str] | None = None) -> None:
        """Switch the closed-loop servo of ``axes`` (all by default) on or off in one ``SVO``
        line, then check ``ERR?``."""
        chosen = self._axes_or_all(axes)
        flag = "1" if on else "0"
        self.send("SVO " + " ".join(f"{a} {flag}" for a in chosen))

    def on_target_states(self, axes: Iterable[str] | None = None) -> dict[str, bool]:
        """Get {axis: on target} with one ``ONT? a b c`` query."""
        return self._query_axes_bool("ONT?", axes)

    def on_target_all(self, axes: Iterable[str] | None = None) -> bool:
        """Get whether every axis in ``axes`` (all by default) is on target (``ONT?``)."""
        return all(self.on_target_states(axes).values())

    def wait_until_on_target(
        self,
        timeout_s: float,
        should_stop: Callable[[], bool] | None = None,
        poll_s: float = 1e-3,
        sleep: Callable[[float], None] = time.sleep,
        monotonic: Callable[[], float] = time.monotonic,
        axes: Iterable[str] | None = None,
    ) -> bool:
        """Poll ``ONT?`` every ``poll_s`` s until all ``axes`` are on target (True), or until
        ``timeout_s`` s have passed or ``should_stop()`` is true (False).

        ``should_stop`` is checked before every poll and the loop never sleeps more than 1 s at a
        time. ``sleep``/``monotonic`` may be a simulated clock's ``sleep``/``now``.
        """
        if not (math.isfinite(timeout_s) and timeout_s >= 0):
            raise ValueError(f"timeout_s must be a finite number >= 0 s, got {timeout_s!r}")
        if not (math.isfinite(poll_s) and poll_s > 0):
            raise ValueError(f"poll_s must be a finite number > 0 s, got {poll_s!r}")
        chosen = self._axes_or_all(axes)
        deadline = monotonic() + timeout_s
        while True:
            if should_stop is not None and should_stop():
                return False
            if self.on_target_all(chosen):
                return True
            remaining = deadline - monotonic()
            if remaining <= 0:
                return False
            sleep(min(poll_s, remaining, 1.0))

    # -- stopping ----------------------------------------------------------------------------
    def halt(self, axes: Iterable[str] | None = None) -> None:
        """Halt motion smoothly (``HLT``, all axes when ``axes`` is None); the axes hold where
        they are. Reads and clears the error 10 that HLT latches (other codes raise)."""
        with self.lock:
            command = "HLT" if axes is None else "HLT " + " ".join(self._axes_or_all(axes))
            self.write(command)
            self._clear_stop_error()

    def stop(self) -> None:
        """Stop all axes (``STP``); reads and clears the error 10 it latches."""
        with self.lock:
            self.write("STP")
            self._clear_stop_error()

    def stop_all(self) -> None:
        """Stop all axes with the single control byte ``#24`` (0x18, no LF); reads and clears
        the error 10 it latches."""
        with self.lock:
            self._send(b"\x18", "#24")
            self._clear_stop_error()

    # -- single-byte status ------------------------------------------------------------------
    def motion_mask(self) -> int:
        """Get the bit mask of moving axes (``#5``, bit 0 = first axis)."""
        with self.lock:
            self._send(b"\x05", "#5")
            reply = self.read().strip()
            try:
                return int(reply, 16)
            except ValueError:
                self._resync()
                raise GCSReplyError("#5", f"not a hex mask: {reply!r}") from None

    def motion_status(self) -> dict[str, bool]:
        """Get {axis: moving} decoded from ``#5`` (bit i = i-th axis of ``SAI?``)."""
        ids = self.connect()
        mask = self.motion_mask()
        return {a: bool(mask >> i & 1) for i, a in enumerate(ids)}

    def ready(self) -> bool:
        """Get whether the controller is ready (``#7`` → single byte 0xB1 ready, 0xB0 busy)."""
        with self.lock:
            self._send(b"\x07", "#7")
            byte = self._read_exact(1)
            self._stray_lf_possible = True
            if byte == b"\xb1":
                return True
            if byte == b"\xb0":
                return False
            self._resync()
            raise GCSReplyError("#7", f"expected 0xB1 or 0xB0, got {byte!r}")


# -- opening a connection -----------------------------------------------------------------------
def open_gcs(address: str, timeout_s: float = 1.0, axes: Sequence[str] | None = None,
             name: str = "PI GCS 2.0 controller", wrap_link: LinkWrapper | None = None,
             **kwargs: Any) -> PIGCSController:
    """Open a GCS controller from an address and return the (not yet connected) controller.

    * ``"socket://127.0.0.1:50000"`` (any pyserial URL) or a device path (``"/dev/ttyUSB0"``,
      ``"COM3"``): pyserial (115200 8N1 for ports) in a SerialAdapter;
    * a VISA resource (``"TCPIP::192.168.0.5::50000::SOCKET"``, ``"ASRL/dev/ttyUSB0::INSTR"``):
      a VISAAdapter (``kwargs`` go to pyvisa, e.g. ``visa_library="@py"``).

    Reads and writes time out after ``timeout_s`` s; ``wrap_link`` wraps the pyserial port
    (fault injection). Raises :class:`~.errors.OpenFailed` naming the cause.
    """
    if not (math.isfinite(timeout_s) and 0 < timeout_s <= 60):
        raise ValueError(f"timeout_s must be in (0, 60] s, got {timeout_s!r}")
    if not isinstance(address, str) or not address:
        raise ValueError(f"address must be a non-empty string, got {address!r}")
    if transport.address_kind(address) == "visa":
        if "visa_library" not in kwargs:
            transport.require_visa()
        kwargs.setdefault("timeout", int(round(timeout_s * 1000)))
        try:
            controller = PIGCSController(address, name=name, axes=axes, **kwargs)
        except Exception as exc:  # noqa: BLE001 - pyvisa raises many kinds
            raise OpenFailed(address, f"cannot open the VISA resource {address}: {exc}") from exc
        transport.set_nodelay_visa(controller.adapter)
        return controller
    port = transport.open_serial(address, timeout_s=timeout_s, baudrate=115200,
                                 bytesize=serial.EIGHTBITS, parity=serial.PARITY_NONE,
                                 stopbits=serial.STOPBITS_ONE)
    if wrap_link is not None:
        port = wrap_link(port)
    adapter = SerialAdapter(port, write_termination="\n", read_termination="\n")
    return PIGCSController(adapter, name=name, axes=axes)
