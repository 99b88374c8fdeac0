"""The ConvONet encoder: shapes, nearest-vertex pooling, permutation invariance, runtime layout."""

from __future__ import annotations

import pytest
import torch

from nicepipe.decoder_pretrain.encoder import (
    EncoderConfig,
    LocalPoolPointNet,
    PointCloudEncoder,
    UNet3D,
    grid_table,
    nearest_vertex_cells,
)
from nicepipe.pipeline.grids import FeatureGrid

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _encoder(seed: int = 0) -> PointCloudEncoder:
    torch.manual_seed(seed)
    return PointCloudEncoder(EncoderConfig())


def test_output_shape_for_odd_grids_and_every_depth():
    enc = _encoder()
    pts = torch.rand(2, 300, 3) * torch.tensor([2.0, 1.5, 3.0])
    nrm = torch.nn.functional.normalize(torch.randn(2, 300, 3), dim=2)
    for shape, depth in (((7, 5, 11), 2), ((3, 3, 3), 0), ((9, 6, 4), 1)):
        out = enc(pts, nrm, torch.zeros(2, 3), 0.32, shape, depth)
        assert out.shape == (2, 32, *shape)
        assert torch.isfinite(out).all()


def test_points_go_to_their_nearest_vertex_and_clamp_into_the_grid():
    origin = torch.tensor([[1.0, -2.0, 0.5]])
    voxel = 0.5
    # vertex (2, 1, 3) is at origin + (1.0, 0.5, 1.5); a point 0.2 voxel off it, and one far outside
    pts = origin[:, None, :] + torch.tensor([[[1.0 + 0.1, 0.5 - 0.1, 1.5 + 0.05], [100.0, -100.0, 1.0]]])
    cell, offset = nearest_vertex_cells(pts, origin, voxel, (4, 3, 5))
    assert cell[0, 0].item() == (2 * 3 + 1) * 5 + 3
    torch.testing.assert_close(offset[0, 0], torch.tensor([0.2, -0.2, 0.1]), atol=1e-5, rtol=0)
    assert cell[0, 1].item() == (3 * 3 + 0) * 5 + 2  # clamped to x = nx - 1, y = 0, z = 2 (1.0 m / 0.5)
    # crop b's cells are offset by b * V
    cell2, _ = nearest_vertex_cells(pts.repeat(2, 1, 1), origin.repeat(2, 1), voxel, (4, 3, 5))
    assert (cell2[1] - cell2[0] == 60).all()


def test_local_pooling_keeps_cells_apart():
    torch.manual_seed(0)
    net = LocalPoolPointNet(6, 16, 3, 8)
    feats = torch.randn(40, 6)
    cell = torch.cat([torch.zeros(20, dtype=torch.int64), torch.full((20,), 3)])
    out = net(feats, cell, 5)
    assert out.shape == (5, 8)
    assert (out[[1, 2, 4]] == 0).all()  # empty cells stay zero
    moved = feats.clone()
    moved[25:] += 1.0  # change only points of cell 3
    out2 = net(moved, cell, 5)
    torch.testing.assert_close(out2[0], out[0])
    assert not torch.allclose(out2[3], out[3])


def test_encoder_is_invariant_to_point_order():
    enc = _encoder(1)
    pts = torch.rand(1, 500, 3) * 2.0
    nrm = torch.nn.functional.normalize(torch.randn(1, 500, 3), dim=2)
    perm = torch.randperm(500, generator=torch.Generator().manual_seed(3))
    a = enc(pts, nrm, torch.zeros(1, 3), 0.32, (8, 8, 8), 2)
    b = enc(pts[:, perm], nrm[:, perm], torch.zeros(1, 3), 0.32, (8, 8, 8), 2)
    torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)


def test_unet_mixes_neighbouring_cells():
    torch.manual_seed(0)
    unet = UNet3D(4, 4, (8, 8, 8))
    x = torch.zeros(1, 4, 8, 8, 8)
    base = unet(x, 2)
    x[0, :, 0, 0, 0] = 1.0
    changed = (unet(x, 2) - base).abs().sum(1)[0]
    assert changed[1, 1, 1] > 0  # a neighbour of the changed cell sees it
    assert changed[7, 7, 7] > 0  # and with two downsamplings so does the far corner


def test_grid_table_is_the_runtime_vertex_order():
    grids = torch.randn(2, 5, 3, 4, 6)
    table = grid_table(grids)
    geom = FeatureGrid(torch.tensor([[0.0, 0.0, 0.0], [0.2 * 2, 0.2 * 3, 0.2 * 5]]), 0.2, channels=5, init="zero")
    assert geom.shape == (3, 4, 6)
    with torch.no_grad():
        geom.features.copy_(table[: geom.num_vertices])
    vertices = geom.vertex_positions()
    values = geom.interpolate(vertices + 1e-6)
    torch.testing.assert_close(values, grids[0].permute(1, 2, 3, 0).reshape(-1, 5), atol=1e-4, rtol=0)
