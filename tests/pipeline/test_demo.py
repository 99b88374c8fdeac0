"""``nicepipe demo``: every stage end to end on a synthetic room (``--fast``), and its checks."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
from tiny_run import is_png_with_content  # noqa: E402

from nicepipe.demo import FAST, FULL, comparison_table, demo_settings  # noqa: E402
from nicepipe.errors import NicepipeError  # noqa: E402


def shipped_decoders() -> bool:
    import nicepipe.decoders

    folder = Path(nicepipe.decoders.__file__).parent
    return all((folder / f"{level}.pt").is_file() for level in ("coarse", "middle", "fine"))


@pytest.fixture
def one_thread():
    """The suite's torch.set_num_threads(2) makes these tiny tensors ~10x slower on the shared
    2-core machine than a plain ``nicepipe`` process; run the demo as a user's process runs."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def test_settings_and_table():
    s = demo_settings(fast=True, frames=7, decoders="random", seed=4)
    assert s.frames == 7 and s.preset == "test" and s.seed == 4 and s.evaluation.seed == 4
    assert "decoders=random" in s.overrides and "seed=4" in s.overrides
    assert demo_settings().preset == "cpu" and FULL.evaluation.n_samples == 200_000 and FULL.evaluation.depth_views == 1000
    assert FAST.frames < FULL.frames
    with pytest.raises(NicepipeError, match="at least 5 frames"):
        demo_settings(frames=2)
    table = comparison_table({"a": {"ate_rmse_cm": 1.0, "accuracy_cm": None}, "b": {"ate_rmse_cm": 2.5, "accuracy_cm": 3.25}})
    lines = table.splitlines()
    assert lines[0].split() == ["metric", "a", "b"]
    assert lines[2].split()[-2:] == ["1.000", "2.500"] and lines[3].split()[-2:] == ["n/a", "3.250"]
    # the legend below the table: the metrics shown, and the culling protocol of the mesh metrics
    assert lines[4] == "" and lines[5].startswith("ATE: camera-centre error after rigid (SE(3)) alignment")
    assert lines[6].startswith("accuracy: mean distance from reconstructed-mesh samples") and lines[6].endswith("lower better")
    assert lines[7:] == ["culling: not recorded"]
    culled = {"accuracy_cm": 1.0, "settings": {"culling": {"protocol": "nice-slam", "far_m": None}}}
    assert comparison_table({"a": culled, "b": culled}).splitlines()[-1].startswith("culling: nice-slam (frustum only")


def test_demo_checks_the_decoders_before_any_work(nicepipe, workspace, tmp_path):
    r = nicepipe("demo", "--fast", "--decoders", tmp_path / "nowhere")
    assert r.exit_code == 1 and "nowhere" in r.stderr
    assert not (workspace / "raw").exists()


@pytest.mark.slow
def test_demo_fast_end_to_end(nicepipe, workspace, one_thread):
    args = ["demo", "--fast"] + ([] if shipped_decoders() else ["--decoders", "random"])
    r = nicepipe(*args)
    assert r.exit_code == 0, r
    assert (workspace / "raw" / "replica" / "demo" / "gt_mesh.ply").is_file()
    assert (workspace / "sequences" / "replica" / "demo.h5").is_file()
    (run,) = list((workspace / "runs").iterdir())
    assert run.name.startswith("replica-demo-")
    for name in ("config.yaml", "run.json", "trajectory.txt", "log.jsonl", "mesh.ply", "mesh_culled.ply", "baseline_tsdf_256.ply"):
        assert (run / name).is_file(), name
    assert list((run / "checkpoints").iterdir())
    for folder in ("eval", "eval_tsdf_256"):
        for name in ("trajectory.png", "ate_per_frame.png", "mesh_views.png"):
            assert is_png_with_content(run / folder / name), f"{folder}/{name}"
        metrics = json.loads((run / folder / "metrics.json").read_text())
        for key in ("ate_rmse_cm", "accuracy_cm", "completion_cm", "completion_ratio_pct", "depth_l1_cm"):
            assert metrics[key] is not None and metrics[key] >= 0, (folder, key)
        assert "## Run" in (run / folder / "report.md").read_text()
    if shipped_decoders():
        # what trajectory.png and mesh_views.png show a reader: no frame jumps off the path (on an
        # AMD EPYC the largest per-frame error is 0.7-0.9 cm), walls and floor flat (flatness 1.35 cm
        # against TSDF-Fusion's 0.43)
        slam = json.loads((run / "eval" / "metrics.json").read_text())
        assert slam["ate_max_cm"] < 2.0 and slam["ate_max_cm"] < 3 * slam["ate_median_cm"], slam
        assert slam["flatness_cm"] < 2.0 and slam["flatness_planes"] >= 2, slam
    header = r.stdout.splitlines()[0].split()
    assert header[:4] == ["metric", "NICE-SLAM", "(nicepipe)", "TSDF-Fusion"]
    for name in ("ATE", "accuracy", "completion", "completion ratio", "depth L1"):
        assert any(line.startswith(f"{name}: ") for line in r.stdout.splitlines()), name
    assert "\nculling: nice-slam (frustum only" in r.stdout
    assert "- **culling**: `nice-slam`" in (run / "eval" / "report.md").read_text()
    assert f"report: {run / 'eval' / 'report.md'}" in r.stdout
    assert f"baseline report: {run / 'eval_tsdf_256' / 'report.md'}" in r.stdout
