"""The one narrow interface to a trained shape: "SDF of these points", plus its weights.

Reconstruction, meshing and the renderer use a :class:`ShapeField` and never
reach into a network's modules.
"""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import torch
from torch.nn.utils import parametrize

from .decoder import bf16_units  # what callers of a field ask (and tests replace) to choose precisions
from .grouped_inference import GroupedDecoder, morton_order
from .network import AutoDecoder, SDFNetwork

BF16_BATCH_MULTIPLE = 256  # bf16 batches are padded to a multiple of this many points: oneDNN builds
# its AMX kernels for each new batch size (milliseconds each), and a
# sphere tracer's ray counts change every step; fp32 pays no such cost, so it is not padded


def default_precision() -> str:
    """bf16 where the CPU computes it natively (AVX-512 BF16 or AMX), else fp32."""
    return "bf16" if bf16_units() else "fp32"


class ShapeField:
    """Signed distance of one shape of an :class:`AutoDecoder`, in the unit-sphere frame."""

    def __init__(self, model: AutoDecoder, shape_index: int):
        self.model = model.eval()
        self.shape_index = shape_index
        self.spec = model.network.spec
        self.dtype = next(model.parameters()).dtype

    def __call__(self, points: torch.Tensor) -> torch.Tensor:
        """points (N, 3) -> sdf (N,); differentiable with respect to the points, which stay in
        float32 (or wider) in a bf16 field (sdfrender_model.encoding)."""
        index = torch.tensor([self.shape_index], device=points.device)
        return self.model(points[None].to(torch.promote_types(self.dtype, torch.float32)), index)[0]

    def for_inference(self, dtype: torch.dtype = torch.float32, grouped: bool = False) -> "ShapeField":
        """A copy for fast repeated evaluation: the same function, built without weight norm
        (its weights folded in) and without dropout, no parameter gradients, parameters in
        ``dtype`` (bf16 avoids autocast's per-call weight casts). Gradients with respect to
        the points still flow. ``grouped`` (fp32 on the CPU): its :meth:`in_chunks` evaluates
        points in Morton order, each run of them through only the hidden units that can be active
        somewhere in it (:mod:`sdfrender_model.grouped_inference`): the same values up to rounding, fewer multiply-adds."""
        network = SDFNetwork(dataclasses.replace(self.spec, weight_norm=False, dropout=0.0))
        network.load_state_dict(_folded_state(self.model.network))
        model = AutoDecoder(network, copy.deepcopy(self.model.codes)).eval().requires_grad_(False).to(dtype)
        if grouped and dtype == torch.float32 and self.device.type == "cpu" and network.decoder.is_plain:  # a GPU gains nothing
            network.decoder = GroupedDecoder(network.decoder)
        return ShapeField(model, self.shape_index)

    def in_chunks(self, points: torch.Tensor, chunk: int) -> torch.Tensor:
        """``self(points)`` as float32, evaluated ``chunk`` points at a time; in bf16 each chunk is
        padded to a multiple of ``BF16_BATCH_MULTIPLE``. fp32 results do not depend on the chunking;
        bf16 ones may differ by a rounding step between batch sizes, and grouped ones (sorted first) by
        rounding between batches."""
        multiple = BF16_BATCH_MULTIPLE if self.dtype == torch.bfloat16 else 1
        decoder = self.model.network.decoder
        grouped = isinstance(decoder, GroupedDecoder) and points.shape[0] > decoder.run_length  # else one run: any order
        if grouped:
            order = morton_order(points)
            points = points[order]
        parts = []
        for start in range(0, points.shape[0], chunk):
            part = points[start:start + chunk]
            padding = -part.shape[0] % multiple
            values = self(torch.cat([part, part.new_zeros(padding, 3)]) if padding else part)
            parts.append(values[:part.shape[0]].float())
        values = torch.cat(parts) if parts else points.new_zeros(0)
        return values[torch.argsort(order)] if grouped else values

    @property
    def device(self) -> torch.device:
        return next(self.model.parameters()).device

    def evaluate(self, points: np.ndarray, chunk: int = 16384) -> np.ndarray:
        """SDF of many (N, 3) numpy points without gradients, in chunks."""
        with torch.no_grad(), parametrize.cached():  # weight norm computed once, not per chunk
            values = self.in_chunks(torch.as_tensor(points, dtype=torch.float32, device=self.device), chunk)
        return values.cpu().numpy()

    def meshing_sdf(self, precision: str, resolution: int, exact_voxels: float = 2.0) -> "MeshingSDF":
        """A fast SDF for meshing at ``resolution`` (:class:`MeshingSDF`): the fp32 or bf16 inference
        copy; with bf16, every value within ``exact_voxels`` voxels of zero is recomputed in fp32."""
        return MeshingSDF(self.for_inference(torch.float32, grouped=True),
                          self.for_inference(torch.bfloat16) if precision == "bf16" else None, exact_voxels * 2.0 / resolution)

    def export(self) -> dict[str, np.ndarray]:
        """Every tensor the forward pass needs, weight norm folded in, and this shape's code."""
        codes = self.model.codes
        tensors = _folded_state(self.model.network)
        tensors["code.latent"] = codes.latent(torch.tensor([self.shape_index]))[0]  # max-norm applied
        if codes.local:
            for name in ("w1", "b1", "w2", "b2"):
                tensors[f"code.{name}"] = getattr(codes, name)[self.shape_index]
        return {name: value.detach().cpu().numpy() for name, value in tensors.items()}


def _folded_state(network: SDFNetwork) -> dict[str, torch.Tensor]:
    """The network's tensors with weight norm folded in, named as in a network built without it."""
    tensors = {name: value for name, value in network.state_dict().items() if ".parametrizations." not in name}
    for name, module in network.named_modules():
        if hasattr(module, "parametrizations"):
            tensors[f"{name}.weight"] = module.weight.detach()
    return tensors


class MeshingSDF:
    """(M, 3) numpy points -> (M,) SDF values for marching cubes.

    The fp32 copy (``precise``) is grouped (:mod:`sdfrender_model.grouped_inference`). With a bf16 copy (``fast``),
    every value below ``exact_below`` is recomputed by the fp32 one. Those include the values that place
    marching-cubes vertices (both ends of an edge that crosses zero), so the mesh is the fp32 mesh; bf16's
    error (about 1e-3) only touches values far from the surface, where it cannot flip a sign."""

    def __init__(self, precise: ShapeField, fast: ShapeField | None, exact_below: float):
        self.precise, self.fast, self.exact_below = precise, fast, exact_below

    def __call__(self, points: np.ndarray) -> np.ndarray:
        if self.fast is None:
            return self.precise.evaluate(points)
        values = self.fast.evaluate(points)
        near = np.abs(values) < self.exact_below
        values[near] = self.precise.evaluate(points[near])
        return values
