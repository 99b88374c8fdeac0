"""Write-then-rename outputs: what a killed writer leaves behind is cleaned up by the next write."""

from __future__ import annotations

import subprocess
import sys

from nicepipe.atomic import _owner, write_text_atomic


def test_a_write_removes_stale_partials_of_dead_writers_and_keeps_live_ones(tmp_path):
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True, check=True)
    host = _owner().rpartition("-")[0]
    stale = tmp_path / f".out.txt.{host}-{int(dead.stdout)}.abc123.partial"
    live = tmp_path / f".out.txt.{_owner()}.def456.partial"  # this process: a writer still at work
    foreign = tmp_path / f".out.txt.otherhost-{int(dead.stdout)}.ghi789.partial"  # another machine's
    other = tmp_path / f".other.txt.{host}-{int(dead.stdout)}.jkl012.partial"  # another output's
    for p in (stale, live, foreign, other):
        p.write_text("half")
    write_text_atomic(tmp_path / "out.txt", "whole")
    assert (tmp_path / "out.txt").read_text() == "whole"
    assert not stale.exists()
    assert live.exists() and foreign.exists() and other.exists()
