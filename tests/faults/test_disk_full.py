"""A full disk at each writer: one error line naming the file, exit status 1, no traceback, and
nothing half-written (an older output unchanged, no temporary file left). Also: what a killed
writer leaves is swept by the next write, and a resumed run falls back from a damaged latest
checkpoint to the newest one that loads.

The full disk is a file-size limit a little under the normal size of the file at fault (measured
on the tiny workspace, or noted beside the case), so that the write fails part-way.
"""

from __future__ import annotations

import errno
import os
import signal
import subprocess
from pathlib import Path

import pytest

from fault_harness import (
    RUN,
    RUN_OVERRIDES,
    SCENE,
    assert_all_whole,
    assert_clean_failure,
    check_whole,
    run,
    run_until,
    snapshot,
)
from nicepipe.atomic import _host, parse_temp_name

FULL = os.strerror(errno.EFBIG)  # "File too large": RLIMIT_FSIZE's error, as ENOSPC is a full disk's
SETS = [arg for override in RUN_OVERRIDES for arg in ("--set", override)]
RECONSTRUCT = ("reconstruct", SCENE, "--preset", "test", "--threads", "1", *SETS, "--run", "r")


def assert_full_disk_failure(ws: Path, outcome, before: dict, path: Path | str) -> None:  # noqa: ANN001 - Outcome
    """Exit 1, one line "cannot write <path>: File too large", and every file left is whole."""
    line = assert_clean_failure(outcome, f"cannot write {path}")
    assert line.endswith(f": {FULL}"), outcome
    assert_all_whole(ws, before)


# ----------------------------------------------------------------------------- ingest, synth
def test_ingest_keeps_the_old_sequence(ws):
    sequence = ws / "sequences" / "replica" / f"{SCENE}.h5"
    before = snapshot(ws)
    failed = run(ws, "ingest", "replica", SCENE, "--overwrite", fsize=sequence.stat().st_size // 2)
    assert_full_disk_failure(ws, failed, before, sequence)
    assert snapshot(ws) == before


@pytest.mark.parametrize(("layout", "fsize", "at_fault"), [
    ("tum", 3_000, "rgb/"),  # the first colour PNG: about 7 kB at 80x60
    ("cofusion", 12_000, "depth_noise/Depth0001.exr"),  # colour PNGs of 8 kB pass, the EXR depth (20 kB) does not
])
def test_synth_writes_no_folder(ws, layout, fsize, at_fault):
    out = ws / "raw" / layout / "room"
    before = snapshot(ws)
    failed = run(ws, "synth", "--layout", layout, "--out", out, "--frames", "2", "--size", "80x60", fsize=fsize)
    assert_full_disk_failure(ws, failed, before, out / at_fault)
    assert not out.parent.exists() or not any(out.parent.iterdir())


def test_synth_over_an_old_folder_keeps_it_when_gt_mesh_does_not_fit(ws):
    folder = ws / "raw" / "replica" / SCENE
    mesh = folder / "gt_mesh.ply"
    before = snapshot(ws)
    failed = run(ws, "synth", "--layout", "replica", "--out", folder, "--frames", "8", "--size", "80x60", "--seed", "2",
                 "--overwrite", fsize=mesh.stat().st_size // 2)  # the images are a few kB: only the mesh is too large
    assert_full_disk_failure(ws, failed, before, mesh)
    assert snapshot(ws) == before


# ----------------------------------------------------------------------------- reconstruct
@pytest.mark.parametrize(("at_fault", "extra", "fsize"), [
    ("config.yaml", (), 1_000),  # about 2.1 kB: the first file of a run
    ("log.jsonl", ("--set", "checkpoint_every=100"), 2_600),  # 8 rows of about 400 bytes, above the config; the checkpoint only at the end
    ("checkpoints/frame_000002.pt", (), 1_000_000),  # about 7.7 MB
])
def test_a_new_run_stops_at_the_file_that_does_not_fit(ws, at_fault, extra, fsize):
    before = snapshot(ws)
    failed = run(ws, *RECONSTRUCT, *extra, fsize=fsize)
    assert_full_disk_failure(ws, failed, before, ws / "runs" / "r" / at_fault)
    assert not (ws / "runs" / "r" / "trajectory.txt").exists()


def test_a_resumed_run_keeps_its_checkpoints_when_the_next_does_not_fit(ws):
    """A run stopped after its frame-6 checkpoint resumes; its frame-8 checkpoint does not fit."""
    run_dir = ws / "runs" / RUN
    (run_dir / "checkpoints" / "frame_000008.pt").unlink()
    before = snapshot(ws)
    failed = run(ws, "reconstruct", "--resume", "--run", RUN, fsize=(run_dir / "checkpoints" / "frame_000006.pt").stat().st_size // 2)
    assert_full_disk_failure(ws, failed, before, run_dir / "checkpoints" / "frame_000008.pt")
    after = snapshot(ws)
    kept = [run_dir / "checkpoints" / "frame_000004.pt", run_dir / "checkpoints" / "frame_000006.pt", run_dir / "trajectory.txt"]
    assert all(after[p] == before[p] for p in kept)


# ----------------------------------------------------------------------------- mesh, cull, baseline, evaluate
def test_mesh_keeps_the_old_mesh(ws):
    run_dir = ws / "runs" / RUN
    before = snapshot(ws)
    failed = run(ws, "mesh", RUN, "--resolution", "32", fsize=(run_dir / "mesh.ply").stat().st_size // 3)
    assert_full_disk_failure(ws, failed, before, run_dir / "mesh.ply")
    assert "RPly" not in failed.stderr  # Open3D's line per element it could not write is held back
    assert snapshot(ws) == before


def test_cull_writes_no_culled_mesh(ws):
    run_dir = ws / "runs" / RUN
    before = snapshot(ws)
    failed = run(ws, "cull", RUN, fsize=500_000)  # the culled mesh is about 1.4 MB (subdivided to 10 cm)
    assert_full_disk_failure(ws, failed, before, run_dir / "mesh_culled.ply")
    assert not (run_dir / "mesh_culled.ply").exists() and not (run_dir / "mesh_culled.json").exists()


def test_baseline_tsdf_writes_no_mesh(ws):
    run_dir = ws / "runs" / RUN
    before = snapshot(ws)
    failed = run(ws, "baseline", "tsdf", RUN, "--resolution", "32", "--no-evaluate", fsize=50_000)  # about 100 kB
    assert_full_disk_failure(ws, failed, before, run_dir / "baseline_tsdf_32.ply")
    assert snapshot(ws) == before


def test_evaluate_stops_at_the_first_plot(ws):
    out = ws / "runs" / RUN / "eval_trajectory"
    before = snapshot(ws)
    failed = run(ws, "evaluate", "--trajectory", ws / "runs" / RUN / "trajectory.txt", "--sequence", SCENE, "--out", out,
                 fsize=20_000)  # trajectory.png, the first output, is about 40 kB
    assert_full_disk_failure(ws, failed, before, out / "trajectory.png")
    assert not any(out.iterdir())


# ----------------------------------------------------------------------------- what a killed writer leaves
def dead_pid() -> int:
    child = subprocess.Popen(["true"])
    child.wait()
    return child.pid


def test_the_next_mesh_sweeps_what_killed_writers_left(ws):
    """A ``nicepipe mesh`` killed in its write leaves its temporary file (a killed process cleans
    nothing), as did two earlier dead writers (planted: a dead pid in the name); the next mesh
    removes them all, and every file is whole."""
    run_dir = ws / "runs" / RUN
    before = snapshot(ws)

    def writing() -> bool:
        try:
            return any(e.name.startswith(".mesh.ply.") and e.stat().st_size > 0 for e in os.scandir(run_dir))
        except FileNotFoundError:  # renamed between the listing and the look
            return False

    killed = run_until(ws, "mesh", RUN, "--resolution", "64", when=writing, sig=signal.SIGKILL)
    assert killed.returncode == -signal.SIGKILL
    left = [p for p in run_dir.iterdir() if p.name.startswith(".")]
    # the kill lands in the write (rarely just after its rename): what is left is named by the rule
    assert all((t := parse_temp_name(p.name)) is not None and t.final in ("mesh.ply", "mesh.json") for p in left), left
    check_whole(run_dir / "mesh.ply")
    pid = dead_pid()
    planted = [run_dir / f".mesh.ply.{_host()}-{pid}.k1ll3d00.partial.ply",  # Open3D's writer needs the .ply suffix
               run_dir / f".mesh.json.{_host()}-{pid}.k1ll3d01.partial"]
    for path in planted:
        path.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 1000\n")
    again = run(ws, "mesh", RUN, "--resolution", "32")
    assert again.returncode == 0, again
    assert not any(path.exists() for path in left + planted)
    assert_all_whole(ws, before)


# ----------------------------------------------------------------------------- a damaged latest checkpoint
def test_resume_falls_back_to_the_newest_checkpoint_that_loads(ws):
    """The latest checkpoint cut short (a crash of the disk under it): the run resumes from the
    one before, says so in one warning line naming the bad file, and ends with the bits of the
    uninterrupted run."""
    run_dir = ws / "runs" / RUN
    bad = run_dir / "checkpoints" / "frame_000008.pt"
    os.truncate(bad, bad.stat().st_size // 2)
    trajectory = (run_dir / "trajectory.txt").read_bytes()
    (run_dir / "trajectory.txt").unlink()
    resumed = run(ws, "reconstruct", "--resume", "--run", RUN)
    assert resumed.returncode == 0, resumed
    warnings = [line for line in resumed.stderr.splitlines() if "WARNING" in line or "warning" in line]
    assert len(warnings) == 1 and str(bad) in warnings[0] and "frame_000006.pt" in warnings[0], resumed
    assert "Traceback" not in resumed.stderr
    assert (run_dir / "trajectory.txt").read_bytes() == trajectory
    check_whole(bad)  # written again when the run reached frame 8


def test_resume_with_no_checkpoint_that_loads_is_one_error(ws):
    run_dir = ws / "runs" / RUN
    before = snapshot(ws)
    for path in (run_dir / "checkpoints").iterdir():
        os.truncate(path, 1000)
    damaged = snapshot(ws)
    failed = run(ws, "reconstruct", "--resume", "--run", RUN)
    assert_clean_failure(failed, run_dir / "checkpoints" / "frame_000008.pt")
    assert snapshot(ws) == damaged and set(damaged) == set(before)  # the bad files are kept for a look
