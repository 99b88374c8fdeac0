"""The paper's Table 2 as one batch: NICE and iMAP* entries, TSDF-Fusion at two resolutions, both protocols.

One batch (two tiny synthetic sequences x one seed) is run once for the module; the tests check the
table per method against the rows it summarises, that each evaluation lies in its own folder and is
fresh on its own, that a re-run does nothing, that single values keep today's stage names, and that
a bad protocol or resolution list is refused with one line.
"""

from __future__ import annotations

import json
import shutil
import statistics
from pathlib import Path

import pytest

ray = pytest.importorskip("ray")

from nicepipe.batch import METHOD_KEYS, SUMMARY_KEYS, load_plan, start_ray  # noqa: E402
from nicepipe.workspace import RunLayout  # noqa: E402

from batch_harness import mtimes, nicepipe, summary, two_rooms, write_plan  # noqa: E402

OVERRIDES = ["decoders=random", "mapping.first_iters=5", "mapping.iters=2", "mapping.pixels=200",
             "tracking.iters=2", "tracking.pixels=100", "checkpoint_every=4"]
SEQUENCES = ["replica/roomA", "replica/roomB"]
PROTOCOLS = ["nice-slam", "co-slam"]
PLAN = {
    "name": "tab", "preset": "test", "threads": 1, "mesh_resolution": 32, "set": OVERRIDES, "seeds": 0,
    "evaluation": {"samples": 4000, "depth_views": 4, "protocol": PROTOCOLS},
    "runs": [{"sequences": SEQUENCES, "label": "nice", "baseline": "tsdf", "tsdf_resolution": [64, 96]},
             {"sequences": SEQUENCES, "label": "imap", "set": ["model=imap"]}],
}
NICE = [f"tab-replica-room{s}-nice-s0" for s in "AB"]
IMAP = [f"tab-replica-room{s}-imap-s0" for s in "AB"]
METHODS = ["nice", "imap", "tsdf-64", "tsdf-96"]
NICE_STAGES = ["reconstruct", "mesh", "cull", "evaluate nice-slam", "evaluate co-slam",
               "baseline tsdf-64", "evaluate baseline tsdf-64 nice-slam", "evaluate baseline tsdf-64 co-slam",
               "baseline tsdf-96", "evaluate baseline tsdf-96 nice-slam", "evaluate baseline tsdf-96 co-slam"]


@pytest.fixture(scope="module")
def ws(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A workspace with two 8-frame 80x60 synthetic rooms, replica/roomA and replica/roomB."""
    ws = tmp_path_factory.mktemp("table") / "ws"
    return two_rooms(ws)


@pytest.fixture(scope="module")
def first(ws: Path):  # noqa: ANN201
    """The plan's batch, run once on a local Ray cluster of 2 CPUs."""
    start_ray(ray, cpus=2)
    try:
        result = nicepipe(ws, "batch", write_plan(ws.parent / "tab.yaml", PLAN))
        yield result
    finally:
        ray.shutdown()


def test_the_table_per_method_is_the_mean_of_its_runs_under_each_protocol(first, ws: Path):
    assert first.exit_code == 0, first.output
    body = summary(ws, "tab")
    rows = body["runs"]
    assert {r["status"] for r in rows} == {"done"}
    assert body["evaluation"]["protocol"] == PROTOCOLS
    # a row per run, method and protocol
    expected = [(run, m, p) for run in NICE for m in ("nice-slam", "tsdf-64", "tsdf-96") for p in PROTOCOLS]
    expected += [(run, "imap", p) for run in IMAP for p in PROTOCOLS]  # the run's own mesh is iMAP*'s
    assert [(r["run"], r["method"], r["protocol"]) for r in rows] == expected
    assert all(r[k] is not None for r in rows for k in SUMMARY_KEYS)

    methods = body["methods"]
    assert [(m["protocol"], m["method"]) for m in methods] == [(p, m) for p in PROTOCOLS for m in METHODS]
    for m in methods:
        members = [r for r in rows if r["protocol"] == m["protocol"]
                   and (r["method"] if r["method"].startswith("tsdf-") else r["label"]) == m["method"]]
        assert len(members) == m["runs"] == m["finished"] == 2 and m["sequences"] == SEQUENCES
        keys = [k for k in METHOD_KEYS if not (m["baseline"] and k == "ate_rmse_cm")]
        assert list(m["metrics"]) == keys and m["baseline"] == m["method"].startswith("tsdf-")
        for key in keys:
            values = [r[key] for r in members]
            assert m["metrics"][key]["mean"] == pytest.approx(statistics.fmean(values))
            assert m["metrics"][key]["std"] == pytest.approx(statistics.pstdev(values))

    # one trajectory, two cullings: the ATE agrees, the accuracy does not
    by = {(r["run"], r["method"], r["protocol"]): r for r in rows}
    assert by[(NICE[0], "nice-slam", "nice-slam")]["ate_rmse_cm"] == by[(NICE[0], "nice-slam", "co-slam")]["ate_rmse_cm"]
    assert by[(NICE[0], "nice-slam", "nice-slam")]["accuracy_cm"] != by[(NICE[0], "nice-slam", "co-slam")]["accuracy_cm"]
    # each evaluation in its own folder, as `nicepipe evaluate` names them
    layout = RunLayout(ws / "runs" / NICE[0])
    for source in ("slam", "tsdf-64", "tsdf-96"):
        for protocol in PROTOCOLS:
            metrics = json.loads((layout.eval_dir(source, None, protocol) / "metrics.json").read_text())
            assert metrics["settings"]["culling"]["protocol"] == protocol
    assert layout.tsdf_labels() == ["64", "96"]
    assert not (ws / "runs" / IMAP[0] / "mesh_tsdf_64.ply").exists()

    md = (ws / "batches" / "tab" / "summary.md").read_text()
    nice = next(m for m in methods if (m["protocol"], m["method"]) == ("co-slam", "nice"))
    acc = nice["metrics"]["accuracy_cm"]
    assert "### Culling `nice-slam`" in md and "### Culling `co-slam`" in md
    assert "| method | runs | ATE (cm) ↓ | Depth L1 (cm) ↓ | Acc. (cm) ↓ | Comp. (cm) ↓ | Comp. ratio (%) ↑ |" in md
    assert f"| nice | 2 | {nice['metrics']['ate_rmse_cm']['mean']:.2f} ± " in md and f"{acc['mean']:.2f} ± {acc['std']:.2f}" in md
    assert "| tsdf-96 | 2 | - |" in md and "higher (↑) for the completion ratio" in md
    assert "| replica/roomA | nice (test) | tsdf-64 | co-slam | 1 |" in md  # the per-sequence table, with the protocol
    assert "| replica/roomB | imap (test) | imap | nice-slam | 1 |" in md
    assert "`co-slam` for the tables and rows marked co-slam" in md
    # the same table as bars, a row per protocol
    assert "![per method](methods.png)" in md and (ws / "batches" / "tab" / "methods.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "per method, over all sequences and seeds" in first.stdout and "co-slam    tsdf-96" in first.stdout
    assert [s.name for s in load_plan(ws / "batches" / "tab" / "plan.yaml", ws).runs] == NICE + IMAP


def test_each_resolution_and_protocol_is_fresh_on_its_own(first, ws: Path):
    plan = ws.parent / "tab.yaml"
    dry = nicepipe(ws, "batch", plan, "--dry-run")
    assert dry.exit_code == 0 and dry.stdout.splitlines() == [f"{run}: finished" for run in NICE + IMAP]
    layout = RunLayout(ws / "runs" / NICE[1])
    aside = ws.parent / "aside"
    aside.mkdir(exist_ok=True)
    moved = [layout.eval_dir("slam", None, "co-slam"), layout.tsdf_mesh("96")]
    for path in moved:
        shutil.move(path, aside / path.name)  # a rename keeps the modification times
    try:
        dry = nicepipe(ws, "batch", plan, "--dry-run")
        assert dry.stdout.splitlines()[1] == (f"{NICE[1]}: evaluate co-slam, baseline tsdf-96, evaluate baseline tsdf-96 nice-slam, "
                                              "evaluate baseline tsdf-96 co-slam")
        assert {line for i, line in enumerate(dry.stdout.splitlines()) if i != 1} == {f"{r}: finished" for r in NICE[:1] + IMAP}
    finally:
        for path in moved:
            shutil.move(aside / path.name, path)


def test_a_rerun_runs_nothing(first, ws: Path):
    before, body = mtimes(ws, NICE + IMAP), summary(ws, "tab")
    again = nicepipe(ws, "batch", ws.parent / "tab.yaml", "--cpus", 2)
    assert again.exit_code == 0, again.output
    assert mtimes(ws, NICE + IMAP) == before
    assert [r | {"status": "skipped"} for r in body["runs"]] == summary(ws, "tab")["runs"] and summary(ws, "tab")["methods"] == body["methods"]
    assert "4 runs: 0 done now, 4 finished earlier" in (ws / "batches" / "tab" / "summary.md").read_text()


def test_single_values_keep_the_stage_names_and_a_list_of_one_is_a_single_value(ws: Path):
    def stages(**change: object) -> list[tuple[str, tuple[str, ...]]]:
        plan = {"name": "one", "preset": "test", "set": OVERRIDES, "evaluation": {"protocol": change.pop("protocol", "nice-slam")},
                "runs": [{"sequence": "replica/roomA", "seeds": 0, "baseline": "tsdf"} | change]}
        return [(s.name, s.stages) for s in load_plan(write_plan(ws.parent / "one.yaml", plan), ws).runs]

    old = [("one-replica-roomA-test-s0", ("reconstruct", "mesh", "cull", "evaluate", "baseline", "evaluate baseline"))]
    assert stages() == stages(tsdf_resolution=[256], protocol=["nice-slam"]) == stages(protocol="co-slam") == old
    assert stages(tsdf_resolution=[64, 96])[0][1] == ("reconstruct", "mesh", "cull", "evaluate", "baseline tsdf-64",
                                                      "evaluate baseline tsdf-64", "baseline tsdf-96", "evaluate baseline tsdf-96")
    assert stages(tsdf_resolution=[64, 96], protocol=PROTOCOLS)[0][1] == tuple(NICE_STAGES)


def _bad_entry(**entry: object) -> dict:
    return PLAN | {"name": "bad", "runs": [PLAN["runs"][1], {"sequence": "replica/roomA", "baseline": "tsdf"} | entry]}


@pytest.mark.parametrize(("plan", "message"), [
    (_bad_entry(tsdf_resolution=[64, 64]), "entry 2: tsdf_resolution [64, 64]: a resolution appears twice; expected e.g. 256 or [256, 512]"),
    (_bad_entry(tsdf_resolution=[64, "x"]), "entry 2: tsdf_resolution [64, 'x']: not every item is a whole number of at least 8"),
    (_bad_entry(tsdf_resolution=[]), "entry 2: tsdf_resolution []: the list is empty"),
    (_bad_entry(tsdf_resolution=4), "entry 2: tsdf_resolution 4: expected a whole number, at least 8"),
    (PLAN | {"name": "bad", "evaluation": {"protocol": ["nice-slam", "coslam"]}},
     "evaluation: protocol ['nice-slam', 'coslam']: 'coslam' is not one; expected nice-slam, co-slam or a list of both"),
    (PLAN | {"name": "bad", "evaluation": {"protocol": ["co-slam", "co-slam"]}},
     "evaluation: protocol ['co-slam', 'co-slam']: a protocol appears twice"),
    (PLAN | {"name": "bad", "evaluation": {"protocol": []}}, "evaluation: protocol []: the list is empty"),
])
def test_a_bad_protocol_or_resolution_list_is_one_line_naming_the_plan_and_entry(ws: Path, plan: dict, message: str):
    path = write_plan(ws.parent / "bad.yaml", plan)
    result = nicepipe(ws, "batch", path, "--cpus", 2)
    assert result.exit_code == 1
    assert result.stderr.count("\n") == 1 and result.stderr.startswith(f"nicepipe: error: {path}: {message}"), result.stderr
    assert not (ws / "batches" / "bad").exists() and not list((ws / "runs").glob("bad-*"))
