"""The ``nicepipe`` group: its options work before and after a command's name."""

from __future__ import annotations

from pathlib import Path

import torch
from click.testing import CliRunner

from nicepipe.pipeline.cli import cli


def invoke(*args: str):  # noqa: ANN201
    return CliRunner().invoke(cli, list(args), catch_exceptions=False)


def test_workspace_and_quiet_after_the_command(tmp_path: Path) -> None:
    before = invoke("--workspace", str(tmp_path / "a"), "info")
    after = invoke("info", "-q", "--workspace", str(tmp_path / "b"))
    assert before.exit_code == after.exit_code == 1
    assert str(tmp_path / "a") in before.output and str(tmp_path / "b") in after.output
    # the later of the two wins, as with any repeated option
    both = invoke("--workspace", str(tmp_path / "a"), "info", "--workspace", str(tmp_path / "c"))
    assert str(tmp_path / "c") in both.output and str(tmp_path / "a") not in both.output


def test_options_of_a_subgroup_command() -> None:
    result = invoke("decoders", "eval", "--help")
    assert result.exit_code == 0
    for option in ("--workspace", "--device", "--verbose", "--quiet"):
        assert option in result.output


def test_device_after_the_command_is_checked() -> None:
    result = invoke("info", "--device", "cuda")
    if torch.cuda.is_available():
        assert "no CUDA device" not in result.output
    else:
        assert result.exit_code == 1
        assert result.output.strip() == "nicepipe: error: --device cuda: no CUDA device is available to torch on this machine"


def test_verbose_after_the_command_prints_the_traceback(tmp_path: Path) -> None:
    quiet = invoke("--workspace", str(tmp_path), "info")
    loud = invoke("info", "-v", "--workspace", str(tmp_path))
    assert quiet.exit_code == loud.exit_code == 1
    assert "Traceback" not in quiet.output and "Traceback" in loud.output
