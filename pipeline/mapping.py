"""Mapping: optimise the scene (and, in the last stage, the window's poses) over a keyframe
window (paper Sec. 3.3; the coarse, middle, fine and colour stages follow the reference code).

Stages by iteration: the first ``middle_ratio`` of the iterations optimise the mid grid with the
mid-level depth loss; until ``fine_ratio`` the mid and fine grids with the fine depth loss; the
rest is local bundle adjustment: all grids, the colour decoder and the window's poses with
L_g^c + L_g^f + lambda_p L_p. The coarse grid is optimised with its own depth loss in every
iteration (reference code: its own stage; its parameters and loss are disjoint from the others,
so summing the two losses optimises both independently).

Frustum feature selection: only grid vertices inside the current view (projected into the image
and at most ``frustum_depth_margin`` behind the observed depth there) are trainable, so features
outside the current frustum stay bit-identical (grids.FeatureGrid.set_trainable).

iMAP*'s single MLP (``model: imap``, ``imap.ImapModel``) has neither stages nor grid levels:
every iteration is the colour stage over all its parameters, with no frustum masks.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

from nicepipe import poses
from nicepipe.camera import Camera, Rays, concat_rays, pixels_seen
from nicepipe.pipeline import losses
from nicepipe.pipeline.config import MappingConfig
from nicepipe.pipeline.decoders import FINE_FEATURE_UNITS
from nicepipe.pipeline.frame_log import FrameRecord
from nicepipe.pipeline.free_space import moving_pixels
from nicepipe.pipeline.grids import FeatureGrid
from nicepipe.pipeline.keyframes import Keyframes, select_window
from nicepipe.pipeline.observed import ObservedSpace
from nicepipe.pipeline.pixels import FrameTensors, RunFrames, frame_rays, sample_pixels
from nicepipe.pipeline.render import RenderOutput, render_rays
from nicepipe.pipeline.sampling import SamplingConfig
from nicepipe.pipeline.scene import SceneRepresentation
from nicepipe.progress import progress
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

# the parameter groups each stage optimises (paper Sec. 3.3 and the reference code; the coarse grid in every
# stage); iMAP*'s one group, the MLP, is in the colour stage, its only one
STAGE_GROUPS = {
    "middle": {"middle", "coarse"},
    "fine": {"middle", "fine", "coarse"},
    "color": {"coarse", "middle", "fine", "color", "color_decoder", "poses", "mlp"},
}


def stage_learning_rate(group: str, stage: str, config: MappingConfig, lr_factor: float = 1.0) -> float:
    """Adam's rate for a parameter group in a stage: 0 where the stage leaves the group alone,
    the pose rate for poses (never scaled by ``lr_factor``), else the group's rate times it (the
    mid grid after its own stage at ``lr_middle_refine`` when that is set)."""
    if group not in STAGE_GROUPS[stage]:
        return 0.0
    if group == "poses":
        return config.lr_pose
    if group == "mlp":
        return config.lr_imap
    rate = {"coarse": config.lr_coarse, "middle": config.lr_middle, "fine": config.lr_fine, "color": config.lr_color,
            "color_decoder": config.lr_color_decoder}[group]
    if group == "middle" and stage != "middle" and config.lr_middle_refine is not None:
        rate = config.lr_middle_refine
    return rate * lr_factor


def stage_of(it: int, iters: int, config: MappingConfig, coarse_to_fine: bool = True) -> str:
    """The stage of iteration ``it`` of ``iters``; the colour stage throughout for a scene
    without coarse-to-fine stages (iMAP*)."""
    if not coarse_to_fine:
        return "color"
    if it < config.middle_ratio * iters:
        return "middle"
    if it < config.fine_ratio * iters:
        return "fine"
    return "color"


@flush_denormals()
def map_window(
    scene: SceneRepresentation,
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
    if frustum is not None:
        scene.grids.set_trainable(frustum)
    scene.requires_grad_(True)
    pose_params = _pose_parameters(window_poses, optimise_poses if config.lr_pose > 0 else (), device)
    optimizer, rate_scale = _optimizer(scene, pose_params)
    fixed = {idx: torch.as_tensor(c2w, dtype=torch.float32, device=device) for idx, c2w in window_poses.items()}
    per_frame = max(1, config.pixels // len(window))
    sample_depth, rejected = _sample_depths(camera, window, window_poses, references, config)
    loss_first = loss_last = float("nan")
    for it in range(iters):
        stage = stage_of(it, iters, config, scene.coarse_to_fine)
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
            scene, rays, stage=stage, with_coarse=config.optimise_coarse, sampling=sampling, perturb=perturb, generator=generator,
            precision=config.precision,
        )
        loss = _window_loss(out, rays, stage, config)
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
        scene.grids.set_trainable({level: None for level in frustum})
    scene.requires_grad_(False)
    new_poses = {idx: np.array(c2w, dtype=np.float64) for idx, c2w in window_poses.items()}
    with torch.no_grad():
        for idx, p in pose_params.items():
            new_poses[idx] = poses.orthonormalize(poses.quaternion_translation_to_matrix_torch(p).to(torch.float64).cpu().numpy())
    fractions = {k: float(m.float().mean()) for k, m in (frustum or {}).items() if m is not None}
    return MappingResult(new_poses, loss_first, loss_last, iters, time.perf_counter() - start, fractions, rejected)


def _pose_parameters(window_poses: dict[int, np.ndarray], ids: list[int], device: torch.device) -> dict[int, Tensor]:
    """Per frame that bundle adjustment refines, its pose as a trainable (7,) quaternion-translation."""
    return {
        idx: poses.matrix_to_quaternion_translation_torch(torch.as_tensor(window_poses[idx])).to(torch.float32).to(device).requires_grad_(True)
        for idx in ids
    }


def _optimizer(scene: SceneRepresentation, pose_params: dict[int, Tensor]) -> tuple[torch.optim.Adam, dict[str, float]]:
    """One Adam over the scene's named groups (rates set per iteration by :func:`stage_learning_rate`)
    and the per-group rate scale: the fine group's rate and eps follow the fine features' units, so
    the map is the same in any units (FINE_FEATURE_UNITS)."""
    groups = scene.param_groups()
    units = scene.fine_decoder.fine_units if "fine" in groups else FINE_FEATURE_UNITS
    param_list = [{"params": params, "lr": 0.0, "name": name, "eps": ADAM_EPS / units if name == "fine" else ADAM_EPS}
                  for name, params in groups.items()]
    if pose_params:
        param_list.append({"params": list(pose_params.values()), "lr": 0.0, "name": "poses"})
    return torch.optim.Adam(param_list), {"fine": units / FINE_FEATURE_UNITS}


def _sample_depths(
    camera: Camera,
    window: list[FrameTensors],
    window_poses: dict[int, np.ndarray],
    references: list[tuple[Tensor, np.ndarray]],
    config: MappingConfig,
) -> tuple[dict[int, Tensor], dict[int, int]]:
    """The depth image each window frame's pixels are drawn from (with ``reject_moving``, moving
    pixels read as no depth) and, per frame, how many pixels that left out."""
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
    return sample_depth, rejected


def _window_loss(out: RenderOutput, rays: Rays, stage: str, config: MappingConfig) -> Tensor:
    """One iteration's mapping loss (paper Eq. 6-8): L1 depth of the stage's level, the coarse
    level's own depth term, the photometric term in the colour stage, and for a density field
    (iMAP*) the free-space term."""
    terms = {"depth": losses.depth_l1(out.depth, rays.depth)}
    weights = {"depth": 1.0}
    if config.optimise_coarse and out.depth_coarse is not None:
        terms["depth_coarse"] = losses.depth_l1(out.depth_coarse, rays.depth)
        weights["depth_coarse"] = 1.0
    if stage == "color" and out.color is not None:
        terms["color"] = losses.color_l1(out.color, rays.rgb)
        weights["color"] = config.color_weight
    if out.density is not None and config.free_space_weight > 0:
        terms["free_space"] = losses.free_space_density(out.density, out.z_vals, rays.depth)
        weights["free_space"] = config.free_space_weight
    return losses.weighted_sum(terms, weights)


class Mapper:
    """Maps the scene over keyframe windows (paper Sec. 3.4, "Mapping"): owns the keyframe list and
    the observed space, and chooses the window, the poses bundle adjustment may move, the frustum
    masks and the end-of-run refinement around :func:`map_window`."""

    def __init__(
        self,
        scene: SceneRepresentation,
        camera: Camera,
        frames: RunFrames,
        config: MappingConfig,
        sampling: SamplingConfig,
        generator: torch.Generator,
        *,
        gap_seconds: float,
        min_valid_depth: float,
    ):
        self.scene, self.camera, self.frames = scene, camera, frames
        self.config, self.sampling, self.generator = config, sampling, generator
        self.gap_seconds, self.min_valid_depth = gap_seconds, min_valid_depth
        self.keyframes = Keyframes(config.keyframe_every)
        self.observed = ObservedSpace(scene.observed_grid)

    def state_dict(self) -> dict:
        return {"keyframes": self.keyframes.state_dict(), "observed": self.observed.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.keyframes.load_state_dict(state["keyframes"])
        self.observed.load_state_dict(state["observed"])

    def should_map(self, j: int) -> bool:
        """The first and last frames, every ``mapping.every``-th, and the first after a frame loss."""
        return j == 0 or j % self.config.every == 0 or j == len(self.frames) - 1 or self.remaps_after_gap(j)

    def remaps_after_gap(self, j: int) -> bool:
        """Whether frame j is the first after a frame loss and ``mapping.after_gap_iters`` asks for it."""
        return self.config.after_gap_iters != 0 and j > 0 and self.frames.dt(j) > self.gap_seconds

    def map(self, j: int, frame: FrameTensors, run_poses: np.ndarray, rec: FrameRecord) -> None:
        """One mapping call at frame j; bundle adjustment's poses are written into ``run_poses``."""
        if frame.valid_fraction < self.min_valid_depth:
            rec.warnings.append(f"frame {j}: only {frame.valid_fraction:.1%} valid depth, not mapped")
            return
        cfg = self.config
        first = j == 0
        after_gap = self.remaps_after_gap(j)
        window_ids = select_window(
            self.keyframes, j, self.camera, frame.depth.cpu().numpy(), run_poses, cfg.window, cfg.overlap_pixels, self.generator
        )
        window = [frame if k == j else self.frames[k] for k in window_ids]
        masks = self._frustum_masks([(j, frame)], run_poses) if self._frustum_selection else None
        references = []
        if cfg.reject_moving and cfg.moving_keyframes > 0:
            older = [k for k in self.keyframes.indices if k not in window_ids][-cfg.moving_keyframes :]
            references = [(self.frames[k].depth, run_poses[k]) for k in older]
        if first or (after_gap and cfg.after_gap_iters is None):
            iters = cfg.first_iters
        else:
            iters = cfg.after_gap_iters if after_gap else cfg.iters
        result = map_window(
            self.scene, self.camera, window, {k: run_poses[k] for k in window_ids}, cfg, self.sampling, self.generator,
            iters=iters,
            lr_factor=cfg.first_lr_factor if first else 1.0,
            optimise_poses=self._ba_poses(window_ids, j),
            frustum=masks,
            perturb=cfg.perturb,
            references=references,
        )
        for k, c2w in result.poses.items():
            run_poses[k] = c2w
        middle = masks["middle"] if masks is not None else frustum_mask(
            self.scene.observed_grid, self.camera, run_poses[j], frame.depth, cfg.frustum_depth_margin
        )
        self.observed.mark(middle)
        rec.mapped, rec.map_loss, rec.map_seconds = True, result.loss_last, result.seconds
        rec.moving_pixels = result.moving_pixels.get(j)
        if self.keyframes.should_add(j, first or after_gap):
            self.keyframes.add(j)
            rec.keyframe = True
        self.frames.keep_only(set(self.keyframes.indices))

    def refine(self, j: int, last: FrameTensors, run_poses: np.ndarray, rec: FrameRecord) -> None:
        """``mapping.final_iters`` over every keyframe and frame ``j`` (the last, if it has
        enough depth), poses fixed. Part of the last frame's step, so its checkpoint holds the
        refined map and a resume redoes both together."""
        cfg = self.config
        ids = sorted(set(self.keyframes.indices) | ({j} if last.valid_fraction >= self.min_valid_depth else set()))
        frames = [last if k == j else self.frames[k] for k in ids]
        masks = self._frustum_masks(list(zip(ids, frames)), run_poses) if self._frustum_selection else None
        bar = progress(total=cfg.final_iters, desc=f"final map refinement ({len(ids)} frames)", unit="it")

        def advance(loss: float) -> None:
            bar.update(1)
            bar.set_postfix({"loss": f"{loss:.4f}"}, refresh=False)

        try:
            result = map_window(
                self.scene, self.camera, frames, {k: run_poses[k] for k in ids}, cfg, self.sampling, self.generator,
                iters=cfg.final_iters, frustum=masks, perturb=cfg.perturb, on_iteration=advance,
            )
        finally:
            bar.close()
        rec.final_map_loss, rec.final_map_seconds = result.loss_last, result.seconds

    def _ba_fixed(self, window_ids: list[int], j: int) -> int | None:
        """The window frame whose pose bundle adjustment leaves alone (``mapping.ba_fixed``)."""
        if self.config.ba_fixed == "first":
            return 0
        keyframes = [k for k in window_ids if k != j]
        return min(keyframes) if keyframes else None

    def _ba_poses(self, window_ids: list[int], j: int) -> list[int]:
        """The window poses bundle adjustment refines: none until more than
        ``mapping.ba_after_keyframes`` keyframes exist, then all but :meth:`_ba_fixed`'s."""
        if len(self.keyframes.indices) <= self.config.ba_after_keyframes:
            return []
        fixed = self._ba_fixed(window_ids, j)
        return [k for k in window_ids if k != fixed]

    @property
    def _frustum_selection(self) -> bool:
        """``mapping.frustum_selection``, for a scene with grid levels to restrict (not iMAP*'s MLP)."""
        return self.config.frustum_selection and bool(self.scene.frustum_levels)

    def _frustum_masks(self, views: list[tuple[int, FrameTensors]], run_poses: np.ndarray) -> dict[str, Tensor]:
        """Per grid level, the vertices inside the frustum of any of ``views`` (frame index, its
        tensors) at its current pose: what a mapping call may train (``mapping.frustum_selection``)."""
        margin = self.config.frustum_depth_margin
        masks = {}
        for level in self.scene.frustum_levels:
            grid = getattr(self.scene.grids, level)
            seen = [frustum_mask(grid, self.camera, run_poses[k], f.depth, margin) for k, f in views]
            masks[level] = torch.stack(seen).any(dim=0)
        return masks
