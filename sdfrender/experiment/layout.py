"""The experiment folder: where every file of an experiment lives (as DeepSDF's ``workspace.py``).

::

    EXP/spec.json                      the spec trained (sdfrender_model.checkpoint)
    EXP/checkpoints/latest.pt          network, codes, optimizer, epoch (sdfrender_model.checkpoint)
    EXP/logs/train.jsonl, tensorboard/ training curves (sdfrender_model.checkpoint)
    EXP/dataset.json                   the dataset it was trained on: {"data": <folder>, "split": <name>}
    EXP/import.json                    where an imported experiment came from (sdfrender.experiment.peer_experiments)
    EXP/reconstructions/<split>/<input>/  codes/, meshes/, meshes_original/, reconstruct.json; <input> is
                                          what the codes were fitted to (RECONSTRUCTION_INPUTS), optionally
                                          with a tag (``views-1view``: reconstruct --tag), so reconstructions
                                          of one split from different inputs or settings sit side by side
    EXP/renders/<class>/<id>/<rig>/       sdfrender render
    EXP/eval/<split>/<input>/             metrics.json, metrics.csv, report.html, renders/<class>/<id>/
    EXP/regress/                       references/<class>/<id>/, changes/<class>/<id>/

Paths named by a shape id or split go through :func:`~sdfrender.data.shape_ids.shape_path`
and :func:`~sdfrender.data.splits.check_split_name`, so none leaves the folder.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path

from sdfrender.data.dataset_layout import DatasetLayout
from sdfrender.data.shape_ids import shape_path
from sdfrender.data.splits import check_split_name
from sdfrender.utils.atomic_io import write_json

DATASET_RECORD = "dataset.json"
# what a split's codes were fitted to (reconstruct --input, or an import)
INPUT_DESCRIPTIONS = {
    "sdf": "the dataset's SDF samples",
    "points": "the dataset's surface points and normals",
    "views": "depth, normal and silhouette images",
    "learned": "the codes learned in training, not fitted",
    "imported": "codes fitted by the peer's own code, imported",
}
RECONSTRUCTION_INPUTS = tuple(INPUT_DESCRIPTIONS)


class ReconstructError(RuntimeError):
    """A problem with the whole run, with a one-line message."""


TAG_PATTERN = re.compile(r"[a-z0-9][a-z0-9_.]{0,39}")


def tag_problem(tag: str) -> str | None:
    """Why ``tag`` cannot follow an input in a folder name, or None where it can."""
    if not TAG_PATTERN.fullmatch(tag):
        return "lower-case letters, digits, '_' and '.', starting with a letter or digit, at most 40 characters"
    return None


def input_problem(input: str) -> str | None:
    """Why ``input`` names no reconstruction input (one of :data:`RECONSTRUCTION_INPUTS`, or one of them,
    '-' and a tag), or None where it names one."""
    kind, dash, tag = input.partition("-")
    if kind not in RECONSTRUCTION_INPUTS or (dash and tag_problem(tag)):
        return f"one of {', '.join(RECONSTRUCTION_INPUTS)}, or one of them, '-' and a tag of lower-case letters, digits, '_' and '.'"
    return None


def check_tag(tag: str) -> str:
    """``tag`` where it can follow an input in a folder name (:func:`tag_problem`)."""
    if tag_problem(tag):
        raise ValueError(f"bad reconstruction tag {tag!r}: {tag_problem(tag)}")
    return tag


def check_input(input: str) -> str:
    """``input`` where it names a reconstruction input (it names a folder)."""
    if input_problem(input):
        raise ValueError(f"unknown reconstruction input {input!r}: {input_problem(input)}")
    return input


def input_name(kind: str, tag: str = "") -> str:
    """The folder name of reconstructions fitted to ``kind`` (one of :data:`RECONSTRUCTION_INPUTS`) under ``tag``."""
    check_input(kind)
    return f"{kind}-{check_tag(tag)}" if tag else kind


def input_kind(input: str) -> str:
    """What the codes of reconstruction ``input`` (``kind`` or ``kind-tag``) were fitted to."""
    return input.partition("-")[0]


def input_tag(input: str) -> str:
    """The tag of reconstruction ``input`` ("" where it has none)."""
    return input.partition("-")[2]


def input_description(input: str) -> str:
    """What reconstruction ``input``'s codes were fitted to, in words."""
    tag = input_tag(input)
    return INPUT_DESCRIPTIONS[input_kind(input)] + (f" (tag {tag})" if tag else "")


def input_order(input: str) -> tuple[int, str]:
    """Sorts inputs as :data:`RECONSTRUCTION_INPUTS`, a kind's tags after it by name."""
    return RECONSTRUCTION_INPUTS.index(input_kind(input)), input


def _inputs_with(folder: Path, file_name: str) -> list[str]:
    """The input folders of ``folder`` that hold ``file_name``, in :func:`input_order`."""
    if not folder.is_dir():
        return []
    names = []
    for child in folder.iterdir():
        if not input_problem(child.name) and (child / file_name).is_file():
            names.append(child.name)
    return sorted(names, key=input_order)


@dataclass(frozen=True)
class ReconstructionLayout:
    experiment: Path
    split: str
    input: str

    SUBFOLDERS = ("codes", "meshes", "meshes_original", "fitting_views")

    def __post_init__(self):
        check_input(self.input)

    @property
    def kind(self) -> str:
        """What the codes were fitted to (the input without its tag)."""
        return input_kind(self.input)

    @property
    def root(self) -> Path:
        return self.experiment / "reconstructions" / check_split_name(self.split) / self.input

    @property
    def manifest(self) -> Path:
        return self.root / "reconstruct.json"

    def code(self, shape_id: str) -> Path:
        return shape_path(self.root / "codes", shape_id, ".pt")

    @classmethod
    def of_code(cls, experiment: Path, code: Path) -> "ReconstructionLayout":
        """The reconstruction a code file (``reconstructions/<split>/<input>/codes/<class>/<id>.pt``) belongs to."""
        return cls(Path(experiment), code.parents[3].name, code.parents[2].name)

    def mesh(self, shape_id: str, original_frame: bool = False) -> Path:
        return shape_path(self.root / ("meshes_original" if original_frame else "meshes"), shape_id, ".ply")

    def fitting_views(self, shape_id: str) -> Path:
        """A view fit's images per fitting view: target, fitted and depth error (input views only)."""
        return shape_path(self.root / "fitting_views", shape_id)


def read_manifest(path: Path) -> dict:
    """A ``reconstruct.json`` (a split's, or a shard's records): ``settings`` and a record per shape id."""
    try:
        manifest = json.loads(Path(path).read_text())
        if not isinstance(manifest.get("shapes"), dict) or not all(isinstance(record, dict) for record in manifest["shapes"].values()):
            raise TypeError
    except (OSError, ValueError, TypeError, AttributeError):
        raise ReconstructError(f"{path}: unreadable manifest; delete it and run 'sdfrender reconstruct' again") from None
    return manifest


def reconstructed_inputs(experiment: Path, split: str) -> list[str]:
    """The inputs that ``split`` has reconstructions from (a ``reconstruct.json`` each)."""
    split_folder = Path(experiment) / "reconstructions" / check_split_name(split)
    if (split_folder / "reconstruct.json").is_file():
        raise ReconstructError(f"{split_folder}: reconstructions in the layout without input folders; move its codes/, "
                               f"meshes/, meshes_original/ and reconstruct.json into {split_folder}/<input>/ (the "
                               "input its reconstruct.json names under settings)")
    return _inputs_with(split_folder, "reconstruct.json")


def chosen_input(experiment: Path, split: str, input: str | None) -> str:
    """``input``, or where it is None the only input that ``split`` has reconstructions from."""
    present = reconstructed_inputs(experiment, split)
    if input is not None:
        if input not in present:
            raise ReconstructError(f"{experiment}: no reconstructions of split {split!r} from input {input!r}"
                                   + (f" (it has: {', '.join(present)})" if present else "")
                                   + f"; run 'sdfrender reconstruct {experiment} --split {split} --input {input}' first")
        return input
    if len(present) != 1:
        raise ReconstructError(f"{experiment}: split {split!r} has reconstructions from {', '.join(present)}; pass --input"
                               if present else f"{experiment}: no reconstructions of split {split!r}; run "
                               f"'sdfrender reconstruct {experiment} --split {split}' first")
    return present[0]


@dataclass(frozen=True)
class EvaluationLayout:
    """Where ``evaluate`` writes the metrics of one split's reconstructions from one input."""

    experiment: Path
    split: str
    input: str

    def __post_init__(self):
        check_input(self.input)

    @property
    def root(self) -> Path:
        return self.experiment / "eval" / check_split_name(self.split) / self.input

    @property
    def metrics(self) -> Path:
        return self.root / "metrics.json"

    @property
    def table(self) -> Path:
        return self.root / "metrics.csv"

    @property
    def report(self) -> Path:
        return self.root / "report.html"

    def renders(self, shape_id: str) -> Path:
        return shape_path(self.root / "renders", shape_id)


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

    def reconstructions(self, split: str, input: str) -> ReconstructionLayout:
        return ReconstructionLayout(self.root, split, input)

    def evaluation(self, split: str, input: str) -> EvaluationLayout:
        return EvaluationLayout(self.root, split, input)

    def evaluations(self, split: str) -> list[EvaluationLayout]:
        """The evaluations of ``split`` that have a metrics.json, one per input."""
        return [self.evaluation(split, name) for name in _inputs_with(self.root / "eval" / check_split_name(split), "metrics.json")]

    def renders(self, shape_id: str, rig: str) -> Path:
        return shape_path(self.root / "renders", shape_id) / rig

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
