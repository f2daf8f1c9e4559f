"""Where a prepared dataset keeps each file (the on-disk contract, DESIGN.md §3)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from sdfrender.data.shape_ids import shape_path
from sdfrender.data.splits import SplitError, check_split_name, read_split, split_shape_ids

MANIFEST_NAME = "prepare.json"


@dataclass(frozen=True)
class DatasetLayout:
    """Paths inside a dataset folder; shape ids are ``<class>/<id>``."""

    root: Path

    @property
    def manifest(self) -> Path:
        return self.root / MANIFEST_NAME

    def samples(self, shape_id: str) -> Path:
        return shape_path(self.root / "samples", shape_id, ".npz")

    def surface(self, shape_id: str) -> Path:
        return shape_path(self.root / "surface", shape_id, ".npz")

    def normalization(self, shape_id: str) -> Path:
        return shape_path(self.root / "normalization", shape_id, ".npz")

    def mesh(self, shape_id: str) -> Path:
        return shape_path(self.root / "meshes", shape_id, ".ply")

    def split(self, name: str) -> Path:
        return self.root / "splits" / f"{check_split_name(name)}.json"

    def split_shapes(self, name: str) -> list[str]:
        """Shape ids of a split, in a stable order; an unknown split is an error listing the known ones."""
        if not self.root.is_dir():
            raise SplitError(f"{self.root}: no such dataset folder")
        if not self.split(name).is_file():
            known = sorted(path.stem for path in (self.root / "splits").glob("*.json"))
            if not known and not self.manifest.is_file():
                raise SplitError(f"{self.root}: not a dataset (no {MANIFEST_NAME}, no splits/); make one with 'sdfrender prepare'")
            raise SplitError(f"{self.root}: no split {name!r}; available: {', '.join(known) or 'none (run prepare)'}")
        return sorted(split_shape_ids(read_split(self.split(name))))

    # the folders prepare writes, where it looks for temporaries of interrupted runs
    SUBFOLDERS = ("samples", "surface", "normalization", "meshes", "splits")

    def shape_files(self, shape_id: str) -> list[Path]:
        """Every file a finished shape has; ``samples`` is written last."""
        return [self.normalization(shape_id), self.surface(shape_id), self.mesh(shape_id), self.samples(shape_id)]
