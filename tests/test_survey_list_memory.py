"""The command line's survey holds no memory per listed target, end to end: the list file is
read once, streaming, into the survey's on-disk listing (validated row by row, a duplicate name
reported with both lines, a pipe read once), and a 200 000-row list costs no more than a
20 000-row one."""

from __future__ import annotations

import dataclasses
import gc
import os
import resource
import threading
import tracemalloc
from pathlib import Path

import pytest

import find_plugin.procedures.survey as survey_procedure
from find_plugin.cli import main
from find_plugin.loops import columns as C
from find_plugin.loops import emitter_listing
from find_plugin.loops.survey import read_survey_rows
from find_plugin.sim.scenarios import make_scenario

#: the field scenario's first listed emitters (name,x_um,y_um,z_um lines, the header first)
FIELD = make_scenario("field", 0).emitter_list_csv().strip().splitlines()[:3]
ARGS = ["--quiet", "--trace-periods", "0", "--no-search", "--no-report",
        "--max-iterations", "20"]


def write_list(path: Path, far: int) -> Path:
    """The field's first two emitters, then ``far`` more listed targets off the field, written
    line by line (never a list in memory)."""
    with open(path, "w", encoding="utf-8") as fh:
        fh.write("\n".join(FIELD) + "\n")
        for k in range(far):
            fh.write(f"far{k},{(k % 400) * 0.1:.1f},{90.0 + (k // 400) * 0.01:.2f},50\n")
    return path


@pytest.fixture
def stop_after(monkeypatch):
    """Make the procedure's survey stop after ``n`` rows (the CLI has no such option)."""
    def arm(n: int) -> None:
        real = survey_procedure.survey

        def survey(stage, counter, calibration, targets, method, options):
            rows: list[dict] = []

            def on_row(row: dict) -> None:
                rows.append(row)
                options.on_row(row)

            return real(stage, counter, calibration, targets, method, dataclasses.replace(
                options, on_row=on_row, should_stop=lambda: len(rows) >= n))

        monkeypatch.setattr(survey_procedure, "survey", survey)
    return arm


def run_cli(emitters: str, out: Path) -> int:
    return main(["survey", "--emitters", emitters, "--output", str(out), *ARGS])


def max_rss_bytes() -> int:
    """The process's peak resident set so far (B; Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def surveyed(path: Path) -> list[str]:
    return [r[C.NAME] for r in read_survey_rows(path)]


def test_a_long_list_costs_no_more_memory_on_the_command_line(tmp_path, stop_after, capsys):
    """One emitter surveyed of 2 002, 20 002 and 200 002 listed targets (the rest stopped).
    The Python heap's peak (tracemalloc) for 18 000 more targets may grow by at most 5 B each
    (90 kB; measured 0.3 B; holding the list in memory costs ~250 B each); the peak resident
    set for 180 000 more (tracemalloc off: it would triple the time) by at most 10 B each
    (1.8 MB; measured 2.9 B: SQLite's page cache, outside Python's heap, grows up to
    CACHE_KIB = 2 MB, and malloc's arenas vary)."""
    stop_after(1)
    small, medium, large = (write_list(tmp_path / f"l{n}.csv", n) for n in (2000, 20_000,
                                                                            200_000))
    assert run_cli(str(write_list(tmp_path / "warm.csv", 10)), tmp_path / "warm.csv.out") == 0
    peaks = []
    for path in (small, medium):
        emitter_listing._LAST.clear()  # the listing kept from the run before is removed
        gc.collect()
        tracemalloc.start()
        try:
            assert run_cli(str(path), tmp_path / f"{path.stem}_s.csv") == 0
            peaks.append(tracemalloc.get_traced_memory()[1])
        finally:
            tracemalloc.stop()
    emitter_listing._LAST.clear()
    gc.collect()
    rss_medium = max_rss_bytes()
    assert run_cli(str(large), tmp_path / "large_s.csv") == 0
    rss_growth = max_rss_bytes() - rss_medium
    capsys.readouterr()
    with capsys.disabled():  # the figures, for the record (pytest -s)
        print(f"\ntracemalloc peaks {peaks} B; peak RSS {rss_medium / 1e6:.1f} MB, "
              f"+{rss_growth / 1e6:.2f} MB for 180 000 more targets")
    for stem in ("l2000", "l20000", "large"):
        assert surveyed(tmp_path / f"{stem}_s.csv") == [FIELD[1].split(",")[0]]
    assert peaks[1] - peaks[0] <= 18_000 * 5, peaks
    assert rss_growth <= 180_000 * 10, rss_growth


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="POSIX named pipes")
def test_a_pipe_is_read_once_and_its_duplicates_name_both_lines(tmp_path, stop_after, capsys):
    stop_after(2)

    def piped(text: str) -> Path:
        fifo = tmp_path / f"list{len(list(tmp_path.iterdir()))}.fifo"
        os.mkfifo(fifo)

        def feed() -> None:
            with open(fifo, "w", encoding="utf-8") as fh:  # blocks until the survey opens it
                fh.write(text)

        threading.Thread(target=feed, daemon=True).start()
        return fifo

    lines = [*FIELD, *(f"far{k},{(k % 900) * 0.1:.1f},90,50" for k in range(3000))]
    out = tmp_path / "s.csv"
    assert run_cli(str(piped("\n".join(lines) + "\n")), out) == 0, capsys.readouterr().err
    assert surveyed(out) == [ln.split(",")[0] for ln in FIELD[1:3]]

    # a name listed again 3000 lines on (far past a batch): both lines named, no file made
    twice = [*lines, FIELD[1]]
    bad = tmp_path / "bad.csv"
    assert run_cli(str(piped("\n".join(twice) + "\n")), bad) == 2
    err = capsys.readouterr().err
    name = FIELD[1].split(",")[0]
    assert f"line {len(twice)}, field 'name': duplicate name {name!r} (first on line 2)" in err
    assert not bad.exists()
