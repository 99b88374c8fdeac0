"""NICE-SLAM end to end on small synthetic sequences: outputs and schedule, determinism, resume,
frustum feature selection, bad input.

Accuracy is not asserted yet: on these sequences the test preset's trajectories drift (ATE of
several cm, see the README), so an ATE bound here would either fail or be loose enough to mean
nothing. The ATE is computed and must be finite.

Sequences are generated here (synth -> ingest), 160x120, so each run takes seconds to a minute.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from nicepipe.datasets.ingest import ingest
from nicepipe.datasets.layout_writers import synthesize
from nicepipe.datasets.store import Sequence
from nicepipe.datasets.trajectory_files import read_tum_trajectory
from nicepipe.pipeline.config import load_run_config
from nicepipe.pipeline.mapping import frustum_mask, map_window
from nicepipe.pipeline.pixels import FrameTensors
from nicepipe.pipeline.reconstruct import reconstruct
from nicepipe.pipeline.scene import SceneModel
from nicepipe.tools import metrics

SIZE = (160, 120)


def make_sequence(root: Path, name: str, frames: int, layout: str = "replica", **options) -> Path:
    raw = root / "raw" / name
    synthesize(layout, raw, n_frames=frames, size=SIZE, seed=3, **options)
    return ingest(layout, name, workspace=root, src=raw)


def ate_cm(run: Path, seq_path: Path) -> tuple[float, np.ndarray]:
    """ATE RMSE (cm) after SE(3) alignment, and the per-frame errors (cm)."""
    stamps, est = read_tum_trajectory(run / "trajectory.txt")
    with Sequence(seq_path) as seq:
        gt = seq.poses[np.searchsorted(seq.timestamps, stamps)]
    R, t, s = metrics.umeyama_alignment(est[:, :3, 3], gt[:, :3, 3])
    err = metrics.translation_errors(metrics.apply_similarity(est, R, t, s), gt)
    return 100 * float(np.sqrt(np.mean(err**2))), 100 * err


def run_slam(seq_path: Path, run: Path, *overrides: str, **kwargs):
    seq = Sequence(seq_path)
    cfg = load_run_config(seq.dataset, seq.scene, preset="test", overrides=list(overrides))
    return reconstruct(seq_path, run, cfg, **kwargs)


@pytest.fixture(scope="module")
def static_seq(tmp_path_factory) -> Path:
    return make_sequence(tmp_path_factory.mktemp("static"), "room", 40)


@pytest.fixture(scope="module")
def static_run(static_seq, tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("runs") / "full"
    run_slam(static_seq, run)
    return run


@pytest.mark.slow
def test_end_to_end_outputs_and_schedule(static_run, static_seq):
    ate, errors = ate_cm(static_run, static_seq)
    assert np.isfinite(ate) and len(errors) == 40
    rows = [json.loads(r) for r in (static_run / "log.jsonl").read_text().splitlines()]
    assert [r["frame"] for r in rows] == list(range(40))
    every = load_run_config("replica", "room", preset="test").mapping.every
    assert [r["mapped"] for r in rows] == [j == 0 or j % every == 0 or j == 39 for j in range(40)]
    assert all(r["tracked"] for r in rows[1:])
    assert (static_run / "config.yaml").is_file() and list((static_run / "checkpoints").glob("frame_*.pt"))


@pytest.mark.slow
def test_same_seed_same_trajectory_and_resume(static_seq, tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    run_slam(static_seq, a, frames=list(range(12)))
    run_slam(static_seq, b, frames=list(range(12)), stop_after=7)
    assert len(read_tum_trajectory(b / "trajectory.txt")[0]) == 7
    reconstruct(static_seq, b, None, resume=True)
    ta, tb = (a / "trajectory.txt").read_text(), (b / "trajectory.txt").read_text()
    assert ta == tb  # bit for bit, through a checkpoint
    rows = [json.loads(r)["frame"] for r in (b / "log.jsonl").read_text().splitlines()]
    assert rows == list(range(12))
    c = tmp_path / "c"
    run_slam(static_seq, c, "seed=1", frames=list(range(12)))
    assert (c / "trajectory.txt").read_text() != ta  # the seed matters


def test_frustum_selection_leaves_other_features_bit_identical(tmp_path):
    seq_path = make_sequence(tmp_path, "small", 6)
    seq = Sequence(seq_path)
    cfg = load_run_config("replica", "small", preset="test")
    bound = torch.tensor([[-4.0, -4.0, -0.3], [4.0, 4.0, 3.0]])
    scene = SceneModel(bound, cfg.scene, None, torch.Generator().manual_seed(0))
    frame = FrameTensors.from_arrays(0, seq.rgb(0), seq.depth(0), "cpu")
    pose = seq.pose(0)
    masks = {lvl: frustum_mask(getattr(scene.grids, lvl), seq.camera, pose, frame.depth, 0.5) for lvl in ("middle", "fine", "color")}
    before = {lvl: getattr(scene.grids, lvl).features.detach().clone() for lvl in masks}
    map_window(scene, seq.camera, [frame], {0: pose}, cfg.mapping, cfg.sampling, torch.Generator().manual_seed(0), iters=10, frustum=masks)
    for lvl, mask in masks.items():
        after = getattr(scene.grids, lvl).features.detach()
        assert 0 < mask.sum() < len(mask)
        assert torch.equal(after[~mask], before[lvl][~mask]), lvl
        if lvl != "fine":  # the fine grid starts at zero and may stay there in 10 iterations
            assert not torch.equal(after[mask], before[lvl][mask]), lvl


def test_bad_input_is_one_clear_line(nicepipe, tmp_path, workspace):
    res = nicepipe("reconstruct", str(tmp_path / "missing.h5"))
    assert res.exit_code == 1 and "missing.h5" in res.stderr and res.stderr.count("\n") == 1
    corrupt = tmp_path / "corrupt.h5"
    corrupt.write_bytes(b"not hdf5 at all")
    res = nicepipe("reconstruct", str(corrupt))
    assert res.exit_code == 1 and "corrupt.h5" in res.stderr
    seq_path = make_sequence(workspace, "tiny", 4)
    res = nicepipe("reconstruct", str(seq_path), "--preset", "test", "--set", "mapping.iter=3")
    assert res.exit_code == 1 and "unknown config key mapping.iter" in res.stderr
    res = nicepipe("reconstruct", str(seq_path), "--preset", "test", "--set", "tracking.iters=many")
    assert res.exit_code == 1 and "tracking.iters: expected an integer" in res.stderr
    assert not list((workspace / "runs").glob("*/trajectory.txt"))
