"""Experiment files written by training, and checkpoints that survive crashes.

An experiment folder holds ``spec.json``, ``checkpoints/latest.pt`` (network,
codes, optimizer state, epoch; written to a temporary and renamed) and
``logs/train.jsonl`` plus ``logs/tensorboard/``.
"""

from __future__ import annotations

import json
import os
import pickle
import warnings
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
                    model: AutoDecoder, optimizer: torch.optim.Optimizer | None, loss: float) -> None:
    """The checkpoint; without an optimizer (an imported model) it has no optimizer state and cannot be resumed."""
    state = {
        "format": CHECKPOINT_FORMAT, "spec": spec.to_dict(), "shape_ids": shape_ids, "epoch": epoch, "loss": loss,
        "model": model.state_dict(),
    }
    if optimizer is not None:
        state["optimizer"] = optimizer.state_dict()
    atomic_write(checkpoint_path(experiment), lambda temporary: torch.save(state, temporary))


def require_checkpoint(experiment: Path) -> Path:
    """The experiment's checkpoint file; a :class:`CheckpointError` saying so where there is none."""
    path = checkpoint_path(experiment)
    if not path.is_file():
        raise CheckpointError(f"{experiment}: no checkpoint ({path} is missing); train first")
    return path


def load_tensors(path: Path, what: str = "checkpoint"):
    """A torch file of tensors and plain containers, read so that it cannot run code.

    ``torch.load(weights_only=True)`` unpickles only tensors, numbers, strings and containers; a
    file whose pickle names anything else (as a crafted file that would run a command does) is
    refused with a :class:`CheckpointError`, as is a truncated or corrupt one. ``what`` names the
    file's role in the message."""
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:
        raise CheckpointError(f"{path}: refused: this {what} holds objects other than tensors and plain data "
                              "(loading it could run code); only files of tensors are read") from None
    except Exception as error:  # truncated zip archives, empty files, bytes that are no torch file at all
        reason = str(error).splitlines()[0] if str(error) else type(error).__name__
        raise CheckpointError(f"{path}: unreadable {what}, truncated or corrupt ({reason})") from None


def read_checkpoint(experiment: Path) -> dict:
    path = require_checkpoint(experiment)
    state = load_tensors(path)
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path}: not an sdfrender checkpoint (format {CHECKPOINT_FORMAT})")
    shape_ids = state.get("shape_ids")
    if not isinstance(shape_ids, list) or not all(isinstance(shape_id, str) for shape_id in shape_ids):
        raise CheckpointError(f"{path}: its shape_ids are not a list of strings")
    return state


def read_training_log(experiment: Path) -> list[dict]:
    """The records of ``logs/train.jsonl`` (none where there is no log).

    A line that is not a JSON object with an integer ``epoch`` is skipped: the last line is cut short
    when a run is killed mid-write, which is expected and skipped silently; a bad line elsewhere is
    skipped with a warning naming the file and line."""
    path = log_path(experiment)
    if not path.is_file():
        return []
    lines = path.read_text(errors="replace").splitlines()
    records = []
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except ValueError:
            record = None
        if isinstance(record, dict) and isinstance(record.get("epoch"), int):
            records.append(record)
        elif number < len(lines):
            warnings.warn(f"{path}:{number}: not a training record; skipped", stacklevel=2)
    return records


def training_losses(experiment: Path) -> list[tuple[int, float]]:
    """(epoch, loss) of every training record with a numeric loss (clamped L1 plus code regularization)."""
    return [(record["epoch"], float(record["loss"])) for record in read_training_log(experiment)
            if isinstance(record.get("loss"), (int, float))]


def check_same_network(state: dict, spec: ExperimentSpec, where: Path) -> None:
    """Refuse a checkpoint whose network differs from ``spec``, naming the first differing key."""
    saved = spec_from_dict(state["spec"], str(where)).to_dict()["network"]  # keys added since it was saved take their defaults
    wanted = spec.to_dict()["network"]
    for key in wanted:
        if saved.get(key) != wanted[key]:
            raise CheckpointError(
                f"{where}: checkpoint is of another architecture (network.{key} = {saved.get(key)!r}, spec says {wanted[key]!r})"
            )


def load_trained(experiment: Path) -> tuple[AutoDecoder, list[str], ExperimentSpec]:
    """The trained auto-decoder of an experiment, its shape ids and spec."""
    return trained_from_state(read_checkpoint(experiment), checkpoint_path(experiment))


def trained_from_state(state: dict, where: Path) -> tuple[AutoDecoder, list[str], ExperimentSpec]:
    """:func:`load_trained` of a checkpoint already read (:func:`read_checkpoint`) from ``where``."""
    spec = spec_from_dict(state["spec"], str(where))
    model = AutoDecoder.build(spec.network, spec.training, len(state["shape_ids"]))
    try:
        model.load_state_dict(state["model"])
    except (RuntimeError, TypeError, AttributeError) as error:
        raise CheckpointError(f"{where}: weights do not fit the saved spec ({str(error).splitlines()[0]})") from None
    return model.eval(), list(state["shape_ids"]), spec


def write_spec(experiment: Path, spec: ExperimentSpec) -> None:
    atomic_write(spec_path(experiment), lambda temporary: temporary.write_text(json.dumps(spec.to_dict(), indent=2) + "\n"))
