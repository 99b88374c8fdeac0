"""The feature-space balance regulariser of the coarse decoder.

The coarse decoder reads the interpolated feature alone, and a fresh coarse grid starts near zero
(N(0, 0.01²)) and is moved by Adam. Measured over 64 random zero-bias coarse decoders
(docs/DECODER_PRIOR_LOG.md, session 16): how fast such a grid fits in 200 steps follows the
fraction of feature space the decoder calls occupied, sigma(10 f(phi)) over isotropic Gaussian
features phi (correlation 0.64 over the 64; a random decoder is positively homogeneous, so the
fraction is the same at every feature scale). Decoders that call less than about a fifth of
feature space occupied are the slow ones (0.866-0.898 IoU; those above 0.3 average 0.902), and
negating a decoder's output moves it between the two groups, both ways. Training on rooms, where
about nine in ten labelled points are empty, drives the coarse decoder's feature space towards
empty: the shipped decoder calls 23 % occupied at feature scale 1 and none at 0.01.

So this term holds the occupied fraction of isotropic features at a few scales near ``target``:
``weight * sum_s (mean sigma(10 f(s z)) - target)²`` with z ~ N(0, I), fresh draws every step
from a seeded generator. It involves the decoder only, not the data, and is added to the
encoder phase's and the grid-fitting phase's losses of the level it is set for. Measured
(docs/DECODER_PRIOR_LOG.md, session 16): over run seeds 0-2 it lifts the coarse decoder's
200-step IoU on ``decoders eval``'s rooms by 0.013-0.020, to 0.895-0.898 (random decoders
average 0.898), and by 0.012-0.024 on eight other rooms (experiment script); not past the
protocol's baseline draw (0.905), and SLAM is not better with it, so alone it is ``pretrain
--recipe balanced-coarse``; the default recipe's coarse level carries it together with the
orthogonality term (:mod:`~nicepipe.decoder_pretrain.orthogonality`, since session 24).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from nicepipe.pipeline.decoders import OCCUPANCY_SCALE, OccupancyDecoder


@dataclass(frozen=True)
class BalanceSettings:
    """The feature-space balance regulariser of one level's decoder."""

    weight: float = 10.0
    """Weight of the term in the loss."""
    target: float = 0.6
    """Occupied fraction of isotropic features asked for (random zero-bias decoders: 0.05-1.0,
    the fast ones above about 0.3)."""
    scales: tuple[float, ...] = (0.1, 1.0)
    """Standard deviations of the isotropic features the fraction is taken at."""
    samples: int = 4096
    """Features drawn per scale and step."""

    def __post_init__(self) -> None:
        if not (self.weight >= 0 and 0 < self.target < 1 and self.scales and min(self.scales) > 0 and self.samples > 0):
            raise ValueError(f"invalid balance settings {self}")


def occupied_fraction(decoder: OccupancyDecoder, scale: float, samples: int, generator: torch.Generator) -> Tensor:
    """Mean occupancy sigma(10 f(scale z)) over ``samples`` isotropic features z ~ N(0, I)
    (differentiable in the decoder's weights)."""
    dim = decoder.arch.input_features(decoder.level)
    device = next(decoder.parameters()).device
    z = torch.randn(samples, dim, generator=generator).to(device) * scale
    return torch.sigmoid(OCCUPANCY_SCALE * decoder(None, z)).mean()


def balance_penalty(decoder: OccupancyDecoder, settings: BalanceSettings, generator: torch.Generator) -> Tensor:
    """``weight * sum over scales of (occupied fraction - target)²``."""
    terms = [(occupied_fraction(decoder, s, settings.samples, generator) - settings.target) ** 2 for s in settings.scales]
    return settings.weight * torch.stack(terms).sum()
