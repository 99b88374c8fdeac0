"""The NICE-SLAM scene model: four feature grids + frozen occupancy decoders + a colour decoder.

One query surface shared by tracking, mapping and meshing (paper Sec. 3.1):

* ``"coarse"``: o⁰ = σ(10 f⁰(φ⁰(p)))
* ``"middle"``: o¹ = σ(10 f¹(p, φ¹(p)))  (mapping's first stage)
* ``"fine"``: o = σ(10 (f¹(p, φ¹(p)) + f²(p, [φ¹(p), φ²(p)])))
* ``"color"``: the fine occupancy and c = g_ω(p, ψ(p))

The mid features are looked up once and shared by the mid and fine decoders; grids of equal
geometry (fine and colour) share their corner weights; the point embeddings of all decoders in
a query come from one matrix product and one ``sin``.

Tracking, mapping and meshing read a scene through :class:`SceneRepresentation`, which iMAP*'s
single MLP (``imap.ImapModel``, the paper's baseline) provides too.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import torch
from torch import Tensor, nn

from nicepipe.errors import NicepipeError
from nicepipe.pipeline.decoders import (
    OCCUPANCY_LEVELS,
    ColorDecoder,
    DecoderArchitecture,
    OccupancyDecoder,
    occupancy_from_logit,
    reads_points,
)
from nicepipe.pipeline.grids import FeatureGrid, SceneGrids, check_bound

STAGES = ("coarse", "middle", "fine", "color")


@dataclass(frozen=True)
class SceneConfig:
    """Grid and decoder settings of the scene model (paper Sec. 3.1 and 4; reference code defaults)."""

    coarse_voxel: float = 2.0
    """Side of a coarse-grid voxel in metres."""
    middle_voxel: float = 0.32
    """Side of a mid-grid voxel in metres (TUM RGB-D: 0.16)."""
    fine_voxel: float = 0.16
    """Side of a fine-grid voxel in metres (TUM RGB-D: 0.08)."""
    color_voxel: float = 0.16
    """Side of a colour-grid voxel in metres."""
    channels: int = 32
    """Feature channels per grid vertex."""
    coarse_bound_enlarge: float = 2.0
    """The coarse grid covers the scene bound scaled by this about its centre (the reference code
    scales about the world origin; ``grids.enlarged_bound``)."""
    bound_divisible: float | None = None
    """The scene bound is grown to a multiple of this (metres); None: the mid voxel size."""
    init_std: float = 0.01
    """Standard deviation of the N(0, std²) initialisation of the coarse, mid and colour grids."""
    free_space_init: bool = True
    """Centre the mid grid's N(0, std²) initialisation on a feature that the frozen mid decoder
    reads as free space (logit -0.5, occupancy 0.007), found by a short fit when a run starts. A mid
    decoder that reads a near-zero feature as occupied (the sparse-points recipe's: 78 % of a room) makes
    the paper's start a solid block the first mapping call must carve, and whether that works then
    depends on where the bound puts the grid vertices. False: the paper's initialisation."""
    coarse_start_logit: float | None = None
    """The coarse grid shifted at the start by one constant feature for which the frozen coarse
    decoder reads this logit (as ``free_space_init`` does for the mid grid); None: the paper's
    N(0, 0.01²) start as it is. Tracking renders coarse occupancy wherever the map has seen
    nothing, so what the coarse decoder reads from the unfitted start is what the camera sees after
    a frame gap: the shipped one reads logit -0.017 (46 % occupied); a start at -0.5 (free) maps
    worse (docs/decoders.md)."""
    hidden_size: int = 32
    """Decoder hidden width."""
    n_blocks: int = 5
    """Decoder fully connected blocks."""
    skip_block: int = 2
    """Decoder block after which the point embedding is re-injected."""
    fourier_features: int = 93
    """Size of the Gaussian Fourier point embedding."""
    fourier_scale: float = 25.0
    """Standard deviation of the Fourier matrix at initialisation."""
    detach_middle_in_fine: bool = False
    """Stop gradients from the fine residual into the mid features (the reference code looks the
    mid feature up under no_grad for the fine decoder; the paper's o = o¹ + Δo does not)."""

    def __post_init__(self) -> None:
        for name in ("coarse_voxel", "middle_voxel", "fine_voxel", "color_voxel", "coarse_bound_enlarge", "init_std"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and value > 0):
                raise NicepipeError(f"scene config: {name} must be a positive number, got {value!r}")
        if self.bound_divisible is not None and not self.bound_divisible > 0:
            raise NicepipeError(f"scene config: bound_divisible must be positive or null, got {self.bound_divisible!r}")
        if self.coarse_bound_enlarge < 1:
            raise NicepipeError(f"scene config: coarse_bound_enlarge must be >= 1, got {self.coarse_bound_enlarge}")
        self.architecture()  # validates the decoder sizes

    def architecture(self) -> DecoderArchitecture:
        """The decoder architecture these settings imply (pretrained weights must match it)."""
        return DecoderArchitecture(
            hidden_size=self.hidden_size,
            n_blocks=self.n_blocks,
            skip_block=self.skip_block,
            fourier_features=self.fourier_features,
            fourier_scale=self.fourier_scale,
            feature_dim=self.channels,
        )


@dataclass
class QueryResult:
    """What a field says about M points. ``logit``/``occupancy`` are the requested stage's; the
    coarse ones are filled for stage "coarse" (the same tensors) or when asked ``with_coarse``."""

    logit: Tensor  # (M,)
    occupancy: Tensor  # (M,) probability in [0, 1]
    rgb: Tensor | None = None  # (M, 3) in [0, 1], stage "color" only
    coarse_logit: Tensor | None = None  # (M,)
    coarse_occupancy: Tensor | None = None  # (M,)
    density: Tensor | None = None  # (M,) volume density >= 0 (iMAP*'s density rendering): the renderer
    # turns it into each sample's occupancy from the spacing of the samples, ``occupancy`` is then
    # for readers without samples (meshing)


class SceneRepresentation(Protocol):
    """What tracking, mapping and meshing use of a scene model: :class:`SceneModel` (NICE-SLAM)
    and ``imap.ImapModel`` (iMAP*'s single MLP, the paper's baseline) both provide it."""

    coarse_to_fine: bool
    """Mapping runs the mid, fine and colour stages (paper Sec. 3.3); False: the colour stage only."""
    frustum_levels: tuple[str, ...]
    """The grid levels frustum feature selection restricts (``mapping.frustum_selection``)."""

    @property
    def bound(self) -> Tensor: ...

    @property
    def device(self) -> torch.device: ...

    @property
    def observed_grid(self) -> FeatureGrid: ...

    @property
    def coarse_grid(self) -> FeatureGrid | None: ...

    def query(self, points: Tensor, stage: str, with_coarse: bool = False) -> QueryResult: ...

    def param_groups(self) -> dict[str, list[nn.Parameter]]: ...

    def requires_grad_(self, requires_grad: bool = True) -> "SceneRepresentation": ...


class SceneModel(nn.Module):
    """Grids + decoders over a scene ``bound`` (2, 3) (or (3, 2) per-axis [min, max])."""

    coarse_to_fine = True
    frustum_levels = ("middle", "fine", "color")

    def __init__(
        self,
        bound: Tensor,
        config: SceneConfig | None = None,
        decoders: dict[str, OccupancyDecoder] | None = None,
        generator: torch.Generator | None = None,
    ) -> None:
        """``decoders``: the pretrained ``{"coarse", "middle", "fine"}`` (see
        :func:`~nicepipe.pipeline.decoders.load_pretrained`); they are frozen in place. ``None``
        builds randomly initialised frozen decoders from ``generator`` (tests, the random-prior
        baseline). The colour decoder is always freshly initialised from ``generator``."""
        super().__init__()
        self.config = config or SceneConfig()
        cfg = self.config
        arch = cfg.architecture()
        self.grids = SceneGrids(
            check_bound(bound),
            coarse_voxel=cfg.coarse_voxel,
            middle_voxel=cfg.middle_voxel,
            fine_voxel=cfg.fine_voxel,
            color_voxel=cfg.color_voxel,
            channels=cfg.channels,
            coarse_bound_enlarge=cfg.coarse_bound_enlarge,
            bound_divisible=cfg.bound_divisible,
            init_std=cfg.init_std,
            generator=generator,
        )
        if decoders is None:
            decoders = {lvl: OccupancyDecoder(lvl, arch, generator) for lvl in OCCUPANCY_LEVELS}
        for lvl in OCCUPANCY_LEVELS:
            dec = decoders.get(lvl)
            if not isinstance(dec, OccupancyDecoder) or dec.level != lvl:
                raise NicepipeError(f"scene model needs an OccupancyDecoder for level {lvl!r}, got {type(dec).__name__}")
            if dec.arch != arch:
                raise NicepipeError(f"the {lvl!r} decoder has architecture {dec.arch.as_dict()}, the scene config implies {arch.as_dict()}")
            dec.requires_grad_(False)
        self.coarse_decoder = decoders["coarse"]
        self.middle_decoder = decoders["middle"]
        self.fine_decoder = decoders["fine"]
        self.color_decoder = ColorDecoder(arch, generator)

    @torch.no_grad()
    def start_in_free_space(self) -> None:
        """Shift the mid grid (``SceneConfig.free_space_init``) and the coarse grid
        (``coarse_start_logit``) by :func:`free_space_feature`; for the start of a run only: a
        model about to load a checkpoint does not need the fit."""
        if self.config.free_space_init:
            self.grids.middle.features += free_space_feature(self.middle_decoder, self.grids.bound, self.config.channels)
        if self.config.coarse_start_logit is not None:
            self.grids.coarse.features += free_space_feature(self.coarse_decoder, self.grids.coarse.bound, self.config.channels,
                                                             target=self.config.coarse_start_logit)

    @property
    def bound(self) -> Tensor:
        """The scene bound (2, 3) after rounding up to ``bound_divisible``; rays are cut to it."""
        return self.grids.bound

    @property
    def device(self) -> torch.device:
        return self.grids.middle.features.device

    @property
    def observed_grid(self) -> FeatureGrid:
        """The grid whose vertices record what mapping has observed (``observed.ObservedSpace``)."""
        return self.grids.middle

    @property
    def coarse_grid(self) -> FeatureGrid:
        """The coarse level, which predicts unobserved space (paper Sec. 3.1; meshing)."""
        return self.grids.coarse

    def query(self, points: Tensor, stage: str, with_coarse: bool = False) -> QueryResult:
        """Occupancy (and colour for "color") of world ``points`` (M, 3) at ``stage``."""
        if stage not in STAGES:
            raise ValueError(f"unknown stage {stage!r}; expected one of {STAGES}")
        levels = {"coarse": (), "middle": ("middle",), "fine": ("middle", "fine"), "color": ("middle", "fine", "color")}[stage]
        if stage == "coarse" or with_coarse:
            levels = ("coarse",) + levels
        feats = self.grids.interpolate(points, levels)
        coarse_logit = coarse_occ = None
        if "coarse" in feats:
            coarse_logit = self.coarse_decoder(None, feats["coarse"])
            coarse_occ = occupancy_from_logit(coarse_logit)
        if stage == "coarse":
            return QueryResult(coarse_logit, coarse_occ, None, coarse_logit, coarse_occ)

        point_decoders = [self.middle_decoder] + ([self.fine_decoder] if "fine" in feats else [])
        point_decoders += [self.color_decoder] if "color" in feats else []
        embedded = self._embed(points, point_decoders)
        logit = self.middle_decoder(points, feats["middle"], embedded[0])
        if "fine" in feats:
            mid = feats["middle"].detach() if self.config.detach_middle_in_fine else feats["middle"]
            logit = logit + self.fine_decoder(points, (mid, feats["fine"]), embedded[1])
        rgb = self.color_decoder(points, feats["color"], embedded[2]) if "color" in feats else None
        return QueryResult(logit, occupancy_from_logit(logit), rgb, coarse_logit, coarse_occ)

    @staticmethod
    def _embed(points: Tensor, decoders: list[nn.Module]) -> list[Tensor]:
        """The Fourier embeddings of several decoders: one (M, 3) x (3, k*93) product and one sin
        per group of equal ``requires_grad`` (so the frozen decoders' embeddings never need a
        backward pass unless the points carry a gradient, as in tracking). A decoder that does not
        read the point (the pretrained fine decoder: ``decoders.reads_points``) gets None."""
        mats = [d.embedding.B for d in decoders]
        used = [reads_points(d) for d in decoders]
        out: list[Tensor | None] = [None] * len(mats)
        for trainable in (False, True):
            idx = [i for i, b in enumerate(mats) if used[i] and b.requires_grad == trainable]
            if not idx:
                continue
            fused = torch.sin(points @ torch.cat([mats[i] for i in idx], dim=1))
            for i, part in zip(idx, fused.split([mats[i].shape[1] for i in idx], dim=1)):
                out[i] = part
        return out

    def requires_grad_(self, requires_grad: bool = True) -> "SceneModel":
        """Switch gradients of the trainable groups (:meth:`param_groups`) only: the pretrained
        occupancy decoders stay frozen, and a masked grid's frozen rows stay frozen. Tracking calls
        ``requires_grad_(False)`` (gradients go to the pose alone), mapping ``requires_grad_(True)``."""
        for params in self.param_groups().values():
            for p in params:
                p.requires_grad_(requires_grad)
        return self

    def param_groups(self) -> dict[str, list[nn.Parameter]]:
        """Named trainable parameters: the four grids (their frustum-selected rows when a mask is
        set) and the colour decoder. The occupancy decoders are frozen and never listed."""
        return {
            "coarse": self.grids.coarse.trainable_parameters(),
            "middle": self.grids.middle.trainable_parameters(),
            "fine": self.grids.fine.trainable_parameters(),
            "color": self.grids.color.trainable_parameters(),
            "color_decoder": list(self.color_decoder.parameters()),
        }


FREE_SPACE_LOGIT = -0.5


def free_space_feature(decoder: OccupancyDecoder, bound: Tensor, channels: int, *, target: float = FREE_SPACE_LOGIT,
                       steps: int = 60, n_points: int = 2048) -> Tensor:
    """(channels,) a constant feature for which ``decoder`` gives logit ``target`` at
    points spread over ``bound``: a least-squares fit with Adam from zero, on its own fixed seed
    (deterministic, and the run's random stream is untouched)."""
    g = torch.Generator().manual_seed(0)
    b = bound.detach().cpu().to(torch.float32)
    device = next(decoder.parameters()).device
    points = (b[0] + (b[1] - b[0]) * torch.rand(n_points, 3, generator=g)).to(device)
    feature = torch.zeros(channels, device=device, requires_grad=True)
    optimizer = torch.optim.Adam([feature], lr=0.05)
    with torch.enable_grad():
        embedded = None if decoder.embedding is None else decoder.embedding(points).detach()
        for _ in range(steps):
            logit = decoder(points, feature.expand(n_points, channels), embedded)
            loss = (logit - target).square().mean()
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
    return feature.detach().to(bound.device)
