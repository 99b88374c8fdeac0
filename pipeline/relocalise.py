"""Finding the camera again after a frame loss: point-to-plane ICP of the new frame's depth
against the keyframes' depth, back-projected at their estimated poses.

After a gap the camera may have moved beyond the basin of the rendering loss (the paper's
100-frame loss; on the synthetic 8-frame gap, 12 cm and 5 degrees). Frame-to-frame odometry
against the last frame before the gap drifts by itself and lands in a pose that the map does
not agree with; registering to the keyframes puts the camera where the *map* says it is, in the
map's own frame, which is what the neural tracking then refines. Never sees ground truth.

Open3D downsamples the clouds and estimates the target normals; the Gauss-Newton steps are
nicepipe's own (scipy KD-tree, numpy sums), because Open3D's ``registration_icp`` sums its normal
equations over OpenMP threads in no fixed order: two runs differed in the last bits, which would
break lockstep mode's bit-for-bit reproducibility. Measured on the synthetic 8-frame gap with
ground-truth keyframes: 12.0 cm from the last pose -> 0.03 cm.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from nicepipe.o3d import open3d
from nicepipe.pipeline import poses
from nicepipe.pipeline.camera import Camera, backproject

# coarse to fine: (voxel for downsampling, largest correspondence distance), metres
SCALES = ((0.08, 0.30), (0.04, 0.12), (0.02, 0.05))
ICP_ITERATIONS = 30
CONVERGED = 1e-6  # step length (metres + radians) below which the iterations stop


@dataclass(frozen=True)
class Relocalisation:
    """The ICP result: the camera's c2w pose, the fraction of the frame's points (finest scale)
    with a keyframe point within the last correspondence distance, and their RMSE in metres."""

    c2w: np.ndarray
    fitness: float
    rmse: float


def relocalise(
    camera: Camera,
    depth: np.ndarray,
    start: np.ndarray,
    keyframes: list[tuple[np.ndarray, np.ndarray]],
    *,
    depth_max: float = 8.0,
) -> Relocalisation | None:
    """Pose of a camera with ``depth`` (H, W), starting from ``start`` (4, 4) c2w, registered to
    ``keyframes`` [(depth (H, W), c2w (4, 4)), ...]; None when either side has no valid depth."""
    o3d = open3d()

    def valid(d: np.ndarray) -> np.ndarray:
        d = np.nan_to_num(np.asarray(d, dtype=np.float64), nan=0.0)
        return np.where(d < depth_max, d, 0.0)

    source_points = backproject(camera, valid(depth))
    target_points = [backproject(camera, valid(d), np.asarray(c2w, dtype=np.float64)) for d, c2w in keyframes]
    target_points = [p for p in target_points if len(p)]
    if len(source_points) == 0 or not target_points:
        return None
    source_full = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(source_points))
    target_full = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.concatenate(target_points)))
    pose = np.array(start, dtype=np.float64)
    fitness = rmse = None
    for voxel, distance in SCALES:
        source = np.asarray(source_full.voxel_down_sample(voxel).points)
        target = target_full.voxel_down_sample(voxel)
        if len(source) < 10 or len(target.points) < 10:
            continue
        target.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3 * voxel, max_nn=30))
        pose, fitness, rmse = point_to_plane_icp(source, np.asarray(target.points), np.asarray(target.normals), pose, distance)
    if fitness is None:
        return None
    return Relocalisation(pose, fitness, rmse)


def point_to_plane_icp(
    source: np.ndarray, target: np.ndarray, normals: np.ndarray, c2w: np.ndarray, distance: float, iterations: int = ICP_ITERATIONS
) -> tuple[np.ndarray, float, float]:
    """Refine ``c2w`` so that camera points ``source`` (N, 3) lie on the planes of world points
    ``target`` (M, 3) with ``normals``; correspondences are nearest neighbours within
    ``distance``. Returns the pose, the inlier fraction and the inlier RMSE (point to point)."""
    tree = cKDTree(target)
    pose = np.array(c2w, dtype=np.float64)

    def matches(pose: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        world = source @ pose[:3, :3].T + pose[:3, 3]
        dist, idx = tree.query(world, distance_upper_bound=distance)
        ok = np.isfinite(dist)
        return world[ok], idx[ok], dist[ok]

    for _ in range(iterations):
        world, idx, _ = matches(pose)
        if len(idx) < 6:
            break
        n = normals[idx]
        residual = np.einsum("ij,ij->i", world - target[idx], n)
        # twist (v, omega) about the camera centre: d r / d v = n, d r / d omega = (p - c) x n
        jacobian = np.hstack([n, np.cross(world - pose[:3, 3], n)])
        step = np.linalg.lstsq(jacobian.T @ jacobian, -(jacobian.T @ residual), rcond=None)[0]
        pose = poses.apply_twist(pose, step)
        if np.linalg.norm(step) < CONVERGED:
            break
    _, idx, dist = matches(pose)
    fitness = len(idx) / max(len(source), 1)
    rmse = float(np.sqrt(np.mean(dist**2))) if len(dist) else float("inf")
    return pose, fitness, rmse
