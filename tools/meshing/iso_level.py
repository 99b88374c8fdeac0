"""The occupancy level at which a run's mesh is extracted: by default, the level its own map has
at its own sensor depth.

The paper meshes the fine occupancy at 0.5 (logit 0). That is where the surface lies only for a
field that steps from 0 to 1 within a sample or two. Rendering reads occupancy as the opacity of
each sample, so depth is fitted where the accumulated opacity reaches about one half; a field
that rises over several centimetres has its rendered surface there, in front of its 0.5
crossing. nicepipe's maps are that soft (docs/evaluation.md, "Meshing choices"): at the sensor-depth
points of synthetic room 1 (100 frames, cpu preset) the fine occupancy has a median of 0.25, and
0.5 lies about 2 cm behind; on ICL-NUIM the median is 0.12. A mesh at 0.5 then sits behind the
measured surface, which costs accuracy, and under occlusion-aware culling (``co-slam``, 3 cm
tolerance) its surface is culled as hidden.

``auto`` reads the fine occupancy at the run's sensor-depth sample (the points the observed hull
is built from: every 5th frame's depth at the estimated poses) that lie in mapped space, and
meshes at their median, so that half the measured points lie on the occupied side of the mesh.
It uses the run's own depth and poses, never the ground truth.

A field that renders a volume density σ (iMAP*, ``imap.render: density``) is meshed on its
occupancy 1 − exp(−σ δ) at ``imap.density_step``, which is linear in σ near 0 rather than
saturated, so its level is not held above 0.05: only above :data:`DENSITY_FLOOR`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from nicepipe.errors import NicepipeError
from nicepipe.pipeline.observed import ObservedSpace
from nicepipe.pipeline.scene import SceneRepresentation

PAPER_LEVEL = 0.5
LEVEL_RANGE = (0.05, 0.95)  # an auto level is clipped to this, away from the saturated ends of the occupancy
DENSITY_FLOOR = 1e-4  # a density field's auto level stops here (sigma 6e-4 / m at a 0.16 m step), not at 0.05
MIN_POINTS = 100  # fewer mapped sensor-depth points than this: auto falls back to PAPER_LEVEL


@dataclass(frozen=True)
class IsoLevel:
    """The level marching cubes uses, and where it came from."""

    level: float
    source: str  # "given" or "sensor depth"
    points: int = 0  # mapped sensor-depth points read (auto)
    quartiles: tuple[float, float, float] | None = None  # of the fine occupancy at them
    note: str = ""  # why auto fell back to the paper's level, if it did
    density_quartiles: tuple[float, float, float] | None = None  # of sigma (1/m) at them, for a density field

    def summary(self) -> dict:
        out: dict = {"level": self.level, "source": self.source}  # unrounded: --level with it remakes the mesh
        if self.source == "sensor depth":
            out["points"] = self.points
            out["occupancy_quartiles"] = None if self.quartiles is None else [round(q, 4) for q in self.quartiles]
            if self.density_quartiles is not None:
                out["density_quartiles"] = [round(q, 4) for q in self.density_quartiles]
        if self.note:
            out["note"] = self.note
        return out


def describe_level(summary: dict) -> str:
    """One phrase for the mesh command's output line, from :meth:`IsoLevel.summary`."""
    if summary["source"] == "given":
        return f"level {summary['level']:g}"
    if summary.get("note"):
        return f"level {summary['level']:g} ({summary['note']})"
    if summary.get("density_quartiles"):
        return (f"level {summary['level']:.4g}, the median occupancy (density {summary['density_quartiles'][1]:.4g} / m) "
                f"at {summary['points']} sensor-depth points")
    return f"level {summary['level']:.3f}, the median fine occupancy at {summary['points']} sensor-depth points"


def parse_level(text: str) -> float | str:
    """``--level``: ``auto`` or a number strictly between 0 and 1."""
    if str(text).strip().lower() == "auto":
        return "auto"
    try:
        value = float(text)
    except ValueError:
        raise NicepipeError(f"mesh level must be 'auto' or a number between 0 and 1, got {text!r}") from None
    if not 0.0 < value < 1.0:
        raise NicepipeError(f"mesh level must lie strictly between 0 and 1, got {value:g}")
    return value


@torch.no_grad()
def sensor_depth_level(scene: SceneRepresentation, observed: ObservedSpace | None, points: np.ndarray, chunk: int = 65536) -> IsoLevel:
    """The median fine occupancy of ``scene`` at the world ``points`` (M, 3) that lie in its bound
    and (given ``observed``) in mapped space, clipped to :data:`LEVEL_RANGE` (a density field's
    lower end: :data:`DENSITY_FLOOR`)."""
    p = torch.as_tensor(np.asarray(points, dtype=np.float64).reshape(-1, 3), dtype=torch.float32, device=scene.device)
    bound = scene.bound.to(p.device)
    keep = ((p >= bound[0]) & (p <= bound[1])).all(dim=1)
    if observed is not None and len(p):
        keep &= observed.contains(p).to(keep.device)
    p = p[keep]
    if len(p) < MIN_POINTS:
        return IsoLevel(PAPER_LEVEL, "sensor depth", int(len(p)), None,
                        f"only {len(p)} sensor-depth points in mapped space, so the paper's {PAPER_LEVEL:g}")
    results = [scene.query(p[s : s + chunk], "fine") for s in range(0, len(p), chunk)]
    occupancy = torch.cat([r.occupancy.float().cpu() for r in results]).numpy().astype(np.float64)
    q1, median, q3 = (float(v) for v in np.quantile(occupancy, [0.25, 0.5, 0.75]))
    density = None
    if all(r.density is not None for r in results):
        sigma = torch.cat([r.density.float().cpu() for r in results]).numpy().astype(np.float64)
        density = tuple(float(v) for v in np.quantile(sigma, [0.25, 0.5, 0.75]))
    low = DENSITY_FLOOR if density is not None else LEVEL_RANGE[0]
    level = float(np.clip(median, low, LEVEL_RANGE[1]))
    return IsoLevel(level, "sensor depth", int(len(p)), (q1, median, q3), density_quartiles=density)
