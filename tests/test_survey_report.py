"""The survey report: every figure embedded and non-empty, tables matching the CSV, graceful
degradation for older CSVs, clear errors for malformed input."""

from __future__ import annotations

import base64
import io
import math
import subprocess
import sys
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest
from matplotlib.image import imread

from find_plugin.reports import columns as C
from find_plugin.reports.reader import read_candidates, read_map, read_survey_csv
from find_plugin.reports.report_cli import main
from find_plugin.reports.survey_report import write_survey_report

#: the first survey files: t_focus in iterations (not comparable across methods)
OLD_COLUMNS = [C.NAME, C.START_X, C.START_Y, C.START_Z, C.FINAL_X, C.FINAL_Y, C.FINAL_Z,
               C.LEGACY_T_FOCUS_ITERATIONS, C.OUTCOME, C.I_MAX, C.SNR, C.REASON]
NEW_COLUMNS = [c for c in OLD_COLUMNS if c != C.LEGACY_T_FOCUS_ITERATIONS] + [
    C.T_FOCUS_MEASUREMENTS, C.T_FOCUS_S, C.TIME, C.DURATION, C.DRIFT_X, C.DRIFT_Y, C.DRIFT_Z,
    C.SEARCH_MEASUREMENTS, C.MEASUREMENTS, C.METHOD, C.FALLBACK]
#: outcome of each synthetic row, in order (40 rows)
OUTCOMES = ([C.FOCUSED] * 30 + [C.NOT_FOCUSED] * 3 + [C.BLEACHED] * 2 + [C.LOST] * 1
            + [C.NOT_FOUND] * 3 + [C.ERROR] * 1)


def synthetic_rows(n_rows: int = 40, seed: int = 0) -> list[dict]:
    """Return survey rows with every column; times, drift and search counts known."""
    rng = np.random.default_rng(seed)
    rows, clock = [], 0.0
    for k in range(n_rows):
        outcome = OUTCOMES[k % len(OUTCOMES)]
        duration = 2.0 + (k % 5)  # 2..6 s
        clock += duration
        x, y = 30 + 40 * rng.random(), 30 + 40 * rng.random()
        found = outcome != C.NOT_FOUND
        rows.append({
            C.NAME: f"E{k:03d}", C.START_X: x, C.START_Y: y, C.START_Z: 50.0,
            C.FINAL_X: x + 0.05, C.FINAL_Y: y - 0.05, C.FINAL_Z: 50.1,
            C.LEGACY_T_FOCUS_ITERATIONS: (k % 30) + 1 if outcome == C.FOCUSED else -1,
            C.T_FOCUS_MEASUREMENTS: 1 + 7 * (k % 30) if outcome == C.FOCUSED else -1,
            C.T_FOCUS_S: 0.03 * (1 + 7 * (k % 30)) if outcome == C.FOCUSED else "nan",
            C.OUTCOME: outcome,
            C.I_MAX: float(np.exp(rng.uniform(np.log(25e3), np.log(250e3)))) if found else "nan",
            C.SNR: float(np.exp(rng.uniform(np.log(5), np.log(50)))) if found else "nan",
            C.REASON: "-" if outcome == C.FOCUSED else "some reason",
            C.TIME: clock, C.DURATION: duration,
            C.DRIFT_X: 0.0035 * clock, C.DRIFT_Y: -0.003 * clock, C.DRIFT_Z: 0.0007 * clock,
            C.SEARCH_MEASUREMENTS: 12 if k % 4 == 0 else 0, C.MEASUREMENTS: 60,
            C.METHOD: "find", C.FALLBACK: "True" if k == 5 else "False",
        })
    return rows


def write_csv(path: Path, rows: list[dict], columns: list[str], *, partial: str = "") -> Path:
    """Write a PyMeasure-like Results file: '#' header lines, the CSV header, rows."""
    lines = ["#Procedure: <find_plugin.procedures.survey_procedure.SurveyProcedure>",
             "#Parameters:", "#\tDwell: 0.01 s", "#Data:", ",".join(columns)]
    lines += [",".join(str(r[c]) for c in columns) for r in rows]
    path.write_text("\n".join(lines) + "\n" + partial, encoding="utf-8")
    return path


def write_map(path: Path, rows: list[dict], scan_time_s: float | None = 600.0) -> Path:
    x = np.arange(28.0, 72.0, 0.5)
    y = np.arange(28.0, 72.0, 0.5)
    image = np.full((y.size, x.size), 1000.0)
    for r in rows:
        image += 1e5 * np.exp(-((x[None, :] - r[C.START_X]) ** 2
                                + (y[:, None] - r[C.START_Y]) ** 2) / (2 * 0.3**2))
    extra = {} if scan_time_s is None else {"scan_time_s": scan_time_s}
    np.savez(path, image_cps=image, x_um=x, y_um=y, **extra)
    return path


def write_candidates(path: Path, rows: list[dict], extra: int = 2) -> Path:
    lines = ["name,x_um,y_um,z_um,rate_cps,edge,close_pair"]
    lines += [f"{r[C.NAME]},{r[C.START_X]:.4f},{r[C.START_Y]:.4f},50.0,1e5,"
              f"{int(k == 0)},{int(k == 1)}" for k, r in enumerate(rows)]
    lines += [f"X{k:02d},{35 + k},{40 + k},50.0,2e4,0,0" for k in range(extra)]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


class _Report(HTMLParser):
    """Collects figures (id -> img src), tables (id -> [[(text, data-value)]]) and notes."""

    def __init__(self) -> None:
        super().__init__()
        self.figures: dict[str, str] = {}
        self.images: list[str] = []
        self.tables: dict[str, list[list[tuple[str, str | None]]]] = {}
        self.notes: list[str] = []
        self._figure = self._table = None
        self._cell: list | None = None
        self._in_note = False

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "figure":
            self._figure = a.get("id")
        elif tag == "img":
            self.images.append(a["src"])
            if self._figure:
                self.figures[self._figure] = a["src"]
        elif tag == "table":
            self._table = a.get("id")
            self.tables[self._table] = []
        elif tag == "tr" and self._table:
            self.tables[self._table].append([])
        elif tag in ("td", "th") and self._table:
            self._cell = ["", a.get("data-value")]
        elif tag == "li" and a.get("class") == "note":
            self._in_note = True
            self.notes.append("")

    def handle_endtag(self, tag):
        if tag == "figure":
            self._figure = None
        elif tag == "table":
            self._table = None
        elif tag in ("td", "th") and self._cell is not None:
            self.tables[self._table][-1].append((self._cell[0].strip(), self._cell[1]))
            self._cell = None
        elif tag == "li":
            self._in_note = False

    def handle_data(self, data):
        if self._cell is not None:
            self._cell[0] += data
        if self._in_note:
            self.notes[-1] += data

    def table(self, ident: str) -> dict[str, tuple[str, str | None]]:
        """Return {first cell text: (second cell text, its data-value)}."""
        return {row[0][0]: row[1] for row in self.tables[ident] if len(row) >= 2}


def parse(path: Path) -> _Report:
    report = _Report()
    report.feed(path.read_text(encoding="utf-8"))
    return report


def decode_png(uri: str) -> np.ndarray:
    prefix = "data:image/png;base64,"
    assert uri.startswith(prefix)
    data = base64.b64decode(uri[len(prefix):], validate=True)
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    return imread(io.BytesIO(data), format="png")


def assert_not_empty(pixels: np.ndarray) -> None:
    assert pixels.ndim == 3 and pixels.shape[0] > 200 and pixels.shape[1] > 300
    grey = pixels[..., :3].mean(axis=-1)
    assert grey.std() > 0.05  # axes, labels and data, not a blank canvas
    assert (grey < 0.5).mean() > 0.005  # some dark ink


@pytest.fixture
def full_survey(tmp_path):
    rows = synthetic_rows()
    csv_path = write_csv(tmp_path / "survey.csv", rows, NEW_COLUMNS)
    return (rows, csv_path, write_map(tmp_path / "map.npz", rows),
            write_candidates(tmp_path / "candidates.csv", rows))


def test_full_report_has_every_figure_and_matching_tables(full_survey):
    rows, csv_path, map_path, cand_path = full_survey
    pyplot_before = sys.modules.get("matplotlib.pyplot")
    figs_before = pyplot_before.get_fignums() if pyplot_before else None
    out = write_survey_report(csv_path, map_path=map_path, candidates_path=cand_path)
    assert out == csv_path.with_name("survey_report.html")
    report = parse(out)
    assert set(report.figures) == {"fig-scatter", "fig-tfocus", "fig-map", "fig-drift"}
    assert len(report.images) == 4 and all(u.startswith("data:") for u in report.images)
    for uri in report.figures.values():
        assert_not_empty(decode_png(uri))
    # no pyplot figure was created (or pyplot imported) by the report
    if pyplot_before is None:
        assert "matplotlib.pyplot" not in sys.modules
    else:
        assert pyplot_before.get_fignums() == figs_before

    outcomes = report.table("outcomes")
    for outcome in C.OUTCOMES:
        expected = sum(r[C.OUTCOME] == outcome for r in rows)
        assert int(outcomes[outcome][1]) == expected
    assert int(outcomes["total"][1]) == len(rows)
    pct = float(report.tables["outcomes"][1][2][1])
    assert pct == pytest.approx(100 * 30 / 40)

    focused_t = sorted(r[C.T_FOCUS_MEASUREMENTS] for r in rows if r[C.OUTCOME] == C.FOCUSED)
    focused_s = sorted(r[C.T_FOCUS_S] for r in rows if r[C.OUTCOME] == C.FOCUSED)
    focus = report.table("focus")
    q90 = focused_t[math.ceil(0.9 * len(focused_t)) - 1]
    assert float(focus["90 % of the focused emitters within (measurements)"][1]) == q90
    q90_s = focused_s[math.ceil(0.9 * len(focused_s)) - 1]
    assert float(focus["90 % of the focused emitters within (s)"][1]) == pytest.approx(q90_s)
    assert float(focus["median t_focus of the focused emitters (measurements)"][1]) == \
        np.median(focused_t)
    assert float(focus["median t_focus of the focused emitters (s)"][1]) == pytest.approx(
        np.median(focused_s), rel=1e-5)
    assert focus["90 % of all emitters focused within (measurements)"][0] == "not reached"
    assert focus["90 % of all emitters focused within (s)"][0] == "not reached"
    assert not any("iteration" in label for label in focus)
    caption = out.read_text(encoding="utf-8").split('id="fig-tfocus"')[1]
    assert f"within {q90} measurements ({q90_s:.3g} s)" in caption

    times = report.table("times")
    assert float(times["total survey time"][1]) == pytest.approx(rows[-1][C.TIME])
    assert float(times["coarse scan time"][1]) == 600.0
    durations = np.array([r[C.DURATION] for r in rows])
    assert float(times["mean time per emitter"][1]) == pytest.approx(durations.mean())
    assert float(times["median time per emitter"][1]) == pytest.approx(np.median(durations))
    searched = [r for r in rows if r[C.SEARCH_MEASUREMENTS] > 0]
    assert times["emitters that needed a search"][0].startswith(f"{len(searched)} (")
    est = sum(r[C.DURATION] * 12 / 72 for r in searched)
    assert float(times["search time (estimate)"][1]) == pytest.approx(est, rel=1e-5)
    methods = report.table("methods")
    assert int(methods["method find"][1]) == 40 and int(methods["fallback used"][1]) == 1
    # 3 not-found rows have NaN I_max/SNR: left out of the scatter, with a note
    assert any("3 row(s) without I_max or SNR" in n for n in report.notes)
    # the candidates not in the survey are counted on the map
    assert "2 not surveyed" in out.read_text(encoding="utf-8")


def test_old_csv_without_the_planned_columns_degrades_with_notes(tmp_path):
    rows = synthetic_rows(20)
    csv_path = write_csv(tmp_path / "old.csv", rows, OLD_COLUMNS)
    out = write_survey_report(csv_path, out_path=tmp_path / "r.html", title="Old <survey>")
    text = out.read_text(encoding="utf-8")
    assert "<title>Old &lt;survey&gt;</title>" in text
    report = parse(out)
    # t_focus in iterations cannot be shown as measurements: no histogram, said in a note
    assert set(report.figures) == {"fig-scatter"}
    for uri in report.figures.values():
        assert_not_empty(decode_png(uri))
    notes = " | ".join(report.notes)
    assert "drift columns" in notes and "Search measurements" in notes
    assert "'t_focus' column counts iterations" in notes and "histogram" in notes
    assert "focus" not in report.tables
    times = report.table("times")
    assert times["total survey time"][0] == "unknown"
    assert times["coarse scan time"][0] == "unknown"
    assert int(report.table("outcomes")["total"][1]) == 20
    assert "methods" not in report.tables


def test_time_and_map_fallbacks(tmp_path):
    """No Duration: time per emitter from Time differences; no map scan time: the CSV's
    'Coarse scan time' header line; a map without candidates; drift against Time."""
    rows = synthetic_rows(10)
    columns = [c for c in NEW_COLUMNS if c not in (C.DURATION, C.DRIFT_Z)]
    csv_path = tmp_path / "s.csv"
    write_csv(csv_path, rows, columns)
    text = csv_path.read_text(encoding="utf-8").replace(
        "#Data:", "#\tCoarse scan time: 123.5 s\n#Data:")
    csv_path.write_text(text, encoding="utf-8")
    out = write_survey_report(csv_path, map_path=write_map(tmp_path / "m.npz", rows, None))
    report = parse(out)
    assert set(report.figures) == {"fig-scatter", "fig-tfocus", "fig-map", "fig-drift"}
    times = report.table("times")
    assert float(times["coarse scan time"][1]) == 123.5
    assert float(times["mean time per emitter"][1]) == pytest.approx(rows[-1][C.TIME] / 10)
    assert any("no candidate list" in n for n in report.notes)


def test_partial_last_line_and_nan_cells_are_ignored(tmp_path):
    rows = synthetic_rows(12)
    rows[3][C.T_FOCUS_MEASUREMENTS] = "nan"  # a focused row without t_focus
    rows[4][C.SNR] = ""
    csv_path = write_csv(tmp_path / "cut.csv", rows, NEW_COLUMNS, partial="E999,41.0,3")
    table = read_survey_csv(csv_path)
    assert len(table) == 12 and any("partial last line 18" in n for n in table.notes)
    out = write_survey_report(csv_path)
    report = parse(out)
    focused = [r for r in rows if r[C.OUTCOME] == C.FOCUSED
               and r[C.T_FOCUS_MEASUREMENTS] != "nan"]
    assert f"t_focus of the {len(focused)} focused" in out.read_text(encoding="utf-8")
    assert int(report.table("outcomes")["total"][1]) == 12


@pytest.mark.parametrize(("edit", "line", "words"), [
    (lambda ls: ls.__setitem__(7, ls[7] + ",extra"), 8, "expected 22 fields, got 23"),
    (lambda ls: ls.__setitem__(9, ls[9].replace(",50.0,", ",fifty,", 1)), 10,
     r"'Start z \(um\)': 'fifty' is not a number"),
    (lambda ls: ls.__setitem__(4, ls[4].replace("SNR", "Name")), 5, "duplicate column"),
])
def test_malformed_csv_raises_naming_file_and_line(tmp_path, edit, line, words):
    path = write_csv(tmp_path / "bad.csv", synthetic_rows(8), NEW_COLUMNS)
    lines = path.read_text(encoding="utf-8").splitlines()
    edit(lines)
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    with pytest.raises(ValueError, match=rf"bad\.csv, line {line}: .*{words}"):
        write_survey_report(path)


def test_other_bad_inputs_are_refused_clearly(tmp_path):
    empty = tmp_path / "empty.csv"
    empty.write_text("#Procedure: x\n#Data:\n", encoding="utf-8")
    with pytest.raises(ValueError, match="empty.csv: no CSV header line"):
        read_survey_csv(empty)
    other = tmp_path / "other.csv"
    other.write_text("a,b\n1,2\n", encoding="utf-8")
    with pytest.raises(ValueError, match="not a survey CSV"):
        read_survey_csv(other)
    np.savez(tmp_path / "m.npz", image_cps=np.zeros((3, 4)), x_um=np.arange(3.0),
             y_um=np.arange(3.0))
    with pytest.raises(ValueError, match=r"m\.npz: image_cps must have shape"):
        read_map(tmp_path / "m.npz")
    np.savez(tmp_path / "n.npz", image=np.zeros((3, 4)))
    with pytest.raises(ValueError, match=r"n\.npz: missing array\(s\) image_cps, x_um, y_um"):
        read_map(tmp_path / "n.npz")
    (tmp_path / "s.npz").write_text("x_um,y_um\n", encoding="utf-8")
    with pytest.raises(ValueError, match=r"s\.npz: not an \.npz archive"):
        read_map(tmp_path / "s.npz")
    cand = tmp_path / "c.csv"
    cand.write_text("name,x_um,y_um,z_um\nA,1,2,3\nB,1,two,3\n", encoding="utf-8")
    with pytest.raises(ValueError, match=r"c\.csv, line 3: x_um, y_um, z_um must be numbers"):
        read_candidates(cand)


def test_byte_order_mark_and_crlf_line_ends_are_read(tmp_path):
    path = write_csv(tmp_path / "win.csv", synthetic_rows(5), OLD_COLUMNS)
    text = path.read_text(encoding="utf-8").replace("\n", "\r\n")
    path.write_bytes(b"\xef\xbb\xbf" + text.encode("utf-8"))
    table = read_survey_csv(path)
    assert len(table) == 5 and table.columns == OLD_COLUMNS and not table.notes
    assert table.text[C.NAME] == [f"E{k:03d}" for k in range(5)]


def test_decreasing_map_axes_are_flipped(tmp_path):
    x, y = np.linspace(10, 0, 6), np.linspace(0, 5, 4)
    image = np.tile(x, (4, 1))
    np.savez(tmp_path / "m.npz", image_cps=image, x_um=x, y_um=y)
    m = read_map(tmp_path / "m.npz")
    assert np.all(np.diff(m.x_um) > 0) and np.allclose(m.image_cps[0], np.linspace(0, 10, 6))


def test_command_line_writes_and_fails_with_exit_2(full_survey, tmp_path, capsys):
    rows, csv_path, map_path, cand_path = full_survey
    out = tmp_path / "cli.html"
    assert main([str(csv_path), "--output", str(out), "--title", "CLI"]) == 0
    assert out.is_file() and "wrote" in capsys.readouterr().out
    missing = tmp_path / "nope.csv"
    assert main([str(missing)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "nope.csv" in err and err.startswith("report: error:")
    # the module entry point, as a user would call it
    proc = subprocess.run([sys.executable, "-m", "find_plugin.reports",
                           str(missing)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "nope.csv" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
