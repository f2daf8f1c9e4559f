"""SDF samples of the training shapes in memory, and DeepSDF's batch sampling.

Each batch holds ScenesPerBatch scenes with SamplesPerScene samples each,
half drawn from the shape's positive samples and half from its negative
ones. The draw for (epoch, shape) comes from its own seeded generator, so it
is the same however scenes are split across processes or runs are resumed.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .array_files import ArrayFileError, read_npz


class SampleError(ValueError):
    """Training samples that cannot be used, with a one-line reason."""


@dataclass
class ShapeSamples:
    shape_ids: list[str]
    positive: list[torch.Tensor]  # (N_i, 4) float32 [x, y, z, sdf]
    negative: list[torch.Tensor]

    @classmethod
    def load(cls, shape_ids: list[str], files: list[Path]) -> "ShapeSamples":
        if not files:
            raise SampleError("no training shapes: the split lists none, or none was prepared")
        positive, negative = [], []
        for path in files:
            pos, neg = read_samples(path)
            positive.append(torch.from_numpy(pos))
            negative.append(torch.from_numpy(neg))
        return cls(list(shape_ids), positive, negative)

    def __len__(self) -> int:
        return len(self.shape_ids)

    def batch(self, shapes: list[int], samples_per_scene: int, epoch: int, seed: int) -> torch.Tensor:
        """(len(shapes), samples_per_scene, 4) samples; the first half of each row positive."""
        half = samples_per_scene // 2
        rows = []
        for shape in shapes:
            generator = torch.Generator().manual_seed(seed_for(seed, epoch, shape))
            pos, neg = self.positive[shape], self.negative[shape]
            rows.append(torch.cat([
                pos[torch.randint(len(pos), (half,), generator=generator)],
                neg[torch.randint(len(neg), (half,), generator=generator)],
            ]))
        return torch.stack(rows)


def read_samples(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """A samples file's ``pos`` and ``neg`` rows ``[x, y, z, sdf]`` as float32; a :class:`SampleError`
    naming the file for anything else (corrupt, truncated, wrong keys, wrong shapes, NaN)."""
    try:
        arrays = read_npz(path, ("pos", "neg"))
    except ArrayFileError as error:
        raise SampleError(f"{error}; a samples file holds 'pos' and 'neg' (prepare it again)") from None
    rows = []
    for name in ("pos", "neg"):
        array = arrays[name]
        if array.ndim != 2 or array.shape[1] != 4 or len(array) == 0 or not np.issubdtype(array.dtype, np.number):
            raise SampleError(f"{path}: '{name}' must be a non-empty N x 4 array of numbers, it is {array.dtype} {array.shape}")
        array = np.ascontiguousarray(array, dtype=np.float32)
        if not np.isfinite(array).all():
            raise SampleError(f"{path}: '{name}' holds NaN or infinite values")
        rows.append(array)
    return rows[0], rows[1]


def epoch_order(count: int, epoch: int, seed: int) -> list[int]:
    """The shuffled order in which an epoch visits the shapes."""
    generator = torch.Generator().manual_seed(seed_for(seed, epoch, -1))
    return torch.randperm(count, generator=generator).tolist()


def seed_for(*values: int) -> int:
    """A 63-bit seed mixed from integers (negative ones allowed)."""
    return int(np.random.SeedSequence([v & 0xFFFFFFFF for v in values]).generate_state(1, np.uint64)[0] >> 1)
