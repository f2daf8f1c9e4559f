"""ReLU followed by dropout, made cheap for the CPU.

Three costs of the plain ops in a CPU training step, each removed here:

- torch's CPU ``bernoulli_`` draws one Mersenne-Twister number per element
  (42% of a paper-size DeepSDF step): the mask is random bytes from numpy's
  PCG64 instead (seeded from torch's generator, so ``torch.manual_seed``
  still makes training reproducible), compared with round(256 p), so the
  drop probability is a multiple of 1/256 (0.2 -> 51/256 = 0.1992);
- relu, the mask product and their gradients are separate memory passes:
  here they are one autograd node whose backward pass is one pass (the
  incoming gradient where the output is non-zero);
- scaling the kept activations by 1/(1-p) is another pass forward and
  backward: the layer that reads the output multiplies its weights by
  ``output_scale`` instead (a 512 x 512 product rather than points x 512).

On GPUs the mask comes from torch's own ``bernoulli_``.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn


class ReluDropout(nn.Module):
    def __init__(self, probability: float):
        super().__init__()
        self.threshold = int(round(probability * 256))
        self.scale = 256.0 / (256 - self.threshold)

    @property
    def output_scale(self) -> float:
        """The factor by which the layer that reads this output scales it: 1/(1-p) in training, else 1."""
        return self.scale if self.training and self.threshold else 1.0

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """relu(x), in training with elements dropped but the rest *not* scaled (see ``output_scale``)."""
        if self.output_scale == 1.0:
            # in place where no graph is recorded (inference): x is the layer's fresh output, and a new
            # tensor per layer would be allocated for nothing
            return torch.relu(x) if torch.is_grad_enabled() and x.requires_grad else x.relu_()
        if x.device.type == "cpu":
            keep = torch.ge(_random_bytes(x.shape), self.threshold, out=torch.empty_like(x))
        else:
            keep = torch.empty_like(x).bernoulli_(1 - self.threshold / 256)
        return _MaskedRelu.apply(x, keep)


def _random_bytes(shape: torch.Size) -> torch.Tensor:
    seed = int(torch.randint(2**62, (1,)).item())
    count = shape.numel()
    words = np.random.default_rng(seed).bit_generator.random_raw(-(-count // 8))
    return torch.from_numpy(words.view(np.uint8)[:count]).view(shape)


class _MaskedRelu(torch.autograd.Function):
    """relu(x) * keep for a 0/1 keep: the gradient is the incoming one where the output is non-zero."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, keep: torch.Tensor) -> torch.Tensor:
        out = torch.relu(x).mul_(keep)
        ctx.save_for_backward(out)  # the next layer keeps it for its own backward pass anyway
        return out

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> tuple[torch.Tensor, None]:
        (out,) = ctx.saved_tensors
        return torch.ops.aten.threshold_backward(grad, out, 0), None
