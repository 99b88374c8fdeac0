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
    """A boolean per vertex of a reference grid (the mid grid), queried at the nearest vertex."""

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
        """(M, 3) -> bool (M,): the nearest vertex has been observed (points outside clamp to the border)."""
        ijk = torch.round((points.detach() - self.origin.to(points)) / self.voxel_size).to(torch.int64)
        hi = torch.tensor(self.shape, device=points.device) - 1
        ijk = torch.minimum(ijk.clamp(min=0), hi)
        nx, ny, nz = self.shape
        rows = (ijk[:, 0] * ny + ijk[:, 1]) * nz + ijk[:, 2]
        return self.mask.to(points.device)[rows]

    def state_dict(self) -> dict:
        return {"mask": self.mask.cpu().clone()}

    def load_state_dict(self, state: dict) -> None:
        if state["mask"].shape != self.mask.shape:
            raise ValueError("observed-space mask has another grid geometry")
        self.mask = state["mask"].to(self.mask.device).clone()
