"""The assembled simulated microscope: one clock, one sample, an E-727 and an SR400 emulator.

The counter's photons come from :meth:`Sample.detect` with the focus at the emulated stage's
TRUE position (not its noisy sensor reading), mapped from controller axes to (x, y, z) by
``axis_map``. Positions in µm, times in s.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from ..instruments.interfaces import Counter, Stage
from ..instruments.transport import LinkWrapper
from .adapter import EmulatorAdapter
from .clock import Clock, RealClock, SimClock
from .emulator import ByteEmulator
from .scenarios import Scenario, make_scenario, with_psf

DEFAULT_AXIS_MAP = {"x": "1", "y": "2", "z": "3"}
GCS_READ_TERMINATION = "\n"  # the GCS driver frames replies itself; LF lets reads stop per line
SR400_TERMINATION = "\r"  # SR400 RS-232: commands and replies end with CR


class SimulatedMicroscope:
    """A confocal microscope in software.

    :param scenario: a scenario name (see :func:`scenario_names`) or a built :class:`Scenario`.
    :param seed: seed of the scenario and of both emulators.
    :param psf: the PSF the sample is seen through: a preset name of
        :data:`~find_plugin.sim.optics.PSF_PRESETS` or a model (None / "gaussian": each
        emitter's own Gaussian); see :func:`~find_plugin.sim.scenarios.with_psf`.
    :param realtime: use a :class:`RealClock` (live demo) instead of a :class:`SimClock`.
    :param overrides: ``stage_<kw>=...`` go to ``E727Emulator`` (e.g. ``stage_settle_tau_s``,
        ``stage_sensor_noise_um``, ``stage_start_um``), ``counter_<kw>=...`` to
        ``SR400Emulator`` (e.g. ``counter_command_latency_s``); ``axis_map={"x": "1", ...}``
        maps sample axes to controller axes; ``clock=`` supplies a clock.

    Attributes: ``clock``, ``scenario``, ``sample``, ``stage_emulator``, ``counter_emulator``,
    ``axis_map``.
    """

    def __init__(self, scenario: str | Scenario = "default", seed: int = 0,
                 realtime: bool = False, psf: Any = None, **overrides: Any) -> None:
        stage_kw: dict[str, Any] = {}
        counter_kw: dict[str, Any] = {}
        axis_map = dict(DEFAULT_AXIS_MAP)
        clock: Clock | None = None
        for key, value in overrides.items():
            if key.startswith("stage_"):
                stage_kw[key[len("stage_"):]] = value
            elif key.startswith("counter_"):
                counter_kw[key[len("counter_"):]] = value
            elif key == "axis_map":
                axis_map = dict(value)
            elif key == "clock":
                clock = value
            else:
                raise ValueError(
                    f"unknown SimulatedMicroscope option {key!r} (use stage_<name>, "
                    f"counter_<name>, axis_map or clock)")
        if sorted(axis_map) != ["x", "y", "z"]:
            raise ValueError(f"axis_map must map exactly 'x', 'y', 'z', got {axis_map!r}")
        self.seed = int(seed)
        self.clock: Clock = clock if clock is not None else (
            RealClock() if realtime else SimClock())
        self.scenario: Scenario = (with_psf(scenario, psf) if isinstance(scenario, Scenario)
                                   else make_scenario(scenario, self.seed, psf))
        self.sample = self.scenario.sample
        self.axis_map: dict[str, str] = axis_map

        from .e727 import E727Emulator  # written alongside; imported lazily
        from .sr400 import SR400Emulator

        axes = tuple(stage_kw.pop("axes", ("1", "2", "3")))
        missing = [a for a in axis_map.values() if a not in axes]
        if missing:
            raise ValueError(f"axis_map {axis_map!r} names axes {missing} not in axes {axes!r}")
        self._axis_index = np.array([axes.index(axis_map[k]) for k in ("x", "y", "z")])
        start_xyz = np.asarray(stage_kw.pop("start_um", self.scenario.start_um), dtype=float)
        start_ctrl = np.full(len(axes), 50.0)
        start_ctrl[self._axis_index] = start_xyz
        stage_kw.setdefault("seed", self.seed)
        self.stage_emulator = E727Emulator(
            self.clock, axes=axes, start_um=tuple(start_ctrl), **stage_kw)
        counter_kw.setdefault("seed", self.seed)
        self.counter_emulator = SR400Emulator(self.clock, self._photons, **counter_kw)

    # -- physics glue ------------------------------------------------------------------------
    def _photons(self, t_start_s: float, duration_s: float) -> int:
        """Photon source of the counter: counts in [t_start_s, t_start_s + duration_s], with the
        focus at the stage's true position at mid-dwell (not when the period is read out)."""
        t_mid = t_start_s + 0.5 * duration_s
        return self.sample.detect(self.focus_position_um(t_mid), t_start_s, duration_s)

    def focus_position_um(self, t_s: float | None = None) -> np.ndarray:
        """Return the stage's true (x, y, z) position in µm at ``t_s`` (s; None: now), i.e. the
        focus in sample space."""
        true = self.stage_emulator.true_position_um(t_s)
        return np.asarray(true, dtype=float)[self._axis_index]

    # -- sample faults (tests, soak runs) -----------------------------------------------------
    def bleach_emitter(self, i: int = 0, t_s: float | None = None) -> None:
        """Make emitter ``i`` bleach at ``t_s`` (s; None: now), irreversibly."""
        self.sample.bleach(i, self.clock.now() if t_s is None else float(t_s))

    def displace_emitter(self, i: int, offset_um) -> None:
        """Move emitter ``i`` by ``offset_um`` (x, y, z) µm at once (a jump of the sample)."""
        self.sample.displace(i, offset_um)

    def scale_brightness(self, factor: float, i: int | None = None) -> None:
        """Multiply the peak rate of emitter ``i`` (None: every emitter) by ``factor`` (e.g. a
        laser power jump that drives the detector above its safe rate)."""
        self.sample.scale_brightness(factor, i)

    def true_emitter_position_um(self, i: int = 0, t: float | None = None) -> np.ndarray:
        """Return emitter ``i``'s true (x, y, z) position in µm at time ``t`` (s; None: now)."""
        return self.sample.emitter_position_um(i, self.clock.now() if t is None else t)

    def true_peak_position_um(self, i: int = 0, t: float | None = None) -> np.ndarray:
        """Return where emitter ``i``'s confocal maximum is, (x, y, z) µm at ``t`` (s; None:
        now): its true position plus the PSF's focal shift (the same for a Gaussian)."""
        return self.sample.peak_position_um(i, self.clock.now() if t is None else t)

    # -- transports ---------------------------------------------------------------------------
    def stage_adapter(self, timeout_s: float = 1.0, wrap_link: LinkWrapper | None = None
                      ) -> EmulatorAdapter:
        """Return a new in-process adapter to the E-727 emulator (reads stop at LF);
        ``wrap_link`` wraps the emulator's feed/take link (fault injection)."""
        link = self.stage_emulator if wrap_link is None else wrap_link(self.stage_emulator)
        return EmulatorAdapter(link, timeout_s, read_termination=GCS_READ_TERMINATION)

    def counter_adapter(self, timeout_s: float = 1.0, wrap_link: LinkWrapper | None = None
                        ) -> EmulatorAdapter:
        """Return a new in-process adapter to the SR400 emulator (CR-terminated both ways)."""
        link = self.counter_emulator if wrap_link is None else wrap_link(self.counter_emulator)
        return EmulatorAdapter(link, timeout_s, read_termination=SR400_TERMINATION,
                               write_termination=SR400_TERMINATION)

    def open_drivers(self, timeout_s: float = 0.2, wrap_link: LinkWrapper | None = None,
                     counter_margin_s: float = 0.5) -> tuple[Stage, Counter]:
        """Return the real drivers (E-727 GCSStage, SR400Counter) on in-process adapters to
        the emulators, on the simulated clock: every byte a real instrument would see is
        exchanged. ``wrap_link`` wraps each emulator link (fault injection)."""
        from ..instruments.gcs_stage import gcs_stage_on
        from ..instruments.sr400_counter import sr400_counter_on

        clock = self.clock
        stage = gcs_stage_on(self.stage_adapter(timeout_s, wrap_link),
                             name="E-727 (simulated)", axis_map=self.axis_map,
                             sleep=clock.sleep, monotonic=clock.now)
        counter = sr400_counter_on(self.counter_adapter(timeout_s, wrap_link),
                                   name="SR400 (simulated)", dwell_s=self.scenario.dwell_s,
                                   sleep=clock.sleep, monotonic=clock.now,
                                   timeout_margin_s=counter_margin_s)
        return stage, counter

    def __repr__(self) -> str:
        psf = self.scenario.psf.name if self.scenario.psf is not None else "gaussian"
        return (f"<SimulatedMicroscope scenario={self.scenario.name!r} psf={psf!r} "
                f"seed={self.seed} clock={type(self.clock).__name__}>")


def at_command(emulator: ByteEmulator, count: int, action: Callable[[], object],
               then: Callable[[], object] | None = None) -> None:
    """Call ``action()`` once, just before ``emulator`` executes its ``count``-th command
    (1-based, counted on ``emulator.log``); ``then()`` (optional) once before the next one.

    This is how a fault is armed "at a chosen point" of a run: e.g.
    ``at_command(e727, 40, lambda: setattr(e727.faults, "drop_reply", 1.0),
    lambda: setattr(e727.faults, "drop_reply", 0.0))`` drops exactly the reply to command 40.
    A command counted before the call never triggers.
    """
    if int(count) < 1:
        raise ValueError(f"count must be >= 1, got {count!r}")
    original = emulator._count_command
    state = {"fired": False, "undone": then is None}

    def counting(command: bytes) -> None:
        n = len(emulator.log) + 1  # this command's number
        if not state["fired"] and n >= count:
            state["fired"] = True
            action()
        elif state["fired"] and not state["undone"]:
            state["undone"] = True
            then()
        original(command)

    emulator._count_command = counting  # type: ignore[method-assign]


def fault_next_reply(emulator: ByteEmulator, attribute: str, value: float) -> None:
    """Apply the byte fault ``emulator.faults.<attribute> = value`` (``drop_reply``,
    ``garble`` or ``delay_s``) to the emulator's next reply only, then switch it off again.

    Commands that have no reply (a GCS ``MOV``, an SR400 ``CS``) do not use it up, so
    ``at_command(e, k, lambda: fault_next_reply(e, "drop_reply", 1.0))`` drops exactly one
    reply: the first one at or after command ``k``.
    """
    if not hasattr(emulator.faults, attribute):
        raise ValueError(f"unknown byte fault {attribute!r}")
    original = emulator._reply

    def reply(data: bytes) -> None:
        if not data or emulator.disconnected:
            original(data)
            return
        emulator._reply = original  # type: ignore[method-assign]
        setattr(emulator.faults, attribute, value)
        try:
            original(data)
        finally:
            setattr(emulator.faults, attribute, 0.0)

    emulator._reply = reply  # type: ignore[method-assign]
