"""Reports written whole or not at all, with the user's usual permissions
(:mod:`photoimpact.outputs`)."""

from __future__ import annotations

import os
import stat

import pytest

from photoimpact.errors import InputError
from photoimpact.outputs import UMASK, AtomicWriter, write_atomic


def _mode(path) -> int:
    return stat.S_IMODE(os.stat(path).st_mode)


def test_files_are_renamed_together_with_the_usual_mode(tmp_path):
    with AtomicWriter(tmp_path / "out") as w:
        w.write_text("a.csv", "1\n")
        w.write_text("b.json", "{}\n")
        assert not (tmp_path / "out" / "a.csv").exists()      # nothing in place yet
    assert (tmp_path / "out" / "a.csv").read_text() == "1\n"
    assert _mode(tmp_path / "out" / "b.json") == 0o666 & ~UMASK
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["a.csv", "b.json"]


def test_a_folder_in_a_reports_place_leaves_every_report_as_it_was(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "a.csv").write_text("old\n")
    (out / "b.json").mkdir()
    with pytest.raises(InputError, match="b.json: cannot write the report: a folder"):
        with AtomicWriter(out) as w:
            w.write_text("a.csv", "new\n")
            w.write_text("b.json", "{}\n")
    assert (out / "a.csv").read_text() == "old\n"                # not half a pair
    assert sorted(p.name for p in out.iterdir()) == ["a.csv", "b.json"]   # no leftovers


@pytest.mark.parametrize("where", ["file", "inside a file"])
def test_an_output_folder_that_is_a_file_is_one_input_error(tmp_path, where):
    (tmp_path / "f").write_text("x")
    out = tmp_path / "f" if where == "file" else tmp_path / "f" / "sub"
    with pytest.raises(InputError, match="a file is in the way"):
        AtomicWriter(out)


def test_a_failed_write_keeps_the_previous_file(tmp_path):
    path = tmp_path / "report.md"
    path.write_text("previous\n")

    def fail(tmp):
        tmp.write_text("half")
        raise RuntimeError("stopped")

    with pytest.raises(RuntimeError):
        write_atomic(path, fail)
    assert path.read_text() == "previous\n" and [p.name for p in tmp_path.iterdir()] == [
        "report.md"]
    assert write_atomic(path, lambda tmp: tmp.write_text("new\n")) == path
    assert path.read_text() == "new\n" and _mode(path) == 0o666 & ~UMASK
