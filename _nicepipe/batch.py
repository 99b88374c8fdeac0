"""``nicepipe batch``: sequences x seeds x presets as Ray tasks, resumable, summarised as the paper's tables.

A plan (YAML, docs/batch.md) lists entries; each (sequence, seed, preset or label) of an entry is
one run in ``runs/<batch>-<dataset>-<scene>-<label>-s<seed>/``: reconstruct -> mesh -> cull ->
evaluate (the defaults of ``nicepipe evaluate RUN``, under each culling protocol of the plan),
optionally the TSDF baseline at each of its resolutions and its evaluations. A run is one Ray task
holding as many CPUs as it has torch threads, in a worker process of its own, so its trajectory has
the bits of a lone ``nicepipe reconstruct`` with that seed and thread count.

A stage is done when its output exists, is newer than its inputs and was made with the plan's
settings: a re-run skips finished runs, resumes killed ones from their last checkpoint and redoes
what failed. ``<workspace>/batches/<batch>/`` holds ``plan.yaml`` (the resolved plan, itself a plan),
``summary.json``, ``summary.csv``, ``summary.md`` (per sequence, and per method as the paper's
Table 2), ``methods.png`` (that table as bars), ``spread.png`` and ``runs/<run>.json`` (seconds per stage).

Imports of torch's model code (``nicepipe.pipeline``, ``nicepipe.tools`` but the report) stay inside
the functions: a Ray worker imports this module before :func:`run_task` sets the run's thread
count, and that code starts torch's threads when it loads.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import logging
import os
import re
import statistics
import time
import traceback
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING

import yaml

from nicepipe import interrupt
from nicepipe.atomic import atomic_path, remove_unfinished, write_text_atomic
from nicepipe.datasets.store import Sequence
from nicepipe.errors import NicepipeError
from nicepipe.progress import set_quiet
from nicepipe.tools.evaluation.report import METRIC_LABELS, aggregate_runs, metric_legend
from nicepipe.workspace import RunLayout, ensure_writable_dir, find_sequence, read_run_json, runs_dir

if TYPE_CHECKING:  # annotations only: importing them loads the model code (see above)
    from nicepipe.pipeline.config import RunConfig
    from nicepipe.tools.evaluation.evaluation import EvaluationSettings

RAY_MISSING = "nicepipe batch needs Ray: pip install 'nicepipe[batch]'"
SUMMARY_KEYS = ("ate_rmse_cm", "accuracy_cm", "completion_cm", "completion_ratio_pct", "depth_l1_cm")
METHOD_KEYS = ("ate_rmse_cm", "depth_l1_cm", "accuracy_cm", "completion_cm", "completion_ratio_pct")  # Table 2's order
HIGHER_IS_BETTER = frozenset({"completion_ratio_pct"})
SHORT_LABELS = {"ate_rmse_cm": "ATE (cm)", "depth_l1_cm": "Depth L1 (cm)", "accuracy_cm": "Acc. (cm)", "completion_cm": "Comp. (cm)",
                "completion_ratio_pct": "Comp. ratio (%)"}
LABELS = dict(METRIC_LABELS)
PROTOCOLS = ("nice-slam", "co-slam")
ENTRY_KEYS = ("sequence", "sequences", "seeds", "preset", "label", "set", "config", "threads", "baseline",
              "mesh_resolution", "tsdf_resolution")
DEFAULT_KEYS = tuple(k for k in ENTRY_KEYS if k not in ("sequence", "sequences", "label"))
PLAN_KEYS = ("name", "evaluation", "runs", *DEFAULT_KEYS)
PLAIN_NAME = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]*$")


# ----------------------------------------------------------------------------- the plan
@dataclass(frozen=True)
class EvaluationPlan:
    """The evaluation of every run of a batch; the defaults are ``nicepipe evaluate RUN``'s."""

    samples: int = 200_000
    depth_views: int = 1000
    seed: int = 0
    threshold: float = 0.05
    protocols: tuple[str, ...] = ("nice-slam",)

    def settings(self) -> EvaluationSettings:
        """The :class:`~nicepipe.tools.evaluation.evaluation.EvaluationSettings` of this plan."""
        from nicepipe.tools.evaluation.evaluation import EvaluationSettings  # here: model code (module docstring)

        return EvaluationSettings(n_samples=self.samples, depth_views=self.depth_views, seed=self.seed, threshold=self.threshold)

    def as_mapping(self) -> dict:
        """The plan's ``evaluation:`` mapping: ``protocol`` one name, or the list when there are several."""
        protocol: str | list[str] = self.protocols[0] if len(self.protocols) == 1 else list(self.protocols)
        return {"samples": self.samples, "depth_views": self.depth_views, "seed": self.seed, "threshold": self.threshold,
                "protocol": protocol}


@dataclass(frozen=True)
class Stage:
    """One step of a run: its name (as progress, ``--dry-run`` and the seconds record show it), what
    it does, at which TSDF resolution and under which culling protocol, and the stages it needs."""

    name: str
    kind: str  # reconstruct, mesh, cull, evaluate, baseline or evaluate baseline
    resolution: int | None = None
    protocol: str | None = None
    needs: tuple[str, ...] = ()

    @property
    def mesh_source(self) -> str:
        """What ``evaluate`` reads: the SLAM mesh, or the TSDF baseline at this resolution."""
        return "slam" if self.resolution is None else f"tsdf-{self.resolution}"


def run_stages(baseline: bool, resolutions: tuple[int, ...], protocols: tuple[str, ...]) -> tuple[Stage, ...]:
    """A run's stages in order. Names carry the resolution and protocol only where the plan has
    several, so a plan of single values keeps the names (and records) it always had."""
    at = (lambda r: f" tsdf-{r}") if len(resolutions) > 1 else (lambda r: "")
    under = (lambda p: f" {p}") if len(protocols) > 1 else (lambda p: "")
    stages = [Stage("reconstruct", "reconstruct"), Stage("mesh", "mesh", needs=("reconstruct",)),
              Stage("cull", "cull", protocol=protocols[0], needs=("mesh",))]
    stages += [Stage(f"evaluate{under(p)}", "evaluate", protocol=p, needs=("mesh",)) for p in protocols]
    for r in resolutions if baseline else ():
        fuse = Stage(f"baseline{at(r)}", "baseline", resolution=r, needs=("reconstruct",))
        stages += [fuse] + [Stage(f"evaluate baseline{at(r)}{under(p)}", "evaluate baseline", r, p, (fuse.name,)) for p in protocols]
    return tuple(stages)


@dataclass(frozen=True)
class RunSpec:
    """One run of a batch: where it lives, what it runs, and how it is meshed and evaluated."""

    name: str
    run_dir: Path
    sequence: Path
    dataset: str
    scene: str
    label: str
    preset: str
    seed: int
    threads: int
    overrides: tuple[str, ...]
    config_file: Path | None
    device: str | None
    mesh_resolution: int
    baseline: bool
    tsdf_resolutions: tuple[int, ...]
    evaluation: EvaluationPlan
    record: Path
    entry: int
    cwd: Path
    config_text: str = field(repr=False)

    @property
    def title(self) -> str:
        return f"{self.dataset}/{self.scene} {self.label} s{self.seed}"

    @property
    def stage_plan(self) -> tuple[Stage, ...]:
        return run_stages(self.baseline, self.tsdf_resolutions, self.evaluation.protocols)

    @property
    def stages(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.stage_plan)

    @property
    def slam_method(self) -> str:
        """The method of the run's own mesh: ``nice-slam``, or ``imap`` for iMAP*'s single MLP (``model: imap``)."""
        model = (yaml.safe_load(self.config_text) or {}).get("model") if self.config_text else None
        return "imap" if model == "imap" else "nice-slam"

    def stage(self, name: str) -> Stage:
        """The stage of that name."""
        return next(s for s in self.stage_plan if s.name == name)

    def method_stages(self) -> list[tuple[str, str, str, tuple[str, ...]]]:
        """(method, protocol, mesh source, stage names) of each row the run gives: the SLAM mesh
        (reconstruct, mesh, cull, its evaluation), then each TSDF resolution (fusion, evaluation)."""
        plan = self.stage_plan
        out = []
        for evaluation in (s for s in plan if s.kind in ("evaluate", "evaluate baseline")):
            if evaluation.resolution is None:
                names = tuple(s.name for s in plan if s.kind in ("reconstruct", "mesh", "cull")) + (evaluation.name,)
            else:
                names = (*evaluation.needs, evaluation.name)
            method = self.slam_method if evaluation.resolution is None else evaluation.mesh_source
            out.append((method, str(evaluation.protocol), evaluation.mesh_source, names))
        return out

    def config(self) -> RunConfig:
        """The run's config, resolved as ``nicepipe reconstruct --preset P --seed S --set ...`` resolves it."""
        from nicepipe.pipeline.config import load_run_config  # here: model code (module docstring)

        extra = {"seed": self.seed} | ({} if self.device is None else {"device": self.device})
        return load_run_config(self.dataset, self.scene, preset=self.preset, config_file=self.config_file,
                               overrides=list(self.overrides), extra=extra)


@dataclass(frozen=True)
class Plan:
    """A validated batch: its name, where it came from, its runs and their evaluation."""

    name: str
    source: str
    workspace: Path
    runs: tuple[RunSpec, ...]
    entries: tuple[dict, ...]
    evaluation: EvaluationPlan

    @property
    def folder(self) -> Path:
        return self.workspace / "batches" / self.name


def _at(source: str, entry: int | None = None) -> str:
    """The prefix of an error about a plan (file name, entry number); none for the command line."""
    if not source:
        return ""
    return f"{source}: " if entry is None else f"{source}: entry {entry + 1}: "


def parse_seeds(value: object) -> list[int]:
    """``3``, ``"0-4"``, ``"0,2,7"``, ``"0-2,9"`` or a list of integers -> the seeds, in order."""
    if isinstance(value, bool):
        raise ValueError(f"seeds {value!r}: expected e.g. 0-4, 0,2,7 or a list of integers")
    if isinstance(value, int):
        seeds = [value]
    elif isinstance(value, list) and all(isinstance(v, int) and not isinstance(v, bool) for v in value):
        seeds = list(value)
    elif isinstance(value, str) and re.fullmatch(r"\s*\d+(\s*-\s*\d+)?(\s*,\s*\d+(\s*-\s*\d+)?)*\s*", value):
        seeds = []
        for part in value.split(","):
            lo, _, hi = part.partition("-")
            lo_i, hi_i = int(lo), int(hi or lo)
            if hi_i < lo_i:
                raise ValueError(f"seeds {value!r}: range {part.strip()} runs backwards")
            seeds += range(lo_i, hi_i + 1)
    else:
        raise ValueError(f"seeds {value!r}: expected e.g. 0-4, 0,2,7 or a list of integers")
    if not seeds or any(s < 0 for s in seeds):
        raise ValueError(f"seeds {value!r}: need at least one seed, none negative")
    twice = sorted({s for s in seeds if seeds.count(s) > 1})
    if twice:
        raise ValueError(f"seeds {value!r}: seed {twice[0]} appears twice")
    return seeds


def _overrides(value: object) -> list[str]:
    """``set:`` as a list of ``KEY=VALUE`` strings, one such string, or a mapping (nested or dotted keys)."""
    if value is None:
        return []
    if isinstance(value, str):
        return [value]
    if isinstance(value, list) and all(isinstance(v, str) for v in value):
        return list(value)
    if isinstance(value, dict):
        def flat(node: dict, prefix: str) -> list[str]:
            out = []
            for k, v in node.items():
                out += flat(v, f"{prefix}{k}.") if isinstance(v, dict) else [f"{prefix}{k}={json.dumps(v)}"]
            return out
        return flat(value, "")
    raise ValueError(f"set {value!r}: expected KEY=VALUE strings or a mapping of keys to values")


def _integer(value: object, key: str, low: int, high: int | None = None) -> int:
    """A whole number in [low, high] (not a bool), else a ValueError naming the key."""
    if isinstance(value, bool) or not isinstance(value, int) or value < low or (high is not None and value > high):
        span = f"at least {low}" if high is None else f"{low} to {high}"
        raise ValueError(f"{key} {value!r}: expected a whole number, {span}")
    return value


def _baseline(value: object) -> bool:
    """``baseline:`` tsdf (or true) -> True; false, none or absent -> False."""
    if value in (None, False, "none"):
        return False
    if value in (True, "tsdf"):
        return True
    raise ValueError(f"baseline {value!r}: expected tsdf (or true), or false")


def _evaluation(raw: object) -> EvaluationPlan:
    """The plan's ``evaluation:`` mapping (samples, depth_views, seed, threshold, protocol)."""
    if raw is None:
        return EvaluationPlan()
    if not isinstance(raw, dict):
        raise ValueError(f"evaluation {raw!r}: expected a mapping of samples, depth_views, seed, threshold, protocol")
    unknown = sorted(set(raw) - {"samples", "depth_views", "seed", "threshold", "protocol"})
    if unknown:
        raise ValueError(f"evaluation: unknown key {unknown[0]!r} (known: samples, depth_views, seed, threshold, protocol)")
    base = EvaluationPlan()
    protocols = _protocols(raw.get("protocol", list(base.protocols)))
    threshold = raw.get("threshold", base.threshold)
    if isinstance(threshold, bool) or not isinstance(threshold, (int, float)) or not threshold > 0:
        raise ValueError(f"evaluation: threshold {threshold!r}: expected a positive number of metres")
    return EvaluationPlan(_integer(raw.get("samples", base.samples), "samples", 1), _integer(raw.get("depth_views", base.depth_views), "depth_views", 0),
                          _integer(raw.get("seed", base.seed), "seed", 0), float(threshold), protocols)


def _protocols(value: object) -> tuple[str, ...]:
    """``protocol:`` one culling protocol or a list of them, each once; a list of one is that one."""
    if not isinstance(value, list):
        if value not in PROTOCOLS:
            raise ValueError(f"evaluation: protocol {value!r}: expected nice-slam or co-slam")
        return (str(value),)
    wrong = next((p for p in value if p not in PROTOCOLS), None)
    if not value or wrong is not None or len(set(value)) < len(value):
        why = "the list is empty" if not value else f"{wrong!r} is not one" if wrong is not None else "a protocol appears twice"
        raise ValueError(f"evaluation: protocol {value!r}: {why}; expected nice-slam, co-slam or a list of both")
    return tuple(value)


def _resolutions(value: object) -> tuple[int, ...]:
    """``tsdf_resolution:`` one grid size or a list of them (each at least 8, each once); a list of one is that one."""
    if not isinstance(value, list):
        return (_integer(value, "tsdf_resolution", 8),)
    good = all(isinstance(v, int) and not isinstance(v, bool) and v >= 8 for v in value)
    if not value or not good or len(set(value)) < len(value):
        why = "the list is empty" if not value else "a resolution appears twice" if good else "not every item is a whole number of at least 8"
        raise ValueError(f"tsdf_resolution {value!r}: {why}; expected e.g. 256 or [256, 512]")
    return tuple(value)


def run_name(batch: str, dataset: str, scene: str, label: str, seed: int) -> str:
    """``<batch>-<dataset>-<scene>-<label>-s<seed>``, characters outside ``[A-Za-z0-9_.-]`` as ``_``."""
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", f"{batch}-{dataset}-{scene}-{label}-s{seed}")


def load_plan(path: Path, workspace: Path, *, name: str | None = None, device: str | None = None) -> Plan:
    """Read and validate a plan file: every error is one line naming the file and the entry."""
    path = Path(path)
    if not path.is_file():
        raise NicepipeError(f"plan file {path} does not exist")
    try:
        raw = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
        raise NicepipeError(f"plan file {path} cannot be read as YAML: {' '.join(str(exc).split())}") from exc
    if not isinstance(raw, dict):
        raise NicepipeError(f"plan file {path}: expected a mapping with a runs: list (docs/batch.md)")
    plan_name = name if name is not None else raw.get("name", path.stem)
    return build_plan(raw, str(path), path.parent, workspace, name=plan_name, device=device)


def flag_plan(sequences: list[str], workspace: Path, *, name: str | None = None, device: str | None = None, **entry: object) -> Plan:
    """The plan of ``nicepipe batch SEQ... --seeds ... --preset ...``: one entry of the given keys."""
    given = {k: v for k, v in entry.items() if v is not None and v != ()}
    raw = {"runs": [{"sequences": list(sequences), **given}]}
    return build_plan(raw, "", Path.cwd(), workspace, name=name if name is not None else "batch", device=device)


def build_plan(raw: dict, source: str, base: Path, workspace: Path, *, name: object, device: str | None = None) -> Plan:
    """Validate a plan's mapping (``source`` names it in errors; relative ``config:`` paths are from ``base``)."""
    where = _at(source)
    unknown = sorted(set(raw) - set(PLAN_KEYS))
    if unknown:
        raise NicepipeError(f"{where}unknown key {unknown[0]!r} (known: {', '.join(PLAN_KEYS)})")
    if not isinstance(name, str) or not PLAIN_NAME.fullmatch(name):
        raise NicepipeError(f"{where}batch name {name!r}: letters, digits, '_', '.' and '-' only, not starting with '.' or '-'")
    entries = raw.get("runs")
    if not isinstance(entries, list) or not entries:
        raise NicepipeError(f"{where}runs: expected a list of entries (each with sequences: and seeds:)")
    try:
        evaluation = _evaluation(raw.get("evaluation"))
    except ValueError as exc:
        raise NicepipeError(f"{where}{exc}") from exc
    workspace = Path(workspace).resolve()
    defaults = {k: raw[k] for k in DEFAULT_KEYS if k in raw}
    specs: list[RunSpec] = []
    resolved: list[dict] = []
    for i, entry in enumerate(entries):
        at = _at(source, i)
        if not isinstance(entry, dict):
            raise NicepipeError(f"{at}expected a mapping (sequences:, seeds:, preset:, ...), got {entry!r}")
        bad = sorted(set(entry) - set(ENTRY_KEYS))
        if bad:
            raise NicepipeError(f"{at}unknown key {bad[0]!r} (known: {', '.join(ENTRY_KEYS)})")
        merged = defaults | entry
        merged["set"] = _overrides_or_fail(defaults.get("set"), at) + _overrides_or_fail(entry.get("set"), at)
        entry_specs, entry_resolved = _entry_runs(merged, at, Path(base), workspace, name, i, evaluation, device)
        specs += entry_specs
        resolved.append(entry_resolved)
    _check_unique(specs, source)
    _check_decoders(specs, source)
    return Plan(name, source, workspace, tuple(specs), tuple(resolved), evaluation)


def _overrides_or_fail(value: object, at: str) -> list[str]:
    """:func:`_overrides`, its error prefixed with the entry."""
    try:
        return _overrides(value)
    except ValueError as exc:
        raise NicepipeError(f"{at}{exc}") from exc


def _entry_settings(entry: dict, at: str, base: Path, device: str | None) -> dict:
    """An entry's keys checked and with their defaults: everything of it but the sequences."""
    from nicepipe.pipeline.config import PRESETS  # here: loads the model code (module docstring)

    try:
        out = {"seeds": parse_seeds(entry.get("seeds", "0-4")), "threads": _integer(entry.get("threads", 1), "threads", 1),
               "mesh_resolution": _integer(entry.get("mesh_resolution", 256), "mesh_resolution", 16, 1024),
               "tsdf_resolution": _resolutions(entry.get("tsdf_resolution", 256)),
               "baseline": _baseline(entry.get("baseline"))}
    except ValueError as exc:
        raise NicepipeError(f"{at}{exc}") from exc
    preset = entry.get("preset", "paper" if (device or "").startswith("cuda") else "cpu")
    if preset not in PRESETS:
        raise NicepipeError(f"{at}preset {preset!r}: expected one of {', '.join(PRESETS)}")
    label = entry.get("label", preset)
    if not isinstance(label, str) or not PLAIN_NAME.fullmatch(label):
        raise NicepipeError(f"{at}label {label!r}: letters, digits, '_', '.' and '-' only")
    return out | {"preset": preset, "label": label, "set": list(entry["set"]), "config": _config_file(entry.get("config"), at, base)}


def _open_sequence(name: str, workspace: Path, at: str) -> tuple[Path, str, str]:
    """A sequence argument's file (absolute), dataset and scene."""
    try:
        path = find_sequence(workspace, name).resolve()
        with Sequence(path) as seq:
            return path, seq.dataset, seq.scene
    except NicepipeError as exc:
        raise NicepipeError(f"{at}sequence {name}: {exc}") from exc


def _entry_runs(entry: dict, at: str, base: Path, workspace: Path, batch: str, index: int, evaluation: EvaluationPlan,
                device: str | None) -> tuple[list[RunSpec], dict]:
    """The runs of one plan entry, each config checked, and the entry as ``plan.yaml`` records it."""
    from nicepipe.pipeline.config import config_yaml  # here: loads the model code (module docstring)

    try:
        names = _sequence_names(entry)
    except ValueError as exc:
        raise NicepipeError(f"{at}{exc}") from exc
    e = _entry_settings(entry, at, base, device)
    specs, paths = [], []
    for seq_name in names:
        path, dataset, scene = _open_sequence(seq_name, workspace, at)
        paths.append(str(path))
        for seed in e["seeds"]:
            run = run_name(batch, dataset, scene, e["label"], seed)
            spec = RunSpec(run, workspace / "runs" / run, path, dataset, scene, e["label"], e["preset"], seed, e["threads"],
                           tuple(e["set"]), e["config"], device, e["mesh_resolution"], e["baseline"], e["tsdf_resolution"],
                           evaluation, workspace / "batches" / batch / "runs" / f"{run}.json", index, Path.cwd(), "")
            try:
                specs.append(replace(spec, config_text=config_yaml(spec.config())))
            except NicepipeError as exc:
                raise NicepipeError(f"{at}{dataset}/{scene} seed {seed}: {exc}") from exc
    resolutions = e["tsdf_resolution"]
    resolved = {"sequences": paths, **{k: e[k] for k in ("seeds", "preset", "label", "set", "threads")},
                "baseline": "tsdf" if e["baseline"] else False, "mesh_resolution": e["mesh_resolution"],
                "tsdf_resolution": resolutions[0] if len(resolutions) == 1 else list(resolutions)}
    resolved |= {"config": str(e["config"])} if e["config"] else {}
    return specs, resolved


def _sequence_names(entry: dict) -> list[str]:
    """The entry's ``sequence:`` or ``sequences:`` as a list of names."""
    if ("sequence" in entry) == ("sequences" in entry):
        raise ValueError("give sequence: NAME or sequences: [NAME, ...] (one of them)")
    value = entry.get("sequence", entry.get("sequences"))
    names = [value] if isinstance(value, str) else value
    if not isinstance(names, list) or not names or not all(isinstance(n, str) and n for n in names):
        raise ValueError(f"sequences {value!r}: expected sequence names (dataset/scene, scene or .h5 paths)")
    if len(set(names)) < len(names):
        raise ValueError(f"sequences {value!r}: a sequence appears twice")
    return names


def _config_file(value: object, at: str, base: Path) -> Path | None:
    """``config:`` as an absolute path (relative to the plan's folder), checked to exist."""
    if value is None:
        return None
    if not isinstance(value, str):
        raise NicepipeError(f"{at}config {value!r}: expected a YAML file's path")
    path = Path(value) if Path(value).is_absolute() else base / value
    if not path.is_file():
        raise NicepipeError(f"{at}config file {path} does not exist")
    return path.resolve()


def _check_unique(specs: list[RunSpec], source: str) -> None:
    """No two runs of the plan share a folder name."""
    seen: dict[str, RunSpec] = {}
    for spec in specs:
        other = seen.setdefault(spec.name, spec)
        if other is not spec:
            raise NicepipeError(f"{_at(source)}entries {other.entry + 1} and {spec.entry + 1} both make run {spec.name}: give one of them another label:")


def _check_decoders(specs: list[RunSpec], source: str) -> None:
    """Load each distinct set of decoder weights once, before any run starts (as ``nicepipe demo``)."""
    from nicepipe.pipeline.reconstruct import build_decoders  # here: model code (module docstring)

    checked: set[str] = set()
    for spec in specs:
        config = spec.config()
        key = f"{config.decoders}|{config.scene.architecture()}"
        if key in checked:
            continue
        try:
            build_decoders(config)
        except NicepipeError as exc:
            raise NicepipeError(f"{_at(source, spec.entry)}{exc}") from exc
        checked.add(key)


def plan_yaml(plan: Plan) -> str:
    """The resolved plan as YAML: absolute sequence paths, seed lists; ``nicepipe batch`` reads it back."""
    body = {"name": plan.name, "evaluation": plan.evaluation.as_mapping(), "runs": list(plan.entries)}
    header = f"# nicepipe batch {plan.name}: the plan as resolved from {plan.source or 'the command line'}\n"
    return header + yaml.safe_dump(body, sort_keys=False)


# ----------------------------------------------------------------------------- one run
def _mtime(path: Path) -> int | None:
    """The modification time in ns, or None when ``path`` is missing."""
    try:
        return path.stat().st_mtime_ns
    except OSError:
        return None


def _newer(out: Path, *inputs: Path) -> bool:
    """``out`` exists and is at least as new as each input that exists."""
    t = _mtime(out)
    return t is not None and all(t >= m for m in map(_mtime, inputs) if m is not None)


def _json(path: Path) -> dict:
    """A JSON object file, or {} when it is missing or not one."""
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def _evaluated_as_planned(metrics: Path, evaluation: EvaluationPlan, protocol: str) -> bool:
    """``metrics.json`` was made with the plan's samples, views, seed, threshold and this culling."""
    settings = _json(metrics).get("settings")
    if not isinstance(settings, dict):
        return False
    rec = settings.get("reconstruction") or {}
    culling = settings.get("culling") or {}
    want = {"n_samples": evaluation.samples, "depth_views": evaluation.depth_views, "completion_threshold_m": evaluation.threshold}
    return (settings.get("seed") == evaluation.seed and all(rec.get(k, v) == v for k, v in want.items())
            and culling.get("protocol", protocol) == protocol)


def _stage_done(spec: RunSpec, stage: Stage) -> bool:
    """``stage``'s output exists, is newer than its inputs and has the plan's settings (its
    resolution, its protocol); ``mesh_culled.ply`` is culled under the plan's first protocol."""
    layout = RunLayout(spec.run_dir)
    if stage.kind == "reconstruct":
        return layout.trajectory.is_file()
    if stage.kind == "mesh":
        info = _json(layout.mesh_info)
        return (_newer(layout.mesh, layout.trajectory) and info.get("resolution") == spec.mesh_resolution
                and info.get("voxel_size_m") is None and (info.get("run") or {}).get("finished", True))
    if stage.kind == "cull":
        return _newer(layout.culled_mesh, layout.mesh) and _json(layout.culled_info).get("protocol") == stage.protocol
    metrics = layout.eval_dir(stage.mesh_source, None, str(stage.protocol)) / "metrics.json"
    if stage.kind == "evaluate":
        return _newer(metrics, layout.mesh, layout.trajectory) and _evaluated_as_planned(metrics, spec.evaluation, str(stage.protocol))
    tsdf = layout.tsdf_mesh(str(stage.resolution))
    if stage.kind == "baseline":
        return _newer(tsdf, layout.trajectory)
    return _newer(metrics, tsdf, layout.trajectory) and _evaluated_as_planned(metrics, spec.evaluation, str(stage.protocol))


def _unstarted_leftovers(layout: RunLayout) -> tuple[list[Path], list[Path]]:
    """A folder without ``run.json``: what a run killed while starting leaves (config, log, temporary
    files), and anything else in it."""
    if not layout.root.is_dir():
        return [], []
    ours = {layout.config.name, layout.log.name}
    items = sorted(layout.root.iterdir())
    left = [p for p in items if p.name in ours or (p.name.startswith(".") and ".partial" in p.name)]
    return left, [p for p in items if p not in left]


def _config_differences(saved: str, planned: str) -> list[str]:
    """Dotted keys whose values differ between two ``config.yaml`` texts, less the ``imap.`` section
    where neither is an iMAP* run (``model: nice`` reads none of it)."""
    def flat(node: object, prefix: str = "") -> dict[str, object]:
        if not isinstance(node, dict):
            return {prefix[:-1]: node}
        out: dict[str, object] = {}
        for k, v in node.items():
            out |= flat(v, f"{prefix}{k}.")
        return out

    a, b = flat(yaml.safe_load(saved) or {}), flat(yaml.safe_load(planned) or {})
    ignored = "imap." if "imap" not in (a.get("model"), b.get("model")) else None
    return sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k) and not (ignored and k.startswith(ignored)))


def folder_problem(spec: RunSpec) -> str | None:
    """Why the existing run folder cannot serve as this run (another sequence, config or thread count), or None."""
    layout = RunLayout(spec.run_dir)
    if not layout.run_json.is_file():
        _, foreign = _unstarted_leftovers(layout)
        return None if not foreign else f"run folder {spec.run_dir} exists and holds no run ({foreign[0].name}); remove it or rename the batch"
    from nicepipe.pipeline.config import config_yaml, load_saved_config  # here: model code (module docstring)

    try:
        meta = read_run_json(spec.run_dir)
        # as --resume reads it: a key the folder's config lacks (added since) takes its default
        saved = config_yaml(load_saved_config(layout.config))
    except (NicepipeError, OSError) as exc:
        return str(exc)
    if Path(str(meta["sequence"])).resolve() != spec.sequence:
        return f"run folder {spec.run_dir} was made from {meta['sequence']}, the plan gives {spec.sequence}; remove it or rename the batch"
    if meta.get("threads") != spec.threads:
        return (f"run folder {spec.run_dir} ran with {meta.get('threads')} threads, the plan asks for {spec.threads} (the bits would "
                "differ); remove it, or keep the plan's threads")
    differ = _config_differences(saved, spec.config_text)
    if differ:
        keys = ", ".join(differ[:3]) + (f" and {len(differ) - 3} more" if len(differ) > 3 else "")
        return (f"run folder {spec.run_dir} was made with another config ({keys} differ); remove it, or give the entry "
                "another label: or the batch another name")
    return None


def run_state(spec: RunSpec) -> tuple[list[str], str | None]:
    """The stages the run still needs, in order (a redone stage makes those after it stale), or
    the problem that stops it."""
    problem = folder_problem(spec)
    if problem is not None:
        return [], problem
    todo: list[str] = []
    for stage in spec.stage_plan:
        if any(dep in todo for dep in stage.needs) or not _stage_done(spec, stage):
            todo.append(stage.name)
    return todo, None


def _workspace(spec: RunSpec) -> Path:
    return spec.run_dir.parent.parent


def _stage_reconstruct(spec: RunSpec, stage: Stage) -> bool:
    """A new run, or the resumed one in the folder; True when resumed."""
    from nicepipe.pipeline.reconstruct import reconstruct  # here: after the thread count (module docstring)

    layout = RunLayout(spec.run_dir)
    if layout.run_json.is_file():
        reconstruct(spec.sequence, spec.run_dir, None, resume=True)
        return True
    for path in _unstarted_leftovers(layout)[0]:
        path.unlink()
    ensure_writable_dir(runs_dir(_workspace(spec)))
    reconstruct(spec.sequence, spec.run_dir, spec.config())
    return False


def _stage_mesh(spec: RunSpec, stage: Stage) -> bool:
    """``nicepipe mesh RUN --resolution N``."""
    from nicepipe.tools.meshing.meshing import MeshSettings, mesh_run  # here: model code (module docstring)

    mesh_run(spec.run_dir, MeshSettings(resolution=spec.mesh_resolution), device=spec.device or "cpu")
    return False


def _stage_cull(spec: RunSpec, stage: Stage) -> bool:
    """``nicepipe cull RUN`` under the plan's (first) protocol."""
    from nicepipe.tools.evaluation.run_evaluation import cull_run  # here: model code (module docstring)

    cull_run(spec.run_dir, protocol=str(stage.protocol))
    return False


def _stage_evaluate(spec: RunSpec, stage: Stage) -> bool:
    """``nicepipe evaluate RUN --protocol P`` (or ``--mesh-source tsdf-N``) with the plan's evaluation."""
    from nicepipe.tools.evaluation.run_evaluation import evaluate_run  # here: model code (module docstring)

    evaluate_run(spec.run_dir, spec.evaluation.settings(), workspace=_workspace(spec), mesh_source=stage.mesh_source,
                 protocol=str(stage.protocol), show_progress=False)
    return False


def _stage_baseline(spec: RunSpec, stage: Stage) -> bool:
    """``nicepipe baseline tsdf RUN --resolution N --no-evaluate``."""
    from nicepipe.tools.baselines.baseline import tsdf_baseline  # here: model code (module docstring)

    tsdf_baseline(spec.run_dir, resolution=stage.resolution, device=spec.device or "cpu")
    return False


STAGES: dict[str, Callable[[RunSpec, Stage], bool]] = {
    "reconstruct": _stage_reconstruct, "mesh": _stage_mesh, "cull": _stage_cull, "evaluate": _stage_evaluate,
    "baseline": _stage_baseline, "evaluate baseline": _stage_evaluate,
}


def _record_seconds(spec: RunSpec, stage: str, seconds: float, *, add: bool) -> None:
    """Seconds of ``stage`` in the run's record (``batches/<batch>/runs/<run>.json``); a resumed
    reconstruction adds to the time of its earlier part."""
    record = _json(spec.record)
    spent = record.get("seconds") if isinstance(record.get("seconds"), dict) else {}
    spent[stage] = round(seconds + (float(spent.get(stage, 0.0)) if add else 0.0), 3)
    ensure_writable_dir(spec.record.parent)
    write_text_atomic(spec.record, json.dumps({"run": spec.name, "run_dir": str(spec.run_dir), "seconds": spent}, indent=2) + "\n")


def error_line(exc: BaseException) -> str:
    """One line for a run's failure: a :class:`NicepipeError`'s message, else its type and message."""
    text = " ".join(str(exc).split())
    return text if isinstance(exc, NicepipeError) else f"{type(exc).__name__}: {text}"


def run_task(spec: RunSpec) -> dict:
    """Do the stages :func:`run_state` finds missing, with ``spec.threads`` torch threads; a stage
    that fails blocks those that need it, the others still run. Returns what ran and what failed."""
    set_quiet(True)
    logging.getLogger().setLevel(logging.WARNING)
    if spec.cwd.is_dir():  # relative paths in a config mean what they mean to a lone run from there
        os.chdir(spec.cwd)
    import torch  # here: before the model code, which starts torch's threads (module docstring)

    torch.set_num_threads(spec.threads)
    outcome: dict = {"ran": [], "errors": {}, "blocked": [], "tracebacks": {}}
    try:
        todo, problem = run_state(spec)
    except Exception as exc:  # noqa: BLE001 - a run's failure is reported, the batch goes on
        todo, problem = [], error_line(exc)
    if problem is not None:
        outcome["errors"]["check"] = problem
        return outcome
    for stage in todo:
        step = spec.stage(stage)
        if any(dep in outcome["errors"] or dep in outcome["blocked"] for dep in step.needs):
            outcome["blocked"].append(stage)
            continue
        started = time.perf_counter()
        try:
            resumed = STAGES[step.kind](spec, step)
        except KeyboardInterrupt:  # ray.cancel: the worker lives on, so its temporary files go now
            remove_unfinished()
            raise
        except Exception as exc:  # noqa: BLE001 - as above
            outcome["errors"][stage] = error_line(exc)
            outcome["tracebacks"][stage] = traceback.format_exc()
            continue
        _record_seconds(spec, stage, time.perf_counter() - started, add=resumed)
        outcome["ran"].append(stage)
    return outcome


# ----------------------------------------------------------------------------- the driver
@dataclass
class BatchResult:
    """What a batch did: its folder, one row per run and method, the groups over seeds, the files written."""

    folder: Path
    rows: list[dict]
    groups: list[dict]
    written: list[Path]
    seconds: float
    methods: list[dict] = field(default_factory=list)

    @property
    def failed(self) -> list[dict]:
        return [r for r in self.rows if r["status"] == "failed"]

    @property
    def failed_runs(self) -> list[str]:
        """The runs with a failed row, in order (a run gives a row per method and protocol)."""
        return list(dict.fromkeys(r["run"] for r in self.failed))

    @property
    def runs(self) -> list[str]:
        return list(dict.fromkeys(r["run"] for r in self.rows))


def import_ray() -> ModuleType:
    """The ``ray`` module, or one line saying how to install it."""
    try:
        import ray  # here: an optional dependency (the batch extra)
    except ImportError as exc:
        raise NicepipeError(RAY_MISSING) from exc
    return ray


@contextlib.contextmanager
def _sleeping_workers() -> Iterator[None]:
    """While a local cluster starts: its workers' OpenMP threads sleep rather than spin (runs share
    the cores; ``nicepipe.runtime``), whatever this process chose for itself."""
    saved = {k: os.environ.get(k) for k in ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT")}
    os.environ["OMP_WAIT_POLICY"] = "PASSIVE"
    os.environ.pop("GOMP_SPINCOUNT", None)
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def start_ray(ray: ModuleType, *, address: str | None = None, cpus: int | None = None, verbose: bool = False) -> bool:
    """Join the cluster at ``address``, or start a local one of ``cpus`` CPUs; False when this
    process was already connected (the caller's cluster, left running)."""
    if ray.is_initialized():
        return False
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    quiet = {"logging_level": logging.INFO if verbose else logging.ERROR, "log_to_driver": verbose}
    try:
        if address is not None:
            ray.init(address=address, **quiet)
        else:
            with _sleeping_workers():  # address "local": a cluster of its own, even beside a `ray start` one
                ray.init(address="local", num_cpus=cpus or os.cpu_count() or 1, include_dashboard=False, **quiet)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        what = f"cannot join the Ray cluster at {address}" if address else "cannot start a local Ray cluster"
        raise NicepipeError(f"{what}: {' '.join(str(exc).split())}") from exc
    interrupt.reclaim()  # a kill stops the batch as Ctrl-C does, not through Ray's stack dump
    return True


def _largest_node_cpus(ray: ModuleType) -> float:
    """The CPUs of the cluster's largest live machine: the most threads one run can have."""
    nodes = [n for n in ray.nodes() if n.get("Alive")]
    return max((float(n.get("Resources", {}).get("CPU", 0)) for n in nodes), default=0.0)


def _check_capacity(specs: list[RunSpec], cpus: float, source: str) -> None:
    """Every run fits on one machine of the cluster, else it would wait forever."""
    for spec in specs:
        if spec.threads > cpus:
            raise NicepipeError(f"{_at(source, spec.entry)}threads {spec.threads}: no machine of the Ray cluster has that many CPUs (at most {cpus:g}; see --cpus)")


class _Progress:
    """One stderr line per finished run: done / running / failed counts and an ETA."""

    def __init__(self, specs: list[RunSpec], cpus: float, say: Callable[[str], None], warn: Callable[[str], None]):
        self.total, self.cpus, self.say, self.warn = len(specs), cpus, say, warn
        self.done = self.failed = 0
        self.started = time.perf_counter()

    def running(self, pending: list[RunSpec]) -> int:
        """How many of the pending runs hold CPUs now, on a cluster of ``cpus``."""
        free, n = self.cpus, 0
        for spec in pending:  # Ray starts them in order while CPUs are free
            if spec.threads <= free:
                free -= spec.threads
                n += 1
        return n

    def finished(self, spec: RunSpec, outcome: dict, pending: list[RunSpec]) -> None:
        """Count a finished run and print its line (a failure through ``warn``, which ``-q`` keeps)."""
        errors = outcome["errors"]
        self.done += 1
        self.failed += bool(errors)
        elapsed = time.perf_counter() - self.started
        eta = elapsed / self.done * (self.total - self.done)
        head = (f"[{self.done}/{self.total} finished, {self.running(pending)} running, {self.failed} failed"
                + (f", ETA {_duration(eta)}]" if pending else f", {_duration(elapsed)}]"))
        if errors:
            stage, line = next(iter(errors.items()))
            self.warn(f"{head} {spec.title}: failed ({stage}): {line}")
        else:
            self.say(f"{head} {spec.title}: {', '.join(outcome['ran']) or 'nothing to do'}")


def _duration(seconds: float) -> str:
    seconds = int(round(seconds))
    return f"{seconds} s" if seconds < 120 else f"{seconds // 60} min {seconds % 60:02d} s"


def _collect(ray: ModuleType, ref: object) -> dict:
    """A task's outcome; a task that died (killed worker, lost machine) as a failed check."""
    try:
        return ray.get(ref)
    except Exception as exc:  # noqa: BLE001 - Ray's errors of a dead task: one line, the batch goes on
        line = " ".join(str(exc).split("\n")[0].split()) or type(exc).__name__
        return {"ran": [], "errors": {"task": f"{type(exc).__name__}: {line}"}, "blocked": [], "tracebacks": {}}


def _cancel(ray: ModuleType, refs: list) -> None:
    """Stop the runs: a KeyboardInterrupt in each, then a kill for those still going after 10 s."""
    for ref in refs:
        with contextlib.suppress(Exception):
            ray.cancel(ref)
    with contextlib.suppress(Exception):
        _, left = ray.wait(refs, num_returns=len(refs), timeout=10)
        for ref in left:
            ray.cancel(ref, force=True)


def drive(ray: ModuleType, specs: list[RunSpec], cpus: float, *, say: Callable[[str], None], warn: Callable[[str], None],
          verbose: bool = False) -> dict[str, dict]:
    """Submit one task per run (``num_cpus`` = its threads, a fresh worker each) and gather the
    outcomes as they come; Ctrl-C cancels every task and re-raises."""
    remote = ray.remote(max_calls=1)(run_task)
    pending = {remote.options(num_cpus=s.threads, num_gpus=1 if (s.device or "").startswith("cuda") else 0, name=s.name).remote(s): s
               for s in specs}
    progress = _Progress(specs, cpus, say, warn)
    outcomes: dict[str, dict] = {}
    try:
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=1.0)
            interrupt.check()
            for ref in ready:
                spec = pending.pop(ref)
                outcomes[spec.name] = _collect(ray, ref)
                progress.finished(spec, outcomes[spec.name], list(pending.values()))
                if verbose:
                    for tb in outcomes[spec.name]["tracebacks"].values():
                        warn(tb.rstrip())
    except KeyboardInterrupt:
        _cancel(ray, list(pending))
        warn(f"nicepipe: batch stopped: {len(outcomes)} of {len(specs)} runs finished, {len(pending)} stopped; "
             "the same command continues the batch")
        raise
    return outcomes


def triage(plan: Plan) -> tuple[dict[str, dict], list[RunSpec]]:
    """Outcomes of the runs that need no task (finished, or a folder that cannot serve) and the runs to do."""
    outcomes: dict[str, dict] = {}
    todo = []
    for spec in plan.runs:
        stages, problem = run_state(spec)
        if problem is not None:
            outcomes[spec.name] = {"ran": [], "errors": {"check": problem}, "blocked": [], "tracebacks": {}}
        elif not stages:
            outcomes[spec.name] = {"ran": [], "errors": {}, "blocked": [], "tracebacks": {}}
        else:
            todo.append(spec)
    return outcomes, todo


def _silent(_: str) -> None:
    return None


def run_batch(plan: Plan, *, address: str | None = None, cpus: int | None = None, verbose: bool = False,
              say: Callable[[str], None] = _silent, warn: Callable[[str], None] = _silent) -> BatchResult:
    """Run what the plan still needs on Ray (a local cluster unless ``address``; one already
    connected is used and left running), then write the batch folder."""
    ray = import_ray()
    if ray.is_initialized() or address is None:  # else known only once joined
        capacity = _largest_node_cpus(ray) if ray.is_initialized() else float(cpus or os.cpu_count() or 1)
        _check_capacity(list(plan.runs), capacity, plan.source)
    started = time.perf_counter()
    folder = ensure_writable_dir(plan.folder)
    write_text_atomic(folder / "plan.yaml", plan_yaml(plan))
    outcomes, todo = triage(plan)
    finished = sum(1 for o in outcomes.values() if not o["errors"])
    say(f"batch {plan.name}: {len(plan.runs)} runs, {finished} finished earlier, {len(todo)} to do")
    for spec in plan.runs:
        if spec.name in outcomes and outcomes[spec.name]["errors"]:
            warn(f"{spec.title}: failed: {outcomes[spec.name]['errors']['check']}")
    if todo:
        own = start_ray(ray, address=address, cpus=cpus, verbose=verbose)
        try:
            capacity = _largest_node_cpus(ray)
            _check_capacity(todo, capacity, plan.source)
            say(f"Ray: {'joined ' + address if address else 'local cluster' if own else 'connected cluster'}, "
                f"{ray.cluster_resources().get('CPU', 0):g} CPUs")
            outcomes |= drive(ray, todo, float(ray.cluster_resources().get("CPU", capacity)), say=say, warn=warn, verbose=verbose)
        finally:
            if own:
                ray.shutdown()
    rows, results = summary_rows(plan, outcomes)
    groups = summary_groups(rows)
    methods = method_groups(rows)
    seconds = time.perf_counter() - started
    written = write_summaries(plan, rows, groups, results, seconds, methods)
    return BatchResult(folder, rows, groups, written, seconds, methods)


# ----------------------------------------------------------------------------- summaries
def _method_status(spec: RunSpec, outcome: dict, stages: tuple[str, ...]) -> tuple[str, str | None]:
    """``done``, ``skipped`` or ``failed`` for one method's stages, and the error that failed it."""
    errors = outcome["errors"]
    upstream = ("check", "task", "reconstruct") + stages
    for stage in upstream:
        if stage in errors:
            return "failed", f"{stage}: {errors[stage]}"
    if any(s in outcome["blocked"] for s in stages):
        first = next((f"{s}: {e}" for s, e in errors.items()), "an earlier stage failed")
        return "failed", first
    return ("done" if any(s in outcome["ran"] for s in ("reconstruct",) + stages) else "skipped"), None


def summary_rows(plan: Plan, outcomes: dict[str, dict]) -> tuple[list[dict], list[dict]]:
    """One row per run, method (NICE-SLAM, and TSDF-Fusion at each planned resolution) and culling
    protocol, with its metrics from the run's ``metrics.json``; and those results in full, for the legend."""
    rows, results = [], []
    for spec in plan.runs:
        outcome = outcomes[spec.name]
        spent = _json(spec.record).get("seconds") or {}
        for method, protocol, source, stages in spec.method_stages():
            status, error = _method_status(spec, outcome, stages)
            metrics = RunLayout(spec.run_dir).eval_dir(source, None, protocol) / "metrics.json"
            result = _json(metrics) if status != "failed" else {}
            seconds = [spent[s] for s in stages if s in spent]
            rows.append({"sequence": f"{spec.dataset}/{spec.scene}", "preset": spec.preset, "label": spec.label, "method": method,
                         "protocol": protocol, "seed": spec.seed, "threads": spec.threads, "status": status,
                         **{k: result.get(k) for k in SUMMARY_KEYS},
                         "seconds": round(sum(seconds), 1) if len(seconds) == len(stages) else None,
                         "run": spec.name, "error": error})
            if result:
                results.append({k: result.get(k) for k in SUMMARY_KEYS} | {"settings": result.get("settings")})
    return rows, results


def _spread(values: list[float]) -> dict[str, float]:
    return {"mean": statistics.fmean(values), "std": statistics.pstdev(values), "n": len(values)}


def _group_key(row: dict) -> tuple[str, str, str, str]:
    return row["sequence"], row["label"], row["method"], row["protocol"]


def summary_groups(rows: list[dict]) -> list[dict]:
    """Per sequence, label, method and protocol: mean and (population) std over the seeds of each metric,
    as :func:`~nicepipe.tools.evaluation.report.aggregate_runs` computes them, and of the seconds."""
    groups = []
    for key in dict.fromkeys(map(_group_key, rows)):
        members = [r for r in rows if _group_key(r) == key]
        ok = [r for r in members if r["status"] != "failed"]
        stats = {k: v for k, v in aggregate_runs(ok).items() if k in SUMMARY_KEYS}
        seconds = [r["seconds"] for r in ok if r["seconds"] is not None]
        if seconds:
            stats["seconds"] = _spread(seconds)
        seq, label, method, protocol = key
        groups.append({"sequence": seq, "label": label, "preset": members[0]["preset"], "method": method, "protocol": protocol,
                       "runs": len(members), "finished": len(ok), "seeds": [r["seed"] for r in ok], "metrics": stats})
    return groups


def is_baseline(row: dict) -> bool:
    """The row (or group) is a TSDF-Fusion baseline, not a run's own mesh."""
    return str(row["method"]).startswith("tsdf-")


def method_name(row: dict, fused_labels: set[str]) -> str:
    """A row's method in the table per method: the entry's label for the SLAM mesh, ``tsdf-N`` for
    the baseline (``tsdf-N (label)`` when runs of several labels are fused: their poses differ)."""
    if not is_baseline(row):
        return row["label"]
    return row["method"] if len(fused_labels) <= 1 else f"{row['method']} ({row['label']})"


def method_key(row: dict, fused: set[str]) -> tuple[str, bool, str]:
    """(protocol, baseline, method) of a summary row: the row of :func:`method_groups` it counts in;
    ``fused`` holds the labels whose runs a baseline fused."""
    return row["protocol"], is_baseline(row), method_name(row, fused)


def method_groups(rows: list[dict]) -> list[dict]:
    """The paper's Table 2: per protocol and method, mean and (population) std of each metric over
    every run of the method (sequences x seeds), failed runs left out. A baseline fuses its run's
    poses, so its ATE is that run's and is left out; SLAM methods come first, then the baselines."""
    fused = {r["label"] for r in rows if is_baseline(r)}
    order = sorted(dict.fromkeys(method_key(r, fused) for r in rows),
                   key=lambda k: ([r["protocol"] for r in rows].index(k[0]), k[1]))
    methods = []
    for protocol, baseline, name in order:
        members = [r for r in rows if method_key(r, fused) == (protocol, baseline, name)]
        ok = [r for r in members if r["status"] != "failed"]
        keys = [k for k in METHOD_KEYS if not (baseline and k == "ate_rmse_cm")]
        stats = aggregate_runs(ok)
        methods.append({"protocol": protocol, "method": name, "baseline": baseline, "runs": len(members), "finished": len(ok),
                        "sequences": list(dict.fromkeys(r["sequence"] for r in ok)), "metrics": {k: stats[k] for k in keys if k in stats}})
    return methods


def _pm(stat: dict | None, digits: int = 2) -> str:
    return "n/a" if not stat else f"{stat['mean']:.{digits}f} ± {stat['std']:.{digits}f}"


def _value(v: object, digits: int = 2) -> str:
    return "n/a" if v is None else f"{v:.{digits}f}" if isinstance(v, float) else str(v)


def _preset_name(row: dict) -> str:
    return row["preset"] if row["label"] == row["preset"] else f"{row['label']} ({row['preset']})"


def _several_protocols(items: list[dict]) -> bool:
    return len({i["protocol"] for i in items}) > 1


def _count(item: dict) -> str:
    return f"{item['finished']}" + (f" of {item['runs']}" if item["finished"] < item["runs"] else "")


def group_table(groups: list[dict]) -> tuple[list[str], list[list[str]]]:
    """One row per sequence, preset, method (and protocol, where the plan has several): mean ± std over the seeds."""
    culling = _several_protocols(groups)
    header = ["sequence", "preset", "method", *(["protocol"] if culling else []), "runs", *(LABELS[k] for k in SUMMARY_KEYS), "seconds"]
    rows = [[g["sequence"], _preset_name(g), g["method"], *([g["protocol"]] if culling else []), _count(g),
             *(_pm(g["metrics"].get(k)) for k in SUMMARY_KEYS), _pm(g["metrics"].get("seconds"), 0)] for g in groups]
    return header, rows


def _better(key: str) -> str:
    return "↑" if key in HIGHER_IS_BETTER else "↓"


def method_table(methods: list[dict], protocol: str | None = None) -> tuple[list[str], list[list[str]]]:
    """The table per method: ``protocol``'s rows, or every row with a protocol column; each metric's
    header says which way is better (↓ lower, ↑ higher); a baseline's ATE reads "-"."""
    shown = [m for m in methods if protocol is None or m["protocol"] == protocol]
    culling = protocol is None
    header = [*(["protocol"] if culling else []), "method", "runs", *(f"{SHORT_LABELS[k]} {_better(k)}" for k in METHOD_KEYS)]
    rows = [[*([m["protocol"]] if culling else []), m["method"], _count(m),
             *("-" if m["baseline"] and k == "ate_rmse_cm" else _pm(m["metrics"].get(k)) for k in METHOD_KEYS)] for m in shown]
    return header, rows


def run_table(rows: list[dict]) -> tuple[list[str], list[list[str]]]:
    """One row per run, method (and protocol, where the plan has several): its status, metrics, seconds and folder."""
    culling = _several_protocols(rows)
    header = ["sequence", "preset", "seed", "method", *(["protocol"] if culling else []), "status", *(LABELS[k] for k in SUMMARY_KEYS),
              "seconds", "run"]
    body = [[r["sequence"], _preset_name(r), str(r["seed"]), r["method"], *([r["protocol"]] if culling else []), r["status"],
             *(_value(r[k]) for k in SUMMARY_KEYS), _value(r["seconds"], 0), r["run"]] for r in rows]
    return header, body


def text_table(header: list[str], rows: list[list[str]], left: int = 3) -> str:
    """A plain-text table, the first ``left`` columns left-aligned, the rest right-aligned."""
    widths = [max(len(str(r[c])) for r in [header, *rows]) for c in range(len(header))]
    line = lambda r: "  ".join(str(x).ljust(w) if c < left else str(x).rjust(w) for c, (x, w) in enumerate(zip(r, widths)))  # noqa: E731
    return "\n".join([line(header), "  ".join("-" * w for w in widths), *(line(r) for r in rows)])


def _markdown_table(header: list[str], rows: list[list[str]]) -> list[str]:
    return ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|", *("| " + " | ".join(r) + " |" for r in rows)]


def run_counts(rows: list[dict]) -> dict[str, int]:
    """Runs (not rows: a baseline or a second protocol is another row of its run) failed, done now or finished earlier."""
    status: dict[str, set[str]] = {}
    for r in rows:
        status.setdefault(r["run"], set()).add(r["status"])
    pick = lambda found: "failed" if "failed" in found else "done" if "done" in found else "skipped"  # noqa: E731
    picked = [pick(found) for found in status.values()]
    return {s: picked.count(s) for s in ("done", "skipped", "failed")}


def _legend(rows: list[dict], results: list[dict]) -> list[str]:
    """The metric legend; under several protocols, one representative result per protocol (a batch
    shares its evaluation settings), so each culling is named once, for the rows marked with it."""
    protocols = list(dict.fromkeys(r["protocol"] for r in rows))
    if len(protocols) < 2:
        return metric_legend(results, markdown=True) if results else []
    chosen, names = [], []
    for protocol in protocols:
        mine = [r for r in results if ((r.get("settings") or {}).get("culling") or {}).get("protocol") == protocol]
        if mine:
            chosen.append({k: next((r[k] for r in mine if r.get(k) is not None), None) for k in SUMMARY_KEYS} | {"settings": mine[0]["settings"]})
            names.append(f"the tables and rows marked {protocol}")
    return metric_legend(chosen, names, markdown=True) if chosen else []


def summary_markdown(plan: Plan, rows: list[dict], groups: list[dict], results: list[dict], seconds: float, *, plot: bool,
                     methods: list[dict] | None = None) -> str:
    """``summary.md``: the table per method (the paper's Table 2), the table over seeds, the runs,
    the failures, the metric legend and the spread plot."""
    counts = run_counts(rows)
    methods = method_groups(rows) if methods is None else methods
    lines = [f"# Batch {plan.name}", "",
             f"{len(plan.runs)} runs: {counts['done']} done now, {counts['skipped']} finished earlier, {counts['failed']} failed; "
             f"{_duration(seconds)} of wall time. The plan as resolved: `plan.yaml`.", "",
             "## Mean ± std per method", "",
             "Over every run of a method: all its sequences and seeds, failed runs left out (population standard deviation). "
             "A method is an entry's label; `tsdf-N` is TSDF-Fusion at N³ with the poses of the run it fuses, so its ATE is "
             "that run's and reads -. Lower is better (↓) for ATE, depth L1, accuracy and completion; higher (↑) for the "
             "completion ratio.", ""]
    for protocol in dict.fromkeys(m["protocol"] for m in methods):
        lines += [f"### Culling `{protocol}`", "", *_markdown_table(*method_table(methods, protocol)), ""]
    lines += ["## Mean ± std over the seeds", "",
              "Population standard deviation, as `nicepipe evaluate` reports over several runs; failed runs are left out.", ""]
    lines += _markdown_table(*group_table(groups))
    lines += ["", "## Runs", ""] + _markdown_table(*run_table(rows))
    failed = [r for r in rows if r["status"] == "failed"]
    if failed:
        lines += ["", "## Failed", ""] + [f"- `{r['run']}` ({r['method']}" + (f", {r['protocol']}" if _several_protocols(rows) else "")
                                          + f"): {r['error']}" for r in failed]
    lines += ["", "## Metrics", "", *_legend(rows, results),
              "- **seconds**: wall time of the run's stages (reconstruct, mesh, cull and evaluate; for TSDF-Fusion the fusion and "
              "its evaluation), including the earlier part of a resumed run", ""]
    if plot:
        lines += ["## Spread over the seeds", "", "![per method](methods.png)", "", "![spread](spread.png)", ""]
    return "\n".join(lines)


def summary_csv(rows: list[dict]) -> str:
    """``summary.csv``: the rows as they are in ``summary.json``."""
    out = io.StringIO()
    writer = csv.DictWriter(out, fieldnames=list(rows[0]) if rows else ["run"], lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    return out.getvalue()


def spread_plot(path: Path, rows: list[dict], groups: list[dict]) -> bool:
    """``spread.png``: per metric, a box per sequence (and preset, method) over the seeds; False when no run finished."""
    import matplotlib  # here: only the summary plots with it

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = [k for k in SUMMARY_KEYS if any(r[k] is not None and r["status"] != "failed" for r in rows)]
    if not keys:
        return False
    culling = _several_protocols(groups)
    names = [f"{g['sequence']}\n{g['label']}" + (f"\n{g['method']}" if is_baseline(g) else "")
             + (f"\n{g['protocol']}" if culling else "") for g in groups]
    cols = 1 if len(groups) > 12 else min(3, len(keys))  # a wide plan: a metric per line
    n_rows = -(-len(keys) // cols)
    width = max(3.2, 0.9 * len(groups) + 1.4)
    fig, axes = plt.subplots(n_rows, cols, figsize=(width * cols, 3.6 * n_rows), squeeze=False)
    for ax in axes.flat[len(keys):]:
        ax.set_visible(False)
    for ax, key in zip(axes.flat, keys):
        _box(ax, key, rows, groups, names)
    fig.tight_layout()
    with atomic_path(Path(path)) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)
    return True


def methods_plot(path: Path, rows: list[dict], methods: list[dict]) -> bool:
    """``methods.png``: the table per method as bars, a row of metrics per protocol: the mean of each
    method's runs with its std, and every run as a point; False when no run finished."""
    import matplotlib  # here: only the summary plots with it

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    protocols = list(dict.fromkeys(m["protocol"] for m in methods))
    keys = [k for k in METHOD_KEYS if any(k in m["metrics"] for m in methods)]
    if not keys or not protocols:
        return False
    fused = {r["label"] for r in rows if is_baseline(r)}
    width = max(2.6, 0.55 * max(sum(1 for m in methods if m["protocol"] == p) for p in protocols) + 1.2)
    fig, axes = plt.subplots(len(protocols), len(keys), figsize=(width * len(keys), 3.2 * len(protocols)), squeeze=False)
    for row, protocol in enumerate(protocols):
        for col, key in enumerate(keys):
            ax = axes[row, col]
            shown = [m for m in methods if m["protocol"] == protocol and key in m["metrics"]]
            for x, m in enumerate(shown):
                stat = m["metrics"][key]
                ax.bar(x, stat["mean"], yerr=stat.get("std") or 0.0, color="tab:grey" if m["baseline"] else "tab:blue",
                       alpha=0.55, capsize=3)
                values = [r[key] for r in rows if r["status"] != "failed" and r[key] is not None
                          and method_key(r, fused) == (protocol, m["baseline"], m["method"])]
                ax.plot([x] * len(values), values, "o", color="black", markersize=2.5, alpha=0.6)
            ax.set_xticks(range(len(shown)))
            ax.set_xticklabels([m["method"] for m in shown], fontsize=7, rotation=30, ha="right")
            better = "higher" if key in HIGHER_IS_BETTER else "lower"
            ax.set_title(f"{SHORT_LABELS[key]}, {better} is better" + (f"\nculling {protocol}" if len(protocols) > 1 else ""), fontsize=8)
            ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    with atomic_path(Path(path)) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)
    return True


def _box(ax, key: str, rows: list[dict], groups: list[dict], names: list[str]) -> None:  # noqa: ANN001 - a matplotlib Axes
    """One metric's boxes, a box per group with its seeds as points; the ATE of a baseline (the run's
    own poses) and under a second protocol (the same trajectory) left out."""
    first = groups[0]["protocol"] if groups else None
    shown = [i for i, g in enumerate(groups) if key != "ate_rmse_cm" or (not is_baseline(g) and g["protocol"] == first)]
    data = [[r[key] for r in rows if _group_key(r) == _group_key(groups[i]) and r["status"] != "failed" and r[key] is not None]
            for i in shown]
    positions = [x + 1 for x, d in enumerate(data) if d]
    ax.boxplot([d for d in data if d], positions=positions, widths=0.5)
    for x, d in zip(positions, [d for d in data if d]):
        ax.plot([x] * len(d), d, "o", color="tab:blue", alpha=0.6, markersize=4)
    better = "higher" if key == "completion_ratio_pct" else "lower"
    ax.set_title(f"{LABELS[key]}, {better} is better", fontsize=9)
    ax.set_xticks(range(1, len(shown) + 1))
    ax.set_xticklabels([names[i] for i in shown], fontsize=7)
    ax.grid(axis="y", alpha=0.3)


def write_summaries(plan: Plan, rows: list[dict], groups: list[dict], results: list[dict], seconds: float,
                    methods: list[dict] | None = None) -> list[Path]:
    """``summary.json``, ``summary.csv``, ``summary.md``, ``methods.png`` and ``spread.png`` in the batch folder, each atomically."""
    folder = ensure_writable_dir(plan.folder)
    methods = method_groups(rows) if methods is None else methods
    body = {"batch": plan.name, "plan": str(folder / "plan.yaml"), "workspace": str(plan.workspace), "seconds": round(seconds, 1),
            "evaluation": plan.evaluation.as_mapping(), "runs": rows, "groups": groups, "methods": methods}
    write_text_atomic(folder / "summary.json", json.dumps(body, indent=2) + "\n")
    write_text_atomic(folder / "summary.csv", summary_csv(rows))
    plot = spread_plot(folder / "spread.png", rows, groups) and methods_plot(folder / "methods.png", rows, methods)
    write_text_atomic(folder / "summary.md", summary_markdown(plan, rows, groups, results, seconds, plot=plot, methods=methods))
    plots = [folder / "methods.png", folder / "spread.png"] if plot else []
    return [folder / "summary.md", folder / "summary.json", folder / "summary.csv"] + plots
