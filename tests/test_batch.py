"""``nicepipe batch`` on a local Ray cluster: two tiny synthetic sequences x two seeds.

One batch is run once for the module (about a minute on 2 shared cores); the tests then check its
summary against its rows, its trajectories against lone ``nicepipe reconstruct`` runs, that a
re-run does nothing, that a killed run resumes to the same bits, that a damaged sequence fails
its own runs only, and that a bad plan is refused with one line before anything starts.
"""

from __future__ import annotations

import csv
import json
import shutil
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path

import h5py
import pytest
import yaml

ray = pytest.importorskip("ray")

from nicepipe.batch import SUMMARY_KEYS, load_plan, parse_seeds, start_ray  # noqa: E402
from nicepipe.workspace import RunLayout  # noqa: E402

from batch_harness import mtimes, nicepipe, summary, two_rooms, write_plan  # noqa: E402

# a run of a second or two: tiny images, few iterations, random decoders, a checkpoint every 2 frames
OVERRIDES = ["decoders=random", "mapping.first_iters=5", "mapping.iters=2", "mapping.pixels=200",
             "tracking.iters=2", "tracking.pixels=100", "checkpoint_every=2"]
PLAN = {
    "name": "t", "preset": "test", "threads": 1, "mesh_resolution": 32, "tsdf_resolution": 32, "set": OVERRIDES,
    "evaluation": {"samples": 5000, "depth_views": 5},
    "runs": [{"sequence": "replica/roomA", "seeds": "0-1", "baseline": "tsdf"}, {"sequence": "replica/roomB", "seeds": [0, 1]}],
}
RUNS = [f"t-replica-room{s}-test-s{seed}" for s in "AB" for seed in (0, 1)]


@pytest.fixture(scope="module")
def ws(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A workspace with two 8-frame 80x60 synthetic rooms, replica/roomA and replica/roomB."""
    ws = tmp_path_factory.mktemp("batch") / "ws"
    return two_rooms(ws)


@pytest.fixture(scope="module")
def cluster():  # noqa: ANN201
    """One local Ray cluster of 2 CPUs for the module; the batch command uses it and leaves it running."""
    start_ray(ray, cpus=2)
    yield ray
    ray.shutdown()


@pytest.fixture(scope="module")
def first(cluster, ws: Path):  # noqa: ANN001, ANN201
    """The plan's batch, run once: 4 runs, the first sequence's with the TSDF baseline."""
    result = nicepipe(ws, "batch", write_plan(ws.parent / "t.yaml", PLAN))
    assert result.exit_code == 0, result.output
    return result


def test_summary_has_a_row_per_run_and_the_mean_and_std_over_seeds(first, ws: Path):
    body = summary(ws, "t")
    rows = body["runs"]
    assert [(r["run"], r["method"]) for r in rows] == [(RUNS[0], "nice-slam"), (RUNS[0], "tsdf-32"), (RUNS[1], "nice-slam"),
                                                       (RUNS[1], "tsdf-32"), (RUNS[2], "nice-slam"), (RUNS[3], "nice-slam")]
    assert {r["status"] for r in rows} == {"done"}
    slam = [r for r in rows if r["method"] == "nice-slam"]
    assert len(slam) == 4 and all(r[k] is not None for r in slam for k in SUMMARY_KEYS) and all(r["seconds"] > 0 for r in slam)
    groups = {(g["sequence"], g["method"]): g for g in body["groups"]}
    assert list(groups) == [("replica/roomA", "nice-slam"), ("replica/roomA", "tsdf-32"), ("replica/roomB", "nice-slam")]
    for (seq, method), group in groups.items():
        members = [r for r in rows if (r["sequence"], r["method"]) == (seq, method)]
        assert group["seeds"] == [0, 1]
        for key in SUMMARY_KEYS:
            values = [r[key] for r in members]
            assert group["metrics"][key]["mean"] == pytest.approx(statistics.fmean(values))
            assert group["metrics"][key]["std"] == pytest.approx(statistics.pstdev(values))
    tsdf = [r for r in rows if r["method"] == "tsdf-32"]
    assert [r["ate_rmse_cm"] for r in tsdf] == [r["ate_rmse_cm"] for r in slam[:2]]  # the run's own poses

    folder = ws / "batches" / "t"
    with open(folder / "summary.csv", newline="") as f:
        table = list(csv.DictReader(f))
    assert [float(r["ate_rmse_cm"]) for r in table] == pytest.approx([r["ate_rmse_cm"] for r in rows])
    md = (folder / "summary.md").read_text()
    assert "| replica/roomA | test | nice-slam | 2 |" in md and "lower is better" in md and "higher is better" in md
    assert "![spread](spread.png)" in md and (folder / "spread.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "replica/roomB  test    nice-slam     2" in first.stdout
    # the resolved plan is a plan: the same runs
    assert [s.name for s in load_plan(folder / "plan.yaml", ws).runs] == RUNS
    assert not list(folder.rglob(".*partial*")) and not list((ws / "runs").rglob(".*partial*"))


def test_a_batch_run_has_the_bits_of_a_lone_reconstruct(first, ws: Path):
    sets = [a for o in OVERRIDES for a in ("--set", o)]
    lone = nicepipe(ws, "reconstruct", "replica/roomB", "--preset", "test", "--seed", 1, "--threads", 1, *sets, "--run", "lone-roomB-s1")
    assert lone.exit_code == 0, lone.output
    batch_run, lone_run = RunLayout(ws / "runs" / RUNS[3]), RunLayout(ws / "runs" / "lone-roomB-s1")
    assert batch_run.trajectory.read_bytes() == lone_run.trajectory.read_bytes()
    assert batch_run.config.read_text() == lone_run.config.read_text()
    assert json.loads(batch_run.run_json.read_text())["threads"] == 1
    # and the two seeds differ
    assert batch_run.trajectory.read_bytes() != RunLayout(ws / "runs" / RUNS[2]).trajectory.read_bytes()


def test_a_rerun_skips_every_finished_run(first, ws: Path):
    before, rows = mtimes(ws, RUNS), summary(ws, "t")["runs"]
    again = nicepipe(ws, "batch", ws.parent / "t.yaml")
    assert again.exit_code == 0, again.output
    assert mtimes(ws, RUNS) == before
    assert [r | {"status": "skipped"} for r in rows] == summary(ws, "t")["runs"]  # the same figures and seconds


def test_a_killed_run_resumes_to_the_same_bits_and_only_it_runs(first, ws: Path):
    killed = RunLayout(ws / "runs" / RUNS[1])
    trajectory = killed.trajectory.read_bytes()
    metrics = json.loads((killed.eval_dir() / "metrics.json").read_text())
    # as if killed after frame 6: no final checkpoint, trajectory, mesh; a torn log row
    killed.checkpoint(8).unlink()
    killed.trajectory.unlink()
    killed.mesh.unlink()
    with open(killed.log, "a") as f:
        f.write('{"frame": 7, "tor')
    others = [r for r in RUNS if r != RUNS[1]]
    before = mtimes(ws, others)
    dry = nicepipe(ws, "batch", ws.parent / "t.yaml", "--dry-run")
    assert f"{RUNS[1]}: reconstruct, mesh, cull, evaluate, baseline, evaluate baseline" in dry.stdout
    assert f"{RUNS[0]}: finished" in dry.stdout

    again = nicepipe(ws, "batch", ws.parent / "t.yaml")
    assert again.exit_code == 0, again.output
    assert killed.trajectory.read_bytes() == trajectory
    assert json.loads((killed.eval_dir() / "metrics.json").read_text())["ate_rmse_cm"] == metrics["ate_rmse_cm"]
    assert mtimes(ws, others) == before
    status = {(r["run"], r["method"]): r["status"] for r in summary(ws, "t")["runs"]}
    assert status[(RUNS[1], "nice-slam")] == status[(RUNS[1], "tsdf-32")] == "done"
    assert {s for (run, _), s in status.items() if run != RUNS[1]} == {"skipped"}


def test_a_damaged_sequence_fails_its_runs_in_one_line_and_not_the_others(cluster, first, ws: Path):
    broken = ws / "sequences" / "replica" / "broken.h5"
    shutil.copyfile(ws / "sequences" / "replica" / "roomA.h5", broken)
    with h5py.File(broken, "r+") as f:  # a whole file whose frames have no depth
        f.attrs["scene"] = "broken"
        f["depth"][...] = 0
    plan = PLAN | {"name": "mixed", "runs": [{"sequence": "replica/broken", "seeds": "0-1"}, {"sequence": "replica/roomB", "seeds": 2}]}
    result = nicepipe(ws, "batch", write_plan(ws.parent / "mixed.yaml", plan))
    assert result.exit_code == 1
    failures = [line for line in result.stderr.splitlines() if "failed" in line]
    assert len(failures) == 3, result.stderr  # one per broken run, and the closing error
    for seed in (0, 1):
        assert any(f"replica/broken test s{seed}: failed (reconstruct): cannot derive a scene bound for {broken}" in line for line in failures)
    assert result.stderr.splitlines()[-1].startswith("nicepipe: error: 2 of 3 runs failed (first: mixed-replica-broken-test-s0: reconstruct:")
    assert "Traceback" not in result.output
    rows = {r["run"]: r for r in summary(ws, "mixed")["runs"]}
    assert rows["mixed-replica-roomB-test-s2"]["status"] == "done" and rows["mixed-replica-roomB-test-s2"]["ate_rmse_cm"] is not None
    assert rows["mixed-replica-broken-test-s1"]["status"] == "failed" and "no frame has valid depth" in rows["mixed-replica-broken-test-s1"]["error"]
    assert "## Failed" in (ws / "batches" / "mixed" / "summary.md").read_text()


def _descendants(pid: int) -> set[int]:
    found: set[int] = set()
    for children in Path(f"/proc/{pid}/task").glob("*/children"):
        for child in map(int, children.read_text().split()):
            found |= {child} | _descendants(child)
    return found


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_ctrl_c_cancels_the_runs_stops_its_cluster_and_exits_130(first, ws: Path, sig: signal.Signals):
    """Ctrl-C, and a kill (SIGTERM, as from a job scheduler), which Ray's own handler took before."""
    name = f"stop{int(sig)}"
    plan = PLAN | {"name": name, "set": ["decoders=random"], "runs": [{"sequence": "replica/roomA", "seeds": "5-6"}]}
    path = write_plan(ws.parent / f"{name}.yaml", plan)
    proc = subprocess.Popen([sys.executable, "-m", "nicepipe.cli", "--workspace", str(ws), "batch", str(path), "--cpus", "2"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    runs = [RunLayout(ws / "runs" / f"{name}-replica-roomA-test-s{seed}") for seed in (5, 6)]
    deadline = time.monotonic() + 120
    while not any(r.run_json.is_file() for r in runs):  # a run has started
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
        time.sleep(0.1)
    cluster = _descendants(proc.pid)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=90)
    assert proc.returncode == 130, err
    assert "nicepipe: batch stopped: " in err and err.splitlines()[-1] == "nicepipe: interrupted" and "Traceback" not in err
    deadline = time.monotonic() + 30  # Ray's daemons exit within seconds, longer on a loaded machine
    while [pid for pid in cluster if _alive(pid)] and time.monotonic() < deadline:
        time.sleep(0.2)
    assert cluster and not [pid for pid in cluster if _alive(pid)]  # Ray's daemons and workers are gone
    dry = nicepipe(ws, "batch", path, "--dry-run")  # and the batch continues from there
    assert dry.exit_code == 0 and all(line.split(": ")[1] in ("finished", "reconstruct, mesh, cull, evaluate") for line in dry.stdout.splitlines())


def test_the_flag_form_makes_the_plan_s_runs_and_checks_their_settings(first, ws: Path):
    sets = [a for o in OVERRIDES for a in ("--set", o)]
    same = nicepipe(ws, "batch", "replica/roomB", "--seeds", "0-1", "--preset", "test", *sets, "--mesh-resolution", 32, "--name", "t", "--dry-run")
    assert same.exit_code == 0, same.output
    # the runs of the plan; only the evaluation (the command line's: nicepipe evaluate's defaults) is to do
    assert same.stdout.splitlines() == [f"{RUNS[2]}: evaluate", f"{RUNS[3]}: evaluate"]
    other = nicepipe(ws, "batch", "replica/roomB", "--seeds", "0", "--preset", "test", *sets, "--set", "mapping.iters=3", "--name", "t", "--dry-run")
    assert "cannot run: run folder" in other.stdout and "another config (mapping.iters differ)" in other.stdout
    # a folder made before a config key existed reads as that key's default, as --resume reads it
    config = ws / "runs" / RUNS[2] / "config.yaml"
    text = config.read_text()
    try:
        older = yaml.safe_load(text)
        del older["mapping"]["precision"], older["tracking"]["precision"]
        older["imap"]["render"] = "occupancy"  # read only by model: imap, so not a difference for this NICE run
        config.write_text(yaml.safe_dump(older))
        again = nicepipe(ws, "batch", "replica/roomB", "--seeds", "0-1", "--preset", "test", *sets, "--mesh-resolution", 32, "--name", "t", "--dry-run")
        assert again.stdout.splitlines() == same.stdout.splitlines(), again.output
        imap = nicepipe(ws, "batch", "replica/roomB", "--seeds", "0", "--preset", "test", *sets, "--set", "model=imap", "--name", "t", "--dry-run")
        assert "another config (imap.render, model differ)" in imap.stdout, imap.output
    finally:
        config.write_text(text)


def _plan_with(**entry: object) -> dict:
    return PLAN | {"name": "bad", "runs": [PLAN["runs"][0], {"sequence": "replica/roomB", "seeds": 0} | entry]}


@pytest.mark.parametrize(("plan", "message"), [
    (_plan_with(sequence="replica/nosuch"), "entry 2: sequence replica/nosuch: no sequence replica/nosuch in workspace"),
    (_plan_with(seeds="0-x"), "entry 2: seeds '0-x': expected e.g. 0-4, 0,2,7 or a list of integers"),
    (_plan_with(set=["mapping.iterz=3"]), "entry 2: replica/roomB seed 0: "),
    (_plan_with(sede=1), "entry 2: unknown key 'sede'"),
    (_plan_with(threads=3), "entry 2: threads 3: no machine of the Ray cluster has that many CPUs"),
    (PLAN | {"name": "bad", "runs": [{"sequence": "replica/roomA", "seeds": 0}, {"sequence": "replica/roomA", "seeds": "0-1"}]},
     "entries 1 and 2 both make run bad-replica-roomA-test-s0: give one of them another label:"),
    (PLAN | {"name": "bad", "evaluation": {"protocol": "co_slam"}}, "evaluation: protocol 'co_slam': expected nice-slam or co-slam"),
])
def test_a_bad_plan_is_refused_in_one_line_before_anything_starts(ws: Path, plan: dict, message: str):
    path = write_plan(ws.parent / "bad.yaml", plan)
    result = nicepipe(ws, "batch", path, "--cpus", 2)
    assert result.exit_code == 1
    assert result.stderr.count("\n") == 1 and result.stderr.startswith(f"nicepipe: error: {path}: {message}"), result.stderr
    assert not (ws / "batches" / "bad").exists() and not list((ws / "runs").glob("bad-*"))


def test_command_line_mistakes_and_a_missing_ray_are_one_line(ws: Path, monkeypatch: pytest.MonkeyPatch):
    mixed = nicepipe(ws, "batch", ws.parent / "t.yaml", "--seeds", "0-2")
    assert mixed.exit_code == 1 and "--seeds: give these in the plan file" in mixed.stderr
    seeds = nicepipe(ws, "batch", "replica/roomA", "--seeds", "3-1", "--dry-run")
    assert seeds.exit_code == 1 and seeds.stderr == "nicepipe: error: seeds '3-1': range 3-1 runs backwards\n"
    monkeypatch.setitem(__import__("sys").modules, "ray", None)  # as if not installed
    missing = nicepipe(ws, "batch", "replica/roomA")
    assert missing.exit_code == 1 and missing.stderr == "nicepipe: error: nicepipe batch needs Ray: pip install 'nicepipe[batch]'\n"


def test_seed_lists():
    assert parse_seeds("0-4") == [0, 1, 2, 3, 4]
    assert parse_seeds("0,2, 7-8") == [0, 2, 7, 8]
    assert parse_seeds(3) == [3] and parse_seeds([5, 1]) == [5, 1]
    for bad in ("", "1-", "a", -1, [1, 1], True, "2,2"):
        with pytest.raises(ValueError):
            parse_seeds(bad)
