"""DeepSDF's unit-sphere normalization: ``normalized = (original + offset) * scale``.

The offset moves the bounding-box centre to the origin; the scale puts the
farthest vertex at radius ``1 / margin`` (DeepSDF's margin is 1.03), so the
shape fits inside the unit sphere with a little room to spare.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

DEEPSDF_MARGIN = 1.03


@dataclass(frozen=True)
class Normalization:
    """The affine map from a mesh's original frame to the unit-sphere frame."""

    offset: np.ndarray  # (3,)
    scale: float

    @classmethod
    def fit(cls, vertices: np.ndarray, margin: float = DEEPSDF_MARGIN) -> "Normalization":
        centre = 0.5 * (vertices.min(axis=0) + vertices.max(axis=0))
        radius = float(np.linalg.norm(vertices - centre, axis=1).max())
        return cls(offset=-centre, scale=1.0 / (radius * margin))

    def apply(self, points: np.ndarray) -> np.ndarray:
        return (points + self.offset) * self.scale

    def invert(self, points: np.ndarray) -> np.ndarray:
        return points / self.scale - self.offset

    def to_npz_dict(self) -> dict[str, np.ndarray]:
        return {"offset": self.offset.astype(np.float64), "scale": np.float64(self.scale)}

    @classmethod
    def from_npz(cls, data) -> "Normalization":
        return cls(offset=np.asarray(data["offset"], dtype=np.float64), scale=float(data["scale"]))
