"""The offline file formats of DESIGN.md (formats.py): what the readers return, where their
errors point (file, line, column), and that what the writers write reads back."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from helpers import LAB_4, LAB_4_JSON
from roadtwin.errors import InputError
from roadtwin.formats import (
    FIX_COLUMNS,
    POSE_COLUMNS,
    TDOA_COLUMNS,
    read_anchors,
    read_body,
    read_fixes_csv,
    read_pose_csv,
    read_tdoa_csv,
    write_csv,
)


def write(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


@pytest.fixture()
def anchors(tmp_path: Path):
    return read_anchors(write(tmp_path, "anchors.json", json.dumps(LAB_4_JSON)))


def test_anchors_json_reads_ids_and_positions(anchors):
    assert anchors.frame == "roadway" and anchors.ids == ("A", "B", "C", "D")
    np.testing.assert_array_equal(anchors.positions_m, LAB_4)
    assert anchors.index() == {"A": 0, "B": 1, "C": 2, "D": 3}


@pytest.mark.parametrize(
    ("doc", "problem"),
    [
        ("", "file is empty"),
        ("{not json", "not valid JSON (line 1"),
        ('{"anchors": {}}', '"anchors" list'),
        ('{"anchors": [{"id": "A", "position": [0, 0, 0]}]}', "at least 2 anchors, found 1"),
        ('{"anchors": [{"id": "A", "position": [0, 0]}, {"id": "B", "position": [1, 0, 0]}]}',
         "anchors[0]: expected [x, y, z]"),
        ('{"anchors": [{"id": "A", "position": [0, 0, 0]}, {"id": "A", "position": [1, 0, 0]}]}',
         "anchors[1]: duplicate anchor id 'A'"),
        ('{"anchors": [{"id": "A", "position": [0, 0, NaN]}, {"id": "B", "position": [1, 0, 0]}]}',
         "expected finite numbers"),
        ('{"anchors": [{"id": "A", "position": [0, 0, true]}, {"id": "B", "position": [1, 0, 0]}]}',
         "expected finite numbers"),
        ('{"frame": 3, "anchors": []}', '"frame" must be a string'),
    ],
)  # fmt: skip
def test_bad_anchors_json_names_the_problem(tmp_path, doc, problem):
    path = write(tmp_path, "anchors.json", doc)
    with pytest.raises(InputError) as err:
        read_anchors(path)
    assert str(path) in str(err.value) and problem in str(err.value)


def test_a_missing_file_is_an_input_error(tmp_path):
    with pytest.raises(InputError, match="cannot read"):
        read_anchors(tmp_path / "nope.json")
    with pytest.raises(InputError, match="cannot read"):
        read_fixes_csv(tmp_path / "nope.csv")


def test_body_json_needs_three_tags(tmp_path):
    body = read_body(write(tmp_path, "b.json", '{"tags": {"E": [1, 0, 0], "F": [0, 1, 0], '
                                                 '"G": [0, 0, 1]}}'))  # fmt: skip
    assert sorted(body) == ["E", "F", "G"]
    np.testing.assert_array_equal(body["F"], [0.0, 1.0, 0.0])
    with pytest.raises(InputError, match="at least 3 tags"):
        read_body(write(tmp_path, "b2.json", '{"tags": {"E": [1, 0, 0], "F": [0, 1, 0]}}'))


def test_tdoa_csv_maps_anchor_ids_to_indices_and_skips_blank_lines(tmp_path, anchors):
    text = "t,tag,anchor_a,anchor_b,tdoa_m\n0.1,E,A,B,0.25\n\n0.1,E,A,C,-1.5\n0.2,F,D,B,0.0\n"
    table = read_tdoa_csv(write(tmp_path, "tdoa.csv", text), anchors)
    assert len(table) == 3
    np.testing.assert_array_equal(table.anchor_a, [0, 0, 3])
    np.testing.assert_array_equal(table.anchor_b, [1, 2, 1])
    np.testing.assert_array_equal(table.tdoa_m, [0.25, -1.5, 0.0])
    assert table.tag.tolist() == ["E", "E", "F"]


def test_tdoa_csv_columns_may_come_in_any_order(tmp_path, anchors):
    text = "tdoa_m,anchor_b,anchor_a,tag,t,extra\n0.5,B,A,E,1.0,x\n"
    table = read_tdoa_csv(write(tmp_path, "tdoa.csv", text), anchors)
    assert (table.anchor_a[0], table.anchor_b[0], table.tdoa_m[0], table.t_s[0]) == (0, 1, 0.5, 1.0)


@pytest.mark.parametrize(
    ("rows", "where", "problem"),
    [
        ("0.1,E,A,Q,0.2\n", ":2", "column anchor_b: unknown anchor id 'Q'"),
        ("0.1,E,A,B,0.2\n0.2,E,B,B,0.2\n", ":3", "the same anchor 'B'"),
        ("0.1,E,A,B,nan\n", ":2", "column tdoa_m: non-finite value 'nan'"),
        ("0.1,E,A,B,abc\n", ":2", "column tdoa_m: 'abc' is not a number"),
        ("0.1,,A,B,0.2\n", ":2", "column tag: empty tag id"),
        ("0.1,E,A\n", ":2", "expected 5 fields, found 3"),
        ("", "", "no data rows after the header"),
    ],
)
def test_bad_tdoa_rows_name_their_line_and_column(tmp_path, anchors, rows, where, problem):
    path = write(tmp_path, "tdoa.csv", ",".join(TDOA_COLUMNS) + "\n" + rows)
    with pytest.raises(InputError) as err:
        read_tdoa_csv(path, anchors)
    assert err.value.where == f"{path}{where}" and problem in err.value.problem


def test_a_missing_column_names_it_and_the_header(tmp_path, anchors):
    path = write(tmp_path, "tdoa.csv", "t,tag,anchor_a,tdoa_m\n0.1,E,A,0.2\n")
    with pytest.raises(InputError, match=r"missing column\(s\) anchor_b; header is t,tag,"):
        read_tdoa_csv(path, anchors)
    with pytest.raises(InputError, match="no header line"):
        read_tdoa_csv(write(tmp_path, "empty.csv", ""), anchors)


def test_fixes_written_read_back_to_the_micrometre(tmp_path):
    rng = np.random.default_rng(4)
    pos = rng.uniform(-50, 50, size=(5, 3))
    t = np.arange(5) * 0.1
    columns = [list(t), ["E", "F", "E", "F", "G"], *[list(pos[:, k]) for k in range(3)],
               [4, 4, 3, 8, 4], ["mckf"] * 5]  # fmt: skip
    path = tmp_path / "fixes.csv"
    assert write_csv(path, [*FIX_COLUMNS, "n_anchors", "filter"], columns) == 5
    assert path.read_text().splitlines()[0] == "t,tag,x,y,z,n_anchors,filter"
    fixes = read_fixes_csv(path)
    assert fixes.tag.tolist() == ["E", "F", "E", "F", "G"]
    np.testing.assert_allclose(fixes.pos_m, pos, atol=5e-7)  # written with 6 decimals
    np.testing.assert_array_equal(fixes.extra["n_anchors"], [4, 4, 3, 8, 4])
    assert np.isnan(fixes.extra["filter"]).all()  # a text column is kept, as NaN


def test_pose_csv_round_trip(tmp_path):
    values = {c: [0.0, 0.1] for c in POSE_COLUMNS}
    values["heading_deg"] = [359.5, -12.25]
    path = tmp_path / "pose.csv"
    write_csv(path, POSE_COLUMNS, [values[c] for c in POSE_COLUMNS])
    got = read_pose_csv(path)
    for c in POSE_COLUMNS:
        np.testing.assert_allclose(got[c], values[c])
    bad = write(tmp_path, "bad.csv", ",".join(POSE_COLUMNS) + "\n0,1,2,3,inf,0,0\n")
    with pytest.raises(InputError, match="column heading_deg: non-finite"):
        read_pose_csv(bad)


def test_polars_reader_equals_the_row_reader_and_is_the_path_taken(tmp_path, anchors, monkeypatch):
    """The column-wise polars reader returns exactly what the row-by-row reader does (same
    floats to the bit, same tags and anchor indices), and a clean file never falls back."""
    from roadtwin import formats

    rng = np.random.default_rng(3)
    n = 500
    ids = np.array(anchors.ids)
    a = rng.integers(0, 4, n)
    b = (a + rng.integers(1, 4, n)) % 4
    lines = ["t,tag,anchor_a,anchor_b,tdoa_m,extra"]
    for k in range(n):
        lines.append(f"{k * 0.01:.6f},T{k % 7},{ids[a[k]]},{ids[b[k]]},{rng.normal():.9f},x")
    path = write(tmp_path, "tdoa.csv", "\n".join(lines) + "\n")
    slow = formats._read_tdoa_rows(path, anchors)

    def no_fallback(*_a):
        raise AssertionError("fell back to the row reader")

    monkeypatch.setattr(formats, "_read_tdoa_rows", no_fallback)
    monkeypatch.setattr(formats, "_read_fixes_rows", no_fallback)
    monkeypatch.setattr(formats, "_read_pose_rows", no_fallback)
    fast = read_tdoa_csv(path, anchors)
    for name in ("t_s", "tag", "anchor_a", "anchor_b", "tdoa_m"):
        np.testing.assert_array_equal(getattr(fast, name), getattr(slow, name))
        assert getattr(fast, name).dtype.kind == getattr(slow, name).dtype.kind
    pos = rng.uniform(-50, 50, (n, 3))
    fpath = tmp_path / "fixes.csv"
    write_csv(fpath, [*FIX_COLUMNS, "n_anchors"], [fast.t_s, fast.tag, *pos.T, np.full(n, 4)])
    fixes = read_fixes_csv(fpath)
    np.testing.assert_allclose(fixes.pos_m, pos, atol=5e-7)
    assert fixes.tag.tolist() == fast.tag.tolist()
    np.testing.assert_array_equal(fixes.extra["n_anchors"], 4.0)
    ppath = tmp_path / "pose.csv"
    write_csv(ppath, POSE_COLUMNS, [fast.t_s] + [pos[:, 0]] * 6)
    np.testing.assert_allclose(read_pose_csv(ppath)["roll_deg"], pos[:, 0], atol=5e-7)


def test_the_cli_parser_and_the_noise_module_do_not_import_polars_or_scipy():
    import subprocess
    import sys

    code = ("import sys; from roadtwin.cli import build_parser; build_parser(); "
            "import roadtwin.geometry.noise, roadtwin.locator.batch; "
            "print(sorted(m for m in ('polars', 'scipy', 'scipy.stats') if m in sys.modules))")  # fmt: skip
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
