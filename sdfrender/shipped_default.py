"""The shipped default model: a small experiment inside the repository (``scenes/default``)."""

from __future__ import annotations

from pathlib import Path

from .rigs import SCENES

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


def copy_slim_experiment(experiment: Path, target: Path) -> None:
    """Copy an experiment's spec, its checkpoint without optimizer state and its training log (epoch and
    losses only) into ``target``: a trained model small enough to keep in the repository."""
    import json
    import shutil

    import torch

    from model.checkpoint import checkpoint_path, log_path, spec_path

    from .atomic_io import atomic_open

    experiment, target = Path(experiment), Path(target)
    state = torch.load(checkpoint_path(experiment), map_location="cpu", weights_only=False)
    with atomic_open(checkpoint_path(target)) as handle:
        torch.save({key: value for key, value in state.items() if "optimizer" not in key}, handle)
    shutil.copy2(spec_path(experiment), spec_path(target))
    records = [json.loads(line) for line in log_path(experiment).read_text().splitlines() if line.strip()]
    with atomic_open(log_path(target), "w") as handle:
        handle.writelines(json.dumps({key: record[key] for key in LOG_KEYS if key in record}) + "\n" for record in records)


def ship(experiment: Path) -> None:
    """Make ``experiment`` (a finished demo run) the shipped default: :func:`copy_slim_experiment` and
    the per-shape metrics of its evaluation (the demo's regression reference)."""
    import json

    from .atomic_io import write_json

    copy_slim_experiment(experiment, SHIPPED_EXPERIMENT)
    metrics = json.loads((Path(experiment) / "eval" / "metrics.json").read_text())
    reference = {shape_id: {name: value for name, value in entry.items() if isinstance(value, float)}
                 for shape_id, entry in metrics["shapes"].items() if entry["status"] == "ok"}
    write_json(SHIPPED_EXPERIMENT / "demo_metrics.json", reference)


if __name__ == "__main__":
    import sys

    ship(Path(sys.argv[1]))
