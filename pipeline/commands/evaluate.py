"""``nicepipe evaluate``: trajectory and reconstruction metrics, plots and a report.

Plain-file mode: ``--trajectory EST.txt --gt-trajectory GT.txt`` (TUM format) and/or
``--mesh REC.ply --gt-mesh GT.ply``; with ``--trajectory`` and ``--sequence`` both meshes are
culled first. The command only resolves paths, builds
:class:`~nicepipe.tools.evaluation.EvaluationInputs` and calls
:func:`~nicepipe.tools.evaluation.evaluate_files`; a run-folder mode resolves a run's files into
the same inputs.
"""

from __future__ import annotations

import json
from pathlib import Path

import click

from nicepipe.errors import NicepipeError

_file = click.Path(dir_okay=False, path_type=Path)


@click.command()
@click.option("--trajectory", type=_file, default=None, help="Estimated trajectory (TUM format: t tx ty tz qx qy qz qw).")
@click.option("--gt-trajectory", type=_file, default=None, help="Ground-truth trajectory (TUM format); default: the --sequence poses.")
@click.option("--mesh", type=_file, default=None, help="Reconstructed mesh (.ply).")
@click.option("--gt-mesh", type=_file, default=None, help="Ground-truth mesh (.ply).")
@click.option("--sequence", default=None, help="Sequence (.h5 path, dataset/scene or scene): intrinsics and depth for culling.")
@click.option("--protocol", type=click.Choice(["nice-slam", "co-slam"]), default=None,
              help="Culling protocol before the 3D metrics (default nice-slam when --trajectory and --sequence are given).")
@click.option("--align", type=click.Choice(["se3", "sim3"]), default="se3", show_default=True, help="Trajectory alignment.")
@click.option("--max-dt", type=float, default=0.01, show_default=True, help="Largest timestamp difference (s) for associating poses.")
@click.option("--rpe-delta", type=click.IntRange(min=1), default=1, show_default=True, help="RPE pair distance in frames.")
@click.option("--samples", type=click.IntRange(min=1), default=200_000, show_default=True, help="Surface samples per mesh.")
@click.option("--threshold", type=float, default=0.05, show_default=True, help="Completion-ratio distance (m).")
@click.option("--depth-views", type=click.IntRange(min=0), default=1000, show_default=True, help="Random views for depth L1 (0: skip).")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of surface samples and views.")
@click.option("--icp", is_flag=True, help="Align the reconstruction to the ground truth with ICP first.")
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Write metrics.json, plots and report.md into this folder.")
@click.option("--json", "as_json", is_flag=True, help="Print the result as one JSON object on the last line.")
@click.pass_obj
def evaluate(obj, trajectory, gt_trajectory, mesh, gt_mesh, sequence, protocol, align, max_dt, rpe_delta,  # noqa: ANN001
             samples, threshold, depth_views, seed, icp, out_dir, as_json) -> None:
    """Evaluate a trajectory and/or a mesh against ground truth."""
    from nicepipe.pipeline.workspace import find_sequence
    from nicepipe.tools.evaluation import EvaluationInputs, EvaluationSettings, evaluate_files, to_jsonable, write_outputs
    from nicepipe.tools.report import terminal_table

    if trajectory is None and mesh is None:
        raise NicepipeError("nothing to evaluate: give --trajectory with --gt-trajectory, and/or --mesh with --gt-mesh")
    seq_path = find_sequence(obj.workspace, sequence) if sequence is not None else None
    inputs = EvaluationInputs(trajectory, gt_trajectory, mesh, gt_mesh, seq_path, protocol)
    settings = EvaluationSettings(align=align, max_dt=max_dt, rpe_delta=rpe_delta, n_samples=samples,
                                  threshold=threshold, depth_views=depth_views, seed=seed, icp=icp)
    outcome = evaluate_files(inputs, settings)
    if out_dir is not None:
        write_outputs(outcome, out_dir)
    result = to_jsonable(outcome.result)
    for group, reason in result["unavailable"].items():
        if group == "reconstruction" and mesh is not None or group == "trajectory" and trajectory is not None:
            click.echo(f"nicepipe: warning: {group} metrics unavailable: {reason}", err=True)
    click.echo(terminal_table(result))
    if out_dir is not None:
        click.echo(f"report: {out_dir / 'report.md'}")
    if as_json:
        click.echo(json.dumps(result, separators=(",", ":")))
