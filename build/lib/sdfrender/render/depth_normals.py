"""A rendered view: depth (ray distance, 0 on a miss) and unit world-space normals, as numpy images."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class DepthNormals:
    depth: np.ndarray    # (H, W) float32, ray distance from the sensor's near plane; 0 where nothing was hit
    normals: np.ndarray  # (H, W, 3) float32, unit world-space normals facing the camera; 0 where nothing was hit

    @property
    def hit(self) -> np.ndarray:
        return self.depth > 0
