"""The ``find-plugin focus | track | survey`` commands: arguments, validation, run, report.

Each command builds its Procedure from the parsed arguments, validates it before any hardware is
opened (one clear error, exit code 2), runs it headless
(:func:`~find_plugin.procedures.headless.run_headless`) and prints the CSV path and a one-line
summary.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, TextIO

from ..loops import columns as C

if TYPE_CHECKING:  # PyMeasure is imported only when a command runs
    from pymeasure.experiment import Procedure

#: The job commands: name -> ("module:prefix", help). ``prefix`` selects
#: ``add_<prefix>_arguments`` and ``run_<prefix>_cli`` in that module.
COMMANDS = {
    "focus": ("find_plugin.cli.commands:focus", "focus on one emitter, headless"),
    "track": ("find_plugin.cli.commands:track", "track one emitter for a duration"),
    "survey": ("find_plugin.cli.commands:survey", "focus on a list of emitters"),
}


# -- command line -----------------------------------------------------------------------------
def _add_common(parser: argparse.ArgumentParser, default_scenario: str) -> None:
    parser.add_argument("--output", default=".", metavar="PATH",
                        help="CSV file or directory (a unique name is made in a directory); "
                             "default: the current directory")
    parser.add_argument("--seed", type=int, default=0, help="simulator seed (default 0)")
    parser.add_argument("--scenario", default=default_scenario,
                        help=f"simulated scenario (default {default_scenario})")
    parser.add_argument("--stage", default="simulated", metavar="ADDRESS",
                        help="E-727 address, e.g. socket://192.168.0.5:50000 "
                             "(default: simulated)")
    parser.add_argument("--counter", default="simulated", metavar="ADDRESS",
                        help="photon counter address, e.g. /dev/ttyUSB1 (default: simulated)")
    parser.add_argument("--dwell", type=float, default=None, help="dwell per sample in s")
    parser.add_argument("--max-iterations", type=int, default=None)
    parser.add_argument("--eps", type=float, default=None, help="target-zone tolerance")
    parser.add_argument("--snr", type=float, default=None,
                        help="SNR for the auto FiND parameters")
    parser.add_argument("--peak-rate", type=float, default=None, help="I_max in counts/s")
    parser.add_argument("--background", type=float, default=None, help="background counts/s")
    parser.add_argument("--delta", type=float, default=None, help="normalised step (0 auto)")
    parser.add_argument("--learning-rate", type=float, default=None,
                        help="normalised learning rate (0 auto)")
    parser.add_argument("--box", type=float, default=None,
                        help="bounding-box half-size in µm")
    parser.add_argument("--max-step", type=float, default=None, help="max step in µm")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


_COMMON_MAP = {"dwell": "dwell", "max_iterations": "max_iterations", "eps": "eps",
               "snr": "snr", "peak_rate": "peak_rate", "background": "background",
               "delta": "delta", "learning_rate": "learning_rate", "box": "box_half_size",
               "max_step": "max_step"}


def _procedure_kwargs(args: argparse.Namespace) -> dict:
    kw = {"stage_address": args.stage, "counter_address": args.counter,
          "scenario": args.scenario, "seed": args.seed}
    for arg, param in _COMMON_MAP.items():
        value = getattr(args, arg, None)
        if value is not None:
            kw[param] = value
    return kw


def _check_hardware_args(args: argparse.Namespace) -> None:
    from ..hardware import check_address

    check_address("--stage", args.stage)
    check_address("--counter", args.counter, "counter")


def _refuse(exc: ValueError) -> int:
    """Print one clear error for bad input (no traceback) and return the exit code 2."""
    sys.stderr.write(f"error: {exc}\n")
    return 2


def _f(value, digits: int = 4) -> str:
    try:
        return f"{float(value):.{digits}f}"
    except (TypeError, ValueError):
        return str(value)


def _last_data_row(path: Path) -> dict | None:
    lines = [ln for ln in path.read_text(encoding="utf-8").splitlines() if not ln.startswith("#")]
    if len(lines) < 2:
        return None
    header = lines[0].split(",")
    cells = lines[-1].split(",")
    return dict(zip(header, cells, strict=False))


def add_focus_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the ``find-plugin focus`` options to ``parser`` and return it."""
    _add_common(parser, "default")
    return parser


#: Exit code of a run that completed but ended on a hardware fault (status "error").
EXIT_HARDWARE_FAULT = 3


def _exit_code(code: int, row: dict | None) -> int:
    """Return the process exit code: the run's own, or 3 when it recorded a hardware fault."""
    if code == 0 and row is not None and row.get(C.STATUS) == "error":
        return EXIT_HARDWARE_FAULT
    return code


def _make_procedure(cls, kw: dict, args: argparse.Namespace,
                    check: Callable[[], object] | None = None) -> Procedure:
    """Build and validate a procedure: raises ValueError before any hardware is opened."""
    _check_hardware_args(args)
    if check is not None:
        check()
    procedure = cls(**kw)
    procedure.validate()
    return procedure


def _run_and_report(procedure: Procedure, args: argparse.Namespace, out: TextIO,
                    describe: Callable[[dict], str]) -> int:
    """Run ``procedure``, print its CSV path and ``describe(last row)``; return the exit code."""
    path, code = _run(procedure, args)
    out.write(f"wrote {path}\n")
    row = _last_data_row(path)
    if row is not None:
        out.write(describe(row) + "\n")
    return _exit_code(code, row)


def run_focus_cli(args: argparse.Namespace, stream: TextIO | None = None) -> int:
    """Run a headless focus from parsed arguments; print the CSV and where the focus ended."""
    from ..procedures.focus import FocusProcedure

    try:  # bad input: one clear error before any hardware is opened
        procedure = _make_procedure(FocusProcedure, _procedure_kwargs(args), args)
    except ValueError as exc:
        return _refuse(exc)
    return _run_and_report(procedure, args, stream or sys.stdout, lambda row: (
        f"focus ended {row.get(C.STATUS, '?')} (t_focus {row.get(C.T_FOCUS, '?')}, "
        f"{row.get(C.REASON, '-')}) at x={_f(row.get(C.X))} y={_f(row.get(C.Y))} "
        f"z={_f(row.get(C.Z))} µm, intensity {_f(row.get(C.INTENSITY), 3)}"))


def add_track_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the ``find-plugin track`` options (``--duration SECONDS``) to ``parser``."""
    _add_common(parser, "drift")
    parser.add_argument("--duration", type=float, default=60.0, metavar="SECONDS",
                        help="tracking duration in s (simulated time on the simulator)")
    parser.add_argument("--decimate", type=int, default=None,
                        help="write every n-th iteration row")
    return parser


def run_track_cli(args: argparse.Namespace, stream: TextIO | None = None) -> int:
    """Run headless tracking from parsed arguments; print the CSV and where it ended."""
    from ..procedures.track import TrackProcedure

    kw = _procedure_kwargs(args)
    kw["duration"] = args.duration
    if args.decimate is not None:
        kw["decimate"] = args.decimate
    try:  # bad input: one clear error before any hardware is opened
        procedure = _make_procedure(TrackProcedure, kw, args)
    except ValueError as exc:
        return _refuse(exc)
    return _run_and_report(procedure, args, stream or sys.stdout, lambda row: (
        f"tracking ended {row.get(C.STATUS, '?')} after {_f(row.get(C.ELAPSED), 1)} s "
        f"at x={_f(row.get(C.X))} y={_f(row.get(C.Y))} z={_f(row.get(C.Z))} µm, mean "
        f"intensity {_f(row.get(C.INTENSITY), 3)}, drift ({_f(row.get(C.VX), 5)}, "
        f"{_f(row.get(C.VY), 5)}, {_f(row.get(C.VZ), 5)}) µm/s"))


def add_survey_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the ``find-plugin survey`` options (``--emitters FILE``) to ``parser``."""
    _add_common(parser, "field")
    parser.add_argument("--emitters", default="", metavar="FILE",
                        help="emitter list CSV name,x_um,y_um,z_um (default: generate a "
                             "simulated field and write its list next to the output)")
    parser.add_argument("--trace-periods", type=int, default=None,
                        help="intensity-trace periods recorded at focus (0: none)")
    return parser


def run_survey_cli(args: argparse.Namespace, stream: TextIO | None = None) -> int:
    """Run a headless survey; resume when ``--output`` is an existing survey CSV."""
    from ..loops.emitters import read_emitter_list
    from ..procedures.survey import SurveyProcedure

    out = stream if stream is not None else sys.stdout
    kw = _procedure_kwargs(args)
    kw["emitter_file"] = args.emitters
    if args.trace_periods is not None:
        kw["trace_periods"] = args.trace_periods
    output = Path(args.output)
    if output.is_file():
        kw["resume_from"] = str(output)
    try:  # bad input: one clear error before any hardware is opened
        procedure = _make_procedure(SurveyProcedure, kw, args, check=(
            (lambda: read_emitter_list(args.emitters)) if args.emitters else None))
    except ValueError as exc:
        return _refuse(exc)
    if output.is_file():
        out.write(f"resuming the survey in {output}\n")
    path, code = _run(procedure, args)
    if procedure.generated_list is not None:
        out.write(f"wrote {procedure.generated_list}\n")
    out.write(f"wrote {path}\n")
    out.write(procedure.summary_text + "\n")
    return code


def _run(procedure: Procedure, args: argparse.Namespace) -> tuple[Path, int]:
    from ..procedures.headless import HeadlessRunError, run_headless

    try:
        return run_headless(procedure, args.output, progress=not args.quiet), 0
    except HeadlessRunError as exc:
        sys.stderr.write(f"error: {exc}\n")
        return exc.path, 1
