"""The experiment folder: where every file of an experiment lives (as DeepSDF's ``workspace.py``).

::

    EXP/spec.json                      the spec trained (sdfrender_model.checkpoint)
    EXP/checkpoints/latest.pt          network, codes, optimizer, epoch (sdfrender_model.checkpoint)
    EXP/logs/train.jsonl, tensorboard/ training curves (sdfrender_model.checkpoint)
    EXP/dataset.json                   the dataset it was trained on: {"data": <folder>, "split": <name>}
    EXP/import.json                    where an imported experiment came from (sdfrender.experiment.peer_experiments)
    EXP/reconstructions/<split>/       codes/, meshes/, meshes_original/, reconstruct.json
    EXP/renders/<class>/<id>/<rig>/    sdfrender render
    EXP/eval/                          metrics.json, metrics.csv, report.html, renders/<class>/<id>/
    EXP/regress/                       references/<class>/<id>/, changes/<class>/<id>/

Paths named by a shape id or split go through :func:`~sdfrender.data.shape_ids.shape_path`
and :func:`~sdfrender.data.splits.check_split_name`, so none leaves the folder.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from sdfrender.data.dataset_layout import DatasetLayout
from sdfrender.data.shape_ids import shape_path
from sdfrender.data.splits import check_split_name
from sdfrender.utils.atomic_io import write_json

DATASET_RECORD = "dataset.json"


class ReconstructError(RuntimeError):
    """A problem with the whole run, with a one-line message."""


@dataclass(frozen=True)
class ReconstructionLayout:
    experiment: Path
    split: str

    SUBFOLDERS = ("codes", "meshes", "meshes_original")

    @property
    def root(self) -> Path:
        return self.experiment / "reconstructions" / check_split_name(self.split)

    @property
    def manifest(self) -> Path:
        return self.root / "reconstruct.json"

    def code(self, shape_id: str) -> Path:
        return shape_path(self.root / "codes", shape_id, ".pt")

    def mesh(self, shape_id: str, original_frame: bool = False) -> Path:
        return shape_path(self.root / ("meshes_original" if original_frame else "meshes"), shape_id, ".ply")


def record_dataset(experiment: Path, data: Path, split: str) -> None:
    """Remember which dataset an experiment was trained on (read by reconstruct and evaluate)."""
    write_json(Path(experiment) / DATASET_RECORD, {"data": str(Path(data).resolve()), "split": split})


def experiment_dataset(experiment: Path, data: Path | None) -> DatasetLayout:
    if data is not None:
        return DatasetLayout(Path(data))
    record = Path(experiment) / DATASET_RECORD
    if not record.is_file():
        raise ReconstructError(f"{experiment}: no {DATASET_RECORD} says which dataset it was trained on; pass --data")
    try:
        data = json.loads(record.read_text())["data"]
        if not isinstance(data, str):
            raise TypeError
    except (OSError, ValueError, KeyError, TypeError):
        raise ReconstructError(f'{record}: unreadable (expected {{"data": "<dataset folder>", ...}}); pass --data') from None
    return DatasetLayout(Path(data))


@dataclass(frozen=True)
class ExperimentLayout:
    """The folders of one experiment that sdfrender's commands write (the model's own files:
    :mod:`sdfrender_model.checkpoint`)."""

    root: Path

    @property
    def import_record(self) -> Path:
        return self.root / "import.json"

    def reconstructions(self, split: str) -> ReconstructionLayout:
        return ReconstructionLayout(self.root, split)

    def renders(self, shape_id: str, rig: str) -> Path:
        return shape_path(self.root / "renders", shape_id) / rig

    @property
    def eval(self) -> Path:
        return self.root / "eval"

    @property
    def metrics(self) -> Path:
        return self.eval / "metrics.json"

    @property
    def report(self) -> Path:
        return self.eval / "report.html"

    def eval_renders(self, shape_id: str) -> Path:
        return shape_path(self.eval / "renders", shape_id)

    @property
    def regress(self) -> Path:
        return self.root / "regress"

    @property
    def references(self) -> Path:
        return self.regress / "references"

    def reference(self, shape_id: str) -> Path:
        return shape_path(self.references, shape_id)

    def changes(self, shape_id: str) -> Path:
        return shape_path(self.regress / "changes", shape_id)
