"""The run configuration: frozen dataclasses nested under :class:`RunConfig`, read once.

Layers, later ones win: ``configs/base.yaml`` (the paper's settings) ->
``configs/<dataset>.yaml`` -> ``configs/scenes/<dataset>/<scene>.yaml`` (bounds, camera quirks) ->
the preset (``configs/presets/<preset>.yaml``: ``all:`` then ``<dataset>:`` sections) ->
``--config FILE`` -> ``--set key=value``. Unknown keys and wrong types are errors naming the key.
Each part of the SLAM system receives only its own sub-config.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Literal

from nicepipe.errors import NicepipeError
from nicepipe.pipeline.config_loader import build, deep_merge, dump_yaml, parse_override, read_yaml
from nicepipe.pipeline.imap import ImapConfig
from nicepipe.pipeline.render import Precision
from nicepipe.pipeline.sampling import SamplingConfig
from nicepipe.pipeline.scene import SceneConfig

PRESETS = ("paper", "cpu", "test")


@dataclass(frozen=True)
class TrackingConfig:
    """Camera tracking against the frozen scene (paper Sec. 3.3)."""

    iters: int = 10
    """optimisation iterations per frame"""
    optimizer: str = "adam"
    """``adam``: the paper's (quaternion + translation, Adam). ``lm``: damped Gauss-Newton
    (Levenberg-Marquardt) steps on a 6-DoF twist about the camera centre, minimising the same
    loss; each iteration costs one forward and at most one backward pass, like Adam's. Adam's
    steps are about ``lr`` per coordinate whatever the gradient, so from a perfect start it walks
    away by ~lr per iteration, where LM steps settle (docs/configuration.md)."""
    lm_damping: float = 1e-2
    """LM: initial damping (times the diagonal of the approximate Hessian); /3 after a step that
    lowers the loss, x4 after one that does not"""
    lr: float = 1e-3
    """Adam learning rate of the pose parameters"""
    lr_decay: float = 1.0
    """the learning rate falls exponentially to this fraction of ``lr`` over the iterations (1: constant,
    as in the reference code). Adam's steps are about ``lr`` long whatever the gradient, so a
    constant rate that is large enough to cover the motion of a frame leaves the pose jittering
    by about ``lr`` at the end; decaying it lets few iterations both travel and settle."""
    rotation_lr_factor: float = 1.0
    """learning rate of the quaternion relative to the translation (reference code option: 0.2)"""
    pixels: int = 200
    """pixels sampled per iteration (M_t)"""
    ignore_edge: int = 20
    """border of the image, in pixels, never sampled"""
    resample_pixels: bool = False
    """draw new pixels every iteration (reference code). Off: one draw per frame, so the losses of
    the iterations are comparable and "keep the pose of lowest loss" picks the best pose rather
    than the luckiest draw (a synthetic room, 20 iterations: 0.2 cm off instead of 1.29 cm)"""
    color_weight: float = 0.5
    """lambda_pt, weight of the photometric term"""
    use_color: bool = True
    """add the photometric term at all"""
    precision: Precision = "float32"
    """the field's products in bfloat16 under autocast (a CPU with AVX-512 BF16, or a GPU), the
    rendering in float32 (docs/performance.md, section Precision)"""
    variance_floor: float = 1e-4
    """added to the rendered depth variance (m^2) before dividing by its square root. The
    reference code adds 1e-10; but once occupancies saturate, a ray's variance is exactly 0 and
    its pixel's loss becomes 1e5 times its depth error, which swamps the frame's loss. 1e-4 caps
    the weight at a 1 cm standard deviation."""
    outlier_factor: float = 10.0
    """pixels whose loss exceeds this times the frame's median are dropped (dynamic objects)"""
    log_rejected: bool = False
    """write the pixels (u, v) that the last tracking iteration dropped into each ``log.jsonl`` row
    (``rejected_pixels``) and those the free-space test left out (``moving_pixel_list``), to check
    what the two tests remove"""
    constant_velocity: bool = True
    """initialise from the two previous poses; else from the previous one"""
    coarse_prediction: bool = True
    """use the coarse level's occupancy where mid/fine have not observed the scene (paper, Sec. 3.3)"""
    gap_seconds: float = 0.25
    """a timestamp gap longer than this is a frame loss: no velocity, more iterations"""
    gap_start: str = "icp"
    """where tracking starts after a frame loss (the camera may have moved beyond the basin of
    the rendering loss): ``icp``, the pose found by point-to-plane ICP of the frame's depth against
    the keyframes' depth at their estimated poses (``pipeline/relocalise.py``), from the last pose;
    ``odometry``, Open3D RGB-D odometry against the previous frame; ``last``, the last pose
    (compared on a synthetic room with 8 frames dropped: docs/configuration.md)"""
    gap_global: bool = True
    """with ``gap_start: icp``, ICP also from the poses a global registration proposes (FPFH
    matches and RANSAC, ``pipeline/global_registration.py``), not only from the last pose: ICP alone
    converges only when the camera moved less than its correspondence distance in the gap"""
    gap_min_fitness: float = 0.3
    """the ICP pose is used only when at least this fraction of the frame's points found a
    keyframe point within 5 cm; else tracking starts from the last pose"""
    gap_max_contradiction: float = 0.05
    """... and when its two-way contradiction (``relocalise.two_way_contradiction``: points seen
    in front of the other side's depth) is at most this; right poses read 0.004-0.014 on 12
    synthetic gaps"""
    gap_refine_icp: bool = False
    """refine an accepted ICP pose after a frame loss with the rendering loss (``gap_iters_factor``
    times the iterations); False: keep it and map the frame from it. The map has not seen most of
    that frame, where the rendering loss follows the coarse prior's guess: on synthetic Co-Fusion
    room 5 with frames 16-59 dropped, the frame after the gap ends 48 cm off refined, 0.5 cm kept"""
    gap_iters_factor: float = 5.0
    """iteration multiplier for the frame after a frame loss (and for a retry after a failure)"""
    gap_lr_factor: float = 3.0
    """learning-rate multiplier for the frame after a frame loss (and for a retry after a failure)"""
    reject_moving: bool = True
    """before tracking, leave out the pixels whose point (at the predicted pose) lies in front of
    what one of the last ``moving_keyframes`` keyframes observed along the same ray: it moved
    (``pipeline/free_space.py``); the 10x-median test then handles what is left"""
    moving_margin: float = 0.1
    """how far in front (metres, plus 2 % of the depth) counts as a free-space violation"""
    moving_keyframes: int = 6
    """how many of the latest keyframes the free-space test compares with (an object that moves
    with the camera hides the same background from the most recent ones; measured on the
    dynamic synthetic rooms, seeds 0-2: 3 keyframes found 67-99 % of the object's pixels, 6
    found 84-100 %)"""
    min_valid_depth: float = 0.02
    """fraction of valid depth pixels below which a frame is not tracked (pose predicted, warned)"""
    perturb: bool = True
    """jitter the stratified samples (the reference code does not), one draw per frame like the
    pixels (``resample_pixels``). With the same sample depths for every frame a camera moving along
    its viewing axis stalls, even with mapping's samples jittered (docs/configuration.md)"""
    blowup_factor: float = 20.0
    """a final loss above this times the median of recent frames' losses counts as a failure"""


@dataclass(frozen=True)
class MappingConfig:
    """Scene optimisation over a keyframe window (paper Sec. 3.3)."""

    every: int = 5
    """map every this many frames (and the first and the last frame)"""
    iters: int = 60
    """iterations per mapping call"""
    first_iters: int = 1500
    """iterations on the first frame"""
    first_lr_factor: float = 5.0
    """learning-rate multiplier on the first frame (reference code)"""
    after_gap_iters: int | None = None
    """iterations for the first frame after a frame loss (``tracking.gap_seconds``), which is then
    always mapped and made a keyframe: the camera may look at space the map has not seen, and the
    frames after it track against that map. None: ``first_iters``; 0: as any other frame (synthetic
    Co-Fusion rooms 5 and 11, frames 16-59 dropped: ATE 14.8 / 137.9 cm with 0, 0.63 / 1.73 with None)"""
    perturb: bool = True
    """jitter the stratified samples of every iteration (the reference code does not). With fixed
    sample depths free space is only supervised at those depths, and the map renders short from
    poses it was not built at (docs/configuration.md)"""
    pixels: int = 1000
    """pixels sampled per iteration over the window (M)"""
    window: int = 5
    """K: frames optimised together (K - 2 overlapping keyframes, the latest keyframe, the current frame)"""
    keyframe_every: int = 50
    """a mapped frame becomes a keyframe every this many frames (and the first)"""
    overlap_pixels: int = 100
    """pixels of the current frame projected into keyframes to test overlap"""
    lr_coarse: float = 1e-3
    lr_middle: float = 1e-1
    lr_middle_refine: float | None = None
    """the mid grid's learning rate in the fine and colour stages; None: ``lr_middle`` in every
    stage. The reference code's stage table gives the mid grid 0.1 in its own stage and 5e-3
    after it, as its fine grid (``mapping.stage`` in its ``configs/nice_slam.yaml``); here that
    maps no better (docs/configuration.md)"""
    lr_fine: float = 8e-2
    """the fine grid's rate in the run-time units of its features (``pipeline.decoders.FINE_FEATURE_UNITS``,
    16): the paper's 5e-3 in the units pretraining fits them in, the same mapping to the bit"""
    lr_color: float = 5e-3
    lr_color_decoder: float = 5e-3
    lr_pose: float = 1e-3
    """learning rate of keyframe poses in bundle adjustment (0 disables BA)"""
    lr_imap: float = 1e-3
    """``model: imap``: Adam's rate for the whole MLP, embedding included (iMAP's 1e-3), in every
    iteration and not scaled by ``first_lr_factor`` (docs/configuration.md, "iMAP*")"""
    precision: Precision = "float32"
    """as ``tracking.precision``, for mapping's iterations"""
    free_space_weight: float = 5e-4
    """``imap.render: density``: weight of the free-space term, Σ |σ| over each ray's samples in
    front of 0.85 x its depth (NICE-SLAM's reference iMAP*: 0.0005); 0 leaves it out"""
    ba_after_keyframes: int = 0
    """bundle adjustment only once more than this many keyframes exist (the reference code: 4;
    0: from the first mapping call after the first frame). Synthetic rooms 0-7, static and with
    the moving object, test preset, run seed 0: 4 reads mean ATE 0.631 / 0.604 cm against 0.625 /
    0.602 (paired +0.004 cm, t 0.21, 16 runs)"""
    ba_fixed: Literal["first", "oldest"] = "first"
    """the window pose bundle adjustment holds fixed: ``first``, the sequence's first frame when
    it is in the window (else none, the map outside the frustum anchors the window); ``oldest``,
    the window's oldest keyframe (the reference code). Synthetic rooms 0-7, static and with the
    moving object, test preset, run seed 0: mean ATE 0.625 / 0.602 cm with ``first``, 0.612 /
    0.588 with ``oldest`` (paired -0.013 cm, t -0.78 over 16 runs: no clear difference)"""
    middle_ratio: float = 0.4
    """first this fraction of iterations: mid grid only"""
    fine_ratio: float = 0.6
    """until this fraction: mid + fine grids; the rest: all grids, colour and keyframe poses"""
    color_weight: float = 0.2
    """lambda_p, weight of the photometric term in the last stage"""
    optimise_coarse: bool = True
    """optimise the coarse grid with its own depth loss in every iteration"""
    frustum_selection: bool = True
    """only optimise grid features inside the current view frustum"""
    frustum_depth_margin: float = 0.5
    """features up to this far behind the observed depth count as inside the frustum (metres)"""
    reject_moving: bool = True
    """leave out of mapping the pixels whose point lies in front of what another window frame
    observed along the same ray (it moved; ``pipeline/free_space.py``). False: every pixel is
    fitted, as in the paper"""
    moving_margin: float = 0.1
    """how far in front (metres, plus 2 % of the depth) counts as a free-space violation"""
    moving_keyframes: int = 3
    """the latest keyframes outside the window that the test also compares with (references
    only, not fitted): an object moving with the camera hides the same background in every
    window frame, and only older views saw behind it"""
    final_iters: int = 0
    """after mapping the last frame, this many more iterations over every keyframe and the last
    frame together, their poses fixed (with ``frustum_selection``, the features inside any of
    their frustums trainable): the per-frame calls leave the field under-fitted, and a mesh is
    cut from that field (docs/evaluation.md). 0: none, as the paper"""


@dataclass(frozen=True)
class RunConfig:
    """Everything a run depends on; written to ``<run>/config.yaml``."""

    seed: int = 0
    """the one seed all randomness flows from"""
    device: str = "cpu"
    """torch device: cpu or cuda"""
    preset: Literal["paper", "cpu", "test"] = "paper"
    bound: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None
    """scene bound (min corner, max corner) in metres; None: derived from the data (see bounds.py)"""
    bound_margin: float = 0.3
    """margin added around a derived bound (metres)"""
    checkpoint_every: int = 50
    """write a checkpoint every this many frames (and at the end)"""
    decoders: str | None = None
    """folder of pretrained decoders; None: the weights shipped with nicepipe (``model: nice`` only)"""
    model: Literal["nice", "imap"] = "nice"
    """the scene representation: ``nice``, NICE-SLAM's grids and decoders (``scene``); ``imap``,
    iMAP*'s single MLP (``imap``), the paper's baseline, with the same tracking, keyframes, pixels
    and losses (docs/configuration.md, "iMAP*")"""
    scene: SceneConfig = field(default_factory=SceneConfig)
    imap: ImapConfig = field(default_factory=ImapConfig)
    sampling: SamplingConfig = field(default_factory=SamplingConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    mapping: MappingConfig = field(default_factory=MappingConfig)

    def __post_init__(self) -> None:
        _check_numbers(self)
        if self.bound is not None and not all(math.isfinite(v) for corner in self.bound for v in corner):
            raise NicepipeError(f"bound: every coordinate must be a finite number, got {self.bound}")
        if self.bound is not None and any(lo >= hi for lo, hi in zip(*self.bound)):
            raise NicepipeError(f"bound: every minimum must be below its maximum, got {self.bound}")
        if not self.mapping.middle_ratio <= self.mapping.fine_ratio <= 1:
            raise NicepipeError(
                f"mapping.middle_ratio <= mapping.fine_ratio <= 1 needed, got {self.mapping.middle_ratio} and {self.mapping.fine_ratio}"
            )
        if self.device != "cpu" and not (self.device == "cuda" or self.device.startswith("cuda:") and self.device[5:].isdigit()):
            raise NicepipeError(f"device: expected cpu, cuda or cuda:N, got {self.device!r}")
        if self.tracking.optimizer not in ("adam", "lm"):
            raise NicepipeError(f"tracking.optimizer: expected adam or lm, got {self.tracking.optimizer!r}")
        if self.tracking.gap_start not in ("icp", "odometry", "last"):
            raise NicepipeError(f"tracking.gap_start: expected icp, odometry or last, got {self.tracking.gap_start!r}")


# the smallest value each number of the run config may take (">": strictly above it); a number
# not listed must only be finite. Scene and sampling settings check themselves.
_LOWER_BOUNDS: dict[str, tuple[float, str]] = {
    "checkpoint_every": (1, ">="), "bound_margin": (0, ">="),
    "tracking.iters": (0, ">="), "tracking.lm_damping": (0, ">"), "tracking.lr": (0, ">"),
    "tracking.lr_decay": (0, ">"), "tracking.rotation_lr_factor": (0, ">"), "tracking.pixels": (1, ">="),
    "tracking.ignore_edge": (0, ">="), "tracking.color_weight": (0, ">="), "tracking.variance_floor": (0, ">="),
    "tracking.outlier_factor": (0, ">"), "tracking.gap_seconds": (0, ">"), "tracking.gap_min_fitness": (0, ">="),
    "tracking.gap_max_contradiction": (0, ">="), "tracking.gap_iters_factor": (0, ">"),
    "tracking.gap_lr_factor": (0, ">"), "tracking.moving_margin": (0, ">="), "tracking.moving_keyframes": (0, ">="),
    "tracking.min_valid_depth": (0, ">="), "tracking.blowup_factor": (1, ">"),
    "mapping.every": (1, ">="), "mapping.iters": (1, ">="), "mapping.first_iters": (1, ">="),
    "mapping.first_lr_factor": (0, ">"), "mapping.after_gap_iters": (0, ">="), "mapping.pixels": (1, ">="),
    "mapping.window": (2, ">="), "mapping.keyframe_every": (1, ">="), "mapping.overlap_pixels": (1, ">="),
    "mapping.lr_coarse": (0, ">="), "mapping.lr_middle": (0, ">="), "mapping.lr_middle_refine": (0, ">="),
    "mapping.lr_fine": (0, ">="), "mapping.lr_color": (0, ">="), "mapping.lr_color_decoder": (0, ">="),
    "mapping.lr_pose": (0, ">="), "mapping.ba_after_keyframes": (0, ">="), "mapping.middle_ratio": (0, ">="),
    "mapping.color_weight": (0, ">="), "mapping.frustum_depth_margin": (0, ">="), "mapping.moving_margin": (0, ">="),
    "mapping.moving_keyframes": (0, ">="), "mapping.final_iters": (0, ">="), "mapping.lr_imap": (0, ">="),
    "mapping.free_space_weight": (0, ">="),
}


def _check_numbers(config: "RunConfig") -> None:
    """Every number of the run config finite and within its bound, or one error naming the key
    and value (a zero ``keyframe_every`` or a negative pixel count would otherwise surface as a
    division by zero or a silently wrong slice deep in the run)."""

    def walk(node: object, prefix: str) -> None:
        for f in dataclasses.fields(node):
            key, value = prefix + f.name, getattr(node, f.name)
            if dataclasses.is_dataclass(value):
                walk(value, key + ".")
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                continue
            if not math.isfinite(value):
                raise NicepipeError(f"{key} must be a finite number, got {value}")
            bound = _LOWER_BOUNDS.get(key)
            if bound is not None and not (value > bound[0] if bound[1] == ">" else value >= bound[0]):
                raise NicepipeError(f"{key} must be {bound[1]} {bound[0]:g}, got {value}")

    walk(config, "")


def _config_dir():
    return resources.files("nicepipe.configs")


def _packaged_yaml(*parts: str) -> dict:
    node = _config_dir().joinpath(*parts)
    if not node.is_file():
        return {}
    with resources.as_file(node) as path:
        return read_yaml(Path(path))


def load_run_config(
    dataset: str,
    scene: str,
    *,
    preset: str,
    config_file: Path | None = None,
    overrides: list[str] = (),
    extra: dict | None = None,
) -> RunConfig:
    """Resolve the layers into a checked :class:`RunConfig`; ``extra`` (e.g. seed, device from
    the command line) goes on top of everything."""
    if preset not in PRESETS:
        raise NicepipeError(f"unknown preset {preset!r} (choose from {', '.join(PRESETS)})")
    data = _packaged_yaml("base.yaml")
    data = deep_merge(data, _packaged_yaml(f"{dataset}.yaml"))
    data = deep_merge(data, _packaged_yaml("scenes", dataset, f"{scene}.yaml"))
    preset_data = _packaged_yaml("presets", f"{preset}.yaml")
    data = deep_merge(data, preset_data.get("all", {}) or {})
    data = deep_merge(data, preset_data.get(dataset, {}) or {})
    if config_file is not None:
        data = deep_merge(data, read_yaml(Path(config_file)))
    for text in overrides:
        data = deep_merge(data, parse_override(text))
    data = deep_merge(data, extra or {})
    data["preset"] = preset
    return build(RunConfig, data)


def load_saved_config(path: Path) -> RunConfig:
    """A run's resolved ``config.yaml`` (for ``--resume`` and later stages)."""
    return build(RunConfig, read_yaml(Path(path)))


def config_yaml(config: RunConfig) -> str:
    return dump_yaml(config)
