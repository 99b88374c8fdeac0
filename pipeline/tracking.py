"""Camera tracking: optimise one frame's pose against the frozen scene (paper Sec. 3.4).

Loss (paper Eq. 9-10): L_g_var + lambda_pt L_p with
L_g_var = mean_m |D_m - D^c_m| / sqrt(Var^c_m) + |D_m - D^f_m| / sqrt(Var^f_m) over sampled pixels,
L_p the L1 colour error. Pixels whose loss exceeds ``outlier_factor`` times the median of the
sampled pixels are dropped (dynamic objects). The coarse level predicts occupancy wherever the
mid/fine levels have not observed the scene (paper Sec. 3.1, left out of the reference code).
The pose of lowest loss is kept. :class:`Tracker` makes the per-frame decisions around
:func:`track`. Nothing here writes files.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from nicepipe import poses
from nicepipe.camera import Camera, Rays
from nicepipe.pipeline.config import TrackingConfig
from nicepipe.pipeline.frame_log import FrameRecord
from nicepipe.pipeline.free_space import moving_pixels
from nicepipe.pipeline.keyframes import Keyframes
from nicepipe.pipeline.observed import ObservedSpace
from nicepipe.pipeline.odometry import RGBDOdometry
from nicepipe.pipeline.pixels import FrameTensors, RunFrames, frame_rays, sample_pixels
from nicepipe.pipeline.relocalise import relocalise
from nicepipe.pipeline.render import Field, RenderOutput, render_rays_with_field
from nicepipe.pipeline.sampling import SamplingConfig
from nicepipe.pipeline.scene import SceneRepresentation
from nicepipe.runtime import flush_denormals

VAR_EPS = 1e-10
RECENT_LOSSES = 10  # frames whose median tracking loss is the blow-up test's yardstick


@dataclass
class TrackingResult:
    """What one tracking call found (no tensors: cheap to log)."""

    c2w: np.ndarray  # (4, 4) float64, the lowest-loss pose
    loss_initial: float
    loss_final: float  # the lowest loss seen
    iters: int
    rejected_fraction: float  # pixels dropped as outliers, mean over iterations
    seconds: float
    rejected_pixels: np.ndarray  # (K, 2) int (u, v): the pixels dropped in the last iteration


def tracking_field(scene: SceneRepresentation, observed: ObservedSpace | None, use_color: bool) -> Field:
    """The field tracking renders: fine occupancy where observed, coarse occupancy elsewhere (a
    scene without a coarse level, iMAP*'s MLP, is rendered as it is everywhere)."""

    def field(points: Tensor):
        q = scene.query(points, "color" if use_color else "fine", with_coarse=True)
        if observed is not None and q.coarse_occupancy is not None:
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


def _kept_loss(loss_px: Tensor, outlier_factor: float) -> tuple[Tensor, Tensor]:
    """The frame loss over the pixels that survive the 10x-median rejection, and their mask."""
    with torch.no_grad():
        finite = torch.isfinite(loss_px)
        median = loss_px[finite].median() if finite.any() else torch.tensor(0.0)
        keep = finite & (loss_px <= outlier_factor * median)
    return (loss_px[keep].mean() if keep.any() else loss_px.sum() * 0.0), keep


@flush_denormals()
def track(
    scene: SceneRepresentation,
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
    """Optimise the pose of ``frame`` from ``init_c2w`` (4, 4); the scene stays frozen.

    ``lr_factor`` scales Adam's learning rate; for ``lm`` it divides the initial damping (a frame
    after a gap needs longer first steps in both)."""
    start = time.perf_counter()
    n_iters = config.iters if iters is None else iters
    scene.requires_grad_(False)
    field = tracking_field(scene, observed if config.coarse_prediction else None, config.use_color)
    pixels = _PixelDraw(frame, config, generator, perturb)
    run = _track_lm if config.optimizer == "lm" else _track_adam
    best, first_loss, best_loss, done = run(
        scene, camera, frame, field, pixels, np.array(init_c2w, dtype=np.float64), config, sampling,
        n_iters, lr_factor, perturb,
    )
    return TrackingResult(
        poses.orthonormalize(best), first_loss, best_loss, done, pixels.mean_rejected(), time.perf_counter() - start,
        pixels.last_rejected,
    )


class _PixelDraw:
    """The pixels and sample jitter of an iteration: one draw per frame, or a new draw per
    iteration if asked (``resample_pixels``). With one draw every iteration renders the same rays at
    the same sample depths, so the loss of one pose compares with another's like for like."""

    def __init__(self, frame: FrameTensors, config: TrackingConfig, generator: torch.Generator, perturb: bool = False):
        self.frame, self.config, self.generator = frame, config, generator
        self.u, self.v = sample_pixels(frame.depth, config.pixels, config.ignore_edge, generator)
        self._jitter_seed = None
        if perturb and not config.resample_pixels:
            self._jitter_seed = int(torch.randint(0, 2**62, (1,), generator=generator))
        self.rejected: list[float] = []
        self._last: tuple[Tensor, Tensor, Tensor] | None = None  # u, v, keep of the last record

    def jitter(self) -> torch.Generator:
        """The generator of this iteration's sample jitter."""
        if self._jitter_seed is None:
            return self.generator
        return torch.Generator().manual_seed(self._jitter_seed)

    def at(self, it: int) -> tuple[Tensor, Tensor]:
        if self.config.resample_pixels and it > 0:
            self.u, self.v = sample_pixels(self.frame.depth, self.config.pixels, self.config.ignore_edge, self.generator)
        return self.u, self.v

    def record(self, keep: Tensor) -> None:
        """Note which of the current pixels the outlier test dropped."""
        self.rejected.append(1.0 - float(keep.float().mean()))
        self._last = (self.u, self.v, keep)

    @property
    def last_rejected(self) -> np.ndarray:
        """(K, 2) int (u, v): the pixels the last recorded iteration dropped (built once, at the end)."""
        if self._last is None:
            return np.zeros((0, 2), dtype=np.int64)
        u, v, keep = self._last
        return torch.stack([u[~keep], v[~keep]], dim=1).cpu().numpy()

    def mean_rejected(self) -> float:
        return float(np.mean(self.rejected)) if self.rejected else 0.0


def _track_adam(scene, camera, frame, field, pixels, init, config, sampling, n_iters, lr_factor, perturb):  # noqa: ANN001, ANN202
    """The paper's tracking: Adam on quaternion + translation, lowest-loss pose kept."""
    device = scene.device
    param = poses.matrix_to_quaternion_translation_torch(torch.as_tensor(init)).to(torch.float32).to(device)
    quat = param[:4].clone().requires_grad_(True)
    trans = param[4:].clone().requires_grad_(True)
    lr = config.lr * lr_factor
    optimizer = torch.optim.Adam([
        {"params": [quat], "lr": lr * config.rotation_lr_factor},
        {"params": [trans], "lr": lr},
    ])
    decay = config.lr_decay ** (1.0 / max(n_iters - 1, 1))
    scheduler = torch.optim.lr_scheduler.ExponentialLR(optimizer, gamma=decay)
    best_loss, best = math.inf, init
    first_loss = math.nan
    for it in range(n_iters + 1):
        c2w = poses.quaternion_translation_to_matrix_torch(torch.cat([quat, trans]))
        u, v = pixels.at(it)
        if len(u) == 0:
            break
        rays = frame_rays(camera, frame, c2w, u, v)
        out = render_rays_with_field(field, rays, scene.bound, sampling=sampling, perturb=perturb, generator=pixels.jitter(),
                                        precision=config.precision)
        loss, keep = _kept_loss(per_pixel_loss(out, rays.depth, rays.rgb, config), config.outlier_factor)
        pixels.record(keep)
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
    return best, first_loss, best_loss, n_iters


def _track_lm(scene, camera, frame, field, pixels, init, config, sampling, n_iters, lr_factor, perturb):  # noqa: ANN001, ANN202
    """Levenberg-Marquardt on the tracking loss, one render per iteration.

    Every ray's outputs depend on its own origin and direction only, so one backward pass of the
    frame loss gives each pixel's gradient G_i with respect to the twist (v: origin moves by v;
    omega: direction d turns to d + omega x d, so dl/domega = d x dl/dd). The loss is a sum of
    absolute values, so the Hessian is approximated as in iteratively reweighted least squares,
    H = sum_i G_i G_i^T / l_i, and the step is -(H + lambda diag H)^-1 g. A step that does not lower
    the loss is undone and the damping raised; the pose of lowest loss is kept, as with Adam.
    """
    device = scene.device
    best, best_loss, first_loss = init, math.inf, math.nan
    best_g = best_h = None
    damping = config.lm_damping / max(lr_factor, 1e-12)
    current = init
    done = 0
    for it in range(n_iters + 1):
        u, v = pixels.at(it)
        if len(u) == 0:
            break
        base = frame_rays(camera, frame, torch.as_tensor(current, dtype=torch.float32, device=device), u, v)
        need_grad = it < n_iters
        origins = base.origins.detach().clone().requires_grad_(need_grad)
        directions = base.directions.detach().clone().requires_grad_(need_grad)
        rays = Rays(origins, directions, base.pixels, base.depth, base.rgb)
        with torch.set_grad_enabled(need_grad):
            out = render_rays_with_field(field, rays, scene.bound, sampling=sampling, perturb=perturb, generator=pixels.jitter(),
                                         precision=config.precision)
            loss_px = per_pixel_loss(out, rays.depth, rays.rgb, config)
            loss, keep = _kept_loss(loss_px, config.outlier_factor)
        pixels.record(keep)
        value = float(loss.detach())
        if it == 0:
            first_loss = value
        improved = math.isfinite(value) and value < best_loss
        if improved:
            best_loss, best = value, current
            damping = max(damping / 3.0, 1e-7)
        else:
            damping *= 4.0
        done = it
        if it == n_iters:
            break
        if improved:
            if not keep.any():
                break
            loss.backward()
            grads = torch.cat([origins.grad, torch.linalg.cross(directions.detach(), directions.grad, dim=1)], dim=1)
            grads = grads[keep].to(torch.float64).cpu().numpy()
            n_kept = grads.shape[0]
            per_pixel = grads * n_kept  # the gradient of each pixel's own loss
            weight = 1.0 / np.maximum(loss_px.detach()[keep].to(torch.float64).cpu().numpy(), 1e-3)
            best_g = grads.sum(axis=0)
            best_h = (per_pixel * weight[:, None]).T @ per_pixel / n_kept
        if best_g is None:
            break
        system = best_h + damping * np.diag(np.diag(best_h)) + 1e-12 * np.eye(6)
        try:
            step = -np.linalg.solve(system, best_g)
        except np.linalg.LinAlgError:
            break
        current = poses.apply_twist(best, step)
    return best, first_loss, best_loss, done


class Tracker:
    """Localises each frame of a run (paper Sec. 3.4, "Camera tracking"): the motion model, the
    restart after a frame loss, moving-pixel masking and the blow-up retry around :func:`track`."""

    def __init__(
        self,
        scene: SceneRepresentation,
        camera: Camera,
        frames: RunFrames,
        keyframes: Keyframes,
        observed: ObservedSpace,
        config: TrackingConfig,
        sampling: SamplingConfig,
        generator: torch.Generator,
    ):
        self.scene, self.camera, self.frames = scene, camera, frames
        self.keyframes, self.observed = keyframes, observed  # the mapper's; read here
        self.config, self.sampling, self.generator = config, sampling, generator
        self.recent_losses: list[float] = []

    def state_dict(self) -> dict:
        return {"recent_losses": list(self.recent_losses)}

    def load_state_dict(self, state: dict) -> None:
        self.recent_losses = list(state["recent_losses"])

    def localise(self, j: int, frame: FrameTensors, poses_so_far: np.ndarray, rec: FrameRecord) -> np.ndarray:
        """Frame j's c2w (4, 4), given the poses of frames 0..j-1; notes what happened in ``rec``."""
        cfg = self.config
        prev = poses_so_far[j - 1]
        prev2 = poses_so_far[j - 2] if j >= 2 else None
        dt = self.frames.dt(j)
        gap = dt > cfg.gap_seconds
        # no velocity across a gap: the motion over the gap is not one frame's (a 36 cm gap
        # extrapolated into the next frame lost track: 6 -> 38 cm)
        after_gap = j >= 2 and self.frames.dt(j - 1) > cfg.gap_seconds
        predicted = prev if (gap or after_gap or not cfg.constant_velocity) else poses.constant_velocity(prev, prev2)
        if gap:
            predicted, start, relocalised = self._after_gap(j, frame, prev, poses_so_far)
            if relocalised and not cfg.gap_refine_icp:
                rec.warnings.append(f"frame {j}: {dt:.2f} s since the previous frame, pose from {start}, not refined by tracking")
                return predicted
            rec.warnings.append(f"frame {j}: {dt:.2f} s since the previous frame, tracking from {start}")
        if frame.valid_fraction < cfg.min_valid_depth:
            rec.warnings.append(f"frame {j}: only {frame.valid_fraction:.1%} valid depth, pose predicted, not tracked")
            return predicted
        if cfg.reject_moving:
            frame = self._without_moving(j, frame, predicted, poses_so_far, rec)
        iters = int(round(cfg.iters * (cfg.gap_iters_factor if gap else 1.0)))
        result = self._track(frame, predicted, iters, cfg.gap_lr_factor if gap else 1.0)
        if self._failed(result.loss_final):
            rec.warnings.append(
                f"frame {j}: tracking loss {result.loss_final:.4g} blew up, retrying from the previous pose with more iterations"
            )
            retry = self._track(frame, prev, int(round(cfg.iters * cfg.gap_iters_factor)), cfg.gap_lr_factor)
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

    def _track(self, frame: FrameTensors, init: np.ndarray, iters: int, lr_factor: float) -> TrackingResult:
        return track(
            self.scene, self.camera, frame, init, self.config, self.sampling, self.generator,
            observed=self.observed, iters=iters, lr_factor=lr_factor, perturb=self.config.perturb,
        )

    def _failed(self, loss: float) -> bool:
        """A non-finite loss, or one over ``blowup_factor`` times the median of the recent frames'."""
        if not math.isfinite(loss):
            return True
        if len(self.recent_losses) < 3:
            return False
        return loss > self.config.blowup_factor * float(np.median(self.recent_losses))

    def _without_moving(
        self, j: int, frame: FrameTensors, predicted: np.ndarray, poses_so_far: np.ndarray, rec: FrameRecord
    ) -> FrameTensors:
        """``frame`` with the depth of its moving pixels (free-space test against the latest
        keyframes, at the predicted pose) set to 0, so tracking never draws them."""
        cfg = self.config
        views = [k for k in self.keyframes.indices if k < j][-cfg.moving_keyframes :]
        if not views:
            return frame
        depths = [frame.depth] + [self.frames[k].depth for k in views]
        moving = moving_pixels(self.camera, depths, [predicted] + [poses_so_far[k] for k in views], cfg.moving_margin, which=[0])[0]
        rec.moving_pixels_tracking = int(moving.sum())
        if cfg.log_rejected:
            v, u = torch.nonzero(moving, as_tuple=True)
            rec.moving_pixel_list = torch.stack([u, v], dim=1).tolist()
        return FrameTensors(frame.index, frame.rgb, torch.where(moving, torch.zeros_like(frame.depth), frame.depth))

    def _after_gap(self, j: int, frame: FrameTensors, prev: np.ndarray, poses_so_far: np.ndarray) -> tuple[np.ndarray, str, bool]:
        """The starting pose after a frame loss (``tracking.gap_start``), its description, and
        whether it is an accepted relocalisation (ICP against the keyframes)."""
        cfg = self.config
        if cfg.gap_start == "odometry":
            odometry = RGBDOdometry(self.camera)
            moved = odometry.relative(odometry.image(*self.frames.images(j)), odometry.image(*self.frames.images(j - 1)))
            if moved is not None:
                return poses.orthonormalize(prev @ moved), "RGB-D odometry from the previous frame", False
        elif cfg.gap_start == "icp":
            # the keyframes and the last frame before the gap (the most recent view of the map)
            views = sorted(set(self.keyframes.indices) | {j - 1})
            keyframes = [(self.frames[k].depth.cpu().numpy(), poses_so_far[k]) for k in views]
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
