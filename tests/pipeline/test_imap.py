"""iMAP*'s single-MLP scene (``model: imap``, pipeline/imap.py): the network's shapes and embedding,
and tiny runs through the same tracking, mapping, meshing and evaluation as NICE-SLAM: the CLI
from reconstruct to evaluate, two runs with the same bits, a resumed run with the uninterrupted
one's bits.

The runs use a 32-wide MLP on 6 frames of 80x60 so that the file stays well under 90 s on one core.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from nicepipe.cli import cli
from nicepipe.camera import Rays
from nicepipe.datasets.ingest import ingest
from nicepipe.datasets.layout_writers import synthesize
from nicepipe.datasets.store import Sequence
from nicepipe.datasets.trajectory_files import read_tum_trajectory
from nicepipe.errors import NicepipeError
from nicepipe.pipeline.config import load_run_config
from nicepipe.pipeline.frame_log import FrameRecord
from nicepipe.pipeline.imap import ImapConfig, ImapModel
from nicepipe.pipeline.mapping import Mapper, _window_loss, stage_learning_rate, stage_of
from nicepipe.pipeline.pixels import RunFrames
from nicepipe.pipeline.reconstruct import reconstruct
from nicepipe.pipeline.render import RenderOutput
from nicepipe.pipeline.run_folder import load_run
from nicepipe.pipeline.scene import SceneConfig

BOUND = torch.tensor([[-1.0, -1.0, -0.5], [1.0, 1.2, 1.0]])
FRAMES = 6
# the test preset, cut further: a 32-wide MLP, fewer first-frame iterations, a checkpoint every 2 frames
TINY = ["model=imap", "imap.hidden_size=32", "mapping.first_iters=30", "checkpoint_every=2"]


def test_mlp_shapes_embedding_and_parameter_groups():
    model = ImapModel(BOUND, ImapConfig(render="occupancy"), SceneConfig(), torch.Generator().manual_seed(0))
    # iMAP: 93 Gaussian features at sigma 25, 4 hidden layers of 256, the embedding again after the second
    assert model.embedding.B.shape == (3, 93)
    assert 20 < float(model.embedding.B.detach().std()) < 30
    assert [(layer.in_features, layer.out_features) for layer in model.layers] == [(93, 256), (256, 256), (349, 256), (256, 256)]
    assert (model.occupancy_head.in_features, model.occupancy_head.out_features, model.color_head.out_features) == (256, 1, 3)
    points = torch.rand(50, 3) * (BOUND[1] - BOUND[0]) + BOUND[0]
    q = model.query(points, "color", with_coarse=True)
    assert q.logit.shape == q.occupancy.shape == (50,) and q.rgb.shape == (50, 3)
    assert q.coarse_occupancy is None and q.coarse_logit is None  # no coarse level: no coarse term
    assert bool(((q.rgb >= 0) & (q.rgb <= 1)).all()) and torch.equal(q.occupancy, torch.sigmoid(q.logit))
    assert model.query(points, "fine").rgb is None
    coarse = model.query(points, "coarse")
    assert coarse.coarse_occupancy is coarse.occupancy and torch.equal(coarse.occupancy, q.occupancy)
    with pytest.raises(ValueError, match="unknown stage"):
        model.query(points, "mid")

    # one group holds every trained parameter, B included; the observed-space lattice is not trained
    (name, params), = model.param_groups().items()
    assert name == "mlp" and any(p is model.embedding.B for p in params)
    assert len(params) == sum(1 for _ in model.parameters()) - 1 and not model.observed_grid.features.requires_grad
    model.requires_grad_(True)
    model.query(points, "color").rgb.sum().backward()
    assert model.embedding.B.grad is not None and model.embedding.B.grad.abs().sum() > 0
    model.requires_grad_(False)
    assert not any(p.requires_grad for p in model.parameters())
    # the bound is rounded up as the grids' is, and the lattice is the mid grid's
    assert model.observed_grid.voxel_size == SceneConfig().middle_voxel and torch.equal(model.observed_grid.bound, model.bound)

    # a state dict reproduces the field in a model drawn from another seed
    other = ImapModel(BOUND, ImapConfig(render="occupancy"), SceneConfig(), torch.Generator().manual_seed(1))
    assert not torch.equal(other.query(points, "color").rgb, q.rgb)
    other.load_state_dict(model.state_dict())
    assert torch.equal(other.query(points, "color").rgb, q.rgb)

    plain = ImapModel(BOUND, ImapConfig(embedding_skip=None, hidden_layers=3), SceneConfig(), None)
    assert [layer.in_features for layer in plain.layers] == [93, 256, 256]

    # density rendering (the default): the same network, its output read as sigma = softplus(x);
    # meshing's occupancy is sigma at imap.density_step
    assert ImapConfig().render == "density"
    dense = ImapModel(BOUND, ImapConfig(density_step=0.1), SceneConfig(), None)
    dense.load_state_dict(model.state_dict())
    d = dense.query(points, "color")
    softplus = torch.nn.functional.softplus(q.logit)
    assert torch.equal(d.logit, q.logit) and torch.equal(d.density, softplus) and q.density is None
    assert torch.allclose(d.occupancy, 1 - torch.exp(-0.1 * softplus))
    relu = ImapModel(BOUND, ImapConfig(density_activation="relu"), SceneConfig(), None)
    relu.load_state_dict(model.state_dict())
    assert torch.equal(relu.query(points, "fine").density, torch.relu(q.logit))
    assert dense.query(points, "coarse").density is not None


def test_config_selects_the_model_and_names_bad_values():
    cfg = load_run_config("replica", "room", preset="test", overrides=["model=imap"])
    assert cfg.model == "imap" and cfg.imap == ImapConfig() and cfg.mapping.lr_imap == 1e-3
    assert load_run_config("replica", "room", preset="test").model == "nice"
    for override, words in [
        ("model=imap-star", "model: expected one of 'nice', 'imap', got 'imap-star'"),
        ("imap.embedding_skip=4", "imap.embedding_skip must be null or 1..3"),
        ("imap.hidden_size=0", "imap.hidden_size must be a positive integer, got 0"),
        ("mapping.lr_imap=-1", "mapping.lr_imap must be >= 0, got -1"),
        ("imap.render=sdf", "imap.render: expected one of 'occupancy', 'density', got 'sdf'"),
        ("imap.density_step=0", "imap.density_step must be positive, got 0"),
        ("mapping.free_space_weight=-1", "mapping.free_space_weight must be >= 0, got -1"),
    ]:
        with pytest.raises(NicepipeError) as err:
            load_run_config("replica", "room", preset="test", overrides=[override])
        assert words in str(err.value) and "\n" not in str(err.value)


@pytest.mark.parametrize("render", ["occupancy", "density"])
def test_mapping_has_one_stage_updates_the_whole_mlp_and_marks_the_observed_space(room, render):
    seq_path, _ = room
    seq = Sequence(seq_path)
    cfg = load_run_config("replica", "room", preset="test", overrides=TINY + [f"imap.render={render}"])
    # every iteration is the colour stage, at iMAP's rate for the MLP (unscaled on the first frame)
    assert {stage_of(it, 10, cfg.mapping, coarse_to_fine=False) for it in range(10)} == {"color"}
    assert stage_learning_rate("mlp", "color", cfg.mapping, lr_factor=5.0) == cfg.mapping.lr_imap
    assert stage_learning_rate("mlp", "middle", cfg.mapping) == 0.0
    model = ImapModel(BOUND, cfg.imap, cfg.scene, torch.Generator().manual_seed(0))
    frames = RunFrames(seq, list(range(FRAMES)), "cpu")
    mapper = Mapper(model, seq.camera, frames, cfg.mapping, cfg.sampling, torch.Generator().manual_seed(0),
                    gap_seconds=cfg.tracking.gap_seconds, min_valid_depth=cfg.tracking.min_valid_depth)
    poses = np.stack([seq.pose(k) for k in range(FRAMES)])
    before = {k: v.clone() for k, v in model.state_dict().items()}
    rec = FrameRecord(frame=0, source_index=0, timestamp=0.0, tracked=False)
    # frustum selection is on in the config; the MLP has no grid to mask, so it is updated globally
    assert cfg.mapping.frustum_selection and not hasattr(model, "grids")
    mapper.map(0, frames[0], poses, rec)
    assert rec.mapped and 0 < mapper.observed.fraction < 1
    changed = {k for k, v in model.state_dict().items() if not torch.equal(v, before[k])}
    assert changed == {k for k in before if k != "bound" and not k.startswith("observed_grid.")}, sorted(set(before) - changed)
    assert np.isfinite(rec.map_loss)


def test_a_density_render_adds_the_free_space_term_to_the_mapping_loss():
    cfg = load_run_config("replica", "room", preset="test", overrides=["model=imap", "imap.render=density"]).mapping
    z = torch.tensor([[0.5, 1.0, 1.5, 2.0]])
    out = RenderOutput(z, torch.tensor([2.0]), torch.tensor([0.0]), torch.zeros(1, 4), density=torch.tensor([[1.0, 2.0, 0.0, 5.0]]))
    rays = Rays(torch.zeros(1, 3), torch.tensor([[0.0, 0.0, 1.0]]), torch.zeros(1, 2), torch.tensor([2.0]))
    with_term = float(_window_loss(out, rays, "fine", cfg))  # depth 0 off; samples at 0.5, 1.0, 1.5 < 1.7 m
    assert with_term == pytest.approx(cfg.free_space_weight * 3.0)
    assert float(_window_loss(out, rays, "fine", replace(cfg, free_space_weight=0.0))) == 0.0


@pytest.fixture(scope="module")
def room(tmp_path_factory) -> tuple[Path, Path]:
    """(sequence file, workspace) of a 6-frame 80x60 synthetic room with its ground-truth mesh."""
    ws = tmp_path_factory.mktemp("imap") / "ws"
    raw = ws / "raw" / "room"
    synthesize("replica", raw, n_frames=FRAMES, size=(80, 60), seed=0)
    return ingest("replica", "room", workspace=ws, src=raw), ws


@pytest.fixture(scope="module")
def cli_run(room) -> Path:
    """An iMAP* run made through ``nicepipe reconstruct``, meshed, culled and evaluated."""
    _, ws = room

    def run(*args: str) -> str:
        result = CliRunner().invoke(cli, ["--workspace", str(ws), "-q", *args], catch_exceptions=False)
        assert result.exit_code == 0, result.output
        return result.output

    sets = [a for s in TINY for a in ("--set", s)]
    run("reconstruct", "room", "--preset", "test", "--threads", "1", "--run", "imap", *sets)
    run("mesh", "imap", "--resolution", "48")
    run("cull", "imap")
    run("evaluate", "imap", "--samples", "5000", "--depth-views", "20")
    return ws / "runs" / "imap"


def test_cli_reconstructs_meshes_culls_and_evaluates_an_imap_run(cli_run):
    assert "model: imap" in (cli_run / "config.yaml").read_text()
    loaded = load_run(cli_run)
    assert isinstance(loaded.scene, ImapModel) and len(loaded.poses) == FRAMES and loaded.observed.fraction > 0
    mesh = json.loads((cli_run / "mesh.json").read_text())
    assert mesh["predict"] is False and mesh["triangles"] > 0  # no coarse level to predict from
    metrics = json.loads((cli_run / "eval" / "metrics.json").read_text())
    for key in ("ate_rmse_cm", "accuracy_cm", "completion_cm", "completion_ratio_pct"):
        assert np.isfinite(metrics[key]), (key, metrics[key])
    assert metrics["n_associated"] == FRAMES


def test_two_runs_give_the_same_bits_and_a_resumed_run_the_uninterrupted_ones(room, cli_run, tmp_path):
    seq_path, _ = room
    cfg = load_run_config("replica", "room", preset="test", overrides=TINY)
    again, resumed = tmp_path / "again", tmp_path / "resumed"
    reconstruct(seq_path, again, cfg)
    whole = (cli_run / "trajectory.txt").read_bytes()
    assert (again / "trajectory.txt").read_bytes() == whole  # the CLI's run and the library's, bit for bit
    reconstruct(seq_path, resumed, cfg, stop_after=3)
    assert len(read_tum_trajectory(resumed / "trajectory.txt")[0]) == 3
    reconstruct(seq_path, resumed, None, resume=True)
    assert (resumed / "trajectory.txt").read_bytes() == whole
    a = load_run(again).scene.state_dict()
    b = load_run(resumed).scene.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
