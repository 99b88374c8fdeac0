"""Frames as tensors and the random choice of pixels that tracking and mapping optimise over."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from nicepipe.pipeline.camera import Camera, Rays, rays_from_pixels


@dataclass
class FrameTensors:
    """One frame on the compute device: colour (H, W, 3) in [0, 1], depth (H, W) metres."""

    index: int  # position in the run's frame list
    rgb: Tensor
    depth: Tensor

    @staticmethod
    def from_arrays(index: int, rgb: np.ndarray, depth: np.ndarray, device: torch.device | str) -> "FrameTensors":
        return FrameTensors(
            index,
            torch.from_numpy(np.ascontiguousarray(rgb)).to(device=device, dtype=torch.float32) / 255.0,
            torch.from_numpy(np.ascontiguousarray(depth)).to(device=device, dtype=torch.float32),
        )

    @property
    def valid_fraction(self) -> float:
        return float((self.depth > 0).float().mean())


def sample_pixels(depth: Tensor, n: int, edge: int, generator: torch.Generator) -> tuple[Tensor, Tensor]:
    """``n`` pixels (u, v), uniformly among those with depth > 0 and at least ``edge`` pixels from
    the border (with replacement only when fewer exist). Drawn on the CPU generator, so the same
    seed picks the same pixels on every device."""
    h, w = depth.shape
    valid = depth.detach() > 0
    if edge > 0:
        e = min(edge, (min(h, w) - 1) // 2)
        border = torch.zeros_like(valid)
        border[e : h - e, e : w - e] = True
        valid &= border
    idx = torch.nonzero(valid.reshape(-1).cpu(), as_tuple=False)[:, 0]
    if len(idx) == 0:
        empty = torch.zeros(0, dtype=torch.int64, device=depth.device)
        return empty, empty
    if len(idx) >= n:
        pick = idx[torch.randperm(len(idx), generator=generator)[:n]]
    else:
        pick = idx[torch.randint(len(idx), (n,), generator=generator)]
    pick = pick.to(depth.device)
    return pick % w, pick // w


def frame_rays(camera: Camera, frame: FrameTensors, c2w: Tensor, u: Tensor, v: Tensor) -> Rays:
    """Rays through pixels ``u``, ``v`` of ``frame`` with its observed depth and colour attached."""
    return rays_from_pixels(camera, c2w.to(torch.float32), u, v, frame.depth[v, u], frame.rgb[v, u])
