"""``find-plugin report CSV``: write the HTML report of a survey CSV.

A CSV that is not a survey's (a focus or tracking run's, an emitter list) is refused with exit 2
and one line naming the file and why; nothing is written then. Without ``--map`` /
``--candidates`` the coarse map and candidate list a region survey wrote beside the CSV
(``<stem>_map.npz``, ``<stem>_candidates.csv``, those of ``<stem>`` for a resumed
``<stem>_<n>.csv``) are found and used; one found but unreadable is skipped with a one-line
warning. Also ``python -m find_plugin.reports``.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the report options (for ``find-plugin report``)."""
    parser.add_argument("csv", help="survey CSV (PyMeasure Results file)")
    parser.add_argument("--map", dest="map_path", default=None,
                        help="coarse map .npz (image_cps, x_um, y_um) (default: <csv "
                             "stem>_map.npz beside the CSV, if there)")
    parser.add_argument("--candidates", dest="candidates_path", default=None,
                        help="emitter list CSV drawn on the map (name,x_um,y_um,z_um,...) "
                             "(default: <csv stem>_candidates.csv beside the CSV, if there)")
    parser.add_argument("--output", dest="out_path", default=None,
                        help="HTML file to write (default: <csv stem>_report.html)")
    parser.add_argument("--title", default=None,
                        help="report title (default: \"Survey report: <CSV name>\")")


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split())


def found_beside(csv_path: str | Path, map_path: str | None, candidates_path: str | None,
                 warn) -> tuple[Path | None, Path | None]:
    """Return (map, candidates): those given, else those beside the CSV that read cleanly
    (``warn(text)`` says why one found was skipped). Candidates found beside are used only with
    a map (they are drawn on it)."""
    from .reader import read_candidates, read_map, sibling_files

    beside_map, beside_list = sibling_files(csv_path)
    chosen_map = Path(map_path) if map_path is not None else None
    if chosen_map is None and beside_map.is_file():
        try:
            read_map(beside_map)
        except ValueError as exc:
            warn(f"skipped the map found beside the CSV: {_one_line(exc)}")
        else:
            chosen_map = beside_map
    chosen_list = Path(candidates_path) if candidates_path is not None else None
    if chosen_list is None and chosen_map is not None and beside_list.is_file():
        try:
            read_candidates(beside_list)
        except ValueError as exc:
            warn(f"skipped the candidate list found beside the CSV: {_one_line(exc)}")
        else:
            chosen_list = beside_list
    return chosen_map, chosen_list


def run(args: argparse.Namespace) -> int:
    """Write the report; 0 on success, 2 (one-line error on stderr, no file) on bad input."""
    from .survey_report import write_survey_report

    def warn(text: str) -> None:
        print(f"report: warning: {text}", file=sys.stderr)

    try:
        map_path, candidates_path = found_beside(args.csv, args.map_path,
                                                 args.candidates_path, warn)
        path = write_survey_report(args.csv, map_path=map_path,
                                   candidates_path=candidates_path,
                                   out_path=args.out_path, title=args.title)
    except (ValueError, OSError) as exc:
        print(f"report: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    for used, given, what in ((map_path, args.map_path, "coarse map"),
                              (candidates_path, args.candidates_path, "candidates")):
        if used is not None and given is None:
            print(f"using the {what} beside the CSV: {used}")
    print(f"wrote {path}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``python -m find_plugin.reports``."""
    parser = argparse.ArgumentParser(
        prog="python -m find_plugin.reports",
        description="Write a self-contained HTML report of a survey CSV.")
    add_arguments(parser)
    return run(parser.parse_args(argv))
