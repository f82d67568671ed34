"""The ``find-plugin survey`` command: its options, the cost of a region scan printed before it
is spent, the run (holding the output's lock until the report beside the CSV is written) and
the report, written whole or not at all."""

from __future__ import annotations

import argparse
import contextlib
import sys
from pathlib import Path
from typing import TYPE_CHECKING, TextIO

from .catalogue import JOB_DEFAULTS, travel_limits
from .catalogue import floats as _floats
from .commands import _add_common, _procedure_kwargs, _run_job
from .errors import EXIT_HARDWARE_FAULT, EXIT_OK
from .lazy import import_experiment

if TYPE_CHECKING:  # PyMeasure is imported only when a command runs
    from pymeasure.experiment import Procedure

def add_survey_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the ``find-plugin survey`` options (``--emitters FILE`` or ``--region``, the drift,
    search and report options, ``--travel``)."""
    _add_common(parser, "survey")
    parser.add_argument("--emitters", default="", metavar="FILE",
                        help="emitter list CSV name,x_um,y_um,z_um (default: generate a "
                             "simulated field and write its list next to the output)")
    d = JOB_DEFAULTS["survey"]
    parser.add_argument("--trace-periods", type=int, default=d["trace_periods"], metavar="N",
                        help="dwells of the intensity trace recorded at each focus (0: none; "
                             f"default {d['trace_periods']})")
    parser.add_argument("--region", type=_floats((4,), "X0,Y0,X1,Y1 (µm)"), default=None,
                        metavar="X0,Y0,X1,Y1",
                        help="scan this region (µm) for the emitters instead of reading a list: "
                             "the candidates and the coarse map are written next to the output "
                             "(default: none, the emitter list; a value starting with '-' needs "
                             "the = form, e.g. --region=-5,0,5,10)")
    parser.add_argument("--z", type=float, default=None, metavar="Z",
                        help="focal plane of the region scan in µm (default: the stage's z)")
    parser.add_argument("--pixel", type=_floats((1, 2), "one or two numbers (µm)"),
                        default=d["pixel"], metavar="PX[,PY]",
                        help="pixel of the region scan in µm (default "
                             + ",".join(f"{v:g}" for v in d["pixel"]) + ")")
    parser.add_argument("--scan-dwell", type=float, default=d["scan_dwell"], metavar="S",
                        help=f"dwell per pixel of the region scan in s (default "
                             f"{d['scan_dwell']:g})")
    parser.add_argument("--max-scan-hours", type=float, default=d["max_scan_hours"],
                        metavar="H",
                        help="refuse a region scan estimated to take longer than H hours "
                             f"(default {d['max_scan_hours']:g}; the estimate is printed first)")
    parser.add_argument("--no-follow-drift", action="store_true",
                        help="do not correct the starts for the drift the survey measures")
    parser.add_argument("--reference-every", type=float, default=d["reference_every"],
                        metavar="S", help="re-focus a reference emitter every S seconds "
                                          "(default 0: never)")
    parser.add_argument("--no-search", action="store_true",
                        help="no search around a start without signal")
    parser.add_argument("--search-budget", type=int, default=d["search_budget"], metavar="N",
                        help="measurements per search (default 0: automatic)")
    parser.add_argument("--no-report", action="store_true",
                        help="do not write the HTML report next to the CSV")
    parser.add_argument("--travel", type=_floats((2, 6), "LO,HI or X0,X1,Y0,Y1,Z0,Z1 (µm)"),
                        default=None, metavar="LO,HI",
                        help="stage travel in µm (LO,HI for every axis, or X0,X1,Y0,Y1,Z0,Z1) "
                             "to check the emitter list against before connecting (default: "
                             "none; the connected stage's own limits are always checked)")
    return parser


def _describe_survey(procedure: Procedure, row: dict | None) -> str | None:
    return getattr(procedure, "summary_text", None)


def run_survey_cli(args: argparse.Namespace, stream: TextIO | None = None) -> int:
    """Run a headless survey; an existing survey CSV as ``--output`` is resumed (with the
    numbered files earlier resumes of it wrote) into a new numbered file. The emitter list is
    read once, into an on-disk listing: memory does not grow with its length."""
    from ..loops.emitter_listing import emitter_listing
    import_experiment()
    from ..procedures.survey import SurveyProcedure

    out = stream if stream is not None else sys.stdout
    kw = _procedure_kwargs(args)
    kw["emitter_file"] = args.emitters
    if args.trace_periods is not None:
        kw["trace_periods"] = args.trace_periods
    if args.region is not None:
        kw["region"] = ",".join(f"{v:g}" for v in args.region)
    if args.z is not None:
        kw["scan_z"] = args.z
    if args.pixel is not None:
        kw["scan_pixel_x"], kw["scan_pixel_y"] = (args.pixel * 2)[:2]
    if args.scan_dwell is not None:
        kw["scan_dwell"] = args.scan_dwell
    if args.max_scan_hours is not None:
        kw["max_scan_hours"] = args.max_scan_hours
    if args.reference_every is not None:
        kw["reference_interval"] = args.reference_every
    if args.search_budget is not None:
        kw["search_budget"] = args.search_budget
    kw["follow_drift"] = not args.no_follow_drift
    kw["search"] = not args.no_search
    output = Path(args.output)
    if output.is_file():
        kw["resume_from"] = str(output)

    def check() -> None:
        """Read the list once, streaming, into its on-disk listing (kept for the procedure:
        a pipe is read only here), each row checked against ``--travel``: before any output
        file is made."""
        travel = travel_limits(args.travel) if args.travel is not None else None
        if args.emitters:
            emitter_listing(args.emitters, travel)

    def on_start(procedure: Procedure, path: Path) -> None:
        if not procedure.resumed_files:
            return
        files = ", ".join(str(p) for p in procedure.resumed_files)
        out.write(f"resuming the survey of {files}: {procedure.emitters_done_before} of "
                  f"{procedure.emitters_total} emitters done; writing {path}\n")
        out.flush()

    procedures: list[Procedure] = []

    def made(procedure: Procedure) -> None:
        procedures.append(procedure)
        if procedure.scan_estimate:  # the cost, before it is spent
            out.write(procedure.scan_estimate + "\n")
            out.flush()

    with contextlib.ExitStack() as hold:  # the output stays locked until the report is written
        code = _run_job(SurveyProcedure, kw, args, out, _describe_survey, check=check,
                        resume_hint=f"rerun the same command (--output {output}) to resume",
                        on_start=on_start, made=made, hold=hold)
        if procedures and code == EXIT_OK:
            code = _write_survey_files(procedures[0], args, out)
    return code


def _write_survey_files(procedure: Procedure, args: argparse.Namespace, out: TextIO) -> int:
    """Print the side files of a finished survey and write its report (whole or not at all:
    a report that cannot be written is exit 3, the survey's CSV being complete)."""
    from ..io.checked import WriteFailed

    scanned = getattr(procedure, "discovery", None) is not None  # not an earlier run's scan
    for path in (procedure.candidates_path, procedure.map_path):
        if path is not None and Path(path).is_file():
            out.write(f"wrote {path}\n" if scanned else f"used {path} (the earlier run's)\n")
    queue = procedure.queue_written
    if queue is not None:
        out.write(f"wrote {queue} (the neighbours queued beside candidates)\n")
    if args.no_report:
        return EXIT_OK
    try:
        report_path = procedure.write_report()
    except WriteFailed as exc:
        out.flush()
        sys.stderr.write(f"error: {exc.line()}; the survey CSV {procedure.output_path} is "
                         f"complete: write the report later with find-plugin report "
                         f"{procedure.output_path}\n")
        return EXIT_HARDWARE_FAULT
    except (OSError, ValueError) as exc:
        sys.stderr.write(f"warning: no report written: {exc}; try find-plugin report CSV\n")
        return EXIT_OK
    if report_path is not None:
        out.write(f"wrote {report_path}\n")
    return EXIT_OK
