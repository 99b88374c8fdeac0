"""The orthogonality regulariser of the coarse decoder's hidden layers.

A fresh coarse grid is fitted through the frozen coarse decoder by Adam for 200 steps in
``decoders eval``'s short budget, and how far it gets depends on the decoder's shape, not its
scale (a zero-bias ReLU decoder is positively homogeneous). Measured (docs/DECODER_PRIOR_LOG.md,
session 21): random coarse decoders whose hidden layers have orthonormal rows (at Xavier's
length) fit faster than Xavier-uniform ones, 8 draws each on 4 training-pool rooms never trained
on 0.888 against 0.878, and on ``decoders eval``'s rooms 0.908 against 0.898 (64 Xavier draws);
a decoder linear in the feature is far slower (0.59 and 0.72 on two of those rooms): the
decoder's nonlinearity places the boundaries inside a 2 m voxel. Training on occupancy loses the
orthogonality (an orthogonal start alone ends at 0.894, penalty 0.034); this term keeps it:
``weight * sum over hidden layers of mean((W Wᵀ / mean(diag(W Wᵀ)) - I)²)``, zero for rows that
are orthogonal and of one length, whatever that length, so it constrains the conditioning and
leaves the scale to the data. Added after the balance term to the encoder and grid-fitting
phases' losses of the coarse level (the default recipe's since session 24): run seeds 0 / 1 / 2
give 0.9069 / 0.9086 / 0.9071 on ``decoders eval``'s rooms, above the protocol's random baseline
(0.9050) and balanced-coarse alone (0.8979 / 0.8983 / 0.8952).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from nicepipe.pipeline.decoders import OccupancyDecoder


@dataclass(frozen=True)
class OrthogonalitySettings:
    """The orthogonality regulariser of one level's decoder."""

    weight: float = 10.0
    """Weight of the term in the loss (random Xavier layers give about 0.03 per layer unweighted)."""

    def __post_init__(self) -> None:
        if not self.weight >= 0:
            raise ValueError(f"invalid orthogonality settings {self}")


def hidden_weights(decoder: OccupancyDecoder) -> list[Tensor]:
    """The weight matrices of the decoder's hidden layers (not its output layer), in order."""
    return [layer.weight for layer in decoder.net.layers]


def orthogonality_penalty(decoder: OccupancyDecoder) -> Tensor:
    """Sum over the hidden layers of the mean squared deviation of the rows' normalised Gram matrix
    from the identity (unweighted; differentiable in the weights)."""
    total: Tensor | float = 0.0
    for w in hidden_weights(decoder):
        gram = w @ w.T
        gram = gram / (torch.diagonal(gram).mean() + 1e-12)
        total = total + ((gram - torch.eye(gram.shape[0], device=gram.device)) ** 2).mean()
    return total  # type: ignore[return-value]
