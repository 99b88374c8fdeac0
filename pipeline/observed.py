"""Which part of the scene the mid/fine levels have observed.

NICE-SLAM uses the coarse level only "to predict geometry that the mid/fine levels have not
observed" (paper Sec. 3.1/3.3): in tracking, samples in unobserved space take the coarse
occupancy instead of the fine one, and meshing colours such predicted regions. nicepipe records
observation on the mid grid's vertices: a vertex is observed once a mapping call has selected it
through frustum feature selection (inside the view and not far behind the observed surface).
"""

from __future__ import annotations

import torch
from torch import Tensor

from nicepipe.pipeline.grids import FeatureGrid


class ObservedSpace:
    """A boolean per vertex of a reference grid (the mid grid)."""

    def __init__(self, grid: FeatureGrid):
        self.origin = grid.origin.detach().clone()
        self.voxel_size = grid.voxel_size
        self.shape = grid.shape
        self.mask = torch.zeros(grid.num_vertices, dtype=torch.bool, device=grid.origin.device)

    def mark(self, vertex_mask: Tensor) -> None:
        self.mask |= vertex_mask.to(self.mask.device)

    @property
    def fraction(self) -> float:
        return float(self.mask.float().mean())

    def contains(self, points: Tensor) -> Tensor:
        """(M, 3) -> bool (M,): any of the 8 vertices of the point's cell has been observed.

        Any corner, not the nearest one: a sample whose interpolated mid/fine feature already
        carries observed information keeps the fine occupancy; only samples in cells no mapping
        call has touched fall back to the coarse prediction (measured on a synthetic room:
        nearest-vertex membership sent samples near the image border to the coarse level and
        doubled the tracking error).
        """
        g = (points.detach() - self.origin.to(points)) / self.voxel_size
        hi = torch.tensor(self.shape, device=points.device) - 1
        base = torch.minimum(torch.floor(g).to(torch.int64).clamp(min=0), hi - 1)
        nx, ny, nz = self.shape
        mask = self.mask.to(points.device)
        seen = torch.zeros(points.shape[0], dtype=torch.bool, device=points.device)
        for dx in (0, 1):
            for dy in (0, 1):
                for dz in (0, 1):
                    rows = ((base[:, 0] + dx) * ny + base[:, 1] + dy) * nz + base[:, 2] + dz
                    seen |= mask[rows]
        return seen

    def state_dict(self) -> dict:
        return {"mask": self.mask.cpu().clone()}

    def load_state_dict(self, state: dict) -> None:
        if state["mask"].shape != self.mask.shape:
            raise ValueError("observed-space mask has another grid geometry")
        self.mask = state["mask"].to(self.mask.device).clone()
