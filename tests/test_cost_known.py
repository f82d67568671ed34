"""Cost known before it is spent: a region scan's estimate is printed first and refused above
--max-scan-hours; the map is spooled to disk and a stopped scan keeps only what it scanned,
marked partial; an emitter list is read once, streamed (a pipe works)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest

from find_plugin.cli import main
from find_plugin.loops import columns as C
from find_plugin.loops.survey import read_survey_rows
from find_plugin.procedures.survey import SurveyProcedure
from find_plugin.sim.scenarios import make_scenario

COMMAND = [sys.executable, "-m", "find_plugin"]


def test_a_region_scan_of_hours_is_refused_with_its_estimate(tmp_path, capsys):
    out = tmp_path / "r.csv"
    code = main(["survey", "--region", "0,0,100,100", "--pixel", "0.02", "--output", str(out),
                 "--quiet"])
    captured = capsys.readouterr()
    assert code == 2, captured
    errors = [ln for ln in captured.err.splitlines() if ln.startswith("error: ")]
    assert len(errors) == 1 and "Traceback" not in captured.err, captured.err
    for word in ("--region", "5000 x 5000 = 25,000,000 pixels", "estimated", " h,", "map 400.0 MB",
                 "at most 2 h"):
        assert word in errors[0], (word, errors[0])
    assert list(tmp_path.iterdir()) == []
    assert main(["survey", "--region", "0,0,100,100", "--pixel", "0.02", "--output", str(out),
                 "--quiet", "--max-scan-hours", "0.5", "--scan-dwell", "1e-5",
                 "--stage", "socket://127.0.0.1:1", "--counter", "socket://127.0.0.1:2"]) == 2
    assert "at most 0.5 h" in capsys.readouterr().err


def test_the_estimate_is_known_before_the_scan():
    proc = SurveyProcedure(region="45,45,50,50", scan_dwell=0.0015)
    proc.validate()
    assert proc.scan_estimate.startswith("region scan of 17 x 20 = 340 pixels")
    assert "estimated 1.5 s" in proc.scan_estimate and "map 5.4 kB" in proc.scan_estimate


def test_an_emitter_list_from_a_pipe_is_read_once(tmp_path, capsys):
    lines = make_scenario("field", 0).emitter_list_csv().strip().splitlines()[:3]
    fifo = tmp_path / "list.fifo"
    os.mkfifo(fifo)

    def feed() -> None:
        with open(fifo, "w", encoding="utf-8") as fh:  # blocks until the survey opens it
            fh.write("\n".join(lines) + "\n")

    writer = threading.Thread(target=feed, daemon=True)
    writer.start()
    out = tmp_path / "s.csv"
    code = main(["survey", "--emitters", str(fifo), "--output", str(out), "--quiet",
                 "--trace-periods", "5", "--max-iterations", "20", "--no-report"])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert [r[C.NAME] for r in read_survey_rows(out)] == [ln.split(",")[0] for ln in lines[1:]]
    writer.join(5)


def _spooled(directory: Path) -> list[Path]:
    return [p for p in directory.iterdir() if p.name.startswith(".") and p.suffix == ".npy"]


@pytest.mark.skipif(not hasattr(signal, "SIGINT"), reason="POSIX signals")
def test_ctrl_c_stops_a_region_scan_at_once_and_keeps_only_what_was_scanned(tmp_path):
    out = tmp_path / "r.csv"
    child = subprocess.Popen([*COMMAND, "survey", "--region", "10,10,50,50", "--pixel", "0.1",
                              "--z", "50", "--output", str(out), "--quiet"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while not _spooled(tmp_path) and time.monotonic() < deadline and child.poll() is None:
            time.sleep(0.05)
        assert child.poll() is None, child.communicate()
        time.sleep(1.0)  # some rows scanned
        t0 = time.monotonic()
        child.send_signal(signal.SIGINT)
        stdout, stderr = child.communicate(timeout=30)
        stopped_in = time.monotonic() - t0
    finally:
        if child.poll() is None:
            child.kill()
    assert child.returncode == 130, stderr
    assert "region scan of 400 x 400 = 160,000 pixels" in stdout
    assert stopped_in < 2.0, stopped_in  # the scan itself stops within a pixel
    assert not _spooled(tmp_path)  # the spool is removed
    cmap = tmp_path / "r_map.npz"
    with zipfile.ZipFile(cmap) as z:
        assert f"{'complete'}.npy" in z.namelist()
    with np.load(cmap) as data:
        assert not bool(data["complete"])
        rows = data[C.MAP_IMAGE].shape[0]
        assert 0 < rows < 400 and data[C.MAP_Y].shape == (rows,)
        assert np.isfinite(data[C.MAP_IMAGE][: rows - 1]).all()
    assert not (tmp_path / "r_candidates.csv").exists()
