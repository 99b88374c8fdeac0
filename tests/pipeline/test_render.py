"""Occupancy volume rendering against analytic scenes (plane, sphere, empty) with known depth.

Tolerances come from the sample spacing: with a step occupancy the ray terminates at the first
sample at or behind the surface, so the rendered depth overshoots the true depth by less than the
spacing of the samples there — (0.1 D) / 15 in the 16-sample band [0.95 D, 1.05 D] around a
sensor depth D, (far - near) / 31 for 32 stratified samples on a ray without depth.
"""

from __future__ import annotations

import math

import pytest
import torch

from nicepipe.camera import Camera, Rays, image_rays, rays_from_pixels
from nicepipe.pipeline.losses import color_l1, depth_l1, depth_var_weighted
from nicepipe.pipeline.render import (
    composite,
    occupancy_from_density,
    render_image,
    render_rays,
    render_rays_with_field,
    termination_weights,
)
from nicepipe.pipeline.sampling import SamplingConfig, bound_exit
from nicepipe.pipeline.scene import QueryResult, SceneConfig, SceneModel

CAMERA = Camera(16, 12, 10.0, 10.0, 7.5, 5.5)
BOUND = torch.tensor([[-4.0, -4.0, -1.0], [4.0, 4.0, 5.0]])
BAND_STEP = 0.1 / 15  # relative spacing of the 16 surface samples


def _field(occupancy_fn, rgb=None):
    def field(points: torch.Tensor) -> QueryResult:
        occ = occupancy_fn(points)
        colors = None if rgb is None else torch.tensor(rgb).expand(points.shape[0], 3)
        return QueryResult(occ, occ, colors)

    return field


def _camera_rays(depth: torch.Tensor | None = None) -> Rays:
    return image_rays(CAMERA, torch.eye(4), depth)


def test_termination_weights_and_composite_match_their_definitions():
    g = torch.Generator().manual_seed(0)
    occ = torch.rand(5, 7, generator=g)
    w = termination_weights(occ, eps=0.0)
    for r in range(5):
        for i in range(7):
            expected = occ[r, i] * math.prod(1 - occ[r, j].item() for j in range(i))
            assert abs(w[r, i].item() - expected) < 1e-6
    z = torch.sort(torch.rand(5, 7, generator=g), dim=1).values
    colors = torch.rand(5, 7, 3, generator=g)
    depth, var, color = composite(w, z, colors)
    assert torch.allclose(depth, (w * z).sum(1))
    assert torch.allclose(var, (w * (depth[:, None] - z) ** 2).sum(1))
    assert torch.allclose(color, (w[..., None] * colors).sum(1))
    assert composite(w, z)[2] is None


@pytest.mark.parametrize("sensor_factor", [1.0, 0.97, 1.03])
def test_plane_depth_within_the_surface_band_spacing(sensor_factor):
    plane = 2.5
    rays = _camera_rays(torch.full((CAMERA.height, CAMERA.width), plane * sensor_factor))
    out = render_rays_with_field(_field(lambda p: (p[:, 2] >= plane).float(), rgb=(0.2, 0.4, 0.6)), rays, BOUND)
    err = out.depth - plane
    assert (err >= -1e-5).all() and (err <= BAND_STEP * plane * sensor_factor + 1e-5).all()
    assert out.var.max() < 1e-4
    assert torch.allclose(out.weights.sum(1), torch.ones(len(rays)), atol=1e-5)
    assert torch.allclose(out.color, torch.tensor([0.2, 0.4, 0.6]).expand(len(rays), 3), atol=1e-5)


def test_density_becomes_occupancy_from_the_metric_sample_spacing():
    z = torch.tensor([[1.0, 1.5, 2.5, 3.0]])
    sigma = torch.tensor([[0.4, 2.0, 0.0, 1.0]])
    # a ray direction of length 2: each depth step is twice as long in metres
    occ = occupancy_from_density(sigma, z, torch.tensor([2.0]))
    expected = [1 - math.exp(-0.4 * 1.0), 1 - math.exp(-2.0 * 2.0), 0.0, 1.0]  # the last step is 1e10
    assert torch.allclose(occ[0], torch.tensor(expected), atol=1e-6)


def test_a_density_field_renders_a_plane_at_its_depth():
    """A wall of high density behind a plane renders as the step occupancy does; colour follows the
    same weights, and the field's densities come back for the free-space term."""
    plane = 2.5

    def field(points: torch.Tensor) -> QueryResult:
        density = torch.where(points[:, 2] >= plane, torch.tensor(1e4), torch.tensor(0.0))
        occ = 1.0 - torch.exp(-density * 0.05)
        return QueryResult(density, occ, torch.tensor([0.2, 0.4, 0.6]).expand(points.shape[0], 3), density=density)

    rays = _camera_rays(torch.full((CAMERA.height, CAMERA.width), plane))
    out = render_rays_with_field(field, rays, BOUND)
    err = out.depth - plane
    assert (err >= -1e-5).all() and (err <= BAND_STEP * plane + 1e-5).all()
    assert torch.allclose(out.weights.sum(1), torch.ones(len(rays)), atol=1e-5)
    assert out.density.shape == out.z_vals.shape and bool((out.density[out.z_vals < plane] == 0).all())
    assert torch.allclose(out.color, torch.tensor([0.2, 0.4, 0.6]).expand(len(rays), 3), atol=1e-5)
    # thin fog: a density of 0.5 / m over the 2.5 m in front absorbs only part of each ray
    fog = render_rays_with_field(lambda p: QueryResult(p[:, 0] * 0, p[:, 0] * 0, density=torch.full((len(p),), 0.5)),
                                 _camera_rays(), BOUND, occupied_outside=False)
    assert bool((fog.weights.sum(1) > 0.5).all()) and float(fog.depth.min()) > 0


def _sphere_truth(rays: Rays, centre: torch.Tensor, radius: float) -> torch.Tensor:
    """Smallest t with |o + t d - c| = r (0 where the ray misses)."""
    oc = rays.origins - centre
    a = (rays.directions**2).sum(1)
    b = 2 * (oc * rays.directions).sum(1)
    c = (oc**2).sum(1) - radius**2
    disc = b * b - 4 * a * c
    t = (-b - disc.clamp(min=0).sqrt()) / (2 * a)
    return torch.where(disc > 0, t, torch.zeros_like(t))


def test_sphere_depth_with_and_without_sensor_depth():
    centre, radius = torch.tensor([0.2, -0.1, 3.0]), 0.8
    inside = lambda p: ((p - centre).norm(dim=1) <= radius).float()  # noqa: E731
    bound = torch.tensor([[-4.0, -4.0, -1.0], [4.0, 4.0, 4.4]])
    rays = _camera_rays()
    truth = _sphere_truth(rays, centre, radius)
    hit = truth > 0
    assert 10 < hit.sum() < len(rays)  # some rays hit, some miss

    with_depth = Rays(rays.origins, rays.directions, rays.pixels, truth)
    out = render_rays_with_field(_field(inside), with_depth, bound)
    err = out.depth[hit] - truth[hit]
    assert (err >= -1e-5).all() and (err <= BAND_STEP * truth[hit] + 1e-5).all()
    # misses: the samples end at 1.2 x the largest depth, before the bound: nothing is hit
    assert out.depth[~hit].abs().max() < 1e-6 and out.weights[~hit].sum(1).max() < 1e-6

    out = render_rays_with_field(_field(inside), rays, bound)  # no depth: 32 stratified samples
    far = bound_exit(rays.origins, rays.directions, bound) + 0.01
    spacing = (far - 0.01) / 31
    err = out.depth[hit] - truth[hit]
    assert (err >= -1e-5).all() and (err <= spacing[hit] + 1e-5).all()
    # misses reach the bound, which counts as occupied: the ray ends at its last sample
    assert torch.allclose(out.depth[~hit], far[~hit], atol=1e-4)


def test_empty_scene():
    rays = _camera_rays(torch.full((CAMERA.height, CAMERA.width), 2.0))
    empty = _field(lambda p: torch.zeros(p.shape[0]), rgb=(1.0, 1.0, 1.0))
    out = render_rays_with_field(empty, rays, BOUND, occupied_outside=False)
    assert out.depth.abs().max() == 0 and out.var.abs().max() == 0 and out.color.abs().max() == 0
    no_depth = _camera_rays()
    out = render_rays_with_field(empty, no_depth, BOUND)
    far = bound_exit(no_depth.origins, no_depth.directions, BOUND) + 0.01
    assert torch.allclose(out.depth, far, atol=1e-4)
    assert torch.allclose(out.weights.sum(1), torch.ones(len(no_depth)))


def _room_scene(seed: int = 0) -> SceneModel:
    return SceneModel(torch.tensor([[-2.0, -1.5, -0.5], [2.0, 1.5, 3.5]]), SceneConfig(), generator=torch.Generator().manual_seed(seed))


def _batch(n: int, seed: int = 1) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    u = torch.randint(0, CAMERA.width, (n,), generator=g)
    v = torch.randint(0, CAMERA.height, (n,), generator=g)
    depth = torch.rand(n, generator=g) * 2.0 + 0.5
    depth[::7] = 0.0  # some pixels without depth
    rgb = torch.rand(n, 3, generator=g)
    return u, v, depth, rgb


def test_chunked_render_equals_unchunked():
    scene = _room_scene()
    u, v, depth, rgb = _batch(150)
    rays = rays_from_pixels(CAMERA, torch.eye(4), u, v, depth, rgb)
    full = render_rays(scene, rays, stage="color", with_coarse=True)
    chunked = render_rays(scene, rays, stage="color", with_coarse=True, chunk=32)
    for name in ("z_vals", "depth", "var", "color", "depth_coarse", "var_coarse", "weights", "weights_coarse"):
        assert torch.allclose(getattr(full, name), getattr(chunked, name), atol=1e-6), name
    g1, g2 = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    a = render_rays(scene, rays, stage="fine", perturb=True, generator=g1)
    b = render_rays(scene, rays, stage="fine", perturb=True, generator=g2, chunk=40)
    assert torch.allclose(a.depth, b.depth, atol=1e-6) and not torch.equal(a.z_vals, full.z_vals)
    assert a.color is None and a.depth_coarse is None


def _rotation(w: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula, differentiable in the rotation vector w (3,)."""
    theta = w.norm()
    k = w / theta
    K = torch.zeros(3, 3, dtype=w.dtype)
    K = K.index_put((torch.tensor([0, 0, 1, 1, 2, 2]), torch.tensor([1, 2, 0, 2, 0, 1])), torch.stack([-k[2], k[1], k[2], -k[0], -k[1], k[0]]))
    return torch.eye(3) + torch.sin(theta) * K + (1 - torch.cos(theta)) * K @ K


def test_gradients_reach_features_colour_decoder_and_pose():
    scene = _room_scene()
    u, v, depth, rgb = _batch(100)
    w = torch.tensor([0.02, -0.03, 0.01], requires_grad=True)
    t = torch.tensor([0.05, 0.0, -0.1], requires_grad=True)
    c2w = torch.cat([torch.cat([_rotation(w), t[:, None]], dim=1), torch.tensor([[0.0, 0.0, 0.0, 1.0]])])
    rays = rays_from_pixels(CAMERA, c2w, u, v, depth, rgb)
    out = render_rays(scene, rays, stage="color", with_coarse=True)
    loss = (
        depth_var_weighted(out.depth, out.var, depth)
        + depth_var_weighted(out.depth_coarse, out.var_coarse, depth)
        + 0.5 * color_l1(out.color, rgb)
        + depth_l1(out.depth, depth)
    )
    loss.backward()
    for p in (w, t):
        assert torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0
    for name in ("middle", "coarse", "color", "color_decoder"):
        grads = [p.grad for p in scene.param_groups()[name]]
        assert all(g is not None and torch.isfinite(g).all() for g in grads) and sum(g.abs().sum() for g in grads) > 0, name


def test_tracking_gradient_with_a_frozen_scene():
    scene = _room_scene()
    scene.requires_grad_(False)
    u, v, depth, rgb = _batch(60)
    t = torch.zeros(3, requires_grad=True)
    c2w = torch.eye(4) + torch.zeros(4, 4).index_put((torch.arange(3), torch.full((3,), 3)), t)
    rays = rays_from_pixels(CAMERA, c2w, u, v, depth, rgb)
    out = render_rays(scene, rays, stage="color")
    depth_l1(out.depth, depth).backward()
    assert torch.isfinite(t.grad).all() and t.grad.abs().sum() > 0
    assert all(p.grad is None for p in scene.parameters())


def test_render_image_matches_the_ray_render():
    scene = _room_scene()
    depth = torch.full((CAMERA.height, CAMERA.width), 1.5)
    image = render_image(scene, CAMERA, torch.eye(4), depth, chunk=50)
    assert image.depth.shape == (12, 16) and image.color.shape == (12, 16, 3) and image.var.shape == (12, 16)
    rays = image_rays(CAMERA, torch.eye(4), depth)
    ref = render_rays(scene, rays, stage="color")
    assert torch.allclose(image.depth.reshape(-1), ref.depth, atol=1e-6)
    assert not image.depth.requires_grad
    no_color = render_image(scene, CAMERA, torch.eye(4), stage="fine", sampling=SamplingConfig(n_stratified=16))
    assert no_color.color is None


def test_forward_and_backward_are_bit_identical_across_runs():
    u, v, depth, rgb = _batch(80)
    results = []
    for _ in range(2):
        scene = _room_scene(3)
        rays = rays_from_pixels(CAMERA, torch.eye(4), u, v, depth, rgb)
        out = render_rays(scene, rays, stage="color", with_coarse=True, perturb=True, generator=torch.Generator().manual_seed(9))
        (depth_l1(out.depth, depth) + depth_l1(out.depth_coarse, depth) + color_l1(out.color, rgb)).backward()
        results.append([out.depth.detach(), out.color.detach()] + [p.grad for ps in scene.param_groups().values() for p in ps])
    for a, b in zip(*results):
        assert torch.equal(a, b)


def test_bfloat16_fields_render_close_to_float32_and_composite_in_float32():
    """Autocast's bfloat16 products move a depth by about half a centimetre on the room scene;
    what comes back is float32, the coarse term's shared occupancy stays shared, gradients flow."""
    scene = _room_scene()
    u, v, depth, rgb = _batch(300)
    rays = rays_from_pixels(CAMERA, torch.eye(4), u, v, depth, rgb)
    full = render_rays(scene, rays, stage="color", with_coarse=True)
    half = render_rays(scene, rays, stage="color", with_coarse=True, precision="bfloat16")
    assert half.depth.dtype == half.weights.dtype == half.color.dtype == torch.float32
    assert float((half.depth - full.depth).abs().mean()) < 0.02 and float((half.color - full.color).abs().mean()) < 0.03
    again = render_rays(scene, rays, stage="color", with_coarse=True, precision="bfloat16")
    assert torch.equal(again.depth, half.depth)
    coarse = render_rays(scene, rays, stage="coarse", precision="bfloat16")
    assert coarse.weights_coarse is coarse.weights  # one occupancy: one set of weights
    scene.requires_grad_(True)
    (half.depth.sum() + half.color.sum()).backward()
    assert all(p.grad is None or torch.isfinite(p.grad).all() for p in scene.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in scene.parameters())
