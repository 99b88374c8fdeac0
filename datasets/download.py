"""``nicepipe ingest --download``: fetch and unpack a known scene's official archive.

The URL table is :data:`nicepipe.datasets.known_scenes.DOWNLOADS`. Downloads go to a
``.<archive>.partial`` file beside the final one and resume from its size with an HTTP Range
request, so an interrupted multi-GB download is not restarted; the finished file is checked
(sha256 where known, else the size the table or the server gives) before it is renamed and
unpacked. Unpacking goes to a temporary folder first, so a scene folder that exists is whole.
"""

from __future__ import annotations

import hashlib
import http.client
import re
import shutil
import tarfile
import urllib.error
import urllib.request
import zipfile
from pathlib import Path

from nicepipe.datasets import known_scenes
from nicepipe.datasets.known_scenes import Archive
from nicepipe.errors import NicepipeError
from nicepipe.progress import progress

CHUNK = 1 << 20
TIMEOUT_S = 60


def partial_path(dest: Path) -> Path:
    return dest.parent / f".{dest.name}.partial"


def fetch(url: str, dest: Path, *, size: int | None = None, sha256: str | None = None) -> Path:
    """Download ``url`` to ``dest``, resuming a previous ``.partial``; check size and checksum."""
    dest = Path(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)
    part = partial_path(dest)
    start = part.stat().st_size if part.is_file() else 0
    if size is not None and start > size:
        part.unlink()
        start = 0
    headers = {"User-Agent": "nicepipe"}
    if start:
        headers["Range"] = f"bytes={start}-"
    total = size
    try:
        try:
            response = urllib.request.urlopen(urllib.request.Request(url, headers=headers), timeout=TIMEOUT_S)
        except urllib.error.HTTPError as exc:
            if exc.code == 416 and start and size is not None and start == size:
                response = None  # the partial file already holds everything
            else:
                raise
        if response is not None:
            with response:
                status = response.status
                length = response.headers.get("Content-Length")
                if status == 206:
                    m = re.match(r"bytes (\d+)-\d+/(\d+|\*)", response.headers.get("Content-Range", ""))
                    if not m or int(m.group(1)) != start:
                        raise NicepipeError(f"download of {url}: the server resumed at the wrong offset ({response.headers.get('Content-Range')})")
                    if m.group(2) != "*":
                        total = int(m.group(2))
                    mode = "ab"
                else:  # 200: the server ignored the Range header, start over
                    start, mode = 0, "wb"
                    if length is not None:
                        total = int(length)
                if total is None and length is not None:
                    total = start + int(length)
                if size is not None and total is not None and total != size:
                    raise NicepipeError(f"download of {url}: the server offers {total} bytes, expected {size}")
                bar = progress(total=total, desc=f"download {dest.name}", unit="B")
                bar.unit_scale = True
                bar.update(start)
                with open(part, mode) as out, bar:
                    while chunk := response.read(CHUNK):
                        out.write(chunk)
                        bar.update(len(chunk))
    except urllib.error.HTTPError as exc:
        raise NicepipeError(f"download of {url} failed: HTTP {exc.code} {exc.reason}") from exc
    except (urllib.error.URLError, http.client.HTTPException, OSError, TimeoutError) as exc:
        reason = getattr(exc, "reason", None) or exc
        resume = f"; run again to resume from {part}" if part.is_file() and part.stat().st_size else ""
        raise NicepipeError(f"download of {url} failed ({type(exc).__name__}: {reason}){resume}") from exc
    got = part.stat().st_size
    expected = size if size is not None else total
    if expected is not None and got != expected:
        if got > expected:
            part.unlink()
            raise NicepipeError(f"download of {url}: got {got} bytes, expected {expected}; the partial file was removed")
        raise NicepipeError(f"download of {url} stopped at {got} of {expected} bytes; run again to resume from {part}")
    if sha256 is not None:
        digest = file_sha256(part)
        if digest != sha256.lower():
            part.unlink()
            raise NicepipeError(f"download of {url}: sha256 {digest} does not match the expected {sha256}; the file was removed")
    part.replace(dest)
    return dest


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(CHUNK):
            h.update(block)
    return h.hexdigest()


def unpack(archive: Path, into: Path) -> None:
    """Extract a .zip / .tar(.gz) into ``into`` (which must not exist), refusing paths that escape it."""
    into.mkdir(parents=True)
    name = archive.name.lower()
    try:
        if name.endswith(".zip"):
            with zipfile.ZipFile(archive) as z:
                root = into.resolve()
                for member in z.namelist():
                    if not (into / member).resolve().is_relative_to(root):
                        raise NicepipeError(f"archive {archive} holds a path outside its folder: {member!r}")
                z.extractall(into)
        else:
            with tarfile.open(archive) as t:
                t.extractall(into, filter="data")
    except (zipfile.BadZipFile, tarfile.TarError, EOFError, OSError) as exc:
        raise NicepipeError(f"cannot unpack {archive}: {exc}") from exc


def _member_folder(root: Path, member: str) -> Path | None:
    path = root / member if member else root
    if member == "":
        entries = [p for p in root.iterdir()]
        if len(entries) == 1 and entries[0].is_dir():
            return entries[0]  # the archive wraps the scene folder in one top-level folder
    return path if path.is_dir() else None


def download_scene(dataset: str, scene: str, dataset_dir: Path) -> Path:
    """Download and unpack ``dataset``/``scene`` into ``dataset_dir/<scene>``; returns that folder.

    ``dataset_dir`` is a raw folder of the dataset (``$NICEPIPE_RAW/<dataset>`` or ``<workspace>/raw/<dataset>``).

    Scenes that share the archive (NICE-SLAM's Replica zip holds all eight) are unpacked
    beside it too, so later ingests of them need no second download.
    """
    archive = known_scenes.DOWNLOADS.get((dataset, scene))
    if archive is None:
        available = sorted(s for d, s in known_scenes.DOWNLOADS if d == dataset)
        hint = (
            "ScanNet has no public archive (it needs a signed licence); download it yourself and use --src"
            if dataset == "scannet"
            else f"downloadable {dataset} scenes: {', '.join(available) or 'none'}"
        )
        raise NicepipeError(f"no download known for {dataset} {scene}: {hint}")
    dataset_dir = Path(dataset_dir)
    target = dataset_dir / scene
    if target.is_dir():
        return target
    try:
        dataset_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise NicepipeError(f"cannot create folder {dataset_dir}: {exc.strerror or exc}") from exc
    dest = dataset_dir / archive.filename
    if not dest.is_file():
        fetch(archive.url, dest, size=archive.size, sha256=archive.sha256)
    staging = dataset_dir / f".{archive.filename}.unpack.partial"
    if staging.exists():
        shutil.rmtree(staging)
    try:
        unpack(dest, staging)
        siblings: list[tuple[str, Archive]] = [
            (s, a) for (d, s), a in known_scenes.DOWNLOADS.items() if d == dataset and a.url == archive.url
        ]
        for name, entry in [(scene, archive)] + [x for x in siblings if x[0] != scene]:
            folder = _member_folder(staging, entry.member)
            if folder is None:
                if name == scene:
                    raise NicepipeError(f"archive {dest} does not hold the folder {entry.member or '(root)'} for {dataset} {scene}")
                continue
            if not (dataset_dir / name).exists():
                folder.replace(dataset_dir / name)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    dest.unlink()
    return target
