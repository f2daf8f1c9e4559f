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
        for shape_id, path in zip(shape_ids, files):
            try:
                with np.load(path) as data:
                    pos, neg = data["pos"], data["neg"]
            except (OSError, KeyError, ValueError) as error:
                raise SampleError(f"{path}: not a samples file with 'pos' and 'neg' ({error})") from None
            if len(pos) == 0 or len(neg) == 0 or pos.ndim != 2 or pos.shape[1] != 4:
                raise SampleError(f"{path}: needs non-empty N x 4 'pos' and 'neg' arrays for {shape_id}")
            positive.append(torch.from_numpy(np.ascontiguousarray(pos, dtype=np.float32)))
            negative.append(torch.from_numpy(np.ascontiguousarray(neg, dtype=np.float32)))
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


def epoch_order(count: int, epoch: int, seed: int) -> list[int]:
    """The shuffled order in which an epoch visits the shapes."""
    generator = torch.Generator().manual_seed(seed_for(seed, epoch, -1))
    return torch.randperm(count, generator=generator).tolist()


def seed_for(*values: int) -> int:
    """A 63-bit seed mixed from integers (negative ones allowed)."""
    return int(np.random.SeedSequence([v & 0xFFFFFFFF for v in values]).generate_state(1, np.uint64)[0] >> 1)
