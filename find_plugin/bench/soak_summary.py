"""What ``bench soak`` reports: the fault table, the summary and the markdown (see
:mod:`.soak`, which runs the survey and collects the episodes summarised here)."""

from __future__ import annotations

from collections import Counter as Tally
from dataclasses import dataclass
from pathlib import Path

from .faults import FAULT_WEIGHTS
from .report import markdown_table


@dataclass(frozen=True)
class SoakRun:
    """How the soak's survey ran (times in s)."""

    wall_s: float
    sim_s: float
    final_target_inside: bool  # the stage's last target inside the travel
    status: str
    path: Path
    n_emitters: int
    seed: int
    fault_rate: float


def summarise(harness, scenario, run: SoakRun) -> dict:
    """Return the soak's result: the summary, outcomes, fault table, memory and lost names,
    from the harness's episodes (:class:`~.soak.SoakHarness`) and the rows on disk."""
    from ..loops import columns as C
    from ..loops.survey import read_survey_rows

    state = harness.state
    rows = read_survey_rows(run.path)
    names = [r[C.NAME] for r in rows]
    attempted = len(state.episodes) + (1 if harness.current is not None else 0)
    lost = sorted({e.name for e in scenario.emitters[:attempted]} - set(names))
    faults = fault_rows(state.episodes, run.n_emitters)
    totals = {k: sum(f[k] for f in faults) for k in ("armed", "injected", "seen", "survived")}
    clean = [e for e in state.episodes if e.kind is None and not e.blinking]
    summary = {
        "emitters": run.n_emitters, "emitters attempted": attempted,
        "emitters done": len(state.episodes), "rows on disk": len(rows),
        "data lines": _data_lines(run.path), "duplicate rows": len(names) - len(set(names)),
        "rows lost": len(lost), "run status": run.status,
        "faults injected": totals["injected"], "faults seen": totals["seen"],
        "faults survived": totals["survived"], "moves audited": state.moves_checked,
        "moves outside travel": state.moves_outside,
        "final stage target inside travel": run.final_target_inside,
        "focused fraction (no fault, not blinking)": (sum(e.outcome == "focused" for e in clean)
                                                       / max(len(clean), 1)),
        "wall time (s)": run.wall_s, "simulated time (s)": run.sim_s,
        "wall ms per emitter": 1e3 * run.wall_s / max(len(state.episodes), 1),
    }
    return {"seed": run.seed, "fault rate": run.fault_rate, "csv": str(run.path),
            "summary": summary, "outcomes": dict(Tally(r[C.OUTCOME] for r in rows)),
            "faults": faults, "memory": state.memory, "lost names": lost[:20]}


def _data_lines(path: Path) -> int:
    """The CSV's data lines: not comments, after the column header."""
    lines = [ln for ln in path.read_text(encoding="utf-8").splitlines()
             if ln and not ln.startswith("#")]
    return max(len(lines) - 1, 0)


def fault_rows(episodes: list, n_emitters: int) -> list[dict]:
    """One row per fault kind, then one for blinking emitters without another fault."""
    position = {e.name: i for i, e in enumerate(episodes)}

    def went_on(e) -> bool:  # the survey reached the next emitter (or this was the last)
        return position[e.name] + 1 < len(episodes) or position[e.name] == n_emitters - 1

    rows = [_fault_row(kind, episodes, went_on) for kind in FAULT_WEIGHTS]
    blinking = [e for e in episodes if e.blinking and e.kind is None]
    rows.append({"fault": "blinking emitter (no other fault)", "armed": len(blinking),
                 "injected": len(blinking),
                 "seen": sum(1 for e in blinking if e.outcome != "focused" or e.warnings),
                 "survived": len(blinking), "stopped the survey (resumed)": 0,
                 "outcomes": _outcomes(blinking)})
    return rows


def _fault_row(kind: str, episodes: list, went_on) -> dict:
    fired = [e for e in episodes if e.kind == kind and e.fired]
    seen = [e for e in fired if e.outcome != "focused" or e.reason not in ("", "-")
            or e.warnings > 0]
    survived = [e for e in fired if e.moves_outside == 0 and went_on(e)]
    return {"fault": kind, "armed": sum(1 for e in episodes if e.kind == kind),
            "injected": len(fired), "seen": len(seen), "survived": len(survived),
            "stopped the survey (resumed)": sum(1 for e in fired if e.stops),
            "outcomes": _outcomes(fired)}


def _outcomes(episodes: list) -> str:
    return ", ".join(f"{n} {o}" for o, n in Tally(e.outcome for e in episodes).most_common())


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
