"""One RGB-D frame as every reader yields it, already in nicepipe's conventions."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Frame:
    """An RGB-D frame.

    ``rgb`` is uint8 (H, W, 3); ``depth`` float32 metres (H, W), 0 = no measurement; ``pose`` a
    c2w 4x4 float64 with OpenCV axes in the dataset's world frame, or ``None`` when unknown
    (stored as NaN).
    """

    index: int  # index in the source sequence
    timestamp: float  # seconds
    rgb: np.ndarray
    depth: np.ndarray
    pose: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.rgb.ndim != 3 or self.rgb.shape[2] != 3 or self.rgb.dtype != np.uint8:
            raise ValueError(f"frame {self.index}: rgb must be uint8 (H, W, 3), got {self.rgb.dtype} {self.rgb.shape}")
        if self.depth.shape != self.rgb.shape[:2]:
            raise ValueError(f"frame {self.index}: depth must be (H, W) = {self.rgb.shape[:2]}, got {self.depth.shape}")
        if self.pose is not None and np.shape(self.pose) != (4, 4):
            raise ValueError(f"frame {self.index}: pose must be 4x4, got {np.shape(self.pose)}")
