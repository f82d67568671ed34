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
from collections import Counter as Tally
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .faults import FAULT_WEIGHTS, LINK_TIMEOUT_S, FaultyLink
from .report import add_output_arguments, markdown_table, publish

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
        if kind is None:
            return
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
    import tempfile

    from ..loops import columns as C
    from ..loops.survey import read_survey_rows
    from ..procedures.headless import HeadlessRunError, run_headless

    if n_emitters < 1:
        raise ValueError(f"n_emitters must be >= 1, got {n_emitters!r}")
    if not 0 <= fault_rate <= 1:
        raise ValueError(f"fault_rate must be in [0, 1], got {fault_rate!r}")
    out_dir = Path(directory) if directory is not None else Path(tempfile.mkdtemp(prefix="soak_"))
    out_dir.mkdir(parents=True, exist_ok=True)
    scenario = soak_scenario(n_emitters, seed)
    listed = out_dir / "soak_emitters.csv"
    listed.write_text(scenario.emitter_list_csv(), encoding="utf-8")

    from ..sim.microscope import SimulatedMicroscope

    loggers = [logging.getLogger("find_plugin"), logging.getLogger("pymeasure")]
    saved = [(lg.propagate, lg.level) for lg in loggers]
    if trace_memory:
        tracemalloc.start(1)
    t0 = time.monotonic()
    scope = SimulatedMicroscope(scenario, seed=seed)
    sim0 = scope.clock.now()
    harness = SoakHarness(scope, scenario, fault_rate, np.random.default_rng(seed + 2),
                          n_emitters, trace_memory)
    for lg in loggers:
        lg.addHandler(harness.warnings)
        lg.propagate = False  # thousands of expected warnings: counted, not printed
        lg.setLevel(logging.WARNING)
    cls = _soak_procedure_class()
    status, resume, resumes, stop_reasons = "finished", "", 0, []
    try:
        while True:
            hw, stage_link, counter_link = _open_faulty(scope, seed + resumes)
            harness.attach(hw, stage_link, counter_link)
            procedure = cls(hardware=hw, harness=harness, emitter_file=str(listed),
                            resume_from=resume, scenario="field",
                            seed=seed, max_iterations=max_iterations,
                            trace_periods=trace_periods, box_half_size=2.0)
            try:
                path = run_headless(procedure, out_dir, progress=False)
                break
            except HeadlessRunError as exc:  # a hardware fault stopped the survey: resume it
                path, resume = exc.path, str(exc.path)
                stop_reasons.append(harness.warnings.last_error)
                harness.stopped()
                resumes += 1
                if progress is not None:
                    progress(f"survey stopped ({harness.warnings.last_error}); resuming")
                if resumes > max(10, n_emitters // 5):
                    status = f"gave up after {resumes} resumes: {exc}"
                    break
    finally:
        for lg, (propagate, level) in zip(loggers, saved, strict=True):
            lg.removeHandler(harness.warnings)
            lg.propagate, lg.level = propagate, level
    wall = time.monotonic() - t0
    sim_s = scope.clock.now() - sim0
    final_target = scope.stage_emulator.target_um()
    if trace_memory:
        tracemalloc.stop()
    if resumes:
        status += f" after {resumes} resumes"

    rows = read_survey_rows(path)
    data_lines = [ln for ln in path.read_text(encoding="utf-8").splitlines()
                  if ln and not ln.startswith("#")][1:]  # after the column header
    names = [r[C.NAME] for r in rows]
    attempted = len(harness.state.episodes) + (1 if harness.current is not None else 0)
    target_names = [e.name for e in scenario.emitters]
    lost = sorted(set(target_names[:attempted]) - set(names))
    result = _summarise(harness.state, scenario, rows, data_lines, names, attempted, lost,
                        status, wall, sim_s, final_target, path, n_emitters, seed, fault_rate)
    result["summary"]["survey resumes"] = resumes
    result["stop reasons"] = stop_reasons
    return result


def _summarise(state: SoakState, scenario, rows, data_lines, names, attempted, lost, status,
               wall, sim_s, final_target, path, n_emitters, seed, fault_rate) -> dict:
    from ..loops import columns as C

    episodes = state.episodes
    by_name = {e.name: i for i, e in enumerate(episodes)}
    faults = []
    for kind in FAULT_WEIGHTS:
        eps = [e for e in episodes if e.kind == kind and e.fired]
        seen = [e for e in eps if e.outcome != "focused" or e.reason not in ("", "-")
                or e.warnings > 0]
        survived = [e for e in eps if e.moves_outside == 0 and (
            by_name[e.name] + 1 < len(episodes) or by_name[e.name] == n_emitters - 1)]
        outcomes = Tally(e.outcome for e in eps)
        faults.append({"fault": kind,
                       "armed": sum(1 for e in episodes if e.kind == kind),
                       "injected": len(eps), "seen": len(seen), "survived": len(survived),
                       "stopped the survey (resumed)": sum(1 for e in eps if e.stops),
                       "outcomes": ", ".join(f"{n} {o}" for o, n in outcomes.most_common())})
    blinking = [e for e in episodes if e.blinking and e.kind is None]
    faults.append({"fault": "blinking emitter (no other fault)", "armed": len(blinking),
                   "injected": len(blinking),
                   "seen": sum(1 for e in blinking if e.outcome != "focused" or e.warnings),
                   "survived": len(blinking), "stopped the survey (resumed)": 0,
                   "outcomes": ", ".join(f"{n} {o}" for o, n in
                                         Tally(e.outcome for e in blinking).most_common())})
    clean = [e for e in episodes if e.kind is None and not e.blinking]
    totals = {k: sum(f[k] for f in faults) for k in ("armed", "injected", "seen", "survived")}
    outcomes = Tally(r[C.OUTCOME] for r in rows)
    summary = {
        "emitters": n_emitters, "emitters attempted": attempted, "emitters done": len(episodes),
        "rows on disk": len(rows), "data lines": len(data_lines),
        "duplicate rows": len(names) - len(set(names)), "rows lost": len(lost),
        "run status": status, "faults injected": totals["injected"],
        "faults seen": totals["seen"], "faults survived": totals["survived"],
        "moves audited": state.moves_checked, "moves outside travel": state.moves_outside,
        "final stage target inside travel": bool(np.all((final_target >= TRAVEL_UM[0])
                                                        & (final_target <= TRAVEL_UM[1]))),
        "focused fraction (no fault, not blinking)": (sum(e.outcome == "focused" for e in clean)
                                             / max(len(clean), 1)),
        "wall time (s)": wall, "simulated time (s)": sim_s,
        "wall ms per emitter": 1e3 * wall / max(len(episodes), 1),
    }
    return {"seed": seed, "fault rate": fault_rate, "csv": str(path), "summary": summary,
            "outcomes": dict(outcomes), "faults": faults, "memory": state.memory,
            "lost names": lost[:20]}


def _memory_rows(memory: list[dict]) -> list[dict]:
    """Return the samples nearest 10 %, 50 % and 100 % of the run."""
    picked = []
    for f in (0.1, 0.5, 1.0):
        if memory:
            picked.append({"at": f"{int(f * 100)} %",
                           **min(memory, key=lambda m: abs(m["fraction"] - f))})
    return picked


def report_markdown(result: dict, command: str) -> str:
    """Return the soak result as markdown."""
    s = result["summary"]
    key_rows = [{"quantity": k, "value": v} for k, v in s.items()]
    lines = [
        "# `find-plugin bench soak`", "",
        f"Command: `{command}` (seed {result['seed']}, fault rate {result['fault rate']:g} per "
        "emitter). A simulated overnight survey through the real SurveyProcedure (PyMeasure "
        "Worker and Results CSV), the real drivers and the emulators over the in-process "
        "adapter, with one fault injected at random into about a third of the emitters "
        "(see `find_plugin/bench/soak.py`). Acceptance: every emitter done, 0 rows lost, "
        "memory flat.", "",
        "## Summary", "", markdown_table(key_rows),
        "## Faults", "",
        "*armed*: drawn for an emitter; *injected*: the fault really happened (a fault armed for "
        "a command count the emitter never reached is not injected); *seen*: the emitter's row "
        "says so (outcome not focused or a reason) or a warning was logged while it ran; "
        "*survived*: the survey went on to the next emitter and no move left the travel.", "",
        markdown_table(result["faults"]),
        "## Outcomes", "", markdown_table([{"outcome": k, "emitters": v}
                                           for k, v in sorted(result["outcomes"].items())]),
        "## Memory", "",
        "Sampled after the emitter at 10 %, 50 % and 100 % of the run: tracemalloc "
        "(Python allocations; peak since the start) and the process's max RSS.", "",
        markdown_table(_memory_rows(result["memory"]),
                       ["at", "emitters done", "traced current (MiB)", "traced peak (MiB)",
                        "max RSS (MiB)", "wall (s)"]),
    ]
    return "\n".join(lines)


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
