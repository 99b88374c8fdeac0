"""The scene bound when the scene config has none: derived from the data, without ground truth.

NICE-SLAM's grids are dense over a hand-set bound. For sequences without one (own recordings,
unknown scenes) nicepipe runs a quick Open3D RGB-D odometry pre-pass over every ``stride``-th
frame, chains it from the first frame's pose, back-projects a subsample of each visited frame's
depth, and takes the 0.5-99.5 percentile box of those points, grown to hold the camera centres,
plus a margin. (A camera outside the bound sees free space up to the box, see ``render``, but its
near samples clamp to the border features, so the bound holds the cameras.) Ground-truth poses
are never used (the same run is possible on a sequence without them). Geometry outside the
bound clamps to the grid border, so a slightly small bound degrades gracefully.

Across a frame loss (a timestamp gap) odometry between two frames 47-75 cm and 26-53 degrees apart
returns a wrong motion without failing, and the bound then misses what the camera sees after the
gap: on a synthetic Co-Fusion room with frames 16-59 dropped only 52 % of the first frame after
the gap lay inside it, and tracking, though relocalised to 1.9 cm, was lost two frames later. So the
first frame after each gap is visited too and placed by the relocalisation tracking uses
(``pipeline/relocalise.py``) against the frames visited before it.
"""

from __future__ import annotations

import logging

import numpy as np

from nicepipe.datasets.store import Sequence
from nicepipe.errors import NicepipeError
from nicepipe.pipeline.camera import backproject
from nicepipe.pipeline.odometry import RGBDOdometry
from nicepipe.pipeline.relocalise import relocalise

log = logging.getLogger(__name__)

BOUND_QUANTUM = 0.01  # metres


def estimate_bound(
    seq: Sequence,
    first_pose: np.ndarray,
    frames: list[int] | range,
    *,
    margin: float,
    stride: int = 5,
    depth_max: float = 8.0,
    points_per_frame: int = 4000,
    gap_seconds: float | None = None,
    min_fitness: float = 0.3,
    max_contradiction: float = 0.05,
) -> tuple[np.ndarray, dict]:
    """(2, 3) bound [min, max] and a small report (frames used, odometry failures, frames placed
    by relocalisation after a gap longer than ``gap_seconds``; None: no gap handling). The
    relocalised pose is taken on the terms tracking takes it (``tracking.gap_min_fitness`` and
    ``gap_max_contradiction``), else odometry's."""
    cam = seq.camera
    odometry = RGBDOdometry(cam, depth_max)
    frames = list(frames)
    stamps = np.asarray(seq.timestamps, dtype=np.float64)[frames]
    after_gap = set() if gap_seconds is None else {frames[j] for j in np.flatnonzero(np.diff(stamps) > gap_seconds) + 1}
    position = {f: k for k, f in enumerate(frames)}
    visit = sorted(set(frames[::stride]) | {frames[-1]} | after_gap, key=position.__getitem__)
    rng = np.random.default_rng(0)
    pose = np.array(first_pose, dtype=np.float64)
    clouds = []
    centres = []
    failures = relocalised = 0
    prev = None
    visited: list[tuple[np.ndarray, np.ndarray]] = []  # (depth, pose) of the frames placed so far
    for i in visit:
        raw = seq.depth(i)
        cur = odometry.image(seq.rgb(i), raw)
        depth = np.where(raw < depth_max, raw, 0.0)
        found = None
        if prev is not None and i in after_gap:
            found = relocalise(cam, depth, prev[0], visited, depth_max=depth_max)
            found = found if found is not None and found.accepted(min_fitness, max_contradiction) else None
        if found is not None:
            pose = found.c2w
            relocalised += 1
        elif prev is not None:
            trans = odometry.relative(cur, prev[1])
            if trans is not None:
                pose = prev[0] @ trans  # trans maps points of `cur` into the camera frame of `prev`
            else:
                failures += 1
                pose = prev[0]
        visited.append((depth, pose.copy()))
        centres.append(pose[:3, 3].copy())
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
    # Widened outwards to whole centimetres: last-bit differences in the poses (another BLAS or
    # CPU; ICP from starts that differ converges to within 1e-6 m) leave the grid, and so a
    # lockstep run, unchanged.
    lo = np.floor(lo / BOUND_QUANTUM) * BOUND_QUANTUM
    hi = np.ceil(hi / BOUND_QUANTUM) * BOUND_QUANTUM
    if failures:
        log.warning("bound pre-pass: RGB-D odometry failed on %d of %d frame pairs", failures, len(visit) - 1)
    report = {"frames_used": len(visit), "odometry_failures": failures, "points": int(len(pts))}
    if gap_seconds is not None:
        report["relocalised_after_gap"] = relocalised
    return np.stack([lo, hi]), report
