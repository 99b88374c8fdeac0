"""Named re-rendering loss terms of NICE-SLAM (paper Sec. 3.3, Eqs. 8-12).

* ``depth_l1``: L_g = |D − D̂| over pixels with a depth measurement (mapping, per level).
* ``depth_var_weighted``: |D − D̂| / sqrt(D̂_var) (tracking's L_g_var, per level).
* ``color_l1``: L_p = ||I − Î||₁ per pixel, the sum of the three channel errors.
* ``free_space_density``: Σ |σ_i| over the samples well in front of the measured depth, for a
  field that renders a volume density (iMAP*'s mapping, as NICE-SLAM's reference iMAP*).

Each term returns per-ray values with ``reduction="none"`` (tracking needs them to drop pixels
whose loss exceeds 10x the median: dynamic objects), else their mean over the valid rays (the
paper's "mean over pixels"; default) or their sum (the reference code sums, so its learning rates
were tuned for sums). :func:`weighted_sum` combines named terms with named multipliers.
"""

from __future__ import annotations

from typing import Literal

import torch
from torch import Tensor

from nicepipe.errors import NicepipeError

Reduction = Literal["mean", "sum", "none"]


def _reduce(per_ray: Tensor, valid: Tensor | None, reduction: Reduction) -> Tensor:
    if reduction == "none":
        return per_ray if valid is None else torch.where(valid, per_ray, torch.zeros_like(per_ray))
    values = per_ray if valid is None else per_ray[valid]
    if reduction == "sum":
        return values.sum()
    if reduction == "mean":
        # an empty selection gives 0 (not NaN), so a batch without depth does not poison the step
        return values.sum() / max(values.numel(), 1)
    raise ValueError(f"unknown reduction {reduction!r}")


def depth_mask(target: Tensor, mask: Tensor | None = None) -> Tensor:
    """Rays (N,) with a depth measurement (> 0), and within ``mask`` when given."""
    valid = target > 0
    return valid if mask is None else valid & mask


def depth_l1(pred: Tensor, target: Tensor, mask: Tensor | None = None, reduction: Reduction = "mean") -> Tensor:
    """|D − D̂| for ``pred``, ``target`` (N,) over rays with target > 0 (and ``mask``)."""
    return _reduce((target - pred).abs(), depth_mask(target, mask), reduction)


def depth_var_weighted(
    pred: Tensor, var: Tensor, target: Tensor, mask: Tensor | None = None, reduction: Reduction = "mean", eps: float = 1e-10
) -> Tensor:
    """|D − D̂| / sqrt(D̂_var + eps) (paper Eq. 11): uncertain rays (large variance) weigh less."""
    return _reduce((target - pred).abs() / torch.sqrt(var + eps), depth_mask(target, mask), reduction)


def color_l1(pred: Tensor, target: Tensor, mask: Tensor | None = None, reduction: Reduction = "mean") -> Tensor:
    """||I − Î||₁ per ray for colours (N, 3); all rays count unless ``mask`` (N,) says otherwise.
    Which rays come in is the caller's choice: mapping and tracking draw pixels with depth only
    (``pipeline/pixels.py``), so colour is supervised where depth is (the reference code's
    mapping draws from every pixel)."""
    return _reduce((target - pred).abs().sum(dim=-1), mask, reduction)


def free_space_density(
    density: Tensor, z_vals: Tensor, target: Tensor, fraction: float = 0.85, reduction: Reduction = "mean"
) -> Tensor:
    """Per ray, Σ |σ_i| over the samples (N, S) nearer than ``fraction`` x the measured depth
    ``target`` (N,), over rays with a depth: density where the sensor saw through is penalised."""
    in_front = z_vals < fraction * target[:, None]
    per_ray = torch.where(in_front, density.abs(), torch.zeros_like(density)).sum(dim=1)
    return _reduce(per_ray, depth_mask(target), reduction)


def weighted_sum(terms: dict[str, Tensor], weights: dict[str, float]) -> Tensor:
    """Σ weights[name] · terms[name]; every term needs a weight (no silent defaults)."""
    missing = sorted(set(terms) - set(weights))
    if missing:
        raise NicepipeError(f"loss weights missing for term(s) {', '.join(missing)}")
    if not terms:
        raise ValueError("weighted_sum: no loss terms")
    return sum(float(weights[name]) * value for name, value in terms.items())
