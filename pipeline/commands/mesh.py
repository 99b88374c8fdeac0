"""``nicepipe mesh``: marching cubes on a run's final scene model -> ``<run>/mesh.ply``."""

from __future__ import annotations

import click


@click.command()
@click.argument("run", required=False)
@click.option("--resolution", type=click.IntRange(16, 1024), default=256, show_default=True, help="Grid points along the longest side of the bound.")
@click.option("--voxel-size", type=float, default=None, help="Metres between grid points (overrides --resolution).")
@click.option("--no-predict", is_flag=True, help="Leave unobserved space empty instead of filling it with the coarse prediction.")
@click.pass_obj
def mesh(obj, run, resolution, voxel_size, no_predict) -> None:  # noqa: ANN001
    """Extract the mesh of RUN (name or folder; default: the most recent run)."""
    from nicepipe.pipeline.run_folder import load_run
    from nicepipe.pipeline.workspace import ensure_writable_dir, find_run
    from nicepipe.tools.mesh_sampling import save_open3d_mesh
    from nicepipe.tools.meshing import MeshSettings, extract_mesh

    run_dir = ensure_writable_dir(find_run(obj.workspace, run))  # before the minutes of marching cubes
    loaded = load_run(run_dir, obj.device)
    settings = MeshSettings(resolution=resolution, voxel_size=voxel_size, predict=not no_predict)
    result = extract_mesh(loaded.scene, loaded.observed, settings)
    out = run_dir / "mesh.ply"
    save_open3d_mesh(result, out)
    click.echo(f"{out}: {len(result.vertices)} vertices, {len(result.triangles)} triangles")
