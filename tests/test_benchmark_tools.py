"""benchmarks/compare.py and benchmarks/scale.py: the ratios of two checkouts' timings, and a long
run's flatness and memory read from its log."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def _load(name: str):  # noqa: ANN202
    spec = importlib.util.spec_from_file_location(f"bench_{name}", BENCHMARKS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _checkout(root: Path, mapping_ms: float) -> Path:
    (root / "benchmarks").mkdir(parents=True)
    (root / "benchmarks" / "fake.py").write_text(
        "import json\nprint('noise')\nprint(json.dumps({'mapping_ms': %r, 'frame_s': 2.0, 'label': 'x'}))\n" % mapping_ms)
    return root


def test_compare_reports_the_median_ratio_of_the_rounds(tmp_path, capsys, monkeypatch):
    compare = _load("compare")
    base = _checkout(tmp_path / "a", 300.0)
    here = _checkout(tmp_path / "b", 150.0)
    monkeypatch.setattr(compare, "HERE", here / "benchmarks")
    assert compare.main(["--base", str(base), "--base-python", sys.executable, "--rounds", "2", "fake.py"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["mapping_ms"] == {"A": 300.0, "B": 150.0, "ratio": 2.0}
    assert summary["frame_s"]["ratio"] == 1.0
    assert "label" not in summary


def test_compare_names_a_failing_script(tmp_path, monkeypatch):
    compare = _load("compare")
    base = _checkout(tmp_path / "a", 1.0)
    (base / "benchmarks" / "fake.py").write_text("raise SystemExit(3)\n")
    monkeypatch.setattr(compare, "HERE", _checkout(tmp_path / "b", 1.0) / "benchmarks")
    with pytest.raises(SystemExit, match="fake.py failed \\(exit 3\\)"):
        compare.main(["--base", str(base), "fake.py"])


def test_scale_reads_flatness_and_peak_memory_and_draws_the_plot(tmp_path, capsys):
    scale = _load("scale")
    run = tmp_path / "run"
    run.mkdir()
    rows = [{"frame": 0, "track_seconds": 0.0, "map_seconds": 9.0, "resident_mb": 500.0}]
    # frames 1-100: 1 s each for the first 50, 1.5 s after; memory grows by 1 MiB a frame
    rows += [{"frame": j, "track_seconds": 1.0 if j <= 50 else 1.5, "map_seconds": 0.0, "resident_mb": 500.0 + j}
             for j in range(1, 101)]
    (run / "log.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    (run / "eval").mkdir()
    (run / "eval" / "metrics.json").write_text(json.dumps({"ate_rmse_cm": 1.5, "accuracy_cm": 2.0, "other": 1}))
    assert scale.main([str(run), "--window", "10"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["frames"] == 101
    assert (result["first_10pct_s"], result["last_10pct_s"], result["last_over_first"]) == (1.0, 1.5, 1.5)
    assert result["peak_resident_mb"] == 600.0
    assert result["ate_rmse_cm"] == 1.5 and result["accuracy_cm"] == 2.0 and "other" not in result
    assert (run / "scale.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_scale_refuses_a_short_log(tmp_path, capsys):
    scale = _load("scale")
    (tmp_path / "log.jsonl").write_text(json.dumps({"track_seconds": 1.0, "map_seconds": 0.0}) + "\n")
    assert scale.main([str(tmp_path)]) == 1
    assert "at least 11" in capsys.readouterr().err


def _floor(n: int, height) -> trimesh.Trimesh:  # noqa: ANN001
    """A 2 x 2 m floor sampled on an n x n grid, at ``height(x, y)`` metres."""
    xs, ys = np.meshgrid(np.linspace(0, 2, n), np.linspace(0, 2, n), indexing="ij")
    vertices = np.stack([xs, ys, height(xs, ys)], axis=-1).reshape(-1, 3)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return trimesh.Trimesh(vertices, faces, process=False)


def test_flatness_map_measures_a_corrugation_and_its_period(tmp_path, capsys):
    flatness_map = _load("flatness_map")
    _floor(2, lambda x, y: 0 * x).export(tmp_path / "gt.ply")
    _floor(2, lambda x, y: 0 * x + 0.01).export(tmp_path / "shifted.ply")  # flat, 1 cm up: reads 0
    _floor(161, lambda x, y: 0.01 * np.sin(2 * np.pi * x / 0.32)).export(tmp_path / "wavy.ply")  # at the mid voxel
    out = tmp_path / "map.png"
    code = flatness_map.main([str(tmp_path / "gt.ply"), f"flat={tmp_path / 'shifted.ply'}", f"wavy={tmp_path / 'wavy.ply'}",
                              "--out", str(out), "--planes", "0", "--samples", "20000"])
    assert code == 0 and out.stat().st_size > 10_000
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    (flat,), (wavy,) = report["flat"], report["wavy"]
    assert flat["samples"] > 19_000 and flat["rms_cm"] < 1e-3
    assert abs(wavy["rms_cm"] - 100 * 0.01 / np.sqrt(2)) < 0.05 and wavy["phase_share"] > 0.9  # locked to the voxel
    assert flatness_map.main([str(tmp_path / "gt.ply"), f"flat={tmp_path / 'shifted.ply'}", "--out", str(out), "--planes", "3"]) == 1
