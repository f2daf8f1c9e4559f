"""DeepSDF's auto-decoder training, for every variant, on CPU or GPU, one or many processes.

Per epoch every training shape is visited once, ScenesPerBatch at a time.
Loss: clamped L1, mean over samples, plus the code regularizer
lambda * min(1, epoch / ramp) * mean ||code|| (DeepSDF's code). Adam with two
parameter groups (network, codes) on step schedules. Every random draw is
seeded by (seed, epoch, ...), so a resumed run ends where an uninterrupted one
does. Under ``torchrun`` the scenes of each batch are split across processes
(DistributedDataParallel; gloo on CPU, nccl on GPU) and rank 0 alone writes.
"""

from __future__ import annotations

import json
import os
import time
import warnings
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.distributed as dist

from .checkpoint import (
    CheckpointError, check_same_network, checkpoint_path, log_path, read_checkpoint, read_training_log, save_checkpoint,
    spec_path, write_spec,
)
from .field import bf16_units
from .network import AutoDecoder
from .random_state import private_rng
from .samples import ShapeSamples, epoch_order, seed_for
from .spec import ExperimentSpec

SAVE_AT_LEAST_EVERY_SECONDS = 120.0


class TrainingError(RuntimeError):
    """Training cannot go on; the message says why and what was kept."""


@dataclass(frozen=True)
class TrainOptions:
    device: str = "auto"  # cpu | cuda | auto
    precision: str = "fp32"  # fp32 | bf16 (autocast)
    resume: bool = False
    progress: bool = True
    stop_after_epoch: int | None = None  # end early (tests and benchmarks); the checkpoint is written
    chunk_samples: int = 8192  # samples per forward/backward pass; gradients accumulate over a batch


@dataclass
class Process:
    rank: int = 0
    world: int = 1

    @property
    def writes(self) -> bool:
        return self.rank == 0


def clamped_l1(predicted: torch.Tensor, target: torch.Tensor, delta: float) -> torch.Tensor:
    return _clamped_error(predicted, target, delta).mean()


def clamped_l1_per_shape(predicted: torch.Tensor, target: torch.Tensor, delta: float) -> torch.Tensor:
    """:func:`clamped_l1` of each shape's row of (B, P) values: (B,)."""
    return _clamped_error(predicted, target, delta).mean(dim=1)


def _clamped_error(predicted: torch.Tensor, target: torch.Tensor, delta: float) -> torch.Tensor:
    return (predicted.clamp(-delta, delta) - target.clamp(-delta, delta)).abs()


def resolve_device(name: str, process: Process) -> torch.device:
    if name not in ("auto", "cpu", "cuda"):
        raise TrainingError(f"unknown device {name!r}; use cpu, cuda or auto")
    if name == "cuda" and not torch.cuda.is_available():
        raise TrainingError("--device cuda, but torch sees no CUDA device (CPU build of torch, or no GPU)")
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda":
        return torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)))
    return torch.device("cpu")


def train(spec: ExperimentSpec, samples: ShapeSamples, experiment: Path, options: TrainOptions = TrainOptions()) -> dict:
    """Train (or resume) an experiment; return a summary of the last epoch."""
    if options.precision not in ("fp32", "bf16"):
        raise TrainingError(f"unknown precision {options.precision!r}; use fp32 or bf16")
    experiment = Path(experiment)
    process = _start_processes(options.device)
    try:
        return _train(spec, samples, experiment, options, process)
    finally:
        if process.world > 1:
            dist.destroy_process_group()


def _start_processes(device: str) -> Process:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world == 1:
        return Process()
    backend = "nccl" if device in ("cuda", "auto") and torch.cuda.is_available() else "gloo"
    dist.init_process_group(backend)
    return Process(dist.get_rank(), dist.get_world_size())


def _train(spec, samples, experiment, options, process) -> dict:
    training = spec.training
    device = resolve_device(options.device, process)
    if options.precision == "bf16" and device.type == "cpu" and not bf16_units() and process.writes:
        warnings.warn("this CPU computes no bf16 natively (no AVX-512 BF16 or AMX): bf16 autocast is emulated here "
                      "and far slower than fp32; train with --precision fp32", stacklevel=2)
    with private_rng(training.seed, device):  # the codes' and network's initial values; the caller's state is kept
        return _train_on(spec, samples, experiment, options, process, device)


def _train_on(spec, samples, experiment, options, process, device) -> dict:
    training = spec.training
    model = AutoDecoder.build(spec.network, training, len(samples)).to(device)
    optimizer = torch.optim.Adam([
        {"params": model.network.parameters(), "lr": training.network_lr},
        {"params": model.codes.parameters(), "lr": training.codes_lr},
    ])
    start_epoch, restored_loss = _restore(experiment, spec, samples, model, optimizer, options.resume)
    if process.writes and not options.resume:
        write_spec(experiment, spec)
    wrapped = torch.nn.parallel.DistributedDataParallel(model) if process.world > 1 else model
    logger = _Logger(experiment, process.writes, start_epoch)
    last_epoch = min(training.epochs, options.stop_after_epoch or training.epochs)
    summary = {"epoch": start_epoch, "loss": restored_loss}  # a finished run resumed trains no epoch
    last_save = time.monotonic()
    bar = _progress(start_epoch, last_epoch, options.progress and process.writes)
    for epoch in range(start_epoch, last_epoch):
        summary = _train_epoch(wrapped, model, optimizer, samples, spec, epoch, device, options, process)
        logger.write(summary)
        bar.update()
        bar.set_postfix(loss=f"{summary['loss']:.5f}", samples_per_s=f"{summary['samples_per_s']:.0f}")
        finished = epoch + 1 == last_epoch
        due = (epoch + 1) % training.checkpoint_every == 0 or time.monotonic() - last_save > SAVE_AT_LEAST_EVERY_SECONDS
        if process.writes and (finished or due):
            save_checkpoint(experiment, spec, samples.shape_ids, epoch + 1, model, optimizer, summary["loss"])
            last_save = time.monotonic()
    bar.close()
    logger.close()
    return summary


def _train_epoch(wrapped, model, optimizer, samples, spec, epoch, device, options, process) -> dict:
    training, precision, chunk_samples = spec.training, options.precision, options.chunk_samples
    for group, base in zip(optimizer.param_groups, (training.network_lr, training.codes_lr)):
        group["lr"] = base * training.lr_step_factor ** (epoch // training.lr_step_epochs)
    ramp = min(1.0, epoch / training.code_regularization_ramp_epochs) if training.code_regularization_ramp_epochs else 1.0
    torch.manual_seed(seed_for(training.seed, epoch, process.rank))  # dropout masks (inside _train's private_rng)
    order = epoch_order(len(samples), epoch, training.seed)
    wrapped.train()
    start = time.perf_counter()
    total_loss, total_sdf, batches = 0.0, 0.0, 0
    for offset in range(0, len(order), training.scenes_per_batch):
        scenes = order[offset:offset + training.scenes_per_batch]
        mine = scenes[process.rank::process.world]
        share = len(mine) * process.world / len(scenes)  # makes the mean over processes the mean over scenes
        if not mine:  # fewer scenes than processes: take part in the gradient average with weight 0
            mine = scenes[:1]
        batch = samples.batch(mine, training.samples_per_scene, epoch, training.seed).to(device)
        index = torch.tensor(mine, device=device)
        optimizer.zero_grad(set_to_none=True)
        model.codes.apply_max_norm()
        code_loss = training.code_regularization * ramp * model.codes.regularization(index).mean()
        sdf_loss = _accumulate_gradients(wrapped, batch, index, code_loss * share, share, training, precision, chunk_samples)
        reported = torch.stack([sdf_loss + code_loss.detach() * share, sdf_loss])
        if process.world > 1:
            dist.all_reduce(reported)
            reported /= process.world
        if not torch.isfinite(reported).all():
            raise TrainingError(
                f"loss is {reported[0].item()} at epoch {epoch + 1}; stopped. The last good checkpoint, if any, "
                "is kept: lower the learning rates or check the samples for NaN"
            )
        optimizer.step()
        total_loss += reported[0].item()
        total_sdf += reported[1].item()
        batches += 1
    seconds = time.perf_counter() - start
    return {
        "epoch": epoch + 1, "loss": total_loss / max(batches, 1), "sdf_loss": total_sdf / max(batches, 1),
        "seconds": seconds, "samples_per_s": len(order) * training.samples_per_scene / seconds,
        "lr_network": optimizer.param_groups[0]["lr"], "lr_codes": optimizer.param_groups[1]["lr"],
    }


def _accumulate_gradients(wrapped, batch, index, extra_loss, share, training, precision, chunk_samples) -> torch.Tensor:
    """Backpropagate the batch's mean clamped-L1 loss (times ``share``) plus ``extra_loss`` in
    chunks of at most ``chunk_samples`` samples (DeepSDF's BatchSplit); return the detached loss."""
    scenes, per_scene = batch.shape[:2]
    rows, columns = max(1, chunk_samples // per_scene), min(per_scene, chunk_samples)
    pieces = [(row, column) for row in range(0, scenes, rows) for column in range(0, per_scene, columns)]
    total = torch.zeros((), device=batch.device)
    for number, (row, column) in enumerate(pieces):
        part = batch[row:row + rows, column:column + columns]
        last = number == len(pieces) - 1
        syncing = nullcontext() if last or not hasattr(wrapped, "no_sync") else wrapped.no_sync()
        with syncing:
            with torch.autocast(batch.device.type, dtype=torch.bfloat16, enabled=precision == "bf16"):
                predicted = wrapped(part[..., :3], index[row:row + rows])
            loss = clamped_l1(predicted.float(), part[..., 3], training.clamp_distance) * (share * part[..., 0].numel() / (scenes * per_scene))
            (loss + extra_loss if last else loss).backward()
        total += loss.detach()
    return total


def _restore(experiment, spec, samples, model, optimizer, resume) -> tuple[int, float]:
    """The epoch to start from and the loss of the checkpoint restored (nan for a fresh run)."""
    if not checkpoint_path(experiment).is_file():
        if resume:
            read_checkpoint(experiment)  # says there is none to resume
        return 0, float("nan")
    try:
        state = read_checkpoint(experiment)
    except CheckpointError as error:  # neither resumable nor to be silently replaced
        raise CheckpointError(f"{error}; delete it to train from scratch, or use another --out") from None
    if not resume:
        raise CheckpointError(f"{experiment} already holds a trained checkpoint; pass --resume to continue it or use another --out")
    check_same_network(state, spec, checkpoint_path(experiment))
    if state["spec"]["training"] != spec.to_dict()["training"]:
        raise CheckpointError(f"{spec_path(experiment)}: the training settings differ from the checkpoint's; resume with the saved spec")
    if state["shape_ids"] != samples.shape_ids:
        raise CheckpointError(f"{experiment}: the checkpoint was trained on other shapes than the given split")
    if "optimizer" not in state:
        raise CheckpointError(f"{checkpoint_path(experiment)}: holds no optimizer state (an imported or shipped model), "
                              "so training cannot resume it")
    model.load_state_dict(state["model"])
    optimizer.load_state_dict(state["optimizer"])
    return int(state["epoch"]), float(state["loss"])


def _progress(start: int, end: int, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=end, initial=start, desc="train", unit="epoch", disable=not enabled)


class _Logger:
    """JSON lines in logs/train.jsonl and TensorBoard scalars (rank 0 only)."""

    def __init__(self, experiment: Path, enabled: bool, start_epoch: int):
        self.enabled = enabled
        self.writer = None
        if not enabled:
            return
        path = log_path(experiment)
        path.parent.mkdir(parents=True, exist_ok=True)
        kept = [record for record in read_training_log(experiment) if record["epoch"] <= start_epoch]
        self.lines = open(path, "w")
        self.lines.write("".join(json.dumps(record) + "\n" for record in kept))  # drop epochs after the resumed checkpoint
        try:
            from torch.utils.tensorboard import SummaryWriter

            self.writer = SummaryWriter(str(log_path(experiment).parent / "tensorboard"))
        except ImportError:  # tensorboard is optional
            self.writer = None

    def write(self, summary: dict) -> None:
        if not self.enabled:
            return
        self.lines.write(json.dumps(summary) + "\n")
        self.lines.flush()
        if self.writer:
            for key, value in summary.items():
                if key != "epoch":
                    self.writer.add_scalar(f"train/{key}", value, summary["epoch"])

    def close(self) -> None:
        if self.enabled:
            self.lines.close()
            if self.writer:
                self.writer.close()
