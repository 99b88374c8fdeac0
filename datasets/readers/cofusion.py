"""Co-Fusion synthetic layout: ``colour/Color%04d.png`` (from 1), ``depth_noise/Depth%04d.exr``
(float metres) and ``trajectories/gt-cam-0.txt`` (``timestamp tx ty tz qx qy qz qw``, c2w)."""

from __future__ import annotations

from pathlib import Path

from nicepipe.datasets.known_scenes import Preprocessing
from nicepipe.datasets.readers.base import SourceFrame, SourceLayout, contiguous, numbered_files, require_dir
from nicepipe.datasets.trajectory_files import read_tum_trajectory
from nicepipe.errors import NicepipeError


def read_cofusion(folder: Path, settings: Preprocessing) -> SourceLayout:
    require_dir(folder, "Co-Fusion source folder")
    cdir = require_dir(folder / "colour", "Co-Fusion colour folder")
    ddir = require_dir(folder / "depth_noise", "Co-Fusion depth folder")
    rgb = contiguous(numbered_files(cdir, r"Color(\d+)\.png"), 1, cdir, "Color%04d.png")
    depth = contiguous(numbered_files(ddir, r"Depth(\d+)\.exr"), 1, ddir, "Depth%04d.exr")
    stamps, T = read_tum_trajectory(folder / "trajectories" / "gt-cam-0.txt")
    if not len(rgb) == len(depth) == len(T):
        raise NicepipeError(
            f"Co-Fusion folder {folder}: frame count mismatch: {len(rgb)} colour, {len(depth)} depth images, "
            f"{len(T)} poses in trajectories/gt-cam-0.txt"
        )
    frames = [SourceFrame(i, float(stamps[i]), rgb[i], depth[i], T[i]) for i in range(len(rgb))]
    return SourceLayout("cofusion", folder, frames, has_pose=True, depth_format="exr")
