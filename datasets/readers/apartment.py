"""Apartment / own recordings / Open3D-style folders: ``color/`` or ``image/``, ``depth/``,
optional ``scene/trajectory.log`` (Open3D .log, c2w). Images pair up in name order."""

from __future__ import annotations

from pathlib import Path

from nicepipe.datasets.known_scenes import Preprocessing
from nicepipe.datasets.readers.base import SourceFrame, SourceLayout, checked_pose, require_dir
from nicepipe.datasets.trajectory_files import read_open3d_log
from nicepipe.errors import NicepipeError

FRAME_RATE = 30.0
COLOUR_SUFFIXES = (".jpg", ".jpeg", ".png")


def _images(folder: Path, suffixes: tuple[str, ...]) -> list[Path]:
    return sorted((p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in suffixes), key=lambda p: p.name)


def read_apartment(folder: Path, settings: Preprocessing) -> SourceLayout:
    require_dir(folder, "source folder")
    cdir = next((folder / n for n in ("color", "image") if (folder / n).is_dir()), None)
    if cdir is None:
        raise NicepipeError(f"source folder {folder} has no colour folder (looked for {folder / 'color'} and {folder / 'image'})")
    ddir = require_dir(folder / "depth", "depth folder")
    rgb, depth = _images(cdir, COLOUR_SUFFIXES), _images(ddir, (".png",))
    if not rgb:
        raise NicepipeError(f"colour folder {cdir} holds no jpg or png images")
    if len(rgb) != len(depth):
        raise NicepipeError(f"source folder {folder}: frame count mismatch: {len(rgb)} colour images in {cdir}, {len(depth)} depth images in {ddir}")
    log = folder / "scene" / "trajectory.log"
    T = None
    if log.is_file():
        T = read_open3d_log(log)
        if len(T) != len(rgb):
            raise NicepipeError(f"source folder {folder}: frame count mismatch: {len(rgb)} images but {len(T)} poses in {log}")
        T = [checked_pose(M, f"{log} (pose {i})") for i, M in enumerate(T)]
    frames = [SourceFrame(i, i / FRAME_RATE, rgb[i], depth[i], None if T is None else T[i]) for i in range(len(rgb))]
    return SourceLayout("apartment", folder, frames, has_pose=T is not None)
