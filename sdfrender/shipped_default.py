"""The shipped default model: a small experiment inside the repository (``scenes/default``)."""

from __future__ import annotations

from pathlib import Path

from .rigs import SCENES

SHIPPED_EXPERIMENT = SCENES / "default"


class ShippedModelMissing(RuntimeError):
    """The repository has no shipped default model (yet)."""


def shipped_experiment() -> Path:
    if not (SHIPPED_EXPERIMENT / "checkpoints" / "latest.pt").is_file():
        raise ShippedModelMissing(f"no shipped default model in {SHIPPED_EXPERIMENT}; pass --experiment EXP "
                                  "(or rebuild the default with 'sdfrender demo --retrain')")
    return SHIPPED_EXPERIMENT


def ship(experiment: Path) -> None:
    """Make ``experiment`` (a finished demo run) the shipped default: its spec, its checkpoint without
    optimizer state, and the per-shape metrics of its evaluation (the demo's regression reference)."""
    import json
    import shutil

    import torch

    from .atomic_io import atomic_open, write_json

    experiment = Path(experiment)
    metrics = json.loads((experiment / "eval" / "metrics.json").read_text())
    state = torch.load(experiment / "checkpoints" / "latest.pt", map_location="cpu", weights_only=False)
    slim = {key: value for key, value in state.items() if "optimizer" not in key}
    with atomic_open(SHIPPED_EXPERIMENT / "checkpoints" / "latest.pt") as handle:
        torch.save(slim, handle)
    shutil.copy2(experiment / "spec.json", SHIPPED_EXPERIMENT / "spec.json")
    reference = {shape_id: {name: value for name, value in entry.items() if isinstance(value, float)}
                 for shape_id, entry in metrics["shapes"].items() if entry["status"] == "ok"}
    write_json(SHIPPED_EXPERIMENT / "demo_metrics.json", reference)


if __name__ == "__main__":
    import sys

    ship(Path(sys.argv[1]))
