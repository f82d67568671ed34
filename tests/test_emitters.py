"""The emitter-list reader rejects malformed files with the line number and the field."""

from __future__ import annotations

import pytest

from find_plugin.loops.emitter_listing import read_emitter_list
from find_plugin.loops.emitters import EmitterListError, write_emitter_list

LIMITS = ((0.0, 0.0, 0.0), (100.0, 100.0, 100.0))


def write(tmp_path, text: str):
    path = tmp_path / "emitters.csv"
    path.write_text(text, encoding="utf-8")
    return path


def test_reads_a_good_list_with_comments_blank_lines_and_short_headers(tmp_path):
    path = write(tmp_path, "# coarse positions\nname,x,y,z\nA,1,2,3\n\nB, 4.5 ,5,6\n")
    targets = read_emitter_list(path, LIMITS)
    assert [(t.name, t.position_um, t.line) for t in targets] == [
        ("A", (1.0, 2.0, 3.0), 3), ("B", (4.5, 5.0, 6.0), 5)]
    again = read_emitter_list(write_emitter_list(tmp_path / "copy.csv", targets))
    assert [t.position_um for t in again] == [t.position_um for t in targets]


@pytest.mark.parametrize(("text", "line", "field", "words"), [
    ("name,x_um,y_um\nA,1,2\n", 1, "z_um or z", "missing column"),
    ("name,x_um,y_um,z_um\nA,1,2,3\nB,1,two,3\n", 3, "y_um", "not a number: 'two'"),
    ("name,x_um,y_um,z_um\nA,1,2,\n", 2, "z_um", "empty value"),
    ("name,x_um,y_um,z_um\nA,1,2,3\nA,4,5,6\n", 3, "name", "duplicate name 'A'"),
    ("name,x_um,y_um,z_um\nA,1,2,3\nB,1,2,150\n", 3, "z_um", "outside the travel"),
    ("name,x_um,y_um,z_um\nA,nan,2,3\n", 2, "x_um", "not finite"),
    ("name,x_um,y_um,z_um\n", 0, "rows", "no emitters"),
    ("", 0, "header", "empty file"),
])
def test_malformed_lists_name_line_and_field(tmp_path, text, line, field, words):
    with pytest.raises(EmitterListError) as info:
        read_emitter_list(write(tmp_path, text), LIMITS)
    exc = info.value
    assert (exc.line, exc.field) == (line, field)
    assert words in str(exc) and isinstance(exc, ValueError)
    if line:
        assert f"line {line}" in str(exc)


def test_missing_file_and_binary_file(tmp_path):
    with pytest.raises(EmitterListError, match="no such file"):
        read_emitter_list(tmp_path / "nope.csv")
    bad = tmp_path / "bin.csv"
    bad.write_bytes(b"\xff\xfe\x00\x01")
    with pytest.raises(EmitterListError):
        read_emitter_list(bad)


def test_a_close_pair_column_flags_its_candidates_as_a_scans_list_writes_them(tmp_path):
    """A scan's candidate list (``close_pair`` 0 or 1) keeps its flags when read back, so a
    resumed region survey tests a merged candidate's shape as the first run did; another
    value is refused naming the line and field."""
    path = write(tmp_path, "name,x_um,y_um,z_um,rate_cps,close_pair,t_s\n"
                           "C001,1,2,3,5e4,0,12.5\nC002,4,5,6,6e4,1,13.0\n")
    assert [t.close_pair for t in read_emitter_list(path, LIMITS)] == [False, True]
    assert [t.close_pair for t in read_emitter_list(write(tmp_path, "name,x,y,z\nA,1,2,3\n"))
            ] == [False]
    bad = write(tmp_path, "name,x,y,z,close_pair\nA,1,2,3,0\nB,1,2,3,yes\n")
    with pytest.raises(EmitterListError, match=r"line 3, field 'close_pair': 0 or 1"):
        read_emitter_list(bad, LIMITS)
