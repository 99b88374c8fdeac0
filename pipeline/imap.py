"""iMAP*: iMAP's single-MLP scene representation (Sucar et al., ICCV 2021), as NICE-SLAM compares
with it (paper Sec. 4, "iMAP*"), behind the query surface of :class:`~nicepipe.pipeline.scene.SceneModel`.

One MLP maps a world point to occupancy and colour: a learnable Gaussian positional embedding
sin(p B), B ~ N(0, 25²) of 93 features (optimised with the network), 4 hidden ReLU layers of
256 with the embedding concatenated again after the second, an occupancy head and a colour head.
The head's output x is read as iMAP's volume density σ = softplus(x), each sample's occupancy
following from its spacing, or (``render: occupancy``) as an occupancy o = sigmoid(x) rendered as
NICE renders its own; tracking, mapping, losses and meshing are the same code for both models and
only the representation differs (docs/configuration.md, "iMAP*"). Nothing is pretrained.
The model has no grids: the mid grid's lattice it keeps is geometry only, for the observed space
(``observed.ObservedSpace``) that mapping marks and meshing reads.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor, nn

from nicepipe.errors import NicepipeError
from nicepipe.pipeline.decoders import GaussianFourierEmbedding
from nicepipe.pipeline.grids import FeatureGrid, check_bound, divisible_bound
from nicepipe.pipeline.scene import STAGES, QueryResult, SceneConfig


@dataclass(frozen=True)
class ImapConfig:
    """The iMAP MLP (Sucar et al. 2021, Sec. 3.1, "Implicit Scene Neural Network"); read with ``model: imap``."""

    hidden_size: int = 256
    """Width of each hidden layer (iMAP: 256)."""
    hidden_layers: int = 4
    """Hidden ReLU layers (iMAP: 4)."""
    fourier_features: int = 93
    """Size of the Gaussian positional embedding sin(p B) (93, as NICE-SLAM's own embedding)."""
    fourier_scale: float = 25.0
    """Standard deviation of B at initialisation (iMAP's sigma, 25, as NICE-SLAM's)."""
    embedding_skip: int | None = 2
    """The embedding is concatenated again to the output of this hidden layer (iMAP: the second);
    None: no skip, as NICE-SLAM's reference iMAP* network (``skips=[]``)."""
    render: Literal["occupancy", "density"] = "density"
    """``density``: σ = softplus(x), the sample occupancy 1 − exp(−σ δ) from the spacing δ of the ray's
    samples (iMAP, Sec. 3.2), with mapping's free-space term (``mapping.free_space_weight``);
    ``occupancy``: o = sigmoid(x), rendered as NICE's occupancies"""
    density_activation: Literal["softplus", "relu"] = "softplus"
    """``render: density``: σ = softplus(x) or relu(x) (the reference iMAP*'s). A relu density
    whose output falls below 0 everywhere has no gradient left: on synthetic rooms 1-3 (20 frames,
    160x120, test preset) the first mapping call emptied the field that way and it never came back"""
    density_step: float = 0.16
    """``render: density``: the spacing δ (m, a fine voxel) at which meshing and the mesh level read
    σ as an occupancy 1 − exp(−σ δ). The automatic level follows any monotone reading, so δ only
    moves the surface where the level is clipped (below 1e-4 or above 0.95, ``iso_level``)"""

    def __post_init__(self) -> None:
        for name in ("hidden_size", "hidden_layers", "fourier_features"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise NicepipeError(f"imap.{name} must be a positive integer, got {value!r}")
        if not self.density_step > 0:
            raise NicepipeError(f"imap.density_step must be positive, got {self.density_step!r}")
        if not self.fourier_scale > 0:
            raise NicepipeError(f"imap.fourier_scale must be positive, got {self.fourier_scale!r}")
        skip = self.embedding_skip
        if skip is not None and not 1 <= skip < self.hidden_layers:
            raise NicepipeError(f"imap.embedding_skip must be null or 1..{self.hidden_layers - 1} (below imap.hidden_layers), got {skip!r}")


def _init_dense(layer: nn.Linear, gain: float, generator: torch.Generator | None) -> None:
    """Xavier-uniform weights and zero bias (the reference code's ``DenseLayer``, ReLU gain for
    the hidden layers, 1 for the heads), drawn from the run's generator."""
    nn.init.xavier_uniform_(layer.weight, gain=gain, generator=generator)
    nn.init.zeros_(layer.bias)


class ImapModel(nn.Module):
    """iMAP*'s scene over ``bound`` (2, 3): one MLP, every parameter trained at run time.

    The capabilities mapping and meshing ask a scene for (the same names as on ``SceneModel``):
    no coarse-to-fine stages, no grid levels for frustum selection, no coarse grid to predict
    unobserved space from; the observed space lives on the mid grid's lattice."""

    coarse_to_fine = False
    """Mapping optimises everything in every iteration (iMAP: geometry and colour together)."""
    frustum_levels: tuple[str, ...] = ()
    """A single MLP is updated globally: nothing for frustum feature selection to restrict."""
    coarse_grid = None
    """No coarse level: meshing leaves unobserved space empty rather than predicting it."""

    def __init__(self, bound: Tensor, config: ImapConfig, scene: SceneConfig, generator: torch.Generator | None = None) -> None:
        """``scene`` gives the bound's rounding and the observed-space lattice (its mid voxel),
        so an iMAP* run cuts rays to the same bound and marks observation as a NICE run does."""
        super().__init__()
        self.config = config
        b = divisible_bound(check_bound(bound), scene.bound_divisible if scene.bound_divisible is not None else scene.middle_voxel)
        self.register_buffer("bound", b)
        # vertex geometry for the observed space; its one-channel zero table is never read or trained
        self.observed_grid = FeatureGrid(b, scene.middle_voxel, channels=1, init="zero")
        self.observed_grid.requires_grad_(False)
        h, e = config.hidden_size, config.fourier_features
        self.embedding = GaussianFourierEmbedding(e, config.fourier_scale, generator)
        widths = [e] + [h + e if i == config.embedding_skip else h for i in range(1, config.hidden_layers)]
        self.layers = nn.ModuleList(nn.Linear(n, h) for n in widths)
        self.occupancy_head = nn.Linear(h, 1)
        self.color_head = nn.Linear(h, 3)
        for layer in self.layers:
            _init_dense(layer, nn.init.calculate_gain("relu"), generator)
        _init_dense(self.occupancy_head, 1.0, generator)
        _init_dense(self.color_head, 1.0, generator)

    @property
    def device(self) -> torch.device:
        return self.bound.device

    def _hidden(self, points: Tensor) -> Tensor:
        """(M, 3) -> (M, hidden_size): the shared trunk both heads read."""
        embedded = self.embedding(points)
        h = embedded
        for i, layer in enumerate(self.layers):
            if i == self.config.embedding_skip:
                h = torch.cat([embedded, h], dim=1)
            h = torch.relu(layer(h))
        return h

    def query(self, points: Tensor, stage: str, with_coarse: bool = False) -> QueryResult:
        """Density softplus(logit) (or relu), or occupancy sigmoid(logit), and colour for "color", of
        world ``points`` (M, 3). Every stage reads the one MLP; with no coarse level ``with_coarse``
        adds nothing, so rendering adds no coarse depth term and tracking renders the MLP everywhere.

        Not NICE's sigmoid(10 x): the fresh MLP's output is about 1 over the whole bound, which
        that reads as solid, and a first mapping call can then empty it past the sigmoid's slope."""
        if stage not in STAGES:
            raise ValueError(f"unknown stage {stage!r}; expected one of {STAGES}")
        h = self._hidden(points)
        logit = self.occupancy_head(h).squeeze(-1)
        density = None
        if self.config.render == "density":
            density = torch.relu(logit) if self.config.density_activation == "relu" else nn.functional.softplus(logit)
            occupancy = 1.0 - torch.exp(-density * self.config.density_step)
        else:
            occupancy = torch.sigmoid(logit)
        if stage == "coarse":
            return QueryResult(logit, occupancy, None, logit, occupancy, density=density)
        rgb = torch.sigmoid(self.color_head(h)) if stage == "color" else None
        return QueryResult(logit, occupancy, rgb, density=density)

    def param_groups(self) -> dict[str, list[nn.Parameter]]:
        """One group, ``mlp``: the embedding's B, the hidden layers and both heads (iMAP
        optimises them together, at ``mapping.lr_imap``)."""
        modules = [self.embedding, self.layers, self.occupancy_head, self.color_head]
        return {"mlp": [p for m in modules for p in m.parameters()]}

    def requires_grad_(self, requires_grad: bool = True) -> "ImapModel":
        """Switch the MLP's gradients (tracking: off, mapping: on); the lattice stays frozen."""
        for params in self.param_groups().values():
            for p in params:
                p.requires_grad_(requires_grad)
        return self
