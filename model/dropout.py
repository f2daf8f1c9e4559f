"""Dropout with fast masks on the CPU.

torch's CPU ``bernoulli_`` draws one Mersenne-Twister number per element and
took 42% of a paper-size DeepSDF training step here; this draws the mask as
bytes from numpy's PCG64 (seeded from torch's generator, so
``torch.manual_seed`` still makes training reproducible), about 5x faster.
The drop probability is rounded to a multiple of 1/256 (0.2 -> 0.1992).
On GPUs it is torch's own dropout.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn


class FastDropout(nn.Module):
    def __init__(self, probability: float):
        super().__init__()
        self.threshold = int(round(probability * 256))
        self.scale = 256.0 / (256 - self.threshold)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or self.threshold == 0:
            return x
        if x.device.type != "cpu":
            return nn.functional.dropout(x, self.threshold / 256, True)
        seed = int(torch.randint(2**62, (1,)).item())
        mask = torch.frombuffer(bytearray(np.random.default_rng(seed).bytes(x.numel())), dtype=torch.uint8)
        # 0/1 in x's dtype, in one pass: the product's backward then needs no conversion of a bool mask
        keep = torch.ge(mask.view(x.shape), self.threshold, out=torch.empty_like(x))
        return (x * keep).mul_(self.scale)
