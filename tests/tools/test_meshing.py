"""Marching cubes on a scene's occupancy (``tools/meshing.py``), on an analytic sphere field:
where the vertices lie, which way the faces point, and how many grid planes the bound gets."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from nicepipe.errors import NicepipeError
from nicepipe.pipeline.scene import QueryResult, SceneModel
from nicepipe.tools.meshing import MeshSettings, extract_mesh, occupancy_volume

CENTRE = torch.tensor([0.1, -0.2, 0.05])
RADIUS = 0.5


def sphere_scene(bound: list[list[float]]) -> SceneModel:
    """A scene whose every stage answers a solid sphere (occupancy 1 inside), grey."""
    scene = SceneModel(torch.tensor(bound, dtype=torch.float32), generator=torch.Generator().manual_seed(0))

    def query(points, stage, with_coarse=False):  # noqa: ANN001, ANN202
        logit = RADIUS - (points - CENTRE).norm(dim=1)
        occupancy = torch.sigmoid(100 * logit)
        rgb = torch.full((len(points), 3), 0.5) if stage == "color" else None
        return QueryResult(logit, occupancy, rgb, logit if with_coarse else None, occupancy if with_coarse else None)

    scene.query = query
    return scene


def test_sphere_mesh_lies_on_the_surface_and_its_normals_point_out_of_the_material():
    mesh = extract_mesh(sphere_scene([[-1, -1, -1], [1, 1, 1]]), None, MeshSettings(resolution=48))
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
    volume, origin, spacing, _ = occupancy_volume(sphere_scene(bound), None, MeshSettings(resolution=32))
    assert volume.shape[0] == 32
    assert origin[0] + spacing * (volume.shape[0] - 1) == pytest.approx(np.float32(bound[1][0]), abs=1e-6)


def test_a_zero_voxel_size_is_an_error_not_the_default_resolution():
    with pytest.raises(NicepipeError, match="mesh voxel size must be positive, got 0"):
        occupancy_volume(sphere_scene([[-1, -1, -1], [1, 1, 1]]), None, MeshSettings(voxel_size=0.0))
