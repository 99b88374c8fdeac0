"""Loss terms on hand-computed examples."""

from __future__ import annotations

import pytest
import torch

from nicepipe.errors import NicepipeError
from nicepipe.pipeline.losses import color_l1, depth_l1, depth_var_weighted, free_space_density, weighted_sum


def test_depth_l1_ignores_missing_depth():
    pred = torch.tensor([1.0, 2.0, 3.0, 4.0])
    target = torch.tensor([1.5, 0.0, 2.0, 4.0])
    assert depth_l1(pred, target).item() == pytest.approx((0.5 + 1.0 + 0.0) / 3)
    assert depth_l1(pred, target, reduction="sum").item() == pytest.approx(1.5)
    assert torch.allclose(depth_l1(pred, target, reduction="none"), torch.tensor([0.5, 0.0, 1.0, 0.0]))
    mask = torch.tensor([True, True, False, True])
    assert depth_l1(pred, target, mask).item() == pytest.approx(0.25)
    assert depth_l1(pred, torch.zeros(4)).item() == 0.0  # no depth at all: 0, not NaN


def test_variance_weighted_depth():
    pred = torch.tensor([1.0, 2.0, 3.0])
    var = torch.tensor([0.25, 4.0, 1.0])
    target = torch.tensor([2.0, 4.0, 0.0])
    assert depth_var_weighted(pred, var, target).item() == pytest.approx((1.0 / 0.5 + 2.0 / 2.0) / 2, rel=1e-6)
    var.requires_grad_(True)
    depth_var_weighted(pred, var, target).backward()
    assert var.grad[0] < 0 and var.grad[2] == 0  # more variance, less loss; invalid rays get none


def test_color_l1_sums_channels_and_averages_rays():
    pred = torch.tensor([[0.0, 0.5, 1.0], [0.2, 0.2, 0.2]])
    target = torch.tensor([[0.1, 0.5, 0.7], [0.2, 0.4, 0.2]])
    assert color_l1(pred, target).item() == pytest.approx((0.4 + 0.2) / 2)
    assert torch.allclose(color_l1(pred, target, reduction="none"), torch.tensor([0.4, 0.2]))
    assert color_l1(pred, target, torch.tensor([False, True])).item() == pytest.approx(0.2)


def test_weighted_sum_needs_every_weight():
    terms = {"depth": torch.tensor(2.0), "color": torch.tensor(1.0)}
    assert weighted_sum(terms, {"depth": 1.0, "color": 0.2}).item() == pytest.approx(2.2)
    with pytest.raises(NicepipeError, match="color"):
        weighted_sum(terms, {"depth": 1.0})
    with pytest.raises(ValueError, match="reduction"):
        depth_l1(torch.ones(2), torch.ones(2), reduction="max")


def test_free_space_density_counts_samples_well_in_front_of_the_depth():
    z = torch.tensor([[1.0, 1.6, 1.8, 2.0], [1.0, 1.6, 1.8, 2.0], [1.0, 1.6, 1.8, 2.0]])
    sigma = torch.tensor([[1.0, -2.0, 4.0, 8.0], [1.0, 1.0, 1.0, 1.0], [5.0, 5.0, 5.0, 5.0]])
    depth = torch.tensor([2.0, 1.5, 0.0])  # 0.85 D: 1.7 and 1.275; the third ray has no depth
    per_ray = free_space_density(sigma, z, depth, reduction="none")
    assert per_ray.tolist() == [3.0, 1.0, 0.0]  # |1| + |-2|; 1; nothing for a ray without depth
    assert float(free_space_density(sigma, z, depth)) == 2.0  # the mean over the two rays with depth
    assert float(free_space_density(sigma, z, depth, fraction=1.0, reduction="sum")) == 8.0  # 1+2+4, 1
