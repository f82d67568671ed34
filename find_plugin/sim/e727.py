"""A byte-faithful emulator of a PI E-727 piezo controller speaking GCS 2.0.

Bytes as in ``shared/reference/pi-gcs.md``: LF-terminated command lines (several per write
allowed, a trailing CR is tolerated), the single control bytes 0x05 (``#5``), 0x07 (``#7``) and
0x18 (``#24``) without LF, commands and axis ids not case sensitive, several axes per line,
multi-line replies whose lines end with ``" \\n"`` except the last one (bare ``"\\n"``), numbers
as ``1=1.883246040e+01``.

Behaviour modelled:

* closed-loop settling: after ``MOV``/``MVR`` at time t0 from p0 to target T the true position is
  ``T + (p0 - T)·exp(-(t - t0)/settle_tau_s)``; ``ONT?`` is 1 when ``|p - T| < window``;
  ``POS?`` is the true position plus Gaussian sensor noise (``sensor_noise_um`` RMS);
* all-or-nothing ``MOV``/``MVR`` (a target outside TMN/TMX → error 7, nothing moves); servo off →
  error 5; ``MVR`` is relative to the last commanded target;
* latched errors, first error wins until ``ERR?`` reads and clears it; a query that cannot be
  executed gets no reply;
* a line longer than ``MAX_LINE_BYTES`` (1024 bytes without its LF; the real input-buffer size
  is not documented, so this cap is unverified) is discarded up to its LF and latches error 3
  (command length out of limits); control bytes inside it still act. Input is framed in time
  linear in its length, so no stream of bytes can make the framing stall;
* ``HLT``/``STP``/``#24`` freeze the axes where they are (the target becomes that position) and
  latch error 10;
* ``#5`` → hex mask of axes not yet within the window (``"0\\n"``), ``#7`` → the byte 0xB1 and LF
  (PI's own PIPython reads ``#7`` until an LF, so the controller sends one; our driver accepts
  the byte with or without it).

Error codes produced: 1 (a non-integer SVO flag), 2 (unknown command), 3 (line too long), 5 (move
with servo off), 7 (target outside limits), 8 (velocity outside (0, max_velocity_um_s]),
10 (stopped), 15 (invalid axis), 17 (SVO flag other than 0/1), 24 (wrong number of parameters: a
set command needs axis/value pairs, STP/ERR?/CSV?/*IDN? take none), 25 (a value that is not a
float).

Not modelled: VEL does not shape the motion (it is stored and reported), ``SPA``/``DCO``/``ATZ``,
wave generator and data recorder (all answer as unknown commands, error 2). The servo is on at
start (as an E-727 configured to power up in closed loop).

Every command advances a simulated clock (``clock.realtime`` False) by ``command_latency_s``: this
is how simulated time passes while a host polls ``ONT?``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from .clock import Clock
from .emulator import ByteEmulator

DEFAULT_IDN = "(c)2015 Physik Instrumente (PI) GmbH & Co. KG, E-727, 0116044408, 13.21.00.09"

#: Longest command line accepted, bytes without its LF (unverified: PI documents no input-buffer
#: size for the E-727; generous for any GCS line a host sends, small like a controller's buffer).
MAX_LINE_BYTES = 1024
_QUERIES_WITHOUT_ARGS = {"*IDN?", "CSV?", "ERR?"}


class _Refused(Exception):
    """Internal: the command is refused with a GCS error code."""

    def __init__(self, code: int) -> None:
        super().__init__(code)
        self.code = code


class _Axis:
    """State of one emulated closed-loop axis (µm, s)."""

    def __init__(self, name: str, low: float, high: float, start: float) -> None:
        self.name = name
        self.low = float(low)
        self.high = float(high)
        self.target = float(start)  # commanded target T
        self.p0 = float(start)  # position at the start of the current move
        self.t0 = 0.0  # start time of the current move
        self.servo = True
        self.velocity = 1000.0  # µm/s, stored only

    def position(self, t: float, tau: float) -> float:
        if t <= self.t0 or self.p0 == self.target:
            return self.p0 if t <= self.t0 else self.target
        return self.target + (self.p0 - self.target) * math.exp(-(t - self.t0) / tau)

    def start_move(self, target: float, t: float, tau: float) -> None:
        self.p0 = self.position(t, tau)
        self.t0 = t
        self.target = float(target)

    def freeze(self, t: float, tau: float) -> None:
        here = self.position(t, tau)
        self.p0 = here
        self.target = here
        self.t0 = t


class E727Emulator(ByteEmulator):
    """PI E-727 (GCS 2.0) emulator on a shared clock.

    :param clock: a :class:`~find_plugin.sim.clock.SimClock` or ``RealClock``.
    :param axes: axis identifiers in controller order (E-727: ``"1", "2", "3"``).
    :param limits_um: (TMN, TMX) per axis in µm.
    :param start_um: initial position (and target) per axis in µm.
    :param settle_tau_s: closed-loop settling time constant in s.
    :param on_target_window_um: ``ONT?`` window in µm.
    :param sensor_noise_um: RMS read-out noise added to ``POS?`` in µm.
    :param command_latency_s: simulated time each command takes (only with a simulated clock).
    :param stage_type: ``CST?`` answer for every axis.
    :param idn: ``*IDN?`` answer.
    :param seed: seed of the sensor-noise generator.
    """

    max_velocity_um_s = 1.0e5  # VEL accepted in (0, max_velocity_um_s]
    terminators = b"\n"
    control_bytes = b"\x05\x07\x18"  # #5, #7, #24
    max_line_bytes = MAX_LINE_BYTES

    def __init__(
        self,
        clock: Clock,
        axes: Sequence[str] = ("1", "2", "3"),
        limits_um: Sequence[tuple[float, float]] = ((0.0, 100.0),) * 3,
        start_um: Sequence[float] = (50.0, 50.0, 50.0),
        settle_tau_s: float = 1e-3,
        on_target_window_um: float = 0.01,
        sensor_noise_um: float = 0.003,
        command_latency_s: float = 2e-4,
        stage_type: str = "P-561.3CD",
        idn: str = DEFAULT_IDN,
        seed: int | None = 0,
    ) -> None:
        super().__init__()
        names = tuple(str(a) for a in axes)
        if not names or len({a.upper() for a in names}) != len(names) or any(
                not a or any(c.isspace() or c == "=" for c in a) for a in names):
            raise ValueError(f"axes must be distinct identifiers without spaces, got {axes!r}")
        if len(limits_um) != len(names) or len(start_um) != len(names):
            raise ValueError(f"limits_um and start_um need one entry per axis ({len(names)}), "
                             f"got {len(limits_um)} and {len(start_um)}")
        for name, (low, high), start in zip(names, limits_um, start_um, strict=True):
            if not (math.isfinite(low) and math.isfinite(high) and low < high):
                raise ValueError(f"limits_um for axis {name!r} must be finite with low < high, "
                                 f"got ({low!r}, {high!r})")
            if not low <= start <= high:
                raise ValueError(f"start_um for axis {name!r} = {start!r} is outside the limits "
                                 f"[{low}, {high}] µm")
        for pname, value in (("settle_tau_s", settle_tau_s),
                             ("on_target_window_um", on_target_window_um)):
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{pname} must be > 0, got {value!r}")
        for pname, value in (("sensor_noise_um", sensor_noise_um),
                             ("command_latency_s", command_latency_s)):
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{pname} must be >= 0, got {value!r}")
        self.clock = clock
        self.axis_names = names
        self._axes = [_Axis(n, lo, hi, s)
                      for n, (lo, hi), s in zip(names, limits_um, start_um, strict=True)]
        t = clock.now()
        for ax in self._axes:
            ax.t0 = t
        self._by_upper = {a.name.upper(): a for a in self._axes}
        self.settle_tau_s = float(settle_tau_s)
        self.on_target_window_um = float(on_target_window_um)
        self.sensor_noise_um = float(sensor_noise_um)
        self.command_latency_s = float(command_latency_s)
        self.stage_type = str(stage_type)
        self.idn = str(idn)
        self._rng = np.random.default_rng(seed)
        self._error = 0
        self.moves_log: list[tuple[float, dict[str, float]]] = []

    # -- public helpers for the simulator and tests -----------------------------------------
    @property
    def command_log(self) -> list[bytes]:
        """Every complete command received, in order (the ByteEmulator ``log``)."""
        return self.log

    def true_position_um(self, t_s: float | None = None) -> np.ndarray:
        """Return the true (noise-free) position of every axis in µm at time ``t_s`` (s on the
        emulator's clock; None: ``clock.now()``), in controller axis order.

        A time before the current move started gives that move's start point: the emulator
        keeps no older history, which is exact for any instant since the last ``MOV``.
        """
        with self._lock:
            t = self.clock.now() if t_s is None else float(t_s)
            return np.array([ax.position(t, self.settle_tau_s) for ax in self._axes])

    def moving_mask(self) -> int:
        """Return the bit mask of axes not yet within the on-target window now (what ``#5``
        answers; bit i = i-th axis), without sending anything."""
        with self._lock:
            return self._moving_mask()

    def restore_link(self) -> None:
        """Undo an injected disconnect (the cable plugged back in): input is accepted again;
        the controller keeps its state (targets, servo, latched error)."""
        with self._lock:
            self.disconnected = False
            self.clear_input()
            self._out.clear()

    def target_um(self) -> np.ndarray:
        """Return the commanded target of every axis in µm, in controller axis order."""
        with self._lock:
            return np.array([ax.target for ax in self._axes])

    def latched_error(self) -> int:
        """Return the currently latched error code without clearing it."""
        with self._lock:
            return self._error

    def inject_error(self, code: int) -> None:
        """Latch a spurious error ``code`` (first error wins until ``ERR?``)."""
        if int(code) <= 0:
            raise ValueError(f"code must be a positive GCS error code, got {code!r}")
        with self._lock:
            self._latch(int(code))

    def set_servo(self, axis: str, on: bool) -> None:
        """Switch the servo of ``axis`` behind the host's back (off: the axis holds where it
        is; on: the target becomes the current position)."""
        with self._lock:
            ax = self._by_upper.get(str(axis).upper())
            if ax is None:
                raise ValueError(f"unknown axis {axis!r}; axes are {self.axis_names}")
            ax.freeze(self.clock.now(), self.settle_tau_s)
            ax.servo = bool(on)

    # -- byte handling -----------------------------------------------------------------------
    def _on_control(self, byte: int) -> None:
        self._count_command(bytes([byte]))
        if self.disconnected:
            return
        self._tick()
        self._control(byte)

    def _on_line(self, line: bytes) -> None:
        line = line.rstrip(b"\r")
        if not line.strip():
            return
        self._count_command(line + b"\n")
        if self.disconnected:
            return
        self._tick()
        self._command(line.decode("latin-1"))

    def _on_overlong_line(self) -> None:
        self._latch(3)  # command length out of limits; the line is discarded up to its LF

    def _tick(self) -> None:
        if not getattr(self.clock, "realtime", False) and self.command_latency_s:
            self.clock.advance(self.command_latency_s)

    def _latch(self, code: int) -> None:
        if self._error == 0:
            self._error = code

    def _send_lines(self, lines: Sequence[str]) -> None:
        self._reply((" \n".join(lines) + "\n").encode("latin-1"))

    def _now_positions(self) -> list[float]:
        t = self.clock.now()
        return [ax.position(t, self.settle_tau_s) for ax in self._axes]

    def _moving_mask(self) -> int:
        mask = 0
        for i, (ax, p) in enumerate(zip(self._axes, self._now_positions(), strict=True)):
            if abs(p - ax.target) >= self.on_target_window_um:
                mask |= 1 << i
        return mask

    def _stop_all(self) -> None:
        t = self.clock.now()
        for ax in self._axes:
            ax.freeze(t, self.settle_tau_s)
        self._latch(10)

    def _control(self, byte: int) -> None:
        if byte == 0x05:
            self._reply(f"{self._moving_mask():X}\n".encode("latin-1"))
        elif byte == 0x07:
            self._reply(b"\xb1\n")
        else:  # 0x18, #24
            self._stop_all()

    # -- command parsing ---------------------------------------------------------------------
    def _axis(self, token: str) -> _Axis:
        ax = self._by_upper.get(token.upper())
        if ax is None:
            raise _Refused(15)
        return ax

    def _axes_arg(self, args: list[str]) -> list[_Axis]:
        """Axes of a query: all when no argument (or ``ALL``), else each named axis."""
        if not args or (len(args) == 1 and args[0].upper() == "ALL"):
            return list(self._axes)
        return [self._axis(a) for a in args]

    @staticmethod
    def _float(token: str) -> float:
        try:
            return float(token)
        except ValueError:
            raise _Refused(25) from None

    def _pairs(self, args: list[str]) -> list[tuple[_Axis, str]]:
        if not args or len(args) % 2:
            raise _Refused(24)
        return [(self._axis(a), v) for a, v in zip(args[::2], args[1::2], strict=True)]

    def _command(self, line: str) -> None:
        tokens = line.split()
        mnemonic, args = tokens[0].upper(), tokens[1:]
        handler = self._HANDLERS.get(mnemonic)
        try:
            if handler is None:
                raise _Refused(2)
            if mnemonic in _QUERIES_WITHOUT_ARGS and args:
                raise _Refused(24)
            handler(self, args)
        except _Refused as refused:
            self._latch(refused.code)  # a refused query sends nothing at all

    # set commands -------------------------------------------------------------------------
    def _mov(self, args: list[str], relative: bool = False) -> None:
        pairs = self._pairs(args)
        wanted: dict[str, float] = {}
        axes: dict[str, _Axis] = {}
        for ax, token in pairs:
            value = self._float(token)
            base = wanted.get(ax.name, ax.target) if relative else 0.0
            wanted[ax.name] = base + value
            axes[ax.name] = ax
        if any(not ax.servo for ax in axes.values()):
            raise _Refused(5)
        for name, value in wanted.items():
            ax = axes[name]
            if not (ax.low <= value <= ax.high):  # also refuses NaN
                raise _Refused(7)
        t = self.clock.now()
        for name, value in wanted.items():
            axes[name].start_move(value, t, self.settle_tau_s)
        self.moves_log.append((t, dict(wanted)))

    def _mvr(self, args: list[str]) -> None:
        self._mov(args, relative=True)

    def _svo(self, args: list[str]) -> None:
        pairs = self._pairs(args)
        flags = []
        for ax, token in pairs:
            try:
                flag = int(token)
            except ValueError:
                raise _Refused(1) from None
            if flag not in (0, 1):
                raise _Refused(17)
            flags.append((ax, bool(flag)))
        t = self.clock.now()
        for ax, on in flags:
            if on != ax.servo:
                ax.freeze(t, self.settle_tau_s)
                ax.servo = on

    def _vel(self, args: list[str]) -> None:
        pairs = self._pairs(args)
        values = []
        for ax, token in pairs:
            value = self._float(token)
            if not (0.0 < value <= self.max_velocity_um_s):
                raise _Refused(8)
            values.append((ax, value))
        for ax, value in values:
            ax.velocity = value

    def _hlt(self, args: list[str]) -> None:
        axes = self._axes_arg(args)
        t = self.clock.now()
        for ax in axes:
            ax.freeze(t, self.settle_tau_s)
        self._latch(10)

    def _stp(self, args: list[str]) -> None:
        if args:
            raise _Refused(24)
        self._stop_all()

    # queries ------------------------------------------------------------------------------
    def _idn(self, args: list[str]) -> None:
        self._send_lines([self.idn])

    def _csv(self, args: list[str]) -> None:
        self._send_lines(["2.0"])

    def _err(self, args: list[str]) -> None:
        code, self._error = self._error, 0
        self._send_lines([str(code)])

    def _sai(self, args: list[str]) -> None:
        if args and not (len(args) == 1 and args[0].upper() == "ALL"):
            raise _Refused(24)
        self._send_lines(list(self.axis_names))

    def _per_axis(self, args: list[str], value) -> None:
        axes = self._axes_arg(args)
        self._send_lines([f"{ax.name}={value(ax)}" for ax in axes])

    def _pos(self, args: list[str]) -> None:
        t = self.clock.now()
        axes = self._axes_arg(args)
        noise = (self._rng.normal(0.0, self.sensor_noise_um, len(axes))
                 if self.sensor_noise_um else np.zeros(len(axes)))
        self._send_lines([f"{ax.name}={ax.position(t, self.settle_tau_s) + n:.9e}"
                          for ax, n in zip(axes, noise, strict=True)])

    def _ont(self, args: list[str]) -> None:
        t = self.clock.now()
        window, tau = self.on_target_window_um, self.settle_tau_s
        self._per_axis(args, lambda ax: int(abs(ax.position(t, tau) - ax.target) < window))

    _HANDLERS = {
        "MOV": _mov,
        "MVR": _mvr,
        "SVO": _svo,
        "VEL": _vel,
        "HLT": _hlt,
        "STP": _stp,
        "*IDN?": _idn,
        "CSV?": _csv,
        "ERR?": _err,
        "SAI?": _sai,
        "POS?": _pos,
        "ONT?": _ont,
        "MOV?": lambda self, args: self._per_axis(args, lambda ax: f"{ax.target:.9e}"),
        "SVO?": lambda self, args: self._per_axis(args, lambda ax: int(ax.servo)),
        "VEL?": lambda self, args: self._per_axis(args, lambda ax: f"{ax.velocity:.9e}"),
        "TMN?": lambda self, args: self._per_axis(args, lambda ax: f"{ax.low:.9e}"),
        "TMX?": lambda self, args: self._per_axis(args, lambda ax: f"{ax.high:.9e}"),
        "CST?": lambda self, args: self._per_axis(args, lambda ax: self.stage_type),
    }
