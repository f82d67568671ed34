"""Every write checked.

A failed write (a full disk) stops the run: exit 3, one line naming the file and the rows safely
on disk, no summary counting rows that are not there, no empty or partial side file (report,
temporary files), no logging traceback; a resume afterwards completes without duplicates.
Fault-injected (a file object raising ENOSPC, any user) and on a real full tmpfs (root only).
"""

from __future__ import annotations

import contextlib
import errno
import os
import subprocess
from pathlib import Path

import pytest

from find_plugin.cli import main
from find_plugin.io import checked
from find_plugin.io.checked import RowFile, WriteFailed, data_rows_on_disk, write_atomic
from find_plugin.loops import columns as C
from find_plugin.loops.survey import read_survey_rows
from find_plugin.sim.scenarios import make_scenario

N_EMITTERS = 6


def _emitter_list(directory: Path, n: int) -> Path:
    lines = make_scenario("field", 0).emitter_list_csv().strip().splitlines()[:n + 1]
    path = directory / "list" / "emitters.csv"
    path.parent.mkdir()
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


@pytest.fixture
def emitter_list(tmp_path) -> Path:
    return _emitter_list(tmp_path, N_EMITTERS)


class _FillingFile:
    """A binary append file that takes ``rows`` writes, then half a row and ENOSPC."""

    def __init__(self, path: Path, rows: int) -> None:
        self._fh = open(path, "ab", buffering=0)  # noqa: SIM115 - closed by close()
        self._left = rows

    def write(self, data) -> int:
        if self._left <= 0:
            self._fh.write(bytes(data[: len(data) // 2]))  # a row cut short, as on a full disk
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        self._left -= 1
        return self._fh.write(data)

    def flush(self) -> None:
        self._fh.flush()

    def fileno(self) -> int:
        return self._fh.fileno()

    def close(self) -> None:
        self._fh.close()


def _survey(emitters: Path, out: Path) -> list[str]:
    return ["survey", "--emitters", str(emitters), "--output", str(out), "--quiet",
            "--trace-periods", "5", "--max-iterations", "20"]


def _assert_stopped_on_the_disk(capsys, code: int, out: Path, rows: int,
                                extra: tuple[str, ...] = ()) -> None:
    captured = capsys.readouterr()
    assert code == 3, captured
    assert "Traceback" not in captured.err and "Logging error" not in captured.err, captured.err
    errors = [ln for ln in captured.err.splitlines() if ln.startswith("error: ")]
    assert len(errors) == 1, captured.err
    assert str(out) in errors[0] and "No space left on device" in errors[0], errors[0]
    assert f"{rows} data rows safely on disk" in errors[0], errors[0]
    assert "survey of" not in captured.out, captured.out  # no summary of rows not on disk
    assert data_rows_on_disk(out) == rows
    assert out.read_bytes().endswith(b"\n")  # no row cut short
    assert len(read_survey_rows(out)) == rows
    left = sorted(p.name for p in out.parent.iterdir())
    assert left == sorted([out.name, *extra]), left  # no report, temporary file or lock left


def _assert_resumes(capsys, emitters: Path, out: Path, rows: int, n: int = N_EMITTERS) -> None:
    assert main(_survey(emitters, out)) == 0
    captured = capsys.readouterr()
    assert f"{rows} of {n} emitters done" in captured.out, captured.out
    names = [r[C.NAME] for r in read_survey_rows(out.with_name(f"{out.stem}_1.csv"))]
    assert sorted(names) == sorted(set(names)) and len(names) == n


def test_a_failed_write_stops_the_survey_with_exit_3(tmp_path, emitter_list, monkeypatch,
                                                     capsys):
    out = tmp_path / "out" / "s.csv"
    out.parent.mkdir()
    monkeypatch.setattr(checked, "_open_append", lambda path: _FillingFile(path, 2))
    _assert_stopped_on_the_disk(capsys, main(_survey(emitter_list, out)), out, 2)
    monkeypatch.undo()
    _assert_resumes(capsys, emitter_list, out, 2)


def test_a_failed_write_stops_a_focus_run(tmp_path, monkeypatch, capsys):
    out = tmp_path / "f.csv"
    monkeypatch.setattr(checked, "_open_append", lambda path: _FillingFile(path, 1))
    code = main(["focus", "--output", str(out), "--quiet"])
    captured = capsys.readouterr()
    assert code == 3, captured
    assert "1 data row safely on disk" in captured.err and "Traceback" not in captured.err
    assert "focus ended" not in captured.out
    assert data_rows_on_disk(out) == 1 and out.read_bytes().endswith(b"\n")


def test_row_file_cuts_a_failed_row_back_off(tmp_path):
    path = tmp_path / "r.csv"
    path.write_text("#h\na,b\n", encoding="utf-8")
    rows = RowFile(path, opener=lambda p: _FillingFile(p, 1))
    rows.write_row("1,2")
    with pytest.raises(WriteFailed) as info:
        rows.write_row("3,4")
    assert path.read_text(encoding="utf-8") == "#h\na,b\n1,2\n"
    assert info.value.rows_on_disk == 1 and info.value.errno == errno.ENOSPC
    with pytest.raises(WriteFailed):  # no later row is written
        rows.write_row("5,6")


def test_a_side_file_is_whole_or_absent(tmp_path, monkeypatch):
    target = tmp_path / "k_candidates.csv"
    real_open = open

    def failing_open(path, mode="r", *args, **kwargs):
        fh = real_open(path, mode, *args, **kwargs)
        if "w" in mode:
            fh.close()
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
        return fh

    monkeypatch.setattr("builtins.open", failing_open)
    with pytest.raises(WriteFailed) as info:
        write_atomic(target, "name,x_um,y_um,z_um\n")
    monkeypatch.undo()
    assert "not written" in info.value.line()
    assert list(tmp_path.iterdir()) == []


@contextlib.contextmanager
def _full_tmpfs(where: Path, free_bytes: int):
    """A 256 kB tmpfs at ``where`` with about ``free_bytes`` free (root only)."""
    where.mkdir()
    try:
        subprocess.run(["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(where)],
                       check=True, capture_output=True)
    except (OSError, subprocess.CalledProcessError) as exc:
        pytest.skip(f"cannot mount a tmpfs here ({exc})")
    try:
        filler = where / "filler"
        fd = os.open(filler, os.O_WRONLY | os.O_CREAT)
        with contextlib.suppress(OSError):
            while os.write(fd, b"\0" * 4096):
                pass
        os.close(fd)
        os.truncate(filler, max(0, filler.stat().st_size - free_bytes))
        yield filler
    finally:
        subprocess.run(["umount", "-l", str(where)], capture_output=True)


@pytest.mark.skipif(os.name != "posix" or os.geteuid() != 0, reason="mounting a tmpfs needs root")
def test_a_full_disk_stops_the_survey_with_exit_3(tmp_path, capsys):
    n = 14  # rows enough to need a second 4 kB page
    emitters = _emitter_list(tmp_path, n)
    disk = tmp_path / "disk"
    with _full_tmpfs(disk, free_bytes=2 * 4096) as filler:  # the lock and one CSV page
        out = disk / "s.csv"
        code = main(_survey(emitters, out))
        rows = data_rows_on_disk(out)
        assert 0 < rows < n
        _assert_stopped_on_the_disk(capsys, code, out, rows, extra=("filler",))
        filler.unlink()
        _assert_resumes(capsys, emitters, out, rows, n)


@pytest.mark.skipif(os.name != "posix" or os.geteuid() != 0, reason="mounting a tmpfs needs root")
def test_a_report_the_full_disk_cannot_take_is_exit_3_and_absent(tmp_path, emitter_list,
                                                                 capsys):
    disk = tmp_path / "disk"
    with _full_tmpfs(disk, free_bytes=3 * 4096):  # the lock and the CSV fit, the report not
        out = disk / "s.csv"
        code = main(_survey(emitter_list, out))
        captured = capsys.readouterr()
        assert code == 3, captured
        assert data_rows_on_disk(out) == N_EMITTERS
        errors = [ln for ln in captured.err.splitlines() if ln.startswith("error: ")]
        assert len(errors) == 1 and "s_report.html" in errors[0] and "complete" in errors[0]
        assert sorted(p.name for p in disk.iterdir()) == ["filler", "s.csv"]  # no report
