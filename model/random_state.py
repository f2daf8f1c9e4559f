"""Seeded work that leaves the caller's random state alone.

Training and fitting seed torch's generators so that their runs repeat bit for bit (codes, per-shape
MLPs and dropout masks draw from them); :func:`private_rng` gives that work its own copy of the global
generator state and puts the caller's back when it ends, so a library call never reseeds its caller.
"""

from __future__ import annotations

from contextlib import contextmanager
from typing import Iterator

import torch


@contextmanager
def private_rng(seed: int, device: torch.device | None = None) -> Iterator[None]:
    """Within the block, torch's CPU generator (and ``device``'s, where it is a GPU) seeded with ``seed``;
    afterwards, as they were before it."""
    devices = [device.index or 0] if device is not None and device.type == "cuda" else []
    with torch.random.fork_rng(devices=devices):
        torch.manual_seed(seed)
        yield
