"""Which part of a run this process does, when several processes share one: ``--shard I/N`` or a torchrun.

Shard ``I`` of ``N`` (``0 <= I < N``) takes the run's items (a split's shapes,
a render's frames) at positions ``I, I + N, I + 2N, ...`` of their order:
deterministic, and every shard gets a mix of a split's classes. Under
``torchrun`` rank ``r`` of a world of ``W`` processes is shard ``r/W``; the
ranks meet at a barrier (torch.distributed, gloo) before rank 0 merges what
they wrote. A job array (SLURM's ``--array``, a shell loop) passes
``--shard $I/$N`` to each job and merges once every job has ended.

Each shard writes its own records into ``<output>/shards/<I>-of-<N>/``, holding a shared lock
on the output folder (:func:`~sdfrender.utils.folder_lock.shared_folder`) and an exclusive one on
its shard folder, so shards run side by side, a shard never runs twice at once, and a merge
(exclusive on the output folder) waits for none of them.
"""

from __future__ import annotations

import contextlib
import datetime
import json
import os
import re
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

from sdfrender.utils.folder_lock import exclusive_folder, shared_folder

SHARDS_FOLDER = "shards"
# a barrier waits for the slowest rank's shapes, which at ShapeNet size may take a day
BARRIER_TIMEOUT = datetime.timedelta(days=7)
_SHARD_TEXT = re.compile(r"(\d{1,6})/(\d{1,6})")
_SHARD_FOLDER = re.compile(r"(\d{1,6})-of-(\d{1,6})")


class ShardError(RuntimeError):
    """Shards that cannot be run or merged, with a one-line message."""


@dataclass(frozen=True)
class Shard:
    index: int
    count: int

    def __post_init__(self):
        if not (self.count >= 1 and 0 <= self.index < self.count):
            raise ShardError(f"bad shard {self.index}/{self.count}: expected I/N with 0 <= I < N")

    def __str__(self) -> str:
        return f"{self.index}/{self.count}"

    @property
    def whole(self) -> bool:
        """Whether this one process does every shape."""
        return self.count == 1

    def take(self, items: list) -> list:
        """This shard's part of ``items`` (positions index, index + count, ...)."""
        return list(items[self.index::self.count])

    def folder(self, output: Path) -> Path:
        """Where this shard writes its records in the output folder ``output``."""
        return Path(output) / SHARDS_FOLDER / f"{self.index}-of-{self.count}"


WHOLE = Shard(0, 1)


def shard_problem(text: str) -> str | None:
    """Why ``text`` names no shard (``I/N``, 0 <= I < N), or None where it names one."""
    match = _SHARD_TEXT.fullmatch(text)
    if not match or not int(match[2]) >= 1 or not int(match[1]) < int(match[2]):
        return "I/N with 0 <= I < N, e.g. 0/4 for the first of 4 (SLURM: $SLURM_ARRAY_TASK_ID/$SLURM_ARRAY_TASK_COUNT)"
    return None


def parse_shard(text: str) -> Shard:
    index, count = text.split("/")
    return Shard(int(index), int(count))


def shard_folders(output: Path) -> list[Path]:
    """The shard folders in the output folder ``output``, in order (index, then count)."""
    folder = Path(output) / SHARDS_FOLDER
    found = [child for child in folder.iterdir() if _SHARD_FOLDER.fullmatch(child.name) and child.is_dir()] \
        if folder.is_dir() else []
    return sorted(found, key=lambda child: tuple(int(part) for part in _SHARD_FOLDER.fullmatch(child.name).groups()))


def shard_records(output: Path, name: str, fields: dict[str, type]) -> list[tuple[Path, dict]]:
    """The records file ``name`` of each shard folder of ``output`` that has one, in shard order, read as JSON
    objects holding ``fields`` (name -> type); a :class:`ShardError` naming a file that cannot be read or
    does not hold them."""
    found = []
    for path in (folder / name for folder in shard_folders(output)):
        if not path.is_file():
            continue
        try:
            records = json.loads(path.read_text())
            if not all(isinstance(records[field], kind) for field, kind in fields.items()):
                raise TypeError
        except (OSError, ValueError, KeyError, TypeError):
            raise ShardError(f"{path}: unreadable shard records; delete it and run its shard again") from None
        found.append((path, records))
    return found


def remove_shard_folders(output: Path) -> None:
    """Delete the shard records of ``output`` (after a merge has taken them in, under the output's exclusive lock)."""
    for folder in shard_folders(output):
        shutil.rmtree(folder)
    with contextlib.suppress(OSError):
        (Path(output) / SHARDS_FOLDER).rmdir()


@contextlib.contextmanager
def locked_for(shard: "Shard", output: Path, command: str) -> Iterator[Path]:
    """The locks ``shard`` writes ``output`` under, for a ``with`` block: a whole run's exclusive lock on it, or
    a shard's shared lock on it and exclusive lock on its shard folder; yields where the run keeps its records
    (``output``, or the shard folder)."""
    if shard.whole:
        with exclusive_folder(output, command):
            yield Path(output)
        return
    command = f"{command} --shard {shard}"
    with shared_folder(output, command), exclusive_folder(shard.folder(output), command):
        yield shard.folder(output)


def torchrun_world() -> int:
    """The number of processes of the torchrun this process is in (1 outside torchrun)."""
    return int(os.environ.get("WORLD_SIZE", "1"))


def torchrun_rank() -> int:
    return int(os.environ.get("RANK", "0"))


@contextlib.contextmanager
def process_shard(requested: Shard | None) -> Iterator[Shard]:
    """The shard of this process for a ``with`` block: ``requested`` (``--shard``), or under torchrun the rank's,
    with the ranks' process group open and the threads of each process set to its share of the node's cores
    (so N processes do not oversubscribe them). --shard and torchrun together are refused."""
    world = torchrun_world()
    if world == 1:
        yield requested or WHOLE
        return
    if requested is not None:
        raise ShardError("--shard under torchrun: the ranks are the shards already; leave --shard out")
    import torch.distributed as dist

    _share_cores(int(os.environ.get("LOCAL_WORLD_SIZE", world)))
    dist.init_process_group("gloo", timeout=BARRIER_TIMEOUT)
    try:
        yield Shard(dist.get_rank(), dist.get_world_size())
    finally:
        dist.destroy_process_group()


def wait_for_every_shard() -> None:
    """Under torchrun: return once every rank has reached this point (their shapes done); else at once."""
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        dist.barrier()


def _share_cores(processes: int) -> None:
    """torch's and Dr.Jit's threads: this process's share of the cores it may run on."""
    import drjit as dr
    import torch

    threads = max(1, len(os.sched_getaffinity(0)) // processes)
    torch.set_num_threads(threads)
    dr.set_thread_count(threads)
