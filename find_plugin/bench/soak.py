"""``find-plugin bench soak``: a simulated overnight survey with faults injected at random.

A field of ``--emitters`` emitters (default 1000; I_max 25-250 kcps, SNR 5-50, 10 % of them
blinking) is surveyed by the real :class:`~find_plugin.procedures.survey_procedure.SurveyProcedure`
in a PyMeasure Worker writing a Results CSV, through the real drivers (PIGCSController + GCSStage,
SR400 + SR400Counter) and the emulators over the in-process adapter. Between the adapter and each
emulator sits a :class:`FaultyLink` (it only calls the emulator's ``feed``/``take``, like every
transport) that drops, garbles or delays one reply, or at a random command injects a spurious GCS
error, switches a servo off, makes the SR400 overflow or reject a command (at a command drawn
within what an emitter uses on that link, whatever the method). Bleaching emitters bleach a
random 0.3-3 s after the survey reaches them. At most one fault per emitter (a fault
"episode", probability ``--fault-rate``).

After each emitter the harness (as an operator would) switches a servo that the fault turned off
back on, audits the E-727 emulator's command log (every MOV target inside the travel) and then
clears the emulators' logs, which would otherwise grow with every command. Reported: emitters
done, outcomes, per fault kind injected / seen (the row's outcome or reason, or a warning logged
while that emitter ran) / survived (the survey went on to the next emitter with every move inside
the travel), rows lost (emitters attempted minus rows on disk), memory at 10 %, 50 % and 100 % of
the run (tracemalloc current/peak and the process's max RSS), wall and simulated time.
"""

from __future__ import annotations

import argparse
import logging
import math
import resource
import sys
import time
import tracemalloc
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .faults import FAULT_WEIGHTS, LINK_TIMEOUT_S, FaultyLink
from .report import add_output_arguments, publish
from .soak_summary import SoakRun, report_markdown, summarise

log = logging.getLogger(__name__)

TRAVEL_UM = (0.0, 100.0)  # the emulated P-561 travel per axis (µm)


# -- the simulated field -----------------------------------------------------------------------
def soak_scenario(n: int, seed: int):
    """Return a Scenario with ``n`` emitters in x, y 3-97 µm, z 49.5-50.5 µm (10 % blinking)."""
    from ..sim.field import coarse_positions_um, random_field
    from ..sim.sample import Detector, Sample
    from ..sim.scenarios import Scenario

    rng = np.random.default_rng(seed)
    spacing = min(2.0, 0.7 * 94.0 / math.sqrt(max(n, 1)))
    emitters = random_field(n, ((3.0, 97.0), (3.0, 97.0), (49.5, 50.5)), rng,
                            reference_dwell_s=0.01, background_cps=1000.0, dark_cps=100.0,
                            min_spacing_um=spacing, blinking_fraction=0.1)
    for k, e in enumerate(emitters):
        e.name = f"E{k:04d}"
    sample = Sample(emitters, 1000.0, Detector(dark_cps=100.0), None, seed=seed)
    coarse = coarse_positions_um(emitters, rng, (0.5, 2.0))
    return Scenario(name="soak", seed=seed, sample=sample, emitters=emitters,
                    start_um=coarse[0].copy(), dwell_s=0.01, coarse_positions_um=coarse,
                    description=f"soak field of {n} emitters", target_snr=None)


def _open_faulty(scope, seed: int):
    """Open the hardware on ``scope`` (a SimulatedMicroscope) exactly as the procedures do
    (:func:`~find_plugin.hardware.open_hardware`: real drivers, one-recovery wrappers), with a
    :class:`FaultyLink` wrapped around each emulator link; return (hardware, stage link,
    counter link)."""
    from ..hardware import open_hardware

    rng = np.random.default_rng(seed + 1)
    links: dict[int, FaultyLink] = {}

    def wrap(emulator):
        links[id(emulator)] = FaultyLink(emulator, rng)
        return links[id(emulator)]

    hw = open_hardware(microscope=scope, timeout_s=LINK_TIMEOUT_S, wrap_link=wrap)
    return hw, links[id(scope.stage_emulator)], links[id(scope.counter_emulator)]


# -- bookkeeping -------------------------------------------------------------------------------
class _WarningCounter(logging.Handler):
    """Counts WARNING+ records (the package's and PyMeasure's) while an emitter runs."""

    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.count = 0
        self.last_error = ""

    def emit(self, record: logging.LogRecord) -> None:
        self.count += 1
        if record.levelno >= logging.ERROR:
            self.last_error = record.getMessage()[:200]


@dataclass
class Episode:
    """One emitter's fault (or none)."""

    name: str
    kind: str | None
    fired: bool = False
    outcome: str = ""
    reason: str = ""
    warnings: int = 0
    moves_outside: int = 0
    blinking: bool = False
    stops: int = 0  # times it stopped the survey (which the harness then resumed)


@dataclass
class SoakState:
    """What the harness collects during a run."""

    episodes: list[Episode] = field(default_factory=list)
    memory: list[dict] = field(default_factory=list)
    moves_checked: int = 0
    moves_outside: int = 0


class SoakHarness:
    """Arms a random fault per emitter and audits each emitter's commands (see module doc)."""

    def __init__(self, scope, scenario, fault_rate: float, rng: np.random.Generator,
                 total: int, trace_memory: bool) -> None:
        self.scope = scope
        self.scenario = scenario
        self.fault_rate = float(fault_rate)
        self.rng = rng
        self.total = total
        self.trace_memory = trace_memory
        self.state = SoakState()
        self.index = {e.name: k for k, e in enumerate(scenario.emitters)}
        self.warnings = _WarningCounter()
        self.current: Episode | None = None
        self.t0 = time.monotonic()
        # commands used per emitter on each link (total, emitters), see arm()
        self._per_emitter = {"stage": [0.0, 0], "counter": [0.0, 0]}
        self._at_arm = (0, 0)
        kinds = list(FAULT_WEIGHTS)
        weights = np.array([FAULT_WEIGHTS[k] for k in kinds])
        self._kinds, self._p = kinds, weights / weights.sum()

    def attach(self, hw, stage_link: FaultyLink, counter_link: FaultyLink) -> None:
        """Use newly opened hardware (a new run after a resume)."""
        self.hw, self.stage_link, self.counter_link = hw, stage_link, counter_link
        self._at_arm = (0, 0)  # new links count from zero

    def stopped(self) -> None:
        """The survey stopped (a hardware fault): note it, fix the servo, keep the episode
        (the resumed survey redoes that emitter)."""
        if self.current is not None:
            self.current.stops += 1
            self.current.fired = (self.current.fired or self.stage_link.fired
                                  or self.counter_link.fired)
        self._servo_on()

    def _servo_on(self) -> None:
        emu = self.scope.stage_emulator
        for axis in emu.axis_names:  # the operator's fix after a "servo off" fault
            with emu._lock:
                servo_off = not emu._by_upper[axis.upper()].servo
            if servo_off:
                emu.set_servo(axis, True)

    # -- per emitter ------------------------------------------------------------------------
    def arm(self, name: str) -> None:
        """Start the episode of emitter ``name``: maybe arm one fault (not on a retry)."""
        if self.current is not None and self.current.name == name:
            return  # the survey redoes the emitter it stopped at: the fault has happened
        k = self.index[name]
        kind = None
        if self.rng.random() < self.fault_rate:
            kind = str(self.rng.choice(self._kinds, p=self._p))
        blinking = bool(self.scenario.emitters[k].blinks)
        self.current = Episode(name, kind, blinking=blinking)
        self.warnings.count = 0
        self._at_arm = (self.stage_link.commands, self.counter_link.commands)
        if kind is not None:
            self._arm_fault(kind, k)

    def _arm_fault(self, kind: str, k: int) -> None:
        """Arm a fault of ``kind`` on emitter ``k``'s episode, on the link it belongs to."""
        # within the mean commands an emitter used on the link (a guess for the first five)
        (st, sn), (ct, cn) = self._per_emitter["stage"], self._per_emitter["counter"]
        stage_n = int(self.rng.integers(1, max(2, int(st / sn if sn >= 5 else 150))))
        counter_n = int(self.rng.integers(1, max(2, int(ct / cn if cn >= 5 else 50))))
        emu_stage, emu_counter = self.scope.stage_emulator, self.scope.counter_emulator
        link_kind = {"dropped": "drop", "garbled": "garble"}
        if kind.startswith("gcs reply") or kind.startswith("sr400 reply"):
            word = kind.split()[-1]
            fault = link_kind.get(word) or str(self.rng.choice(["delay_short", "delay_long"]))
            link = self.stage_link if kind.startswith("gcs") else self.counter_link
            link.arm(fault, stage_n if link is self.stage_link else counter_n)
        elif kind == "gcs spurious error":
            code = int(self.rng.choice([1, 2, 5, 7, 15, 24]))
            self.stage_link.arm("action", stage_n, lambda: emu_stage.inject_error(code))
        elif kind == "servo off":
            axis = str(self.rng.choice(list(emu_stage.axis_names)))
            self.stage_link.arm("action", stage_n, lambda: emu_stage.set_servo(axis, False))
        elif kind == "counter overflow":
            self.counter_link.arm("action", counter_n, emu_counter.inject_overflow)
        elif kind == "sr400 command error":
            self.counter_link.arm("action", counter_n, emu_counter.inject_command_error)
        elif kind == "bleaching":  # bleaches 0.3-3 s (simulated) after the survey arrives
            self.scope.sample.bleach(k, self.hw.clock.now() + float(self.rng.uniform(0.3, 3)))
            self.current.fired = True

    def finish(self, row: dict) -> bool:
        """End the episode of the emitter whose summary row this is; restore and audit.
        Returns False for a row that is not the current emitter's (a resumed, copied row)."""
        from ..loops import columns as C

        ep = self.current
        if ep is None or row.get(C.NAME) != ep.name:
            return False
        ep.fired = ep.fired or self.stage_link.fired or self.counter_link.fired
        self.stage_link.disarm()
        self.counter_link.disarm()
        for link, used in (("stage", self.stage_link.commands - self._at_arm[0]),
                           ("counter", self.counter_link.commands - self._at_arm[1])):
            self._per_emitter[link] = [self._per_emitter[link][0] + max(used, 0),
                                       self._per_emitter[link][1] + (used > 0)]
        ep.outcome, ep.reason = str(row[C.OUTCOME]), str(row[C.REASON])
        ep.warnings = self.warnings.count
        emu = self.scope.stage_emulator
        self._servo_on()
        for _, targets in emu.moves_log:  # audit: every commanded target inside the travel
            self.state.moves_checked += 1
            if any(not TRAVEL_UM[0] <= v <= TRAVEL_UM[1] for v in targets.values()):
                ep.moves_outside += 1
        self.state.moves_outside += ep.moves_outside
        emu.log.clear()
        emu.moves_log.clear()
        self.scope.counter_emulator.log.clear()
        self.state.episodes.append(ep)
        self.current = None
        done = len(self.state.episodes)
        marks = {max(1, round(self.total * f)) for f in (0.1, 0.5, 1.0)}
        if done in marks or done % max(1, self.total // 20) == 0:
            self.sample_memory(done)
        return True

    def sample_memory(self, done: int) -> None:
        """Record memory use after ``done`` emitters."""
        current = peak = math.nan
        if self.trace_memory and tracemalloc.is_tracing():
            current, peak = (v / 2**20 for v in tracemalloc.get_traced_memory())
        rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # kB -> MiB (Linux)
        self.state.memory.append({"emitters done": done, "fraction": done / self.total,
                                  "traced current (MiB)": current, "traced peak (MiB)": peak,
                                  "max RSS (MiB)": rss,
                                  "wall (s)": time.monotonic() - self.t0})


def _soak_procedure_class():
    from ..loops import columns as C
    from ..procedures.survey import SurveyProcedure

    class SoakSurveyProcedure(SurveyProcedure):
        """The real SurveyProcedure on the faulty simulated hardware, with the soak harness."""

        def __init__(self, hardware=None, harness: SoakHarness | None = None, **kwargs) -> None:
            super().__init__(**kwargs)
            self.soak_hardware = hardware
            self.harness = harness

        def open(self):
            return self.soak_hardware

        def execute(self) -> None:
            harness = self.harness
            emit = self.emit

            names = [t.name for t in self.targets]
            done = {r[C.NAME] for r in self.previous_rows}
            todo = [n for n in names if n not in done]

            def emit_and_advance(topic, record):
                emit(topic, record)
                if topic == "results" and C.NAME in record and harness.finish(record):
                    k = todo.index(record[C.NAME]) + 1
                    if k < len(todo):
                        harness.arm(todo[k])

            self.emit = emit_and_advance
            if todo:
                harness.arm(todo[0])
            super().execute()

    return SoakSurveyProcedure


# -- the run -----------------------------------------------------------------------------------
def run_soak(n_emitters: int = 1000, seed: int = 0, fault_rate: float = 0.35,
             directory: str | Path | None = None, trace_memory: bool = True,
             max_iterations: int = 20, trace_periods: int = 20,
             progress: Callable[[str], object] | None = None) -> dict:
    """Run the soak and return its results (see the module docstring)."""
    from ..sim.microscope import SimulatedMicroscope

    _check_soak(n_emitters, fault_rate)
    out_dir = _output_directory(directory)
    scenario = soak_scenario(n_emitters, seed)
    listed = out_dir / "soak_emitters.csv"
    listed.write_text(scenario.emitter_list_csv(), encoding="utf-8")
    if trace_memory:
        tracemalloc.start(1)
    t0 = time.monotonic()
    scope = SimulatedMicroscope(scenario, seed=seed)
    sim0 = scope.clock.now()
    harness = SoakHarness(scope, scenario, fault_rate, np.random.default_rng(seed + 2),
                          n_emitters, trace_memory)
    settings = dict(emitter_file=str(listed), scenario="field", seed=seed,
                    max_iterations=max_iterations, trace_periods=trace_periods,
                    box_half_size=2.0)
    with _warnings_counted(harness.warnings):
        path, status, stop_reasons = _survey_resuming(scope, harness, out_dir, settings, seed,
                                                      n_emitters, progress)
    target = scope.stage_emulator.target_um()
    inside = bool(np.all((target >= TRAVEL_UM[0]) & (target <= TRAVEL_UM[1])))
    run = SoakRun(wall_s=time.monotonic() - t0, sim_s=scope.clock.now() - sim0,
                  final_target_inside=inside, status=status, path=path,
                  n_emitters=n_emitters, seed=seed, fault_rate=fault_rate)
    if trace_memory:
        tracemalloc.stop()
    result = summarise(harness, scenario, run)
    result["summary"]["survey resumes"] = len(stop_reasons)
    result["stop reasons"] = stop_reasons
    return result


def _check_soak(n_emitters: int, fault_rate: float) -> None:
    if n_emitters < 1:
        raise ValueError(f"n_emitters must be >= 1, got {n_emitters!r}")
    if not 0 <= fault_rate <= 1:
        raise ValueError(f"fault_rate must be in [0, 1], got {fault_rate!r}")


def _output_directory(directory: str | Path | None) -> Path:
    import tempfile

    out_dir = Path(directory) if directory is not None else Path(tempfile.mkdtemp(prefix="soak_"))
    out_dir.mkdir(parents=True, exist_ok=True)
    return out_dir


@contextmanager
def _warnings_counted(handler: logging.Handler):
    """Count the package's and PyMeasure's warnings with ``handler`` instead of printing them
    (thousands are expected), then restore the loggers."""
    loggers = [logging.getLogger("find_plugin"), logging.getLogger("pymeasure")]
    saved = [(lg.propagate, lg.level) for lg in loggers]
    for lg in loggers:
        lg.addHandler(handler)
        lg.propagate = False
        lg.setLevel(logging.WARNING)
    try:
        yield
    finally:
        for lg, (propagate, level) in zip(loggers, saved, strict=True):
            lg.removeHandler(handler)
            lg.propagate, lg.level = propagate, level


def _survey_resuming(scope, harness: SoakHarness, out_dir: Path, settings: dict, seed: int,
                     n_emitters: int, progress) -> tuple[Path, str, list[str]]:
    """Run the survey procedure, resuming it after each hardware fault that stops it; return
    the CSV, the run's status and why each stop happened."""
    from ..procedures.headless import HeadlessRunError, run_headless

    cls = _soak_procedure_class()
    status, resume, stop_reasons = "finished", "", []
    while True:
        hw, stage_link, counter_link = _open_faulty(scope, seed + len(stop_reasons))
        harness.attach(hw, stage_link, counter_link)
        procedure = cls(hardware=hw, harness=harness, resume_from=resume, **settings)
        try:
            path = run_headless(procedure, out_dir, progress=False)
            break
        except HeadlessRunError as exc:  # a hardware fault stopped the survey: resume it
            path, resume = exc.path, str(exc.path)
            stop_reasons.append(harness.warnings.last_error)
            harness.stopped()
            if progress is not None:
                progress(f"survey stopped ({harness.warnings.last_error}); resuming")
            if len(stop_reasons) > max(10, n_emitters // 5):
                status = f"gave up after {len(stop_reasons)} resumes: {exc}"
                break
    if stop_reasons:
        status += f" after {len(stop_reasons)} resumes"
    return path, status, stop_reasons


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``bench soak`` options."""
    parser.add_argument("--emitters", type=int, default=1000,
                        help="emitters in the simulated field (default 1000)")
    add_output_arguments(parser)
    parser.add_argument("--seed", type=int, default=0, help="base random seed (default 0)")
    parser.add_argument("--fault-rate", type=float, default=0.35,
                        help="probability of a fault per emitter (default 0.35)")
    parser.add_argument("--output", type=Path, default=None,
                        help="directory for the survey CSV (default: a temporary one)")
    parser.add_argument("--no-tracemalloc", action="store_true",
                        help="skip tracemalloc (faster; max RSS only)")


def run(args: argparse.Namespace) -> int:
    """Run ``bench soak`` from parsed arguments; exit 1 if a row was lost or not all done."""
    try:
        result = run_soak(args.emitters, args.seed, args.fault_rate, args.output,
                          trace_memory=not args.no_tracemalloc)
    except ValueError as exc:
        sys.stderr.write(f"error: {exc}\n")
        return 2
    command = "find-plugin bench soak " + " ".join(
        f"--{k.replace('_', '-')} {v}" for k, v in
        (("emitters", args.emitters), ("seed", args.seed)))
    publish(report_markdown(result, command), result, args.json, args.markdown)
    s = result["summary"]
    ok = s["rows lost"] == 0 and s["emitters done"] == args.emitters and \
        s["duplicate rows"] == 0 and s["moves outside travel"] == 0
    return 0 if ok else 1
