"""The shipped default model: a small experiment inside the repository (``scenes/default``)."""

from __future__ import annotations

from pathlib import Path

from sdfrender.experiment.layout import ExperimentLayout
from sdfrender.utils.resources import SCENES

SHIPPED_EXPERIMENT = SCENES / "default"
SHIPPED_FILES = ("spec.json", "checkpoints/latest.pt", "logs/train.jsonl")
LOG_KEYS = ("epoch", "loss", "sdf_loss")


class ShippedModelMissing(RuntimeError):
    """The repository has no shipped default model (yet)."""


def shipped_experiment() -> Path:
    if not (SHIPPED_EXPERIMENT / "checkpoints" / "latest.pt").is_file():
        raise ShippedModelMissing(f"no shipped default model in {SHIPPED_EXPERIMENT}; pass --experiment EXP "
                                  "(or rebuild the default with 'sdfrender demo --retrain')")
    return SHIPPED_EXPERIMENT


def shipped_gt_mesh(shape_id: str):
    """A shipped default shape's GT mesh, normalized as ``prepare`` normalized it, from the mesh it was
    prepared from (a CC0 mesh of ``scenes/meshes``, or a generated solid, written again: the same every
    time): (TriangleMesh, where it came from), or None for an id the default was not trained on."""
    import tempfile

    from sdfrender.data.generated_shapes import write_generated_meshes
    from sdfrender.data.prepare import load_normalized

    group, _, name = shape_id.partition("/")
    if group == "cc0" and (SCENES / "meshes" / "cc0" / f"{name}.obj").is_file():
        path = SCENES / "meshes" / "cc0" / f"{name}.obj"
        return load_normalized(path)[0], str(path)
    if group == "generated":
        with tempfile.TemporaryDirectory() as folder:
            paths = {path.stem: path for path in write_generated_meshes(Path(folder))}
            if name in paths:
                return load_normalized(paths[name])[0], f"sdfrender.data.generated_shapes: {name}"
    return None


def copy_slim_experiment(experiment: Path, target: Path) -> None:
    """Copy an experiment's spec, its checkpoint without optimizer state and its training log (epoch and
    losses only) into ``target``: a trained model small enough to keep in the repository."""
    import json
    import shutil

    import torch

    from sdfrender.utils.atomic_io import atomic_open
    from sdfrender_model.checkpoint import checkpoint_path, load_tensors, log_path, read_training_log, spec_path

    experiment, target = Path(experiment), Path(target)
    state = load_tensors(checkpoint_path(experiment))
    with atomic_open(checkpoint_path(target)) as handle:
        torch.save({key: value for key, value in state.items() if "optimizer" not in key}, handle)
    shutil.copy2(spec_path(experiment), spec_path(target))
    records = read_training_log(experiment)
    with atomic_open(log_path(target), "w") as handle:
        handle.writelines(json.dumps({key: record[key] for key in LOG_KEYS if key in record}) + "\n" for record in records)


def ship(experiment: Path) -> None:
    """Make ``experiment`` (a finished demo run) the shipped default: :func:`copy_slim_experiment` and
    the per-shape metrics of its evaluation (the demo's regression reference)."""
    import json

    from sdfrender.utils.atomic_io import write_json

    copy_slim_experiment(experiment, SHIPPED_EXPERIMENT)
    metrics = json.loads(ExperimentLayout(Path(experiment)).evaluation("train", "learned").metrics.read_text())
    reference = {shape_id: {name: value for name, value in entry.items() if isinstance(value, float)}
                 for shape_id, entry in metrics["shapes"].items() if entry["status"] == "ok"}
    write_json(SHIPPED_EXPERIMENT / "demo_metrics.json", reference)


if __name__ == "__main__":
    import sys

    ship(Path(sys.argv[1]))
