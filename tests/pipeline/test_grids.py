"""Feature grids: trilinear lookup against grid_sample, gradients, frustum masks, bounds."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from nicepipe.errors import NicepipeError
from nicepipe.pipeline.grids import FeatureGrid, SceneGrids, divisible_bound, enlarged_bound

BOUND = torch.tensor([[-1.0, -0.5, 0.0], [1.0, 0.7, 0.9]])


def _grid_sample_reference(grid: FeatureGrid, points: torch.Tensor) -> torch.Tensor:
    """The reference code's lookup: 3D grid_sample, align_corners=True, border padding."""
    nx, ny, nz = grid.shape
    vol = grid.table().reshape(nx, ny, nz, -1).permute(3, 2, 1, 0)[None]  # (1, C, nz, ny, nx)
    lo, hi = grid.bound[0], grid.bound[1]
    norm = 2.0 * (points - lo) / (hi - lo) - 1.0  # x -> W, y -> H, z -> D
    out = F.grid_sample(vol, norm[None, :, None, None, :], mode="bilinear", padding_mode="border", align_corners=True)
    return out[0, :, :, 0, 0].T  # (N, C)


def test_shape_and_vertices_follow_the_voxel_size():
    grid = FeatureGrid(BOUND, 0.25, channels=4, generator=torch.Generator().manual_seed(0))
    # sides 2.0, 1.2, 0.9 -> 8, 4.8 -> 5, 3.6 -> 4 voxels
    assert grid.shape == (9, 6, 5)
    pos = grid.vertex_positions()
    assert pos.shape == (9 * 6 * 5, 3)
    assert torch.allclose(pos[0], BOUND[0])
    assert torch.allclose(pos[1] - pos[0], torch.tensor([0.0, 0.0, 0.25]))  # z fastest (row order)
    assert torch.allclose(pos[-1], BOUND[0] + 0.25 * torch.tensor([8.0, 5.0, 4.0]))
    assert (grid.bound[1] >= BOUND[1] - 1e-6).all()


def test_lookup_equals_grid_sample_inside_and_outside():
    g = torch.Generator().manual_seed(1)
    # features of the size they have at run time (init std 0.01, fitted values up to ~0.3):
    # float32 rounding of the cell fraction then stays far below 1e-6
    grid = FeatureGrid(BOUND, 0.2, channels=32, generator=g, std=0.1)
    pts = torch.rand(2000, 3, generator=g) * 3.0 - 1.5  # many outside the bound: border clamp
    ours = grid.interpolate(pts)
    ref = _grid_sample_reference(grid, pts)
    assert (ours - ref).abs().max() < 1e-6


def test_lookup_is_exact_at_vertices():
    grid = FeatureGrid(BOUND, 0.3, channels=8, generator=torch.Generator().manual_seed(2), std=1.0)
    out = grid.interpolate(grid.vertex_positions())
    assert torch.equal(out, grid.features.detach())


def test_feature_gradient_matches_grid_sample():
    g = torch.Generator().manual_seed(3)
    grid = FeatureGrid(BOUND, 0.2, channels=16, generator=g, std=1.0)
    pts = torch.rand(500, 3, generator=g) * 2.2 - 1.1
    w = torch.randn(500, 16, generator=g)
    (grid.interpolate(pts) * w).sum().backward()
    ours = grid.features.grad.clone()
    grid.features.grad = None
    (_grid_sample_reference(grid, pts) * w).sum().backward()
    assert torch.allclose(ours, grid.features.grad, atol=1e-5)


def test_gradcheck_features_and_points():
    g = torch.Generator().manual_seed(4)
    grid = FeatureGrid(BOUND, 0.5, channels=3, generator=g, std=1.0).double()
    table = grid.features.detach().clone().requires_grad_(True)
    # interior points away from cell faces, where trilinear interpolation is smooth
    cells = torch.tensor([[0.3, 0.6, 0.2], [1.7, 0.4, 0.8], [2.5, 1.5, 0.5]], dtype=torch.float64)
    pts = (grid.origin.double() + cells * grid.voxel_size).requires_grad_(True)

    def f(tab, p):
        from nicepipe.pipeline.grids import _WeightedRowSum

        corners = grid.corners(p)
        return _WeightedRowSum.apply(tab, corners.weights, corners)

    assert torch.autograd.gradcheck(f, (table, pts), eps=1e-6, atol=1e-6)


def test_point_gradient_outside_the_bound_is_zero():
    grid = FeatureGrid(BOUND, 0.2, channels=4, generator=torch.Generator().manual_seed(5), std=1.0)
    pts = torch.tensor([[5.0, 0.05, 0.5], [0.1, 0.1, 0.5], [-3.0, 2.0, 7.0]], requires_grad=True)
    grid.interpolate(pts).sum().backward()
    assert pts.grad[0, 0] == 0 and pts.grad[0, 1:].abs().min() > 0  # clamped in x, free along the face
    assert pts.grad[1].abs().min() > 0
    assert torch.equal(pts.grad[2], torch.zeros(3))  # outside on every axis: a corner value


def test_backward_is_deterministic():
    g = torch.Generator().manual_seed(6)
    grid = FeatureGrid(BOUND, 0.1, channels=32, generator=g)
    pts = torch.rand(20000, 3, generator=g) * 2 - 1
    grads = []
    for _ in range(2):
        grid.features.grad = None
        grid.interpolate(pts).square().sum().backward()
        grads.append(grid.features.grad.clone())
    assert torch.equal(grads[0], grads[1])


@pytest.mark.parametrize("voxel", [0.1, 0.02])  # 3 000 vertices (int16 sort keys) and 330 000 (int32)
def test_transposed_corners_are_the_stable_order_by_vertex(voxel):
    """The backward's bags (vertex -> samples) are a stable sort of the corner rows, whatever
    key width sorts them, so the sums keep one order (bit-reproducible table gradients)."""
    g = torch.Generator().manual_seed(8)
    grid = FeatureGrid(BOUND, voxel, channels=4)
    corners = grid.corners(torch.rand(5000, 3, generator=g) * 2 - 1)
    point, offsets, w = corners.transposed()
    order = torch.argsort(corners.rows.reshape(-1), stable=True)  # int64 keys
    assert torch.equal(point, order // 8) and torch.equal(w, corners.weights.reshape(-1)[order])
    counts = torch.bincount(corners.rows.reshape(-1), minlength=grid.num_vertices)
    assert torch.equal(offsets, torch.cumsum(counts, 0) - counts)


def test_masked_vertices_stay_bit_identical_under_adam():
    g = torch.Generator().manual_seed(7)
    grid = FeatureGrid(BOUND, 0.2, channels=8, generator=g)
    before = grid.features.detach().clone()
    mask = grid.vertex_positions()[:, 0] < 0.0  # the x < 0 half is "in the frustum"
    pts = torch.rand(3000, 3, generator=g) * 2.0 - 1.0  # touches both halves
    target = torch.randn(3000, 8, generator=g)

    def adam_steps(n: int) -> None:
        opt = torch.optim.Adam(grid.trainable_parameters(), lr=0.05, weight_decay=0.1)
        for _ in range(n):
            opt.zero_grad()
            (grid.interpolate(pts) - target).square().mean().backward()
            opt.step()

    adam_steps(3)  # unmasked first: builds Adam momentum on every row
    after_free = grid.table().detach().clone()
    grid.set_trainable(mask)
    adam_steps(5)
    table = grid.table().detach()
    assert torch.equal(table[~mask], after_free[~mask])
    assert not torch.equal(table[mask], after_free[mask])
    state = grid.state_dict()
    assert set(state) == {"features", "origin", "bound"}
    assert torch.equal(state["features"], table)
    grid.set_trainable(None)  # writes the rows back
    assert torch.equal(grid.features.detach(), table)
    assert grid.trainable_parameters() == [grid.features]
    assert not torch.equal(before, table)


def test_state_dict_round_trip_and_geometry_check():
    g = torch.Generator().manual_seed(8)
    a = FeatureGrid(BOUND, 0.2, channels=4, generator=g)
    b = FeatureGrid(BOUND, 0.2, channels=4, generator=g)
    b.set_trainable(torch.zeros(b.num_vertices, dtype=torch.bool).index_fill_(0, torch.tensor([3, 9]), True))
    b.load_state_dict(a.state_dict())
    assert torch.equal(b.table(), a.features.detach())
    assert torch.equal(b.active.detach(), a.features.detach()[[3, 9]])
    other = FeatureGrid(BOUND + 0.01, 0.2, channels=4)
    with pytest.raises(RuntimeError, match="bound"):
        other.load_state_dict(a.state_dict())


def test_bad_inputs_raise_clear_errors():
    with pytest.raises(NicepipeError, match="max > min"):
        FeatureGrid(torch.tensor([[0.0, 0, 0], [1.0, -1, 1]]), 0.1)
    with pytest.raises(NicepipeError, match="voxel size"):
        FeatureGrid(BOUND, 0.0)
    grid = FeatureGrid(BOUND, 0.5)
    with pytest.raises(ValueError, match="bool tensor"):
        grid.set_trainable(torch.ones(3, dtype=torch.bool))


def test_bounds_helpers_and_scene_grids_initialisation():
    b = torch.tensor([[-2.9, -3.2, -3.5], [8.9, 5.5, 3.3]])
    d = divisible_bound(b, 0.32)
    sides = (d[1] - d[0]) / 0.32
    assert torch.allclose(sides, sides.round(), atol=1e-4) and (d[1] >= b[1]).all()
    assert torch.allclose(divisible_bound(torch.tensor([[0.0, 0, 0], [0.64, 0.32, 0.96]]), 0.32)[1], torch.tensor([0.64, 0.32, 0.96]))
    e = enlarged_bound(torch.tensor([[0.0, 0, 0], [2.0, 4.0, 6.0]]), 2.0)
    assert torch.allclose(e, torch.tensor([[-1.0, -2.0, -3.0], [3.0, 6.0, 9.0]]))

    grids = SceneGrids(b.T, generator=torch.Generator().manual_seed(9))  # (3, 2) reference layout accepted
    assert torch.allclose(grids.bound, d)
    assert (grids.coarse.bound[0] <= d[0] - 0.5 * (d[1] - d[0]) + 1e-5).all()
    assert grids.fine.features.abs().max() == 0
    for grid in (grids.coarse, grids.middle, grids.color):
        assert 0.008 < grid.features.std().item() < 0.012
    assert grids.fine.same_geometry(grids.color) and not grids.fine.same_geometry(grids.middle)
    pts = torch.rand(100, 3) * (d[1] - d[0]) + d[0]
    feats = grids.interpolate(pts, ("coarse", "middle", "fine", "color"))
    assert torch.equal(feats["color"], grids.color.interpolate(pts))
    rows, w = grids.fine.corners(pts)  # unpacked corners, e.g. to look up a subset
    assert torch.equal(grids.fine.lookup(rows[:10], w[:10]), grids.fine.interpolate(pts[:10]))
    assert torch.equal(feats["middle"], grids.middle.interpolate(pts))


def test_float64_points_look_up_the_float32_table():
    """Rays built from a float64 c2w give float64 points; the lookup answers them in float32."""
    grid = FeatureGrid(torch.tensor([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]]), 0.25, channels=4, generator=torch.Generator().manual_seed(0))
    points = torch.rand(50, 3, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    out = grid.interpolate(points)
    assert out.dtype == torch.float32 and torch.equal(out, grid.interpolate(points.float()))
