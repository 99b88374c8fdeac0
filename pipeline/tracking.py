"""Camera tracking: optimise one frame's pose against the frozen scene (paper Sec. 3.4).

Loss (paper Eq. 9-10): L_g_var + lambda_pt L_p with
L_g_var = mean_m |D_m - D^c_m| / sqrt(Var^c_m) + |D_m - D^f_m| / sqrt(Var^f_m) over sampled pixels,
L_p the L1 colour error. Pixels whose loss exceeds ``outlier_factor`` times the median of the
sampled pixels are dropped (dynamic objects). The coarse level predicts occupancy wherever the
mid/fine levels have not observed the scene (paper Sec. 3.1, left out of the reference code).
The pose of lowest loss is kept. Nothing here writes files.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from nicepipe.pipeline import poses
from nicepipe.pipeline.camera import Camera
from nicepipe.pipeline.config import TrackingConfig
from nicepipe.pipeline.observed import ObservedSpace
from nicepipe.pipeline.pixels import FrameTensors, frame_rays, sample_pixels
from nicepipe.pipeline.render import Field, RenderOutput, render_rays_with_field
from nicepipe.pipeline.sampling import SamplingConfig
from nicepipe.pipeline.scene import SceneModel

VAR_EPS = 1e-10


@dataclass
class TrackingResult:
    """What one tracking call found (no tensors: cheap to log)."""

    c2w: np.ndarray  # (4, 4) float64, the lowest-loss pose
    loss_initial: float
    loss_final: float  # the lowest loss seen
    iters: int
    rejected_fraction: float  # pixels dropped as outliers, mean over iterations
    seconds: float


def tracking_field(scene: SceneModel, observed: ObservedSpace | None, use_color: bool) -> Field:
    """The field tracking renders: fine occupancy where observed, coarse occupancy elsewhere."""

    def field(points: Tensor):
        q = scene.query(points, "color" if use_color else "fine", with_coarse=True)
        if observed is not None:
            seen = observed.contains(points)
            q.occupancy = torch.where(seen, q.occupancy, q.coarse_occupancy)
        return q

    return field


def per_pixel_loss(out: RenderOutput, depth: Tensor, rgb: Tensor, config: TrackingConfig) -> Tensor:
    """(N,) the tracking loss of each ray (paper Eq. 9 and the photometric term)."""
    floor = max(config.variance_floor, VAR_EPS)
    geo = (depth - out.depth).abs() / torch.sqrt(out.var + floor)
    if out.depth_coarse is not None:
        geo = geo + (depth - out.depth_coarse).abs() / torch.sqrt(out.var_coarse + floor)
    if config.use_color and out.color is not None and config.color_weight > 0:
        geo = geo + config.color_weight * (rgb - out.color).abs().sum(dim=1)
    return geo


def track(
    scene: SceneModel,
    camera: Camera,
    frame: FrameTensors,
    init_c2w: np.ndarray,
    config: TrackingConfig,
    sampling: SamplingConfig,
    generator: torch.Generator,
    *,
    observed: ObservedSpace | None = None,
    iters: int | None = None,
    lr_factor: float = 1.0,
    perturb: bool = False,
) -> TrackingResult:
    """Optimise the pose of ``frame`` from ``init_c2w`` (4, 4); the scene stays frozen."""
    start = time.perf_counter()
    n_iters = config.iters if iters is None else iters
    device = scene.device
    scene.requires_grad_(False)
    param = poses.matrix_to_quaternion_translation_torch(torch.as_tensor(init_c2w)).to(torch.float32).to(device)
    quat = param[:4].clone().requires_grad_(True)
    trans = param[4:].clone().requires_grad_(True)
    lr = config.lr * lr_factor
    optimizer = torch.optim.Adam([
        {"params": [quat], "lr": lr * config.rotation_lr_factor},
        {"params": [trans], "lr": lr},
    ])
    decay = config.lr_decay ** (1.0 / max(n_iters - 1, 1))
    scheduler = torch.optim.lr_scheduler.ExponentialLR(optimizer, gamma=decay)
    field = tracking_field(scene, observed if config.coarse_prediction else None, config.use_color)
    best_loss, best = math.inf, np.array(init_c2w, dtype=np.float64)
    first_loss = math.nan
    rejected = []
    u, v = sample_pixels(frame.depth, config.pixels, config.ignore_edge, generator)
    for it in range(n_iters + 1):
        c2w = poses.quaternion_translation_to_matrix_torch(torch.cat([quat, trans]))
        if config.resample_pixels and it > 0:
            u, v = sample_pixels(frame.depth, config.pixels, config.ignore_edge, generator)
        if len(u) == 0:
            break
        rays = frame_rays(camera, frame, c2w, u, v)
        out = render_rays_with_field(field, rays, scene.bound, sampling=sampling, perturb=perturb, generator=generator)
        loss_px = per_pixel_loss(out, rays.depth, rays.rgb, config)
        with torch.no_grad():
            finite = torch.isfinite(loss_px)
            median = loss_px[finite].median() if finite.any() else torch.tensor(0.0)
            keep = finite & (loss_px <= config.outlier_factor * median)
            rejected.append(1.0 - float(keep.float().mean()))
        loss = loss_px[keep].mean() if keep.any() else loss_px.sum() * 0.0
        value = float(loss.detach())
        if it == 0:
            first_loss = value
        if math.isfinite(value) and value < best_loss:
            best_loss = value
            best = c2w.detach().to(torch.float64).cpu().numpy()
        if it == n_iters:  # the last pass only evaluates the final pose
            break
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        scheduler.step()
    best = poses.orthonormalize(best)
    return TrackingResult(
        best, first_loss, best_loss, n_iters, float(np.mean(rejected)) if rejected else 0.0, time.perf_counter() - start
    )
