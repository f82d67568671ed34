"""The assembled simulated microscope: one clock, one sample, an E-727 and an SR400 emulator.

The counter's photons come from :meth:`Sample.detect` with the focus at the emulated stage's
TRUE position (not its noisy sensor reading), mapped from controller axes to (x, y, z) by
``axis_map``. Positions in µm, times in s.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .adapter import EmulatorAdapter
from .clock import Clock, RealClock, SimClock
from .scenarios import Scenario, make_scenario

DEFAULT_AXIS_MAP = {"x": "1", "y": "2", "z": "3"}
GCS_READ_TERMINATION = "\n"  # the GCS driver frames replies itself; LF lets reads stop per line
SR400_TERMINATION = "\r"  # SR400 RS-232: commands and replies end with CR


class SimulatedMicroscope:
    """A confocal microscope in software.

    :param scenario: a scenario name (see :func:`scenario_names`) or a built :class:`Scenario`.
    :param seed: seed of the scenario and of both emulators.
    :param realtime: use a :class:`RealClock` (live demo) instead of a :class:`SimClock`.
    :param overrides: ``stage_<kw>=...`` go to ``E727Emulator`` (e.g. ``stage_settle_tau_s``,
        ``stage_sensor_noise_um``, ``stage_start_um``), ``counter_<kw>=...`` to
        ``SR400Emulator`` (e.g. ``counter_command_latency_s``); ``axis_map={"x": "1", ...}``
        maps sample axes to controller axes; ``clock=`` supplies a clock.

    Attributes: ``clock``, ``scenario``, ``sample``, ``stage_emulator``, ``counter_emulator``,
    ``axis_map``.
    """

    def __init__(self, scenario: str | Scenario = "default", seed: int = 0,
                 realtime: bool = False, **overrides: Any) -> None:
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
        self.scenario: Scenario = (scenario if isinstance(scenario, Scenario)
                                   else make_scenario(scenario, self.seed))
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
        """Photon source of the counter: counts in [t_start_s, t_start_s + duration_s]."""
        return self.sample.detect(self.focus_position_um(), t_start_s, duration_s)

    def focus_position_um(self) -> np.ndarray:
        """Return the stage's true (x, y, z) position in µm now (the focus in sample space)."""
        return np.asarray(self.stage_emulator.true_position_um(), dtype=float)[self._axis_index]

    def true_emitter_position_um(self, i: int = 0, t: float | None = None) -> np.ndarray:
        """Return emitter ``i``'s true (x, y, z) position in µm at time ``t`` (s; None: now)."""
        return self.sample.emitter_position_um(i, self.clock.now() if t is None else t)

    # -- transports ---------------------------------------------------------------------------
    def stage_adapter(self, timeout_s: float = 1.0) -> EmulatorAdapter:
        """Return a new in-process adapter to the E-727 emulator (reads stop at LF)."""
        return EmulatorAdapter(self.stage_emulator, timeout_s,
                               read_termination=GCS_READ_TERMINATION)

    def counter_adapter(self, timeout_s: float = 1.0) -> EmulatorAdapter:
        """Return a new in-process adapter to the SR400 emulator (CR-terminated both ways)."""
        return EmulatorAdapter(self.counter_emulator, timeout_s,
                               read_termination=SR400_TERMINATION,
                               write_termination=SR400_TERMINATION)

    def __repr__(self) -> str:
        return (f"<SimulatedMicroscope scenario={self.scenario.name!r} seed={self.seed} "
                f"clock={type(self.clock).__name__}>")
