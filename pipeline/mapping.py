"""Mapping: optimise the scene (and, in the last stage, the window's poses) over a keyframe
window (paper Sec. 3.4, "Mapping"; PAPER.md for the reference code's stage split).

Stages by iteration: the first ``middle_ratio`` of the iterations optimise the mid grid with the
mid-level depth loss; until ``fine_ratio`` the mid and fine grids with the fine depth loss; the
rest is local bundle adjustment: all grids, the colour decoder and the window's poses with
L_g^c + L_g^f + lambda_p L_p. The coarse grid is optimised with its own depth loss in every
iteration (reference code: its own stage; its parameters and loss are disjoint from the others,
so summing the two losses optimises both independently).

Frustum feature selection: only grid vertices inside the current view (projected into the image
and at most ``frustum_depth_margin`` behind the observed depth there) are trainable, so features
outside the current frustum stay bit-identical (grids.FeatureGrid.set_trainable).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

from nicepipe.pipeline import losses, poses
from nicepipe.pipeline.camera import Camera, concat_rays, pixels_seen
from nicepipe.pipeline.config import MappingConfig
from nicepipe.pipeline.decoders import FINE_FEATURE_UNITS
from nicepipe.pipeline.free_space import moving_pixels
from nicepipe.pipeline.grids import FeatureGrid
from nicepipe.pipeline.pixels import FrameTensors, frame_rays, sample_pixels
from nicepipe.pipeline.render import render_rays
from nicepipe.pipeline.sampling import SamplingConfig
from nicepipe.pipeline.scene import SceneModel
from nicepipe.runtime import flush_denormals

GRID_LEVELS = ("coarse", "middle", "fine", "color")


@dataclass
class MappingResult:
    poses: dict[int, np.ndarray]  # updated c2w of the window's frames (all of them, changed or not)
    loss_first: float
    loss_last: float
    iters: int
    seconds: float
    trainable_fraction: dict[str, float] = field(default_factory=dict)
    moving_pixels: dict[int, int] = field(default_factory=dict)  # per window frame, left out (reject_moving)


def frustum_mask(grid: FeatureGrid, camera: Camera, c2w: np.ndarray, depth: Tensor, margin: float) -> Tensor:
    """bool (V,): grid vertices that project into the image with a valid depth there and lie at
    most ``margin`` metres behind it (in front of the surface counts as inside)."""
    verts = grid.vertex_positions().detach()
    pose = torch.as_tensor(c2w, dtype=torch.float32, device=verts.device)
    z, inside, d = pixels_seen(camera, verts, pose, depth)
    return inside & (d > 0) & (z <= d + margin)


ADAM_EPS = 1e-8
"""torch's default, for every group but the fine grid's (divided by its feature units: ``map_window``)."""

# the parameter groups each stage optimises (PAPER.md "Mapping"; the coarse grid in every stage)
STAGE_GROUPS = {
    "middle": {"middle", "coarse"},
    "fine": {"middle", "fine", "coarse"},
    "color": {"coarse", "middle", "fine", "color", "color_decoder", "poses"},
}


def stage_learning_rate(group: str, stage: str, config: MappingConfig, lr_factor: float = 1.0) -> float:
    """Adam's rate for a parameter group in a stage: 0 where the stage leaves the group alone,
    the pose rate for poses (never scaled by ``lr_factor``), else the group's rate times it (the
    mid grid after its own stage at ``lr_middle_refine`` when that is set)."""
    if group not in STAGE_GROUPS[stage]:
        return 0.0
    if group == "poses":
        return config.lr_pose
    rate = {"coarse": config.lr_coarse, "middle": config.lr_middle, "fine": config.lr_fine, "color": config.lr_color,
            "color_decoder": config.lr_color_decoder}[group]
    if group == "middle" and stage != "middle" and config.lr_middle_refine is not None:
        rate = config.lr_middle_refine
    return rate * lr_factor


def stage_of(it: int, iters: int, config: MappingConfig) -> str:
    if it < config.middle_ratio * iters:
        return "middle"
    if it < config.fine_ratio * iters:
        return "fine"
    return "color"


@flush_denormals()
def map_window(
    scene: SceneModel,
    camera: Camera,
    window: list[FrameTensors],
    window_poses: dict[int, np.ndarray],
    config: MappingConfig,
    sampling: SamplingConfig,
    generator: torch.Generator,
    *,
    iters: int,
    lr_factor: float = 1.0,
    optimise_poses: list[int] = (),
    frustum: dict[str, Tensor] | None = None,
    perturb: bool = False,
    references: list[tuple[Tensor, np.ndarray]] = (),
    on_iteration: Callable[[float], None] | None = None,
) -> MappingResult:
    """Optimise ``scene`` over ``window`` (the last entry is the current frame).

    ``window_poses`` maps frame index -> c2w; poses of ``optimise_poses`` are refined in the
    bundle-adjustment stage. ``frustum``: per grid level a trainable-vertex mask (None: all).
    ``references``: more (depth, c2w) views for the moving-pixel test only (not fitted).
    ``on_iteration`` is called with each iteration's loss (a progress bar).
    """
    start = time.perf_counter()
    device = scene.device
    grids = scene.grids
    if frustum is not None:
        grids.set_trainable(frustum)
    scene.requires_grad_(True)
    groups = scene.param_groups()
    pose_params: dict[int, Tensor] = {}
    ba = config.lr_pose > 0
    for idx in optimise_poses if ba else ():
        pose_params[idx] = (
            poses.matrix_to_quaternion_translation_torch(torch.as_tensor(window_poses[idx])).to(torch.float32).to(device).requires_grad_(True)
        )
    # every rate is set per iteration by stage_learning_rate; the fine group's rate and eps follow
    # the units of the fine features (FINE_FEATURE_UNITS), so the map is the same in any units
    units = scene.fine_decoder.fine_units
    rate_scale = {"fine": units / FINE_FEATURE_UNITS}
    param_list = [{"params": groups[name], "lr": 0.0, "name": name, "eps": ADAM_EPS / units if name == "fine" else ADAM_EPS}
                  for name in ("coarse", "middle", "fine", "color", "color_decoder")]
    if pose_params:
        param_list.append({"params": list(pose_params.values()), "lr": 0.0, "name": "poses"})
    optimizer = torch.optim.Adam(param_list)
    fixed = {idx: torch.as_tensor(c2w, dtype=torch.float32, device=device) for idx, c2w in window_poses.items()}
    per_frame = max(1, config.pixels // len(window))
    # the depth images pixels are drawn from: with reject_moving, moving pixels read as no depth
    sample_depth = {frame.index: frame.depth for frame in window}
    rejected = {}
    if config.reject_moving and len(window) + len(references) > 1:
        masks = moving_pixels(
            camera,
            [f.depth for f in window] + [d for d, _ in references],
            [window_poses[f.index] for f in window] + [c for _, c in references],
            config.moving_margin,
            which=list(range(len(window))),
        )
        for frame, moving in zip(window, masks):
            sample_depth[frame.index] = torch.where(moving, torch.zeros_like(frame.depth), frame.depth)
            rejected[frame.index] = int(moving.sum())
    loss_first = loss_last = float("nan")
    for it in range(iters):
        stage = stage_of(it, iters, config)
        for group in optimizer.param_groups:
            group["lr"] = stage_learning_rate(group["name"], stage, config, lr_factor) * rate_scale.get(group["name"], 1.0)
        ray_parts = []
        for frame in window:
            if frame.index in pose_params and stage == "color":
                c2w = poses.quaternion_translation_to_matrix_torch(pose_params[frame.index])
            else:
                c2w = fixed[frame.index]
            u, v = sample_pixels(sample_depth[frame.index], per_frame, 0, generator)
            if len(u):
                ray_parts.append(frame_rays(camera, frame, c2w, u, v))
        if not ray_parts:
            break
        rays = concat_rays(ray_parts)
        out = render_rays(
            scene, rays, stage=stage, with_coarse=config.optimise_coarse, sampling=sampling, perturb=perturb, generator=generator
        )
        terms = {"depth": losses.depth_l1(out.depth, rays.depth)}
        weights = {"depth": 1.0}
        if config.optimise_coarse and out.depth_coarse is not None:
            terms["depth_coarse"] = losses.depth_l1(out.depth_coarse, rays.depth)
            weights["depth_coarse"] = 1.0
        if stage == "color" and out.color is not None:
            terms["color"] = losses.color_l1(out.color, rays.rgb)
            weights["color"] = config.color_weight
        loss = losses.weighted_sum(terms, weights)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        value = float(loss.detach())
        if it == 0:
            loss_first = value
        loss_last = value
        if on_iteration is not None:
            on_iteration(value)
    if frustum is not None:  # before freezing: writing the rows back makes the whole table trainable
        grids.set_trainable({level: None for level in frustum})
    scene.requires_grad_(False)
    new_poses = {idx: np.array(c2w, dtype=np.float64) for idx, c2w in window_poses.items()}
    with torch.no_grad():
        for idx, p in pose_params.items():
            new_poses[idx] = poses.orthonormalize(poses.quaternion_translation_to_matrix_torch(p).to(torch.float64).cpu().numpy())
    fractions = {k: float(m.float().mean()) for k, m in (frustum or {}).items() if m is not None}
    return MappingResult(new_poses, loss_first, loss_last, iters, time.perf_counter() - start, fractions, rejected)

