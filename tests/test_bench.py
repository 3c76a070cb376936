"""``photoimpact bench``'s argument checks (the benchmark itself runs in ``benchmarks/``:
it renders realistic stacks and takes minutes)."""

from __future__ import annotations

import pytest

from photoimpact.cli import main


@pytest.mark.parametrize("args, where", [
    (["--rounds", "0"], "--rounds"),
    (["--repeats", "0"], "--repeats"),
    (["--long-frames", "10"], "--long-frames"),
    (["--only", "no such setting"], "--only"),
])
def test_bad_arguments_exit_2_with_one_line(tmp_path, capsys, args, where):
    code = main(["bench", "--out", str(tmp_path / "b"), "--cache", str(tmp_path / "c"), *args])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and where in err[0]
