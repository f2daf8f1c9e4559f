"""Experiment files written by training, and checkpoints that survive crashes.

An experiment folder holds ``spec.json``, ``checkpoints/latest.pt`` (network,
codes, optimizer state, epoch; written to a temporary and renamed) and
``logs/train.jsonl`` plus ``logs/tensorboard/``.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import torch

from .network import AutoDecoder
from .spec import ExperimentSpec, spec_from_dict

CHECKPOINT_FORMAT = 1


class CheckpointError(ValueError):
    """A checkpoint that is missing or does not fit, with a one-line reason."""


def checkpoint_path(experiment: Path) -> Path:
    return Path(experiment) / "checkpoints" / "latest.pt"


def spec_path(experiment: Path) -> Path:
    return Path(experiment) / "spec.json"


def log_path(experiment: Path) -> Path:
    return Path(experiment) / "logs" / "train.jsonl"


def atomic_write(path: Path, write) -> None:
    """``write(temporary_path)``, then rename it over ``path``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(f"{path.name}.tmp-{os.getpid()}")
    try:
        write(temporary)
        os.replace(temporary, path)
    finally:
        temporary.unlink(missing_ok=True)


def save_checkpoint(experiment: Path, spec: ExperimentSpec, shape_ids: list[str], epoch: int,
                    model: AutoDecoder, optimizer: torch.optim.Optimizer, loss: float) -> None:
    state = {
        "format": CHECKPOINT_FORMAT, "spec": spec.to_dict(), "shape_ids": shape_ids, "epoch": epoch, "loss": loss,
        "model": model.state_dict(), "optimizer": optimizer.state_dict(),
    }
    atomic_write(checkpoint_path(experiment), lambda temporary: torch.save(state, temporary))


def require_checkpoint(experiment: Path) -> Path:
    """The experiment's checkpoint file; a :class:`CheckpointError` saying so where there is none."""
    path = checkpoint_path(experiment)
    if not path.is_file():
        raise CheckpointError(f"{experiment}: no checkpoint ({path} is missing); train first")
    return path


def read_checkpoint(experiment: Path) -> dict:
    path = require_checkpoint(experiment)
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as error:
        raise CheckpointError(f"{path}: unreadable checkpoint ({type(error).__name__})") from None
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path}: not an sdfrender checkpoint (format {CHECKPOINT_FORMAT})")
    return state


def check_same_network(state: dict, spec: ExperimentSpec, where: Path) -> None:
    """Refuse a checkpoint whose network differs from ``spec``, naming the first differing key."""
    saved = state["spec"]["network"]
    wanted = spec.to_dict()["network"]
    for key in wanted:
        if saved.get(key) != wanted[key]:
            raise CheckpointError(
                f"{where}: checkpoint is of another architecture (network.{key} = {saved.get(key)!r}, spec says {wanted[key]!r})"
            )


def load_trained(experiment: Path) -> tuple[AutoDecoder, list[str], ExperimentSpec]:
    """The trained auto-decoder of an experiment, its shape ids and spec."""
    state = read_checkpoint(experiment)
    spec = spec_from_dict(state["spec"], str(checkpoint_path(experiment)))
    model = AutoDecoder.build(spec.network, spec.training, len(state["shape_ids"]))
    try:
        model.load_state_dict(state["model"])
    except RuntimeError as error:
        raise CheckpointError(f"{checkpoint_path(experiment)}: weights do not fit the saved spec ({str(error).splitlines()[0]})") from None
    return model.eval(), list(state["shape_ids"]), spec


def write_spec(experiment: Path, spec: ExperimentSpec) -> None:
    atomic_write(spec_path(experiment), lambda temporary: temporary.write_text(json.dumps(spec.to_dict(), indent=2) + "\n"))
