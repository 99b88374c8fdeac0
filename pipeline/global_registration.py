"""Registration without a starting pose: FPFH feature matches and RANSAC over them.

Point-to-plane ICP from the last pose (``pipeline/relocalise.py``) only converges when the camera
moved less than about its largest correspondence distance during a frame loss. On synthetic
Co-Fusion rooms with frames 16-59 dropped (47-75 cm, 26-53 degrees) it found the pose in 2 of 8
rooms even against ground-truth keyframes, and in 2 of the 6 others it converged to a wrong pose
with a higher inlier fraction than the right one has (a box room matches itself turned by 90
degrees). Global registration proposes poses from local geometry instead, wherever the camera went.

Open3D computes the normals and FPFH descriptors (per point, so the same on every run). The
matching and the RANSAC loop are nicepipe's, in numpy with their own fixed seed: Open3D's
``registration_ransac_based_on_feature_matching`` draws its samples on TBB threads, and lockstep
mode needs the same pose from the same frames every time.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from nicepipe.o3d import open3d


@dataclass(frozen=True)
class GlobalSettings:
    """Scales in metres; the FPFH radius spans a few voxels so that a descriptor sees a corner or
    an object edge rather than one plane."""

    voxel: float = 0.05
    normal_radius: float = 0.12
    feature_radius: float = 0.25
    inlier_distance: float = 0.075
    """a correspondence is an inlier of a pose when its points end up this close"""
    hypotheses: int = 20_000
    batch: int = 2_000
    edge_similarity: float = 0.9
    """a sampled triple is kept when its three edge lengths agree to this ratio on both sides"""
    candidates: int = 5
    """distinct poses returned (20 cm or 10 degrees apart), most inliers first"""
    seed: int = 0


@dataclass(frozen=True)
class Candidate:
    """A pose (4, 4) mapping source points onto target points, and how many feature matches it
    explains."""

    pose: np.ndarray
    inliers: int
    matches: int


def oriented_cloud(points: np.ndarray, viewpoints: np.ndarray, settings: GlobalSettings):
    """Open3D cloud of ``points`` (N, 3) downsampled, with normals turned towards the nearest of
    ``viewpoints`` (K, 3): FPFH depends on the normals' signs, which must agree between the frame
    (seen from its own camera) and the keyframes (seen from theirs)."""
    o3d = open3d()
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    cloud = cloud.voxel_down_sample(settings.voxel)
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=settings.normal_radius, max_nn=30))
    pts, normals = np.asarray(cloud.points), np.asarray(cloud.normals)
    _, nearest = cKDTree(np.asarray(viewpoints, dtype=np.float64)).query(pts)
    towards = np.asarray(viewpoints, dtype=np.float64)[nearest] - pts
    flip = np.einsum("ij,ij->i", normals, towards) < 0
    normals[flip] *= -1
    cloud.normals = o3d.utility.Vector3dVector(normals)
    return cloud


def fpfh(cloud, settings: GlobalSettings) -> np.ndarray:
    """(N, 33) FPFH descriptors of an oriented cloud."""
    o3d = open3d()
    feature = o3d.pipelines.registration.compute_fpfh_feature(
        cloud, o3d.geometry.KDTreeSearchParamHybrid(radius=settings.feature_radius, max_nn=100)
    )
    return np.asarray(feature.data).T.copy()


def feature_matches(source_features: np.ndarray, target_features: np.ndarray) -> np.ndarray:
    """(M, 2) index pairs that are each other's nearest descriptor (mutual matches)."""
    _, forward = cKDTree(target_features).query(source_features)
    _, backward = cKDTree(source_features).query(target_features)
    mutual = backward[forward] == np.arange(len(source_features))
    return np.stack([np.flatnonzero(mutual), forward[mutual]], axis=1)


def rigid_fit(p: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares R (B, 3, 3), t (B, 3) with R p + t = q for point sets (B, K, 3) (Kabsch)."""
    pc, qc = p.mean(axis=1, keepdims=True), q.mean(axis=1, keepdims=True)
    h = np.einsum("bki,bkj->bij", p - pc, q - qc)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(np.einsum("bij,bjk->bik", u, vt)))
    fix = np.ones((len(p), 3))
    fix[:, 2] = d
    r = np.einsum("bji,bj,bkj->bik", vt, fix, u)
    t = qc[:, 0] - np.einsum("bij,bj->bi", r, pc[:, 0])
    return r, t


def ransac(source: np.ndarray, target: np.ndarray, matches: np.ndarray, settings: GlobalSettings) -> list[Candidate]:
    """Up to ``settings.candidates`` distinct poses, most inliers first, each refitted on its
    inliers: the best by inlier count is not always the right one (a symmetric room), so the
    caller weighs a few."""
    if len(matches) < 3:
        return []
    p, q = source[matches[:, 0]], target[matches[:, 1]]
    rng = np.random.default_rng(settings.seed)
    pool: list[tuple[int, int, np.ndarray, np.ndarray]] = []  # (-count, order, R, t)
    for _ in range(max(1, settings.hypotheses // settings.batch)):
        triples = rng.integers(0, len(matches), size=(settings.batch, 3))
        a, b = p[triples], q[triples]
        ea = np.linalg.norm(a - np.roll(a, 1, axis=1), axis=2)
        eb = np.linalg.norm(b - np.roll(b, 1, axis=1), axis=2)
        ratio = np.minimum(ea, eb) / np.maximum(np.maximum(ea, eb), 1e-9)
        keep = (ratio >= settings.edge_similarity).all(axis=1) & (ea.min(axis=1) > 2 * settings.voxel)
        if not keep.any():
            continue
        r, t = rigid_fit(a[keep], b[keep])
        moved = np.einsum("bij,mj->bmi", r, p) + t[:, None, :]
        counts = (np.linalg.norm(moved - q[None], axis=2) < settings.inlier_distance).sum(axis=1)
        for i in np.argsort(-counts, kind="stable")[: 4 * settings.candidates]:
            pool.append((-int(counts[i]), len(pool), r[i], t[i]))
    pool.sort(key=lambda h: (h[0], h[1]))
    chosen: list[Candidate] = []
    for neg_count, _, r, t in pool:
        if -neg_count < 3 or len(chosen) == settings.candidates:
            break
        inliers = np.linalg.norm(p @ r.T + t - q, axis=1) < settings.inlier_distance
        r2, t2 = rigid_fit(p[inliers][None], q[inliers][None])
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = r2[0], t2[0]
        if all(not _same_pose(pose, c.pose) for c in chosen):
            chosen.append(Candidate(pose, -neg_count, len(matches)))
    return chosen


def _same_pose(a: np.ndarray, b: np.ndarray, metres: float = 0.2, degrees: float = 10.0) -> bool:
    rel = a[:3, :3].T @ b[:3, :3]
    angle = np.degrees(np.arccos(np.clip((np.trace(rel) - 1) / 2, -1.0, 1.0)))
    return bool(np.linalg.norm(a[:3, 3] - b[:3, 3]) < metres and angle < degrees)


def register(
    source_points: np.ndarray,
    target_points: np.ndarray,
    target_viewpoints: np.ndarray,
    settings: GlobalSettings = GlobalSettings(),
) -> list[Candidate]:
    """Poses (4, 4) that map camera-frame ``source_points`` onto world ``target_points`` (seen
    from ``target_viewpoints``, the keyframes' camera centres), by RANSAC over mutual FPFH
    matches, most inliers first; empty when too few points or matches."""
    source = oriented_cloud(source_points, np.zeros((1, 3)), settings)
    target = oriented_cloud(target_points, target_viewpoints, settings)
    if len(source.points) < 10 or len(target.points) < 10:
        return []
    matches = feature_matches(fpfh(source, settings), fpfh(target, settings))
    return ransac(np.asarray(source.points), np.asarray(target.points), matches, settings)
