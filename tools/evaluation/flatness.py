"""Flatness of the reconstruction where the ground truth is a plane (docs/evaluation.md).

A grid-based map meshes a flat wall as lumps and stair-steps at the grid's scale, which accuracy
and completion average away; this metric measures only that spread about each true plane.

Definition. The planes are the ground truth's facets (adjacent coplanar faces, or one face) of
at least ``min_area`` m²; plane ``p`` has unit normal ``n_p`` and offset ``c_p`` (area-weighted
over its faces). A reconstruction sample ``x`` belongs to ``p`` when its nearest point on the
ground-truth surface lies on a face of ``p`` and within ``band`` m of ``x``; its signed distance
is ``d = n_p . x - c_p``. With ``m_p`` the mean ``d`` of plane ``p``'s samples,
``flatness_cm = 100 * sqrt(sum_p sum_(x in p) (d - m_p)^2 / N)`` over all ``N`` such samples:
an RMS about each plane's own mean offset, so a plane reconstructed exactly but shifted (what
accuracy measures) reads 0. Lower is better.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from nicepipe.o3d import open3d

MIN_PLANE_AREA = 1.0  # m²: walls, floors, table tops; not the small faces of furniture


@dataclass(frozen=True)
class GroundTruthPlane:
    """One planar region of the ground truth: the faces it holds, its area (m²), and the plane
    ``normal . x = offset`` fitted to them."""

    faces: np.ndarray
    area: float
    normal: np.ndarray
    offset: float


def ground_truth_planes(mesh: trimesh.Trimesh, min_area: float = MIN_PLANE_AREA) -> list[GroundTruthPlane]:
    """The planar regions of ``mesh`` of at least ``min_area`` m², largest first: trimesh's
    facets (on a copy with coincident vertices merged, so that a triangle soup still connects)
    and single faces that large on their own."""
    merged = trimesh.Trimesh(np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64), process=False)
    merged.merge_vertices()
    areas = merged.area_faces
    normals = merged.face_normals
    centroids = merged.triangles_center
    groups = [np.asarray(f, dtype=np.int64) for f in merged.facets]
    in_facet = np.zeros(len(merged.faces), dtype=bool)
    for faces in groups:
        in_facet[faces] = True
    groups += [np.array([f]) for f in np.nonzero(~in_facet & (areas >= min_area))[0]]
    planes = []
    for faces in groups:
        area = float(areas[faces].sum())
        if area < min_area:
            continue
        normal = (areas[faces, None] * normals[faces]).sum(axis=0)
        normal /= np.linalg.norm(normal)
        offset = float(np.sum(areas[faces] * (centroids[faces] @ normal)) / area)
        planes.append(GroundTruthPlane(np.sort(faces), area, normal, offset))
    planes.sort(key=lambda p: (-p.area, int(p.faces[0])))
    return planes


def nearest_surface_points(mesh: trimesh.Trimesh, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The nearest point (N, 3) on ``mesh``'s surface to each of ``points`` (N, 3) and the face
    (N,) it lies on (Open3D's ``RaycastingScene``, single precision)."""
    o3d = open3d()
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(np.ascontiguousarray(mesh.vertices, dtype=np.float32)),
        o3d.core.Tensor(np.ascontiguousarray(mesh.faces, dtype=np.uint32)),
    )
    out = scene.compute_closest_points(o3d.core.Tensor(np.ascontiguousarray(points, dtype=np.float32)))
    return out["points"].numpy().astype(np.float64), out["primitive_ids"].numpy().astype(np.int64)


def flatness(
    rec_points: np.ndarray,
    gt_mesh: trimesh.Trimesh,
    *,
    band: float = 0.05,
    min_area: float = MIN_PLANE_AREA,
) -> dict:
    """``flatness_cm`` of reconstruction samples ``rec_points`` (N, 3) against the planes of
    ``gt_mesh`` (module docstring), with ``flatness_planes`` (planes holding a sample) and
    ``flatness_points``; where nothing can be measured, ``flatness_cm`` is None and
    ``flatness_unavailable`` says why."""
    rec_points = np.asarray(rec_points, dtype=np.float64)
    out: dict = {"flatness_cm": None, "flatness_planes": 0, "flatness_points": 0}
    planes = ground_truth_planes(gt_mesh, min_area)
    if not planes:
        out["flatness_unavailable"] = f"the ground-truth mesh has no planar region of at least {min_area:g} m²"
        return out
    plane, _, residual = plane_residuals(rec_points, gt_mesh, planes, band)
    if not len(plane):
        out["flatness_unavailable"] = (f"no reconstruction sample lies within {100 * band:g} cm of the ground truth's "
                                       f"{len(planes)} planar regions of at least {min_area:g} m²")
        return out
    out["flatness_cm"] = 100.0 * float(np.sqrt(np.mean(residual ** 2)))
    out["flatness_planes"] = int(np.count_nonzero(np.bincount(plane, minlength=len(planes))))
    out["flatness_points"] = int(len(residual))
    return out


def plane_residuals(
    rec_points: np.ndarray, gt_mesh: trimesh.Trimesh, planes: list[GroundTruthPlane], band: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The samples of ``rec_points`` (N, 3) that belong to one of ``planes`` (module docstring):
    the index of their plane in ``planes`` (K,), the samples (K, 3) and their signed distances
    about their plane's mean (K,), what ``flatness_cm`` pools."""
    plane_of_face = np.full(len(gt_mesh.faces), -1, dtype=np.int64)
    for i, plane in enumerate(planes):
        plane_of_face[plane.faces] = i
    nearest, face = nearest_surface_points(gt_mesh, rec_points)
    plane = plane_of_face[face]
    keep = (plane >= 0) & (np.linalg.norm(rec_points - nearest, axis=1) <= band)
    plane, x = plane[keep], rec_points[keep]
    normals = np.stack([p.normal for p in planes])
    offsets = np.array([p.offset for p in planes])
    d = np.einsum("ij,ij->i", x, normals[plane]) - offsets[plane]
    counts = np.bincount(plane, minlength=len(planes))
    means = np.bincount(plane, weights=d, minlength=len(planes)) / np.maximum(counts, 1)
    return plane, x, d - means[plane]
