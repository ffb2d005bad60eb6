"""Tests of mrc/io/paths.py's atomic CSV writer (the other path checks: tests/test_hardening.py)."""

from __future__ import annotations

from pathlib import Path

import pytest

from mrc.io.paths import OutputError, write_csv_atomic


@pytest.mark.parametrize("end", ["\r\n", "\n"])
def test_csv_bytes_with_each_line_end(tmp_path: Path, end: str) -> None:
    rows = [{"a": 1, "b": 'x, "y"'}, {"a": None}, ["z", 2.5], ("two\nlines", "\u00e9")]
    out = write_csv_atomic(tmp_path / "t.csv", ["a", "b"], rows, lineterminator=end)
    assert out == tmp_path / "t.csv"
    e = end.encode()
    assert out.read_bytes() == (
        b"a,b" + e + b'1,"x, ""y"""' + e + b"," + e + b"z,2.5" + e
        + b'"two\nlines",' + "\u00e9".encode() + e)


def test_csv_line_end_is_crlf_by_default(tmp_path: Path) -> None:
    out = write_csv_atomic(tmp_path / "t.csv", ("a",), iter([{"a": 1}]))
    assert out.read_bytes() == b"a\r\n1\r\n"


def test_csv_unknown_field_leaves_the_file_as_it_was(tmp_path: Path) -> None:
    out = tmp_path / "t.csv"
    out.write_bytes(b"old\n")
    with pytest.raises(ValueError, match=r"dict contains fields not in fieldnames: 'c'"):
        write_csv_atomic(out, ["a"], [{"a": 1}, {"a": 2, "c": 3}])
    assert out.read_bytes() == b"old\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.csv"]


def test_csv_rows_that_raise_leave_no_file(tmp_path: Path) -> None:
    def rows():
        yield [1]
        raise RuntimeError("boom")

    with pytest.raises(RuntimeError, match=r"^boom$"):
        write_csv_atomic(tmp_path / "t.csv", ["a"], rows())
    assert list(tmp_path.iterdir()) == []


def test_csv_destination_a_folder_names_the_parameter(tmp_path: Path) -> None:
    (tmp_path / "d").mkdir()
    with pytest.raises(OutputError, match=r"--csv"):
        write_csv_atomic(tmp_path / "d", ["a"], [[1]], name="--csv")
    assert list((tmp_path / "d").iterdir()) == []
