"""The ConvONet point-cloud encoder used to pretrain the occupancy decoders (paper, supplementary;
Peng et al., ECCV 2020, "Convolutional Occupancy Networks", Sec. 3.1).

A noisy surface point cloud becomes a dense 3D feature grid in two steps:

1. :class:`LocalPoolPointNet`: per-point ResNet-FC blocks; after every block but the last the
   per-point features are max-pooled over the grid cell each point falls in and the pooled
   feature is concatenated back to every point of that cell ("local pool PointNet"), so that
   points of one cell exchange information. The final per-point features are averaged per cell.
2. :class:`UNet3D`: a small 3D U-Net over that grid spreads information between cells (a
   surface seen on one side tells the cells behind it that they are inside).

The grid is *vertex aligned* like the runtime :class:`~nicepipe.pipeline.grids.FeatureGrid`:
vertex ``(i, j, k)`` sits at ``origin + voxel * (i, j, k)``, and a point belongs to the "cell"
of its nearest vertex. The output is laid out ``(B, C, nx, ny, nz)``; :func:`grid_table` turns it
into the runtime's ``(V, C)`` x-major table so that the runtime lookup (``FeatureGrid.corners``
+ ``embedding_bag``) interpolates it exactly as it will interpolate a fitted grid at run time.

After pretraining only the decoders are kept (the encoder is a training device, as in the paper).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn


@dataclass(frozen=True)
class EncoderConfig:
    """Sizes of the encoder; small on purpose (the whole pretraining runs on 2 CPU cores)."""

    point_features: int = 6
    """Per-point input: offset to the nearest vertex in voxel units (3) and the surface normal (3)."""
    hidden: int = 32
    """Width of the PointNet blocks."""
    pointnet_blocks: int = 3
    """ResNet-FC blocks of the PointNet (local pooling after each but the last)."""
    unet_channels: tuple[int, ...] = (16, 32, 32)
    """U-Net channels per resolution, full resolution first; its length - 1 is the most
    downsamplings (a level asks for fewer with ``depth``)."""
    unet_convs: int = 1
    """3³ convolutions per U-Net resolution and direction (ConvONet: 2; 1 keeps 2-core training short)."""
    out_features: int = 32
    """Feature channels of the output grid (the decoders' ``feature_dim``)."""


class ResnetBlockFC(nn.Module):
    """relu -> fc -> relu -> fc with an identity / linear shortcut (ConvONet's ResnetBlockFC)."""

    def __init__(self, size_in: int, size_out: int) -> None:
        super().__init__()
        self.fc_0 = nn.Linear(size_in, size_out)
        self.fc_1 = nn.Linear(size_out, size_out)
        self.shortcut = nn.Linear(size_in, size_out, bias=False) if size_in != size_out else None
        nn.init.zeros_(self.fc_1.weight)  # each block starts as the identity (reference ConvONet)

    def forward(self, x: Tensor) -> Tensor:
        dx = self.fc_1(F.relu(self.fc_0(F.relu(x))))
        xs = x if self.shortcut is None else self.shortcut(x)
        return xs + dx


def _scatter_max(src: Tensor, index: Tensor, size: int) -> Tensor:
    """Max of the rows of ``src`` (N, C) per ``index`` (N,) in [0, size); empty slots are 0."""
    out = torch.zeros(size, src.shape[1], dtype=src.dtype, device=src.device)
    return out.scatter_reduce(0, index[:, None].expand_as(src), src, reduce="amax", include_self=False)


def _scatter_mean(src: Tensor, index: Tensor, size: int) -> Tensor:
    """Mean of the rows of ``src`` (N, C) per ``index`` (N,); empty slots are 0."""
    total = torch.zeros(size, src.shape[1], dtype=src.dtype, device=src.device).index_add_(0, index, src)
    count = torch.zeros(size, dtype=src.dtype, device=src.device).index_add_(0, index, torch.ones_like(index, dtype=src.dtype))
    return total / count.clamp(min=1.0)[:, None]


class LocalPoolPointNet(nn.Module):
    """Points (N, point_features) with cell indices (N,) -> cell features (cells, out)."""

    def __init__(self, in_features: int, hidden: int, blocks: int, out_features: int) -> None:
        super().__init__()
        self.fc_pos = nn.Linear(in_features, 2 * hidden)
        self.blocks = nn.ModuleList(ResnetBlockFC(2 * hidden, hidden) for _ in range(blocks))
        self.fc_c = nn.Linear(hidden, out_features)

    def forward(self, features: Tensor, cell: Tensor, cells: int) -> Tensor:
        net = self.blocks[0](self.fc_pos(features))
        for block in self.blocks[1:]:
            pooled = _scatter_max(net, cell, cells)[cell]  # (N, hidden): the max over the point's cell
            net = block(torch.cat([net, pooled], dim=1))
        return _scatter_mean(self.fc_c(net), cell, cells)


def _conv_block(c_in: int, c_out: int, convs: int) -> nn.Sequential:
    """``convs`` x (3³ conv, GroupNorm, ReLU) (ConvONet's UNet3D uses two per resolution)."""
    groups = 8 if c_out % 8 == 0 else 1
    layers: list[nn.Module] = []
    for i in range(convs):
        layers += [nn.Conv3d(c_in if i == 0 else c_out, c_out, 3, padding=1), nn.GroupNorm(groups, c_out), nn.ReLU(inplace=True)]
    return nn.Sequential(*layers)


class UNet3D(nn.Module):
    """A small 3D U-Net: (B, c_in, X, Y, Z) -> (B, c_out, X, Y, Z) for any X, Y, Z.

    ``depth`` (<= len(channels) - 1) downsamplings by 2 (max pooling), trilinear upsampling,
    skip connections by concatenation (ConvONet's UNet3D, reduced). Inputs are zero-padded at the
    upper end to a multiple of 2**depth and cropped back.
    """

    def __init__(self, c_in: int, c_out: int, channels: tuple[int, ...], convs: int = 1) -> None:
        super().__init__()
        self.inp = _conv_block(c_in, channels[0], convs)
        self.down = nn.ModuleList(_conv_block(channels[i], channels[i + 1], convs) for i in range(len(channels) - 1))
        self.up = nn.ModuleList(_conv_block(channels[i] + channels[i + 1], channels[i], convs) for i in range(len(channels) - 1))
        self.out = nn.Conv3d(channels[0], c_out, 1)
        self.max_depth = len(channels) - 1

    def forward(self, x: Tensor, depth: int) -> Tensor:
        if not 0 <= depth <= self.max_depth:
            raise ValueError(f"U-Net depth must be in [0, {self.max_depth}], got {depth}")
        size = x.shape[2:]
        m = 2**depth
        pad = [(-s) % m for s in size]
        if any(pad):
            x = F.pad(x, (0, pad[2], 0, pad[1], 0, pad[0]))
        skips = [self.inp(x)]
        for i in range(depth):
            skips.append(self.down[i](F.max_pool3d(skips[-1], 2)))
        h = skips[-1]
        for i in reversed(range(depth)):
            h = F.interpolate(h, size=skips[i].shape[2:], mode="trilinear", align_corners=False)
            h = self.up[i](torch.cat([skips[i], h], dim=1))
        h = self.out(h)
        return h[:, :, : size[0], : size[1], : size[2]]


class PointCloudEncoder(nn.Module):
    """ConvONet encoder: surface points -> a vertex-aligned feature grid (B, C, nx, ny, nz)."""

    def __init__(self, config: EncoderConfig | None = None) -> None:
        super().__init__()
        self.config = config or EncoderConfig()
        c = self.config
        self.pointnet = LocalPoolPointNet(c.point_features, c.hidden, c.pointnet_blocks, c.unet_channels[0])
        self.unet = UNet3D(c.unet_channels[0], c.out_features, c.unet_channels, c.unet_convs)

    def forward(
        self,
        points: Tensor,
        normals: Tensor,
        origins: Tensor,
        voxel_size: float,
        shape: tuple[int, int, int],
        depth: int,
    ) -> Tensor:
        """Feature grids (B, C, nx, ny, nz) from ``points`` and ``normals`` (B, N, 3) (world, metres)
        of B crops whose vertex 0 sits at ``origins`` (B, 3); ``depth``: U-Net downsamplings."""
        if points.ndim != 3 or points.shape[2] != 3 or normals.shape != points.shape:
            raise ValueError(f"encoder: points and normals must both be (B, N, 3), got {tuple(points.shape)}, {tuple(normals.shape)}")
        b, n, _ = points.shape
        nx, ny, nz = shape
        cell, offset = nearest_vertex_cells(points, origins, voxel_size, shape)
        feats = torch.cat([offset, normals], dim=2).reshape(b * n, -1)
        grid = self.pointnet(feats, cell.reshape(-1), b * nx * ny * nz)  # (B*V, c0)
        grid = grid.reshape(b, nx, ny, nz, -1).permute(0, 4, 1, 2, 3).contiguous()
        return self.unet(grid, depth)


def nearest_vertex_cells(points: Tensor, origins: Tensor, voxel_size: float, shape: tuple[int, int, int]) -> tuple[Tensor, Tensor]:
    """The cell (= nearest vertex, clamped into the grid) of each of ``points`` (B, N, 3) in crops
    with vertex 0 at ``origins`` (B, 3): global cell indices (B, N) int64 (crop b's cells are
    ``b * V + (i * ny + j) * nz + k``) and offsets from that vertex in voxel units (B, N, 3)."""
    b = points.shape[0]
    nx, ny, nz = shape
    g = (points - origins[:, None, :]) / voxel_size  # (B, N, 3) in vertex units
    top = torch.tensor([nx - 1, ny - 1, nz - 1], device=points.device, dtype=points.dtype)
    ijk = torch.minimum(g.round().clamp(min=0.0), top)
    offset = g - ijk  # in [-0.5, 0.5] for points inside the grid
    ijk = ijk.to(torch.int64)
    cell = (ijk[..., 0] * ny + ijk[..., 1]) * nz + ijk[..., 2] + torch.arange(b, device=points.device)[:, None] * (nx * ny * nz)
    return cell, offset


def grid_table(grids: Tensor) -> Tensor:
    """(B, C, nx, ny, nz) -> (B * nx * ny * nz, C): the runtime's x-major vertex table, crop b's
    vertex (i, j, k) at row ``b * V + (i * ny + j) * nz + k`` (see ``FeatureGrid``)."""
    b, c = grids.shape[:2]
    return grids.permute(0, 2, 3, 4, 1).reshape(-1, c)
