"""Occupancy volume rendering (paper Sec. 3.2, Eqs. 6-7): occupancies -> termination weights -> depth,
depth variance and colour.

With occupancy probabilities o_i at sorted distances d_i along a ray, the ray terminates at
sample i with weight w_i = o_i ∏_{j<i} (1 − o_j); then D̂ = Σ w_i d_i, Î = Σ w_i c_i and
D̂_var = Σ w_i (D̂ − d_i)². Weights are not normalised (as in the paper and reference code), so a
ray through empty space renders depth 0; by default points outside the scene bound count as
occupied (reference code: logit 100 there), so such a ray ends where it leaves the bound.

A field may give a volume density σ_i instead (iMAP*, ``imap.render: density``): each sample's
occupancy is then o_i = 1 − exp(−σ_i δ_i) with δ_i the distance to the next sample (iMAP Sec. 3.2),
and the same weights follow.

``precision="bfloat16"`` evaluates the field under autocast (its matrix products in bfloat16 on a
CPU with AVX-512 BF16 or a GPU) and composites in float32 (docs/performance.md, section Precision).

The renderer takes any field — a callable from points (M, 3) to a
:class:`~nicepipe.pipeline.scene.QueryResult` — so tests can render analytic scenes;
:func:`render_rays` wraps a :class:`~nicepipe.pipeline.scene.SceneModel`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, fields, replace
from typing import Literal

import torch
from torch import Tensor

from nicepipe.camera import Camera, Rays, image_rays
from nicepipe.pipeline.sampling import SamplingConfig, bound_entry_exit, sample_depths
from nicepipe.pipeline.scene import QueryResult, SceneModel

Field = Callable[[Tensor], QueryResult]
"""points (M, 3) -> QueryResult with occupancy (M,), optionally rgb (M, 3) and coarse_occupancy (M,)."""

Precision = Literal["float32", "bfloat16"]
"""the field's arithmetic: float32, or its products in bfloat16 under autocast"""


@dataclass
class RenderOutput:
    """Per-ray renders of N rays with S samples each. ``depth``/``var``/``weights`` are the
    requested stage's; the ``*_coarse`` ones come from the coarse level when it was evaluated
    (stage "coarse", where they equal the main ones, or ``with_coarse``)."""

    z_vals: Tensor  # (N, S) sample distances
    depth: Tensor  # (N,)
    var: Tensor  # (N,)
    weights: Tensor  # (N, S)
    color: Tensor | None = None  # (N, 3), stage "color"
    depth_coarse: Tensor | None = None  # (N,)
    var_coarse: Tensor | None = None  # (N,)
    weights_coarse: Tensor | None = None  # (N, S)
    density: Tensor | None = None  # (N, S) the field's volume density, when it renders one


@dataclass
class ImageRender:
    """A rendered view: depth and variance (H, W), colour (H, W, 3) or None."""

    depth: Tensor
    var: Tensor
    color: Tensor | None


def termination_weights(occupancy: Tensor, eps: float = 1e-10) -> Tensor:
    """w_i = o_i ∏_{j<i} (1 − o_j + eps) for occupancies (N, S) along sorted samples.

    ``eps`` keeps the product (and its gradient) away from exact zeros after a saturated sample
    (reference code uses 1e-10).
    """
    ones = torch.ones_like(occupancy[:, :1])
    transmittance = torch.cumprod(torch.cat([ones, 1.0 - occupancy + eps], dim=1), dim=1)[:, :-1]
    return occupancy * transmittance


def occupancy_from_density(density: Tensor, z_vals: Tensor, ray_lengths: Tensor) -> Tensor:
    """o_i = 1 − exp(−σ_i δ_i) for densities (N, S) at sorted depths ``z_vals`` (N, S): δ_i is the
    metric distance to the next sample (depth step times the ray direction's length (N,)); the
    last sample's δ is 1e10, so a ray absorbed nowhere else ends there (as NeRF's renderer)."""
    steps = z_vals[:, 1:] - z_vals[:, :-1]
    steps = torch.cat([steps, torch.full_like(z_vals[:, :1], 1e10)], dim=1) * ray_lengths[:, None]
    return 1.0 - torch.exp(-density * steps)


def composite(weights: Tensor, z_vals: Tensor, colors: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor | None]:
    """Depth (N,), depth variance (N,) and colour (N, 3) (None without ``colors`` (N, S, 3))."""
    depth = (weights * z_vals).sum(dim=1)
    var = (weights * (z_vals - depth[:, None]).square()).sum(dim=1)
    color = None if colors is None else (weights[..., None] * colors).sum(dim=1)
    return depth, var, color


def _outside_bound(rays: Rays, z_vals: Tensor, points: Tensor, bound: Tensor) -> tuple[Tensor, Tensor]:
    """(N * S,) masks of the sample ``points`` (N * S, 3) outside ``bound``: before the ray enters
    the box (free space: a camera outside the bound must not see a wall at its lens) and after it
    has left (occupied, so every ray terminates)."""
    with torch.no_grad():
        b = bound.to(points)
        outside = ((points < b[0]) | (points > b[1])).any(dim=-1).reshape(z_vals.shape)
        entry, _ = bound_entry_exit(rays.origins.detach(), rays.directions.detach(), b)
        before = outside & (z_vals <= entry[:, None])
        return before.reshape(-1), (outside & ~before).reshape(-1)


def _query(field: Field, points: Tensor, precision: Precision) -> QueryResult:
    """``field(points)``, under bfloat16 autocast if asked, its outputs back in float32 (a tensor
    shared by two outputs stays shared: the renderer reuses the weights of identical occupancies)."""
    if precision == "float32":
        return field(points)
    with torch.autocast(device_type=points.device.type, dtype=torch.bfloat16):
        q = field(points)
    converted: dict[int, Tensor] = {}
    values = {}
    for f in fields(q):
        value = getattr(q, f.name)
        if value is not None:
            value = converted.setdefault(id(value), value.float())
        values[f.name] = value
    return replace(q, **values)


def _render_chunk(field: Field, rays: Rays, z_vals: Tensor, occupied_outside: Tensor | None, precision: Precision) -> RenderOutput:
    n, s = z_vals.shape
    points = (rays.origins[:, None, :] + rays.directions[:, None, :] * z_vals[..., None]).reshape(-1, 3)
    q = _query(field, points, precision)
    masks = None if occupied_outside is None else _outside_bound(rays, z_vals, points.detach(), occupied_outside)

    def weights_of(occ: Tensor) -> Tensor:
        if masks is not None:
            before, beyond = masks
            occ = torch.where(beyond, torch.ones_like(occ), torch.where(before, torch.zeros_like(occ), occ))
        return termination_weights(occ.reshape(n, s))

    density = None if q.density is None else q.density.reshape(n, s)
    if density is None:
        occupancy = q.occupancy
    else:
        occupancy = occupancy_from_density(density, z_vals, rays.directions.norm(dim=-1)).reshape(-1)
    w = weights_of(occupancy)
    colors = None if q.rgb is None else q.rgb.reshape(n, s, 3)
    depth, var, color = composite(w, z_vals, colors)
    out = RenderOutput(z_vals, depth, var, w, color, density=density)
    if q.coarse_occupancy is not None:
        wc = w if q.coarse_occupancy is q.occupancy else weights_of(q.coarse_occupancy)
        out.depth_coarse, out.var_coarse, _ = composite(wc, z_vals)
        out.weights_coarse = wc
    return out


def _cat(parts: list[RenderOutput]) -> RenderOutput:
    if len(parts) == 1:
        return parts[0]
    fields = {}
    for name in RenderOutput.__dataclass_fields__:
        values = [getattr(p, name) for p in parts]
        fields[name] = None if values[0] is None else torch.cat(values, dim=0)
    return RenderOutput(**fields)


def render_rays_with_field(
    field: Field,
    rays: Rays,
    bound: Tensor,
    *,
    sampling: SamplingConfig = SamplingConfig(),
    perturb: bool = False,
    generator: torch.Generator | None = None,
    chunk: int | None = None,
    occupied_outside: bool = True,
    precision: Precision = "float32",
) -> RenderOutput:
    """Render ``rays`` through ``field`` inside ``bound`` (2, 3).

    The whole batch is sampled first (the far bound depends on the batch's largest depth), then
    evaluated ``chunk`` rays at a time (None: all at once), so a chunked render equals the
    unchunked one while memory stays bounded.
    """
    z_vals = sample_depths(rays, bound, sampling, perturb=perturb, generator=generator)
    outside = bound if occupied_outside else None
    n = len(rays)
    if n == 0 or chunk is None or chunk >= n:
        return _render_chunk(field, rays, z_vals, outside, precision)
    step = max(1, int(chunk))
    parts = [_render_chunk(field, rays[i : i + step], z_vals[i : i + step], outside, precision) for i in range(0, n, step)]
    return _cat(parts)


def render_rays(
    scene: SceneModel,
    rays: Rays,
    *,
    stage: str,
    with_coarse: bool = False,
    sampling: SamplingConfig = SamplingConfig(),
    perturb: bool = False,
    generator: torch.Generator | None = None,
    chunk: int | None = None,
    occupied_outside: bool = True,
    precision: Precision = "float32",
) -> RenderOutput:
    """Render ``rays`` through ``scene`` at ``stage`` ("coarse", "middle", "fine", "color");
    ``with_coarse`` also renders the coarse level on the same samples (tracking's and bundle
    adjustment's L_g^c). Differentiable in the scene parameters and in the rays (the pose)."""
    return render_rays_with_field(
        lambda points: scene.query(points, stage, with_coarse=with_coarse),
        rays,
        scene.bound,
        sampling=sampling,
        perturb=perturb,
        generator=generator,
        chunk=chunk,
        occupied_outside=occupied_outside,
        precision=precision,
    )


@torch.no_grad()
def render_image(
    scene: SceneModel,
    camera: Camera,
    c2w: Tensor,
    depth: Tensor | None = None,
    *,
    stage: str = "color",
    sampling: SamplingConfig = SamplingConfig(),
    chunk: int = 4096,
    occupied_outside: bool = True,
) -> ImageRender:
    """Render a whole view of ``camera`` at ``c2w`` (4, 4) in bounded memory (no gradients).

    ``depth`` (H, W) guides the samples as in mapping (sensor depth); without it every ray gets
    ``sampling.n_stratified`` samples up to where it leaves the bound.
    """
    device = scene.device
    c2w = torch.as_tensor(c2w, dtype=torch.float32, device=device)
    d = None if depth is None else torch.as_tensor(depth, dtype=torch.float32, device=device)
    rays = image_rays(camera, c2w, d)
    out = render_rays(scene, rays, stage=stage, sampling=sampling, chunk=chunk, occupied_outside=occupied_outside)
    h, w = camera.height, camera.width
    color = None if out.color is None else out.color.reshape(h, w, 3)
    return ImageRender(out.depth.reshape(h, w), out.var.reshape(h, w), color)
