"""Marching cubes on a scene's occupancy (``tools/meshing/meshing.py``), on analytic fields: where the
vertices lie, which way the faces point, how many grid planes the bound gets, the second
surface behind a wall that the observed hull removes, the surface the hull's own facets make
where a camera looked through them, and the level read from sensor depth (``tools/meshing/iso_level.py``)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from nicepipe.camera import Camera, backproject
from nicepipe.errors import NicepipeError
from nicepipe.pipeline.scene import QueryResult, SceneModel
from nicepipe.tools.meshing.iso_level import DENSITY_FLOOR, LEVEL_RANGE, MIN_POINTS, PAPER_LEVEL, describe_level, parse_level, sensor_depth_level
from nicepipe.tools.meshing.meshing import MeshSettings, extract_mesh, occupancy_volume
from nicepipe.tools.meshing.observed_hull import hull_of_points, hull_of_run_points, looked_through

CENTRE = torch.tensor([0.1, -0.2, 0.05])
RADIUS = 0.5


def analytic_scene(bound: list[list[float]], logit_of) -> SceneModel:  # noqa: ANN001 - points (M, 3) -> logit (M,)
    """A scene whose every stage answers occupancy sigmoid(100 logit) of the points, grey."""
    scene = SceneModel(torch.tensor(bound, dtype=torch.float32), generator=torch.Generator().manual_seed(0))

    def query(points, stage, with_coarse=False):  # noqa: ANN001, ANN202
        logit = logit_of(points)
        occupancy = torch.sigmoid(100 * logit)
        rgb = torch.full((len(points), 3), 0.5) if stage == "color" else None
        return QueryResult(logit, occupancy, rgb, logit if with_coarse else None, occupancy if with_coarse else None)

    scene.query = query
    return scene


def sphere_scene(bound: list[list[float]]) -> SceneModel:
    """A solid sphere (occupancy 1 inside)."""
    return analytic_scene(bound, lambda points: RADIUS - (points - CENTRE).norm(dim=1))


def test_sphere_mesh_lies_on_the_surface_and_its_normals_point_out_of_the_material():
    mesh = extract_mesh(sphere_scene([[-1, -1, -1], [1, 1, 1]]), None, MeshSettings(resolution=48, level=0.5))
    v = np.asarray(mesh.vertices)
    n = np.asarray(mesh.vertex_normals)
    radius = np.linalg.norm(v - CENTRE.numpy(), axis=1)
    spacing = 2.0 / 47
    assert abs(radius.mean() - RADIUS) < 0.05 * spacing and radius.std() < 0.2 * spacing
    # scikit-image's own winding faces into the higher occupancy; every normal must point outwards
    assert np.all(((v - CENTRE.numpy()) * n).sum(axis=1) > 0)


def test_the_longest_side_gets_exactly_resolution_planes():
    """A 0.32 m-divisible float32 bound whose extent / spacing rounds to 30.999999: the plane at
    the upper bound used to be dropped."""
    bound = [[-2.0, -2.0, -2.0], [0.24000000953674316, -1.3600000143051147, -1.3600000143051147]]
    volume, origin, spacing, _, _ = occupancy_volume(sphere_scene(bound), None, MeshSettings(resolution=32))
    assert volume.shape[0] == 32
    assert origin[0] + spacing * (volume.shape[0] - 1) == pytest.approx(np.float32(bound[1][0]), abs=1e-6)


def test_a_zero_voxel_size_is_an_error_not_the_default_resolution():
    with pytest.raises(NicepipeError, match="mesh voxel size must be positive, got 0"):
        occupancy_volume(sphere_scene([[-1, -1, -1], [1, 1, 1]]), None, MeshSettings(voxel_size=0.0))


def test_the_hull_removes_the_second_surface_behind_a_wall():
    """A wall seen from x < 1: solid for 1 <= x <= 1.4 and free again behind it, as the free-space
    start leaves the field past the band mapping trains."""
    bound = [[0.0, -1.0, -1.0], [2.0, 1.0, 1.0]]
    rng = np.random.default_rng(3)
    seen = np.c_[np.full(400, 1.0), rng.uniform(-0.9, 0.9, (400, 2))]  # the wall's front, from a camera at x = 0
    hull = hull_of_points(np.concatenate([seen, [[0.0, 0.0, 0.0]]]), n_frames=1)
    settings = MeshSettings(resolution=41, level=0.5)

    def slab(points: torch.Tensor) -> torch.Tensor:
        return torch.minimum(points[:, 0] - 1.0, 1.4 - points[:, 0])

    plain = np.asarray(extract_mesh(analytic_scene(bound, slab), None, settings).vertices)
    cleaned = np.asarray(extract_mesh(analytic_scene(bound, slab), None, settings, hull).vertices)
    assert np.abs(plain[:, 0] - 1.4).min() < 0.03  # without the hull: the back of the slab
    assert np.abs(cleaned[:, 0] - 1.4).min() > 0.3 and np.abs(cleaned[:, 0] - 1.0).min() < 0.03


def test_the_hull_facets_a_camera_looked_through_make_no_surface_but_the_hidden_ones_stay():
    """An open scene, as TUM's desk: a camera 1.6 m above a floor (solid below z = 0.2) looks
    down, and its depth has a band of pixels without measurement at the border (as real sensors
    leave; where the depth reaches the image's edge, the hull's facet runs along it and about
    half its vertices fall just outside the image, so they stay). The hull of the camera centre and the measured floor is a pyramid whose sides, solid
    outside and free inside, would be surface in the air; the camera looked through them. What
    lies behind the measured floor is hidden, not looked through, so a hull facet there (the
    stand-in for a wall no camera saw) would stay."""
    bound = [[-1.2, -1.2, 0.0], [1.2, 1.2, 2.0]]
    camera = Camera(64, 48, 40.0, 40.0, 31.5, 23.5)
    c2w = np.eye(4)
    c2w[:3, :3] = np.diag([1.0, -1.0, -1.0])  # the optical axis points down (-z)
    c2w[:3, 3] = [0.0, 0.0, 1.8]
    depth = np.full((camera.height, camera.width), 1.6)
    depth[:5], depth[-5:], depth[:, :6], depth[:, -6:] = 0.0, 0.0, 0.0, 0.0  # a border without depth
    poses = c2w[None]
    hull = hull_of_run_points(poses, backproject(camera, depth, c2w), frames=1)
    scene = analytic_scene(bound, lambda points: 0.2 - points[:, 2])
    settings = MeshSettings(resolution=61, level=0.5)
    through = lambda points: looked_through(points, camera, poses, lambda i: depth)  # noqa: E731

    plain = np.asarray(extract_mesh(scene, None, settings, hull).vertices)
    cleaned = np.asarray(extract_mesh(scene, None, settings, hull, through).vertices)
    floor = lambda v: (np.abs(v[:, 2] - 0.2) < 0.02).sum()  # noqa: E731
    assert (plain[:, 2] > 0.3).sum() > 1000  # the pyramid's sides
    # gone but for a few vertices (2 % here: faces with one vertex that no pixel shows stay)
    assert (cleaned[:, 2] > 0.3).sum() < 0.05 * (plain[:, 2] > 0.3).sum()
    assert floor(cleaned) == floor(plain) > 1000

    # a point hidden behind what its pixel measured is not looked through; one in front is, and
    # one on a pixel without depth is
    below = np.array([[0.0, 0.0, 0.1], [0.0, 0.0, 0.19], [0.0, 0.0, 1.0]])
    assert looked_through(below, camera, poses, lambda i: depth).tolist() == [False, False, True]
    in_band = np.array([[0.0, 1.6 * (23.5 - 1.0) / 40.0, 0.2 + 1e-3]])  # on row 1 of the image, no depth
    assert looked_through(in_band, camera, poses, lambda i: depth).tolist() == [True]


def soft_wall(bound: list[list[float]], half_at: float, at_sensor: float) -> SceneModel:
    """A wall filling x >= ``half_at`` whose occupancy rises slowly along x, from ``at_sensor``
    at x = 1 (where the sensor depth puts the surface) to 0.5 at ``half_at``: the soft field
    whose 0.5 crossing lies behind the measured surface."""
    slope = float(np.log(1.0 / at_sensor - 1.0)) / (100.0 * (half_at - 1.0))  # sigmoid(100 slope (1 - half_at)) = at_sensor
    return analytic_scene(bound, lambda points: slope * (points[:, 0] - half_at))


def test_the_sensor_depth_level_puts_a_soft_surface_at_the_measured_depth():
    bound = [[0.0, -1.0, -1.0], [2.0, 1.0, 1.0]]
    scene = soft_wall(bound, half_at=1.04, at_sensor=0.2)
    rng = np.random.default_rng(0)
    measured = np.c_[np.full(500, 1.0), rng.uniform(-0.9, 0.9, (500, 2))]
    iso = sensor_depth_level(scene, None, measured)
    assert iso.source == "sensor depth" and iso.points == 500 and iso.level == pytest.approx(0.2, abs=1e-4)
    settings = MeshSettings(resolution=101)  # 2 cm between grid planes
    x_auto = np.asarray(extract_mesh(scene, None, MeshSettings(resolution=101, level=iso.level)).vertices)[:, 0]
    x_paper = np.asarray(extract_mesh(scene, None, MeshSettings(resolution=101, level=PAPER_LEVEL)).vertices)[:, 0]
    assert np.abs(x_auto - 1.0).max() < 2e-3 and np.abs(x_paper - 1.04).max() < 2e-3
    with pytest.raises(NicepipeError, match="needs a run's sensor depth"):
        extract_mesh(scene, None, settings)  # "auto" cannot be resolved without the run


def test_the_sensor_depth_level_reads_only_mapped_points_and_is_bounded():
    bound = [[0.0, -1.0, -1.0], [2.0, 1.0, 1.0]]
    rng = np.random.default_rng(1)
    measured = np.c_[np.full(300, 1.0), rng.uniform(-0.9, 0.9, (300, 2))]
    outside = measured + [5.0, 0.0, 0.0]  # beyond the bound: never read
    iso = sensor_depth_level(soft_wall(bound, 1.04, 0.3), None, np.concatenate([measured, outside]))
    assert iso.points == 300 and iso.level == pytest.approx(0.3, abs=1e-4)
    empty = analytic_scene(bound, lambda points: torch.full((len(points),), -1.0))  # occupancy sigmoid(-100) everywhere
    assert sensor_depth_level(empty, None, measured).level == LEVEL_RANGE[0]
    few = sensor_depth_level(soft_wall(bound, 1.04, 0.3), None, measured[: MIN_POINTS - 1])
    assert few.level == PAPER_LEVEL and "only 99 sensor-depth points" in few.note


def density_wall(bound: list[list[float]], sigma_at_sensor: float, step: float = 0.16) -> SceneModel:
    """iMAP*'s reading: a density that grows tenfold every 2 cm past x = 1 (``sigma_at_sensor`` / m
    there), answered as the occupancy 1 - exp(-sigma step) with the density beside it."""
    scene = SceneModel(torch.tensor(bound, dtype=torch.float32), generator=torch.Generator().manual_seed(0))

    def query(points, stage, with_coarse=False):  # noqa: ANN001, ANN202
        sigma = sigma_at_sensor * torch.pow(10.0, (points[:, 0] - 1.0) / 0.02)
        occupancy = 1.0 - torch.exp(-sigma * step)
        rgb = torch.full((len(points), 3), 0.5) if stage == "color" else None
        return QueryResult(sigma, occupancy, rgb, density=sigma)

    scene.query = query
    return scene


def test_a_density_field_is_meshed_at_its_own_sensor_depth_level_below_the_occupancy_clip():
    """A fog-like density (occupancy 0.003 at the measured depth) gets that level, not 0.05, which
    would put its surface 2.4 cm behind the measured points; an occupancy field keeps the clip."""
    bound = [[0.0, -1.0, -1.0], [2.0, 1.0, 1.0]]
    rng = np.random.default_rng(2)
    measured = np.c_[np.full(400, 1.0), rng.uniform(-0.9, 0.9, (400, 2))]
    scene = density_wall(bound, sigma_at_sensor=0.02)
    iso = sensor_depth_level(scene, None, measured)
    assert iso.level == pytest.approx(1 - np.exp(-0.02 * 0.16), rel=1e-3) and iso.level < LEVEL_RANGE[0]
    assert iso.density_quartiles[1] == pytest.approx(0.02, rel=1e-4)
    summary = iso.summary()
    assert summary["density_quartiles"][1] == pytest.approx(0.02, abs=1e-4) and "density 0.02 / m" in describe_level(summary)
    x = np.asarray(extract_mesh(scene, None, MeshSettings(resolution=201, level=iso.level)).vertices)[:, 0]
    x_clipped = np.asarray(extract_mesh(scene, None, MeshSettings(resolution=201, level=LEVEL_RANGE[0])).vertices)[:, 0]
    assert np.abs(x - 1.0).max() < 3e-3 and x_clipped.min() > 1.02  # 1 cm grid planes, linear between them
    assert sensor_depth_level(density_wall(bound, 1e-6), None, measured).level == DENSITY_FLOOR
    assert "density_quartiles" not in sensor_depth_level(soft_wall(bound, 1.04, 0.01), None, measured).summary()
    assert sensor_depth_level(soft_wall(bound, 1.04, 0.01), None, measured).level == LEVEL_RANGE[0]


def test_mesh_level_parsing():
    assert parse_level("auto") == "auto" and parse_level("AUTO") == "auto" and parse_level("0.3") == 0.3
    for bad, message in (("1", "strictly between 0 and 1, got 1"), ("0", "strictly between 0 and 1, got 0"), ("half", "'auto' or a number")):
        with pytest.raises(NicepipeError, match=message):
            parse_level(bad)
