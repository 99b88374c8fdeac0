"""Where a mesh departs from the ground truth's planes: a map of each sample's offset.

``flatness_cm`` (tools/evaluation/flatness.py) is one number; this draws what it pools. For the
largest planes of the ground truth (floor, walls), every sample of each mesh whose nearest
ground-truth point lies on that plane within ``--band`` is plotted at its place in the plane,
coloured by its signed offset from the plane's mean offset of that mesh, with the grid's mid-voxel
lines over it (``--voxel``): lumps locked to the grid show as a pattern of that period, warps and
curled edges as broad patches. Prints one JSON line: per mesh and plane, the samples and their RMS
(cm), and the share of the variance explained by the sample's phase within the voxel (0: none).

Usage: ``python benchmarks/flatness_map.py GT.ply LABEL=MESH.ply [LABEL=MESH.ply ...] --out PNG
[--planes 0,1] [--band 0.05] [--voxel 0.32] [--origin X,Y,Z] [--samples 200000]``
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import trimesh  # noqa: E402

from nicepipe.tools.evaluation.flatness import ground_truth_planes, plane_residuals  # noqa: E402

PHASE_BINS = 8  # bins of the phase within a voxel along each in-plane axis


def plane_offsets(gt: trimesh.Trimesh, planes: list, points: np.ndarray, band: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per plane, the samples (K, 3) that belong to it and their signed offsets (K,) about their
    mean, as ``flatness_cm`` takes them."""
    plane, x, residual = plane_residuals(points, gt, planes, band)
    return [(x[plane == i], residual[plane == i]) for i in range(len(planes))]


def phase_share(points: np.ndarray, offsets: np.ndarray, normal: np.ndarray, voxel: float, origin: np.ndarray) -> float | None:
    """Share of the offsets' variance that their phase within a voxel explains (binned means)."""
    if len(offsets) < PHASE_BINS**2 or offsets.var() == 0:
        return None
    axes = [k for k in range(3) if abs(normal[k]) < 0.5][:2]
    phase = np.floor(((points[:, axes] - origin[axes]) % voxel) / voxel * PHASE_BINS).astype(int).clip(0, PHASE_BINS - 1)
    bins = phase[:, 0] * PHASE_BINS + phase[:, 1]
    counts = np.bincount(bins, minlength=PHASE_BINS**2)
    sums = np.bincount(bins, weights=offsets, minlength=PHASE_BINS**2)
    means = np.divide(sums, counts, out=np.zeros_like(sums), where=counts > 0)
    return float((counts * means**2).sum() / counts.sum() / offsets.var())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("gt", type=Path, help="ground-truth mesh")
    parser.add_argument("meshes", nargs="+", metavar="LABEL=MESH", help="meshes to map, each with its label")
    parser.add_argument("--out", type=Path, required=True, help="PNG to write")
    parser.add_argument("--planes", default="0,1", help="which planes, largest first from 0 (a room's floor and ceiling are two)")
    parser.add_argument("--band", type=float, default=0.05, help="a sample's distance to its plane (m), as flatness's threshold")
    parser.add_argument("--voxel", type=float, default=0.32, help="grid period drawn and tested (m): the mid voxel")
    parser.add_argument("--origin", default="0,0,0", help="a grid vertex (the run's bound minimum, run.json)")
    parser.add_argument("--samples", type=int, default=200_000)
    args = parser.parse_args(argv)
    labelled = []
    for item in args.meshes:
        label, sep, path = item.partition("=")
        if not sep or not Path(path).is_file():
            parser.error(f"expected LABEL=MESH with an existing mesh, got {item!r}")
        labelled.append((label, Path(path)))
    origin = np.array([float(v) for v in args.origin.split(",")])
    gt = trimesh.load(args.gt, process=False)
    every = ground_truth_planes(gt)
    try:
        picked = [int(v) for v in args.planes.split(",")]
    except ValueError:
        parser.error(f"--planes: expected indices such as 0,2, got {args.planes!r}")
    if not every or max(picked) >= len(every) or min(picked) < 0:
        print(f"{args.gt}: {len(every)} planes of 1 m² or more, asked for {args.planes}", file=sys.stderr)
        return 1
    planes = [every[i] for i in picked]
    fig, axes = plt.subplots(len(labelled), len(planes), figsize=(4.2 * len(planes), 3.6 * len(labelled)), squeeze=False)
    report: dict[str, list] = {}
    for r, (label, path) in enumerate(labelled):
        mesh = trimesh.load(path, process=False)
        points = np.asarray(trimesh.sample.sample_surface(mesh, args.samples, seed=0)[0], dtype=np.float64)
        report[label] = []
        for c, (plane, (p, d)) in enumerate(zip(planes, plane_offsets(gt, planes, points, args.band))):
            share = phase_share(p, d, plane.normal, args.voxel, origin)
            rms = float(100 * np.sqrt(np.mean(d**2))) if len(d) else None
            report[label].append({"plane": picked[c], "area_m2": round(plane.area, 2), "samples": int(len(d)),
                                  "rms_cm": None if rms is None else round(rms, 3),
                                  "phase_share": None if share is None else round(share, 3)})
            ax = axes[r, c]
            axes_in = [k for k in range(3) if abs(plane.normal[k]) < 0.5][:2]
            lo, hi = gt.submesh([plane.faces], append=True).bounds
            image = ax.scatter(p[:, axes_in[0]], p[:, axes_in[1]], c=100 * d, s=0.3, cmap="coolwarm", vmin=-3, vmax=3)
            for k, draw in ((axes_in[0], ax.axvline), (axes_in[1], ax.axhline)):
                for t in np.arange(origin[k] + np.ceil((lo[k] - origin[k]) / args.voxel) * args.voxel, hi[k], args.voxel):
                    draw(t, lw=0.2, color="0.3")
            ax.set_xlim(lo[axes_in[0]], hi[axes_in[0]])
            ax.set_ylim(lo[axes_in[1]], hi[axes_in[1]])
            ax.set_aspect("equal")
            ax.set_title(f"{label}, plane {picked[c]} ({plane.area:.1f} m²): RMS {rms if rms is not None else float('nan'):.2f} cm", fontsize=8)
            ax.set_xlabel("xyz"[axes_in[0]] + " (m)", fontsize=7)
            ax.set_ylabel("xyz"[axes_in[1]] + " (m)", fontsize=7)
    fig.colorbar(image, ax=axes.ravel().tolist(), label="offset from the plane's mean offset (cm)")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_name(f".{args.out.stem}.partial.png")
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    tmp.replace(args.out)
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
