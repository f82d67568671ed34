"""The ``find-plugin focus | track | survey`` commands: arguments, validation, run, report.

Each command builds its Procedure from the parsed arguments, validates it, then runs it headless
(:func:`~find_plugin.procedures.headless.run_headless`), which opens the hardware and checks
positions against the stage travel before the CSV is made; it prints the CSV path and a
one-line summary. Every failure is one line from :func:`~.errors.report` with its exit code
(:data:`~.errors.EXIT_CODES`): bad input or a device that cannot be opened leave no file.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, TextIO

from .catalogue import (
    DEFAULT_OUTPUT,
    DEFAULT_PSF,
    HARDWARE_BACKGROUND_CPS,
    HARDWARE_PEAK_RATE_CPS,
    HARDWARE_SIGMA_UM,
    JOB_DEFAULTS,
    PSF_SUMMARY,
    SCENARIOS,
    address_help,
    method_help,
    registered,
)
from .catalogue import floats as _floats
from .errors import EXIT_HARDWARE_FAULT, EXIT_OK, hardware_fault_text, is_hardware_fault, report
from .lazy import import_experiment

if TYPE_CHECKING:  # PyMeasure is imported only when a command runs
    from pymeasure.experiment import Procedure

#: The job commands: name -> ("module:prefix", help). ``prefix`` selects
#: ``add_<prefix>_arguments`` and ``run_<prefix>_cli`` in that module.
COMMANDS = {
    "focus": ("find_plugin.cli.commands:focus", "focus on one emitter, headless"),
    "track": ("find_plugin.cli.commands:track", "track one emitter for a duration"),
    "survey": ("find_plugin.cli.survey_command:survey",
               "focus on a list of emitters, or on those a scan of a region finds"),
}

#: argument -> procedure parameter, for the options every job command has.
_COMMON_MAP = {"method": "method", "dwell": "dwell", "max_iterations": "max_iterations",
               "eps": "eps",
               "snr": "snr", "peak_rate": "peak_rate", "background": "background",
               "delta": "delta", "learning_rate": "learning_rate", "box": "box_half_size",
               "max_step": "max_step"}

#: procedure parameter (and other names errors use) -> the flag a user typed.
FLAGS = {param: "--" + arg.replace("_", "-") for arg, param in _COMMON_MAP.items()} | {
    "seed": "--seed", "scenario": "--scenario", "psf": "--psf", "stage_address": "--stage",
    "counter_address": "--counter", "duration": "--duration", "decimate": "--decimate",
    "emitter_file": "--emitters", "trace_periods": "--trace-periods", "output": "--output",
    "sigma_x": "--sigma (x)", "sigma_y": "--sigma (y)", "sigma_z": "--sigma (z)",
    "resume_from": "--output (the survey to resume)", "region": "--region", "scan_z": "--z",
    "scan_pixel_x": "--pixel (x)", "scan_pixel_y": "--pixel (y)", "scan_dwell": "--scan-dwell",
    "reference_interval": "--reference-every", "search_budget": "--search-budget",
    "max_scan_hours": "--max-scan-hours"}


# -- command line -----------------------------------------------------------------------------
def _add_common(parser: argparse.ArgumentParser, command: str) -> None:
    """Add the options every job command has, with ``command``'s defaults (every help line
    states its default and unit: tests/test_help_defaults.py checks them against the
    Procedures)."""
    d = JOB_DEFAULTS[command]
    parser.add_argument("--output", default=DEFAULT_OUTPUT, metavar="PATH",
                        help="CSV file or directory (a unique name is made in a directory; "
                             f"default {DEFAULT_OUTPUT}: a directory made in the current one)")
    parser.add_argument("--seed", type=int, default=0, help="simulator seed (default 0)")
    parser.add_argument("--scenario", default=d["scenario"], metavar="NAME",
                        help="simulated scenario: " + ", ".join(SCENARIOS)
                             + f" (default {d['scenario']})")
    parser.add_argument("--psf", default=DEFAULT_PSF, metavar="NAME",
                        help=f"simulator: the PSF the sample is seen through: {PSF_SUMMARY} "
                             f"(default {DEFAULT_PSF}: the scenario's Gaussian; the others "
                             "need the 'psf' extra)")
    parser.add_argument("--stage", default="simulated", metavar="ADDRESS",
                        help=address_help("stage"))
    parser.add_argument("--counter", default="simulated", metavar="ADDRESS",
                        help=address_help("counter"))
    parser.add_argument("--dwell", type=float, default=d["dwell"], metavar="S",
                        help=f"dwell per measurement in s (default {d['dwell']:g})")
    if "max_iterations" in d:
        parser.add_argument("--max-iterations", type=int, default=d["max_iterations"],
                            metavar="N",
                            help="budget in the paper's iterations of 7 measurements (a method "
                                 "with fewer measurements per iteration gets as many "
                                 f"measurements; default {d['max_iterations']})")
    else:  # accepted as before, but tracking has no budget: see _procedure_kwargs
        parser.add_argument("--max-iterations", type=int, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--eps", type=float, default=d["eps"],
                        help="target-zone tolerance: in the zone at intensity >= 1 - eps "
                             f"(default {d['eps']:g})")
    parser.add_argument("--method", default=d["method"], type=registered("method"),
                        metavar="NAME", help=method_help(d["method"]))
    parser.add_argument("--snr", type=float, default=d["snr"],
                        help="signal-to-noise ratio for the automatic FiND parameters (default "
                             "0: from the counts the calibration implies, shot noise on the "
                             "background)")
    parser.add_argument("--peak-rate", type=float, default=None, metavar="CPS",
                        help="I_max in counts/s (default: the scenario's on the simulator, "
                             f"{HARDWARE_PEAK_RATE_CPS:g} on real hardware)")
    parser.add_argument("--background", type=float, default=None, metavar="CPS",
                        help="background in counts/s (default: the scenario's on the "
                             f"simulator, {HARDWARE_BACKGROUND_CPS:g} on real hardware)")
    parser.add_argument("--sigma", type=_floats((1, 3), "one or three numbers (µm)"),
                        default=None, metavar="S[,SY,SZ]",
                        help="PSF sigma in µm: one value for x, y, z or three (default: the "
                             "scenario's on the simulator, "
                             + ",".join(f"{v:.2f}" for v in HARDWARE_SIGMA_UM)
                             + " on real hardware)")
    parser.add_argument("--delta", type=float, default=d["delta"],
                        help="sampling radius in PSF sigmas (default 0: from the theory)")
    parser.add_argument("--learning-rate", type=float, default=d["learning_rate"],
                        help="normalised learning rate (default 0: from the theory)")
    parser.add_argument("--box", type=float, default=d["box"], metavar="UM",
                        help=f"bounding-box half-size in µm (default {d['box']:g})")
    parser.add_argument("--max-step", type=float, default=d["max_step"], metavar="UM",
                        help=f"largest step in µm (default {d['max_step']:g})")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    add_logging_arguments(parser, suppress=True)


def add_logging_arguments(parser: argparse.ArgumentParser, suppress: bool = False) -> None:
    """Add ``--verbose`` and ``--log-file`` (``suppress``: no default, so that a value given
    before the command is kept)."""
    default = argparse.SUPPRESS if suppress else None
    parser.add_argument("-v", "--verbose", action="store_true",
                        default=argparse.SUPPRESS if suppress else False,
                        help="log progress and show tracebacks on stderr")
    parser.add_argument("--log-file", metavar="PATH", default=default,
                        help="append the full log (with tracebacks) to this file")


def _add_auto_calibrate(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--auto-calibrate", action="store_true",
                        help="measure sigma, I_max, background and SNR at the start "
                             "(about 170 measurements) instead of using the values given")


def _procedure_kwargs(args: argparse.Namespace) -> dict:
    kw = {"stage_address": args.stage, "counter_address": args.counter,
          "scenario": args.scenario, "psf": args.psf, "seed": args.seed}
    for arg, param in _COMMON_MAP.items():
        value = getattr(args, arg, None)
        if value is not None:
            kw[param] = value
    if args.sigma is not None:
        sigma = args.sigma * 3 if len(args.sigma) == 1 else args.sigma
        kw["sigma_x"], kw["sigma_y"], kw["sigma_z"] = sigma
    if getattr(args, "auto_calibrate", False):
        kw["auto_calibrate_first"] = True
    return kw


def _check_hardware_args(args: argparse.Namespace) -> None:
    from ..hardware import check_addresses

    check_addresses(args.stage, args.counter, "--stage", "--counter")


#: calibration parameter -> (label, lowest, highest, units) a value typed on the command line
#: must have (the Procedures' "auto" values 0 and -1 are what an option left out means).
_CALIBRATION_RANGES = {"sigma_x": ("Sigma x", 1e-3, 10.0, "um"),
                       "sigma_y": ("Sigma y", 1e-3, 10.0, "um"),
                       "sigma_z": ("Sigma z", 1e-3, 10.0, "um"),
                       "peak_rate": ("I_max", 1.0, 1e8, "cps"),
                       "background": ("Background", 0.0, 1e8, "cps")}


def _check_calibration_args(kw: dict) -> None:
    """Refuse a typed --sigma / --peak-rate / --background outside its range (ParameterError
    naming the parameter; a value left out means the scenario's or the default)."""
    from ..procedures.validation import ParameterError

    for name, (label, lo, hi, units) in _CALIBRATION_RANGES.items():
        value = kw.get(name)
        if value is not None and not lo <= float(value) <= hi:
            raise ParameterError(name, label, float(value),
                                 f"a finite number in [{lo:g}, {hi:g}] {units}")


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


def _exit_code(code: int, row: dict | None) -> int:
    """Return the process exit code: the run's own, or 3 when it recorded a hardware fault."""
    from ..loops import columns as C  # the loops (and scipy) only when a job runs

    if code == EXIT_OK and row is not None and row.get(C.STATUS) == "error":
        return EXIT_HARDWARE_FAULT
    return code


def _make_procedure(cls, kw: dict, args: argparse.Namespace,
                    check: Callable[[], object] | None = None) -> Procedure:
    """Build and validate a procedure: raises ValueError before any hardware is opened."""
    _check_hardware_args(args)
    _check_calibration_args(kw)
    if check is not None:
        check()
    procedure = cls(**kw)
    procedure.validate()
    return procedure


def _verbose(args: argparse.Namespace) -> bool:
    return bool(getattr(args, "verbose", False))


def _run_job(procedure_cls, kw: dict, args: argparse.Namespace, out: TextIO,
             describe: Callable[[Procedure, dict | None], str | None],
             check: Callable[[], object] | None = None, resume_hint: str = "",
             on_start: Callable[[Procedure, Path], object] | None = None,
             made: Callable[[Procedure], object] | None = None,
             hold: contextlib.ExitStack | None = None) -> int:
    """Validate, run and report one job; every failure is one line (see :mod:`.errors`).
    ``made`` is called with the validated procedure before it runs; ``hold`` keeps the
    output's lock after the run (see :func:`~find_plugin.procedures.headless.run_headless`)."""
    from ..io.checked import WriteFailed
    from ..procedures.headless import HeadlessRunError, run_headless

    flags = FLAGS
    try:
        procedure = _make_procedure(procedure_cls, kw, args, check)
        if made is not None:
            made(procedure)
        path = run_headless(procedure, args.output, progress=not args.quiet,
                            on_start=(lambda p: on_start(procedure, p)) if on_start else None,
                            hold=hold)
    except HeadlessRunError as exc:  # the run started: its CSV holds the rows so far
        out.write(f"wrote {exc.path}\n")
        # after a failed write only the error line, which counts the rows on disk: a summary
        # of the run would count rows that are not in the file
        line = (None if isinstance(exc.cause, WriteFailed)
                else describe(procedure, _last_data_row(exc.path)))
        if line:
            out.write(line + "\n")
        out.flush()
        return report(exc, flags, resume_hint, verbose=_verbose(args))
    except Exception as exc:  # noqa: BLE001 - bad input, a device that cannot be opened, a bug
        return report(exc, flags, verbose=_verbose(args))
    generated = getattr(procedure, "generated_list", None)
    if generated is not None:
        out.write(f"wrote {generated}\n")
    out.write(f"wrote {path}\n")
    row = _last_data_row(path)
    line = describe(procedure, row)
    if line:
        out.write(line + "\n")
    code = _exit_code(EXIT_OK, row)
    fault = _run_fault(procedure)
    if code == EXIT_OK and fault is not None:
        code = EXIT_HARDWARE_FAULT
    if code == EXIT_HARDWARE_FAULT:
        out.flush()
        why = fault or _ending_reason(procedure, row) or "see the CSV"
        why = why.removeprefix("hardware fault: ")
        sys.stderr.write(f"error: the run ended on a hardware fault: {why}; data in {path}"
                         + (f"; {resume_hint}" if resume_hint else "") + "\n")
    return code


def _run_fault(procedure: Procedure) -> str | None:
    """Return the hardware fault that ended a completed run (a FocusOutcome's ``fault``)."""
    fault = getattr(getattr(procedure, "outcome", None), "fault", None)
    return hardware_fault_text(fault) if is_hardware_fault(fault) else None


def _ending_reason(procedure: Procedure, row: dict | None) -> str:
    """Return why the run ended: the outcome's reason, else the CSV's Reason column."""
    from ..loops import columns as C  # the loops (and scipy) only when a job runs

    reason = str(getattr(getattr(procedure, "outcome", None), "reason", "") or "")
    if not reason and row is not None:
        reason = str(row.get(C.REASON, "") or "")
    return " ".join(reason.split()) if reason not in ("", "-") else ""


def add_focus_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the ``find-plugin focus`` options to ``parser`` and return it."""
    _add_common(parser, "focus")
    _add_auto_calibrate(parser)
    return parser


def _describe_focus(procedure: Procedure, row: dict | None) -> str | None:
    from ..loops import columns as C
    from ..loops.outcome import describe_t_focus

    if row is None:
        return None
    reason = str(row.get(C.REASON, "-") or "-")
    if "contradict the calibration" in reason:  # what to change, in this command's words
        reason += "; set --peak-rate, --background and --sigma, or use --auto-calibrate"
    why = f" ({reason})" if reason != "-" else ""
    spent = describe_t_focus(row.get(C.MEASUREMENTS), row.get(C.ELAPSED))
    spent = f" after {spent}" if spent != "-" else ""
    t_focus = describe_t_focus(row.get(C.T_FOCUS_MEASUREMENTS), row.get(C.T_FOCUS_S))
    return (f"focus ended {row.get(C.STATUS, '?')}{why}{spent}, t_focus {t_focus}, at "
            f"x={_f(row.get(C.X))} y={_f(row.get(C.Y))} z={_f(row.get(C.Z))} µm, intensity "
            f"{_f(row.get(C.INTENSITY), 3)}")


def run_focus_cli(args: argparse.Namespace, stream: TextIO | None = None) -> int:
    """Run a headless focus from parsed arguments; print the CSV and where the focus ended."""
    import_experiment()
    from ..procedures.focus import FocusProcedure

    return _run_job(FocusProcedure, _procedure_kwargs(args), args, stream or sys.stdout,
                    _describe_focus)


def add_track_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the ``find-plugin track`` options (``--duration SECONDS``) to ``parser``."""
    _add_common(parser, "track")
    _add_auto_calibrate(parser)
    d = JOB_DEFAULTS["track"]
    parser.add_argument("--duration", type=float, default=d["duration"], metavar="SECONDS",
                        help="tracking duration in s (simulated time on the simulator; "
                             f"default {d['duration']:g})")
    parser.add_argument("--decimate", type=int, default=d["decimate"], metavar="N",
                        help="write every N-th iteration row (default "
                             f"{d['decimate']}: every row)")
    return parser


def _describe_track(procedure: Procedure, row: dict | None) -> str | None:
    from ..loops import columns as C  # the loops (and scipy) only when a job runs

    if row is None:
        return None
    reason = _ending_reason(procedure, None)
    why = f" ({reason})" if reason and reason != row.get(C.STATUS) else ""
    return (f"tracking ended {row.get(C.STATUS, '?')}{why} after {_f(row.get(C.ELAPSED), 1)} s "
            f"at x={_f(row.get(C.X))} y={_f(row.get(C.Y))} z={_f(row.get(C.Z))} µm, mean "
            f"intensity {_f(row.get(C.INTENSITY), 3)}, drift ({_f(row.get(C.VX), 5)}, "
            f"{_f(row.get(C.VY), 5)}, {_f(row.get(C.VZ), 5)}) µm/s")


def run_track_cli(args: argparse.Namespace, stream: TextIO | None = None) -> int:
    """Run headless tracking from parsed arguments; print the CSV and where it ended."""
    import_experiment()
    from ..procedures.track import TrackProcedure

    kw = _procedure_kwargs(args)
    if kw.pop("max_iterations", None) is not None:  # accepted as before; tracking has no budget
        sys.stderr.write("warning: --max-iterations has no effect on track: it runs for "
                         "--duration\n")
    kw["duration"] = args.duration
    if args.decimate is not None:
        kw["decimate"] = args.decimate
    return _run_job(TrackProcedure, kw, args, stream or sys.stdout, _describe_track)
