"""The lockstep scheduler: one process, a fixed schedule, reproducible to the bit on the CPU.

Frame j (position in the run's frame list) is tracked, then mapped when j is the first frame,
a multiple of ``mapping.every`` or the last frame. Tracking and mapping never run concurrently
and every random draw comes from one ``torch.Generator`` seeded from the config, so the same
sequence, config and seed give the same trajectory. The scheduler owns the state that outlives a
frame (poses, keyframes, observed space, the scene) and saves it in checkpoints; tracking and
mapping are pure optimisation steps.
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from nicepipe.datasets.store import Sequence
from nicepipe.pipeline import checkpoint as ckpt
from nicepipe.pipeline import poses
from nicepipe.pipeline.config import RunConfig
from nicepipe.pipeline.keyframes import Keyframes, select_window
from nicepipe.pipeline.mapping import frustum_mask, map_window
from nicepipe.pipeline.observed import ObservedSpace
from nicepipe.pipeline.pixels import FrameTensors
from nicepipe.pipeline.scene import SceneModel
from nicepipe.pipeline.tracking import track

log = logging.getLogger(__name__)
RECENT_LOSSES = 10


@dataclass
class FrameRecord:
    """One row of ``log.jsonl``."""

    frame: int
    source_index: int
    timestamp: float
    tracked: bool
    loss_initial: float | None = None
    loss_final: float | None = None
    iters: int = 0
    rejected_fraction: float | None = None
    track_seconds: float = 0.0
    mapped: bool = False
    map_loss: float | None = None
    map_seconds: float = 0.0
    final_map_loss: float | None = None  # last frame with mapping.final_iters: the refinement's last loss
    final_map_seconds: float | None = None
    moving_pixels: int | None = None  # mapped frames: pixels left out of mapping (mapping.reject_moving)
    moving_pixels_tracking: int | None = None  # pixels left out of tracking (tracking.reject_moving)
    moving_pixel_list: list[list[int]] | None = None  # their (u, v), with tracking.log_rejected
    keyframe: bool = False
    warnings: list[str] = field(default_factory=list)
    rejected_pixels: list[list[int]] | None = None  # with tracking.log_rejected

    def as_json(self) -> str:
        def clean(v):  # noqa: ANN001, ANN202
            return None if isinstance(v, float) and not math.isfinite(v) else v

        optional = ("rejected_pixels", "moving_pixel_list", "final_map_loss", "final_map_seconds")
        return json.dumps({k: clean(v) for k, v in self.__dict__.items() if not (k in optional and v is None)})


class Scheduler:
    """Runs NICE-SLAM over ``frames`` (sequence indices) of ``seq``."""

    def __init__(
        self,
        seq: Sequence,
        frames: list[int],
        config: RunConfig,
        scene: SceneModel,
        first_pose: np.ndarray,
    ):
        self.seq = seq
        self.frames = frames
        self.config = config
        self.scene = scene
        self.device = scene.device
        self.camera = seq.camera
        self.generator = torch.Generator().manual_seed(config.seed)
        self.poses = np.full((len(frames), 4, 4), np.nan)
        self.first_pose = np.array(first_pose, dtype=np.float64)
        self.keyframes = Keyframes(config.mapping.keyframe_every)
        self.observed = ObservedSpace(scene.grids.middle)
        self.recent_losses: list[float] = []
        self.next_frame = 0
        self._frame_cache: dict[int, FrameTensors] = {}

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict:
        return {
            "scene": {k: v.detach().cpu().clone() for k, v in self.scene.state_dict().items()},
            "poses": self.poses.copy(),
            "frames": list(self.frames),
            "keyframes": self.keyframes.state_dict(),
            "observed": self.observed.state_dict(),
            "recent_losses": list(self.recent_losses),
            "generator": self.generator.get_state(),
            "first_pose": self.first_pose.copy(),
        }

    def load_state_dict(self, state: dict) -> None:
        if list(state["frames"]) != list(self.frames):
            raise ValueError("checkpoint was made for other frames")
        self.scene.load_state_dict(state["scene"])
        self.poses = np.array(state["poses"], dtype=np.float64)
        self.keyframes.load_state_dict(state["keyframes"])
        self.observed.load_state_dict(state["observed"])
        self.recent_losses = list(state["recent_losses"])
        # the draws stay on a CPU generator on every device; a checkpoint loaded with
        # map_location="cuda" brings its state onto the GPU, where set_state refuses it
        self.generator.set_state(state["generator"].cpu())
        self.first_pose = np.array(state["first_pose"], dtype=np.float64)
        self.next_frame = int(state["next_frame"])

    # ------------------------------------------------------------------ frames
    def frame(self, j: int) -> FrameTensors:
        cached = self._frame_cache.get(j)
        if cached is not None:
            return cached
        i = self.frames[j]
        f = FrameTensors.from_arrays(j, self.seq.rgb(i), self.seq.depth(i), self.device)
        if j in self.keyframes.indices or j == self.next_frame:
            self._frame_cache[j] = f
        return f

    def _forget_frames(self) -> None:
        keep = set(self.keyframes.indices)
        self._frame_cache = {j: f for j, f in self._frame_cache.items() if j in keep}

    def should_map(self, j: int) -> bool:
        return j == 0 or j % self.config.mapping.every == 0 or j == len(self.frames) - 1 or self._remaps_after_gap(j)

    def _remaps_after_gap(self, j: int) -> bool:
        """Whether frame j is the first after a frame loss and ``mapping.after_gap_iters`` asks for it."""
        return self.config.mapping.after_gap_iters != 0 and j > 0 and self._dt(j) > self.config.tracking.gap_seconds

    # ------------------------------------------------------------------ one frame
    def step(self, j: int) -> FrameRecord:
        cfg = self.config
        i = self.frames[j]
        ts = float(self.seq.timestamps[i])
        rec = FrameRecord(frame=j, source_index=int(self.seq.source_index[i]), timestamp=ts, tracked=False)
        frame = self.frame(j)
        if j == 0:
            self.poses[0] = self.first_pose
        else:
            self.poses[j] = self._track(j, frame, rec)
        if self.should_map(j):
            if frame.valid_fraction < cfg.tracking.min_valid_depth:
                rec.warnings.append(f"frame {j}: only {frame.valid_fraction:.1%} valid depth, not mapped")
            else:
                self._map(j, frame, rec)
        if j == len(self.frames) - 1 and cfg.mapping.final_iters > 0:
            self._refine_map(j, frame, rec)
        return rec

    def _track(self, j: int, frame: FrameTensors, rec: FrameRecord) -> np.ndarray:
        cfg = self.config.tracking
        prev = self.poses[j - 1]
        prev2 = self.poses[j - 2] if j >= 2 else None
        dt = self._dt(j)
        gap = dt > cfg.gap_seconds
        # no velocity across a gap: the motion over the gap is not one frame's (measured: a 36 cm
        # gap extrapolated into the next frame lost track, 6 -> 38 cm)
        after_gap = j >= 2 and self._dt(j - 1) > cfg.gap_seconds
        predicted = prev if (gap or after_gap or not cfg.constant_velocity) else poses.constant_velocity(prev, prev2)
        if gap:
            predicted, start, relocalised = self._after_gap(j, frame, prev)
            if relocalised and not cfg.gap_refine_icp:
                rec.warnings.append(f"frame {j}: {dt:.2f} s since the previous frame, pose from {start}, not refined by tracking")
                return predicted
            rec.warnings.append(f"frame {j}: {dt:.2f} s since the previous frame, tracking from {start}")
        if frame.valid_fraction < cfg.min_valid_depth:
            rec.warnings.append(f"frame {j}: only {frame.valid_fraction:.1%} valid depth, pose predicted, not tracked")
            return predicted
        if cfg.reject_moving:
            frame = self._without_moving(j, frame, predicted, rec)
        iters = int(round(cfg.iters * (cfg.gap_iters_factor if gap else 1.0)))
        lr_factor = cfg.gap_lr_factor if gap else 1.0
        result = self._run_tracking(frame, predicted, iters, lr_factor)
        if self._failed(result.loss_final):
            rec.warnings.append(
                f"frame {j}: tracking loss {result.loss_final:.4g} blew up, retrying from the previous pose with more iterations"
            )
            retry = self._run_tracking(frame, prev, int(round(cfg.iters * cfg.gap_iters_factor)), cfg.gap_lr_factor)
            if retry.loss_final < result.loss_final or not math.isfinite(result.loss_final):
                result = retry
            if self._failed(result.loss_final):
                rec.warnings.append(f"frame {j}: tracking did not recover (loss {result.loss_final:.4g}); keeping the prediction")
                rec.tracked, rec.iters = False, result.iters
                return predicted
        rec.tracked = True
        rec.loss_initial, rec.loss_final = result.loss_initial, result.loss_final
        rec.iters, rec.rejected_fraction, rec.track_seconds = result.iters, result.rejected_fraction, result.seconds
        if cfg.log_rejected:
            rec.rejected_pixels = result.rejected_pixels.tolist()
        self.recent_losses = (self.recent_losses + [result.loss_final])[-RECENT_LOSSES:]
        return result.c2w

    def _without_moving(self, j: int, frame: FrameTensors, predicted: np.ndarray, rec: FrameRecord) -> FrameTensors:
        """``frame`` with the depth of its moving pixels (free-space test against the latest
        keyframes, at the predicted pose) set to 0, so tracking never draws them."""
        from nicepipe.pipeline.free_space import moving_pixels

        cfg = self.config.tracking
        views = [k for k in self.keyframes.indices if k < j][-cfg.moving_keyframes :]
        if not views:
            return frame
        depths = [frame.depth] + [self.frame(k).depth for k in views]
        moving = moving_pixels(self.camera, depths, [predicted] + [self.poses[k] for k in views], cfg.moving_margin, which=[0])[0]
        rec.moving_pixels_tracking = int(moving.sum())
        if cfg.log_rejected:
            v, u = torch.nonzero(moving, as_tuple=True)
            rec.moving_pixel_list = torch.stack([u, v], dim=1).tolist()
        return FrameTensors(frame.index, frame.rgb, torch.where(moving, torch.zeros_like(frame.depth), frame.depth))

    def _ba_fixed(self, window_ids: list[int], j: int) -> int | None:
        """The window frame whose pose bundle adjustment leaves alone (``mapping.ba_fixed``)."""
        if self.config.mapping.ba_fixed == "first":
            return 0
        keyframes = [k for k in window_ids if k != j]
        return min(keyframes) if keyframes else None

    def _ba_poses(self, window_ids: list[int], j: int) -> list[int]:
        """The window poses bundle adjustment refines: none until more than
        ``mapping.ba_after_keyframes`` keyframes exist, then all but :meth:`_ba_fixed`'s."""
        if len(self.keyframes.indices) <= self.config.mapping.ba_after_keyframes:
            return []
        fixed = self._ba_fixed(window_ids, j)
        return [k for k in window_ids if k != fixed]

    def _dt(self, j: int) -> float:
        """Seconds between frame j - 1 and frame j of the run."""
        return float(self.seq.timestamps[self.frames[j]] - self.seq.timestamps[self.frames[j - 1]])

    def _after_gap(self, j: int, frame: FrameTensors, prev: np.ndarray) -> tuple[np.ndarray, str, bool]:
        """The starting pose after a frame loss (``tracking.gap_start``), its description, and
        whether it is an accepted relocalisation (ICP against the keyframes)."""
        cfg = self.config.tracking
        if cfg.gap_start == "odometry":
            moved = self._odometry(j)
            if moved is not None:
                return poses.orthonormalize(prev @ moved), "RGB-D odometry from the previous frame", False
        elif cfg.gap_start == "icp":
            from nicepipe.pipeline.relocalise import relocalise

            # the keyframes and the last frame before the gap (the most recent view of the map)
            views = sorted(set(self.keyframes.indices) | {j - 1})
            keyframes = [(self.frame(k).depth.cpu().numpy(), self.poses[k]) for k in views]
            found = relocalise(self.camera, frame.depth.cpu().numpy(), prev, keyframes, global_search=cfg.gap_global)
            if found is not None and found.accepted(cfg.gap_min_fitness, cfg.gap_max_contradiction):
                return poses.orthonormalize(found.c2w), (
                    f"ICP against {len(keyframes)} earlier frames (fitness {found.fitness:.2f}, rmse {100 * found.rmse:.1f} cm, "
                    f"contradiction {found.contradiction:.3f})"
                ), True
            if found is not None:
                why = "too little overlap" if found.fitness < cfg.gap_min_fitness else "contradicts the keyframes"
                return prev, (
                    f"the last pose (ICP against the keyframes rejected, {why}: fitness {found.fitness:.2f}, "
                    f"contradiction {found.contradiction:.3f})"
                ), False
        return prev, "the last pose", False

    def _odometry(self, j: int) -> np.ndarray | None:
        """Camera j's pose relative to camera j - 1 by RGB-D odometry (None when it fails)."""
        from nicepipe.pipeline.odometry import RGBDOdometry

        odometry = RGBDOdometry(self.camera)
        a, b = self.frames[j - 1], self.frames[j]
        return odometry.relative(odometry.image(self.seq.rgb(b), self.seq.depth(b)), odometry.image(self.seq.rgb(a), self.seq.depth(a)))

    def _run_tracking(self, frame: FrameTensors, init: np.ndarray, iters: int, lr_factor: float):
        return track(
            self.scene, self.camera, frame, init, self.config.tracking, self.config.sampling, self.generator,
            observed=self.observed, iters=iters, lr_factor=lr_factor, perturb=self.config.tracking.perturb,
        )

    def _failed(self, loss: float) -> bool:
        if not math.isfinite(loss):
            return True
        if len(self.recent_losses) < 3:
            return False
        return loss > self.config.tracking.blowup_factor * float(np.median(self.recent_losses))

    def _map(self, j: int, frame: FrameTensors, rec: FrameRecord) -> None:
        cfg = self.config.mapping
        first = j == 0
        after_gap = self._remaps_after_gap(j)
        self._frame_cache[j] = frame
        window_ids = select_window(
            self.keyframes, j, self.camera, frame.depth.cpu().numpy(), self.poses, cfg.window, cfg.overlap_pixels, self.generator
        )
        window = [self.frame(k) for k in window_ids]
        masks = self._frustum_masks([(j, frame)]) if cfg.frustum_selection else None
        references = []
        if cfg.reject_moving and cfg.moving_keyframes > 0:
            older = [k for k in self.keyframes.indices if k not in window_ids][-cfg.moving_keyframes :]
            references = [(self.frame(k).depth, self.poses[k]) for k in older]
        result = map_window(
            self.scene, self.camera, window, {k: self.poses[k] for k in window_ids}, cfg, self.config.sampling, self.generator,
            iters=cfg.first_iters if first or (after_gap and cfg.after_gap_iters is None) else cfg.after_gap_iters if after_gap else cfg.iters,
            lr_factor=cfg.first_lr_factor if first else 1.0,
            optimise_poses=self._ba_poses(window_ids, j),
            frustum=masks,
            perturb=self.config.mapping.perturb,
            references=references,
        )
        for k, c2w in result.poses.items():
            self.poses[k] = c2w
        middle = masks["middle"] if masks is not None else frustum_mask(
            self.scene.grids.middle, self.camera, self.poses[j], frame.depth, cfg.frustum_depth_margin
        )
        self.observed.mark(middle)
        rec.mapped, rec.map_loss, rec.map_seconds = True, result.loss_last, result.seconds
        rec.moving_pixels = result.moving_pixels.get(j)
        if self.keyframes.should_add(j, first or after_gap):
            self.keyframes.add(j)
            rec.keyframe = True
        self._forget_frames()

    def _frustum_masks(self, views: list[tuple[int, FrameTensors]]) -> dict[str, torch.Tensor]:
        """Per grid level, the vertices inside the frustum of any of ``views`` (frame index, its
        tensors) at its current pose: what a mapping call may train (``mapping.frustum_selection``)."""
        margin = self.config.mapping.frustum_depth_margin
        masks = {}
        for level in ("middle", "fine", "color"):
            grid = getattr(self.scene.grids, level)
            seen = [frustum_mask(grid, self.camera, self.poses[k], f.depth, margin) for k, f in views]
            masks[level] = torch.stack(seen).any(dim=0)
        return masks

    def _refine_map(self, j: int, last: FrameTensors, rec: FrameRecord) -> None:
        """``mapping.final_iters`` over every keyframe and frame ``j`` (the last, if it has
        enough depth), poses fixed. Part of the last frame's step, so its checkpoint holds the
        refined map and a resume redoes both together."""
        cfg = self.config.mapping
        ids = sorted(set(self.keyframes.indices) | ({j} if last.valid_fraction >= self.config.tracking.min_valid_depth else set()))
        frames = [last if k == j else self.frame(k) for k in ids]
        masks = self._frustum_masks(list(zip(ids, frames))) if cfg.frustum_selection else None
        from nicepipe.progress import progress

        bar = progress(total=cfg.final_iters, desc=f"final map refinement ({len(ids)} frames)", unit="it")

        def advance(loss: float) -> None:
            bar.update(1)
            bar.set_postfix({"loss": f"{loss:.4f}"}, refresh=False)

        try:
            result = map_window(
                self.scene, self.camera, frames, {k: self.poses[k] for k in ids}, cfg, self.config.sampling, self.generator,
                iters=cfg.final_iters, frustum=masks, perturb=cfg.perturb, on_iteration=advance,
            )
        finally:
            bar.close()
        rec.final_map_loss, rec.final_map_seconds = result.loss_last, result.seconds

    # ------------------------------------------------------------------ the loop
    def run(
        self,
        run_dir: Path,
        *,
        on_frame: Callable[[FrameRecord], None] | None = None,
        stop_after: int | None = None,
    ) -> None:
        """Process frames from ``next_frame`` to the end (or ``stop_after`` frames, for tests of
        resuming), writing checkpoints every ``checkpoint_every`` frames and at the end."""
        from nicepipe.progress import progress

        n = len(self.frames)
        end = n if stop_after is None else min(n, self.next_frame + stop_after)
        bar = progress(total=n, desc="reconstruct", unit="frame")
        bar.update(self.next_frame)
        start = time.perf_counter()
        done = 0
        while self.next_frame < end:
            j = self.next_frame
            rec = self.step(j)
            for w in rec.warnings:
                log.warning(w)
            self.next_frame = j + 1
            done += 1
            if on_frame is not None:
                on_frame(rec)
            if self.next_frame % self.config.checkpoint_every == 0 or self.next_frame == end:
                ckpt.save_checkpoint(run_dir, self.next_frame, self.state_dict())
            bar.update(1)
            postfix = {"fps": f"{done / max(time.perf_counter() - start, 1e-9):.2f}"}
            if rec.loss_final is not None:
                postfix["loss"] = f"{rec.loss_final:.4f}"
            bar.set_postfix(postfix)
        bar.close()
