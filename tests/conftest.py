"""Shared fixtures: the CLI runner, paths to the shared real data, a temporary workspace."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch
from click.testing import CliRunner

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("NICEPIPE_SHARED_DATA", REPO.parent / "shared" / "data"))

# One thread: small torch work on 2 shared cores runs several times faster without OpenMP fan-out,
# and results do not depend on the thread count chosen by the machine.
torch.set_num_threads(1)


@pytest.fixture
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.skip(f"shared data folder {SHARED_DATA} not found")
    return SHARED_DATA


@pytest.fixture
def workspace(tmp_path: Path) -> Path:
    ws = tmp_path / "ws"
    ws.mkdir()
    return ws


class CliResult:
    def __init__(self, result):
        self.exit_code = result.exit_code
        self.stdout = result.stdout
        self.stderr = result.stderr
        self.exception = result.exception

    def __repr__(self) -> str:
        return f"<exit {self.exit_code}\nstdout:\n{self.stdout}\nstderr:\n{self.stderr}>"


@pytest.fixture
def nicepipe(workspace: Path):
    """Run ``nicepipe --workspace <tmp> ARGS...`` in-process; returns exit code, stdout, stderr."""
    from nicepipe.pipeline.cli import cli

    def run(*args: str, ws: Path | None = workspace) -> CliResult:
        runner = CliRunner()
        prefix = ["--workspace", str(ws), "-q"] if ws is not None else ["-q"]
        return CliResult(runner.invoke(cli, prefix + [str(a) for a in args], catch_exceptions=True))

    return run
