"""The scene bound when the scene config has none: derived from the data, without ground truth.

NICE-SLAM's grids are dense over a hand-set bound. For sequences without one (own recordings,
unknown scenes) nicepipe runs a quick Open3D RGB-D odometry pre-pass over every ``stride``-th
frame, chains it from the first frame's pose, back-projects a subsample of each visited frame's
depth, and takes the 0.5-99.5 percentile box of those points, grown to hold the camera centres,
plus a margin. (A camera outside the bound sees free space up to the box, see ``render``, but its
near samples clamp to the border features, so the bound holds the cameras.) Ground-truth poses
are never used (the same run is possible on a sequence without them). Geometry outside the
bound clamps to the grid border, so a slightly small bound degrades gracefully.
"""

from __future__ import annotations

import logging

import numpy as np

from nicepipe.datasets.store import Sequence
from nicepipe.errors import NicepipeError
from nicepipe.pipeline.camera import backproject
from nicepipe.pipeline.odometry import RGBDOdometry

log = logging.getLogger(__name__)


def estimate_bound(
    seq: Sequence,
    first_pose: np.ndarray,
    frames: list[int] | range,
    *,
    margin: float,
    stride: int = 5,
    depth_max: float = 8.0,
    points_per_frame: int = 4000,
) -> tuple[np.ndarray, dict]:
    """(2, 3) bound [min, max] and a small report (frames used, odometry failures)."""
    cam = seq.camera
    odometry = RGBDOdometry(cam, depth_max)
    visit = list(frames)[::stride]
    if visit[-1] != frames[-1]:
        visit.append(frames[-1])
    rng = np.random.default_rng(0)
    pose = np.array(first_pose, dtype=np.float64)
    clouds = []
    centres = []
    failures = 0
    prev = None
    for i in visit:
        cur = odometry.image(seq.rgb(i), seq.depth(i))
        if prev is not None:
            trans = odometry.relative(cur, prev[1])
            if trans is not None:
                pose = prev[0] @ trans  # trans maps points of `cur` into the camera frame of `prev`
            else:
                failures += 1
                pose = prev[0]
        centres.append(pose[:3, 3].copy())
        depth = seq.depth(i)
        depth = np.where(depth < depth_max, depth, 0.0)
        pts = backproject(cam, depth, pose)
        if len(pts):
            clouds.append(pts[rng.choice(len(pts), size=min(points_per_frame, len(pts)), replace=False)])
        prev = (pose, cur)
    if not clouds:
        raise NicepipeError(f"cannot derive a scene bound for {seq.path}: no frame has valid depth; set `bound` in the config")
    pts = np.concatenate(clouds)
    centres = np.asarray(centres)
    lo = np.minimum(np.percentile(pts, 0.5, axis=0), centres.min(axis=0)) - margin
    hi = np.maximum(np.percentile(pts, 99.5, axis=0), centres.max(axis=0)) + margin
    if failures:
        log.warning("bound pre-pass: RGB-D odometry failed on %d of %d frame pairs", failures, len(visit) - 1)
    return np.stack([lo, hi]), {"frames_used": len(visit), "odometry_failures": failures, "points": int(len(pts))}
