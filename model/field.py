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

from .active_units import ActiveUnitDecoder, active_units
from .decoder import bf16_units  # what callers of a field ask (and tests replace) to choose precisions
from .network import AutoDecoder, SDFNetwork


BF16_BATCH_MULTIPLE = 256  # bf16 batches are padded to a multiple of this many points: oneDNN builds
# its AMX kernels for each new batch size (about 17 ms for the 8 x 512 network, measured), and a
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
        float32 (or wider) in a bf16 field (model.encoding)."""
        index = torch.tensor([self.shape_index], device=points.device)
        return self.model(points[None].to(torch.promote_types(self.dtype, torch.float32)), index)[0]

    def for_inference(self, dtype: torch.dtype = torch.float32, active: list[torch.Tensor] | None = None) -> "ShapeField":
        """A copy for fast repeated evaluation: the same function, built without weight norm
        (its weights folded in) and without dropout, no parameter gradients, parameters in
        ``dtype`` (bf16 avoids autocast's per-call weight casts). Gradients with respect to
        the points still flow. With ``active`` (per hidden layer, a (width,) bool of the units
        to keep: :meth:`units_active_at` points near where it will be evaluated), the decoder
        leaves out the others (:mod:`model.active_units`): the same values up to rounding,
        faster near those points."""
        network = SDFNetwork(dataclasses.replace(self.spec, weight_norm=False, dropout=0.0))
        network.load_state_dict(_folded_state(self.model.network))
        model = AutoDecoder(network, copy.deepcopy(self.model.codes)).eval().requires_grad_(False).to(dtype)
        if active is not None:
            network.decoder = ActiveUnitDecoder(network.decoder, active)
        return ShapeField(model, self.shape_index)

    def units_active_at(self, points: np.ndarray, regions: torch.Tensor | None = None, count: int = 1) -> list[torch.Tensor]:
        """Per hidden layer, a (count, width) bool: the units of the fp32 decoder active at some of
        these (M, 3) points in each region (``regions``: each point's, in [0, count); all in one where
        None). :func:`model.active_units.active_units`."""
        inference = self.for_inference(torch.float32)
        network = inference.model.network
        with torch.no_grad():
            features = network.encoding(torch.as_tensor(points, dtype=torch.float32)[None])
            inputs = network.decoder_inputs(inference.model.codes(torch.tensor([self.shape_index]), features), features)
        return active_units(network.decoder, inputs, regions, count)

    def in_chunks(self, points: torch.Tensor, chunk: int) -> torch.Tensor:
        """``self(points)`` as float32, evaluated ``chunk`` points at a time; in bf16 each chunk is
        padded to a multiple of ``BF16_BATCH_MULTIPLE``. fp32 results do not depend on the chunking;
        bf16 ones may differ by a rounding step between batch sizes."""
        multiple = BF16_BATCH_MULTIPLE if self.dtype == torch.bfloat16 else 1
        parts = []
        for start in range(0, points.shape[0], chunk):
            part = points[start:start + chunk]
            padding = -part.shape[0] % multiple
            values = self(torch.cat([part, part.new_zeros(padding, 3)]) if padding else part)
            parts.append(values[:part.shape[0]].float())
        return torch.cat(parts) if parts else points.new_zeros(0)

    @property
    def device(self) -> torch.device:
        return next(self.model.parameters()).device

    def evaluate(self, points: np.ndarray, chunk: int = 16384) -> np.ndarray:
        """SDF of many points without gradients, in chunks."""
        return evaluate_in_chunks(self, points, chunk)

    def meshing_sdf(self, precision: str, resolution: int, exact_voxels: float = 2.0) -> "MeshingSDF":
        """A fast SDF for meshing at ``resolution`` (:class:`MeshingSDF`): the fp32 or bf16 inference
        copy; with bf16, every value within ``exact_voxels`` voxels of zero is recomputed in fp32."""
        return MeshingSDF(self, self.for_inference(torch.float32),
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


def evaluate_in_chunks(field, points: np.ndarray, chunk: int) -> np.ndarray:
    """(N,) SDF of (N, 3) numpy points through ``field.in_chunks`` on ``field.device``, without gradients
    (a :class:`ShapeField` or a field narrowed region by region)."""
    with torch.no_grad(), parametrize.cached():  # weight norm computed once, not per chunk
        values = field.in_chunks(torch.as_tensor(points, dtype=torch.float32, device=field.device), chunk)
    return values.cpu().numpy()


def _folded_state(network: SDFNetwork) -> dict[str, torch.Tensor]:
    """The network's tensors with weight norm folded in, named as in a network built without it."""
    tensors = {name: value for name, value in network.state_dict().items() if ".parametrizations." not in name}
    for name, module in network.named_modules():
        if hasattr(module, "parametrizations"):
            tensors[f"{name}.weight"] = module.weight.detach()
    return tensors


class MeshingSDF:
    """(M, 3) numpy points -> (M,) SDF values for marching cubes.

    With a bf16 copy (``fast``), every value below ``exact_below`` is recomputed by the fp32 one
    (``precise``). Those include the values that place marching-cubes vertices (both ends of an edge
    that crosses zero), so the mesh is the fp32 mesh; bf16's error (about 1e-3) only touches values far
    from the surface, where it cannot flip a sign. :meth:`narrowed_near` is the same SDF with its fp32
    copy narrowed, region by region, to the hidden units active near given points
    (:class:`model.regional_field.RegionalField`): the same values up to rounding, which
    :func:`model.meshing.extract_mesh` takes for the points near the surface."""

    def __init__(self, field: ShapeField, precise, fast: ShapeField | None, exact_below: float):
        self.field, self.precise, self.fast, self.exact_below = field, precise, fast, exact_below

    def __call__(self, points: np.ndarray) -> np.ndarray:
        if self.fast is None:
            return self.precise.evaluate(points)
        values = self.fast.evaluate(points)
        near = np.abs(values) < self.exact_below
        values[near] = self.precise.evaluate(points[near])
        return values

    def narrowed_near(self, points: np.ndarray) -> "MeshingSDF":
        from .regional_field import RegionalField

        return MeshingSDF(self.field, RegionalField(self.field, points), self.fast, self.exact_below)
