"""``nicepipe cull MESH --trajectory FILE --sequence SEQ``: remove what no camera saw.

Calls :func:`nicepipe.tools.culling.cull_mesh_file`; a run-folder mode resolves a run's mesh,
trajectory and sequence into the same call.
"""

from __future__ import annotations

from pathlib import Path

import click


@click.command()
@click.argument("mesh", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--trajectory", type=click.Path(dir_okay=False, path_type=Path), required=True,
              help="Camera trajectory (TUM format) whose frusta define the seen space.")
@click.option("--sequence", required=True, help="Sequence (.h5 path, dataset/scene or scene): intrinsics, and depth for co-slam.")
@click.option("--protocol", type=click.Choice(["nice-slam", "co-slam"]), default="nice-slam", show_default=True,
              help="nice-slam: frustum test; co-slam: frustum and occlusion against the sensor depth.")
@click.option("--tolerance", type=float, default=0.03, show_default=True, help="co-slam: depth tolerance (m).")
@click.option("--max-dt", type=float, default=0.01, show_default=True, help="Timestamp window (s) matching poses to frames.")
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Output mesh (default: <mesh stem>_culled.ply beside MESH).")
@click.pass_obj
def cull(obj, mesh, trajectory, sequence, protocol, tolerance, max_dt, out) -> None:  # noqa: ANN001
    """Cull MESH to the space seen by the cameras of a trajectory."""
    from nicepipe.pipeline.workspace import find_sequence
    from nicepipe.tools.culling import cull_mesh_file

    summary = cull_mesh_file(mesh, trajectory, find_sequence(obj.workspace, sequence), protocol=protocol,
                             out=out, tolerance=tolerance, max_dt=max_dt)
    click.echo(
        f"culled {mesh} ({protocol}, {summary['poses']} poses): {summary['faces_in']} -> {summary['faces_out']} faces, "
        f"written to {summary['out']}"
    )
