"""Where a prepared dataset keeps each file (the on-disk contract, DESIGN.md §3)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

MANIFEST_NAME = "prepare.json"


@dataclass(frozen=True)
class DatasetLayout:
    """Paths inside a dataset folder; shape ids are ``<class>/<id>``."""

    root: Path

    @property
    def manifest(self) -> Path:
        return self.root / MANIFEST_NAME

    def samples(self, shape_id: str) -> Path:
        return self.root / "samples" / f"{shape_id}.npz"

    def surface(self, shape_id: str) -> Path:
        return self.root / "surface" / f"{shape_id}.npz"

    def normalization(self, shape_id: str) -> Path:
        return self.root / "normalization" / f"{shape_id}.npz"

    def mesh(self, shape_id: str) -> Path:
        return self.root / "meshes" / f"{shape_id}.ply"

    def split(self, name: str) -> Path:
        return self.root / "splits" / f"{name}.json"

    def split_shapes(self, name: str) -> list[str]:
        """Shape ids of a split, in a stable order; an unknown split is an error listing the known ones."""
        from .splits import SplitError, read_split, split_shape_ids

        if not self.split(name).is_file():
            known = sorted(path.stem for path in (self.root / "splits").glob("*.json"))
            raise SplitError(f"{self.root}: no split {name!r}; available: {', '.join(known) or 'none (run prepare)'}")
        return sorted(split_shape_ids(read_split(self.split(name))))

    def shape_files(self, shape_id: str) -> list[Path]:
        """Every file a finished shape has; ``samples`` is written last."""
        return [self.normalization(shape_id), self.surface(shape_id), self.mesh(shape_id), self.samples(shape_id)]
