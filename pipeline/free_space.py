"""Moving objects kept out of the map: a free-space test between the frames of a mapping window.

Tracking drops a moving object's pixels (10x the median loss), but mapping fits every pixel, as
in the paper and the reference code, so the object is baked into the map and the next frames
track against it (measured on the synthetic dynamic room: ATE 3.4 cm against 1.3 cm without the
object, same bound). A pixel of frame a whose 3D point lies clearly *in front of* the surface
that another frame b of the window observed along the same ray is a point that b saw through:
it was not there when b looked, so it moved (or b's pose is wrong). Such pixels are left out of
mapping. A static point is never in front of what another frame sees there; it can only be
hidden behind it (occlusion), which the test leaves alone. Depth images and window poses only,
no rendering: a few projections of each window frame per mapping call.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from nicepipe.pipeline.camera import Camera, camera_directions, pixels_seen


def moving_pixels(
    camera: Camera,
    depths: list[Tensor],
    c2ws: list[np.ndarray],
    margin: float,
    *,
    max_fraction: float = 0.5,
    which: list[int] | None = None,
) -> list[Tensor]:
    """For each frame of a window (depth (H, W), c2w (4, 4)), a bool (H, W) mask of its valid
    pixels whose point lies more than ``margin`` metres (plus 2 % of the depth) in front of the
    depth that another window frame observed where the point projects. A frame with more than
    ``max_fraction`` of its pixels flagged gets an empty mask instead: that many disagreements
    mean a wrong pose rather than a moving object, and the frame's depth is kept whole.
    ``which``: the frames to return masks for (default all), tested against all the others."""
    device = depths[0].device
    u, v = camera.pixel_grid()
    directions = torch.as_tensor(camera_directions(camera, u.reshape(-1), v.reshape(-1)), dtype=torch.float32, device=device)
    poses = [torch.as_tensor(np.asarray(c, dtype=np.float64), dtype=torch.float32, device=device) for c in c2ws]
    masks = []
    for a in range(len(depths)) if which is None else which:
        depth_a = depths[a]
        d = depth_a.reshape(-1)
        valid = d > 0
        points = (directions * d[:, None]) @ poses[a][:3, :3].T + poses[a][:3, 3]  # world
        moving = torch.zeros_like(valid)
        for b, depth_b in enumerate(depths):
            if b == a:
                continue
            z, inside, seen = pixels_seen(camera, points, poses[b], depth_b)
            moving |= valid & inside & (seen > 0) & (z < seen - margin - 0.02 * seen)
        if moving.sum() > max_fraction * max(int(valid.sum()), 1):
            moving = torch.zeros_like(moving)
        masks.append(moving.reshape(depth_a.shape))
    return masks
