"""Pluggable SDF evaluators for the sphere tracer: f(points) inside Dr.Jit, differentiable for normals.

Every evaluator is called as ``evaluator(points, precise)`` with a Dr.Jit
``Vector3f`` and returns a ``Float``; with gradients enabled on the points,
``dr.backward`` through the result gives the SDF gradient. ``precise=False``
is the marching evaluation, which may be cheaper (bf16); the tracer refines
hits and computes normals with ``precise=True``.

- ``coopvec``: the network ported to Dr.Jit cooperative vectors
  (:mod:`sdfrender.render.coopvec_network`), no torch at render time.
- ``torch``: the trained torch module itself, called from Dr.Jit's wavefront
  loop (zero-copy arrays; ``dr.wrap`` for the reverse-mode normal pass).
  Its fp32 field evaluates each call's points in Morton order, each run of
  them through only the hidden units that can be active somewhere in it
  (:mod:`sdfrender_model.grouped_inference`; the same values up to rounding).
- ``torch-bf16``: the same, marching in a bf16 copy of the network (AMX where the CPU has it),
  with fp32 refinement and normals; it measures its largest bf16 error near
  the surface (``march_error``), which widens the tracer's precise band if need be.

``auto`` (:func:`resolve_evaluator`) stands for torch-bf16 where the CPU
has AMX and for torch elsewhere: without AMX a bf16 matmul gains too little
to pay for evaluating the values near the surface again in fp32
(bench/HISTORY.md, Rendering).
"""

from __future__ import annotations

import contextlib
import functools
import warnings

import drjit as dr
import numpy as np
import torch

from sdfrender.render.sphere_tracer import SDFEvaluator

EVALUATORS = ("coopvec", "torch", "torch-bf16")
AUTO = "auto"  # torch-bf16 where the CPU has AMX, else torch (the faster on each: docs/benchmarks.md)


class AnalyticSphere(SDFEvaluator):
    """The exact SDF of a sphere, for testing the tracer against Mitsuba's own sphere."""

    name = "analytic-sphere"
    march_is_precise = True

    def __init__(self, radius: float = 0.5, centre=(0.0, 0.0, 0.0)):
        self.radius, self.centre = radius, centre

    def __call__(self, points, precise: bool = True):
        import mitsuba as mi

        return dr.norm(points - mi.Vector3f(*self.centre)) - self.radius


class AnalyticTorus(SDFEvaluator):
    """The exact SDF of a torus around the y axis (tube radius ``minor``), for regression tests."""

    name = "analytic-torus"
    march_is_precise = True

    def __init__(self, major: float = 0.55, minor: float = 0.2):
        self.major, self.minor = major, minor

    def __call__(self, points, precise: bool = True):
        import mitsuba as mi

        ring = dr.sqrt(points.x * points.x + points.z * points.z) - self.major
        return dr.norm(mi.Vector2f(ring, points.y)) - self.minor


class TorchEvaluator(SDFEvaluator):
    """A :class:`sdfrender_model.field.ShapeField` evaluated by torch in chunks; marching in fp32 or bf16.

    It evaluates inference copies of the field (weight norm folded; a bf16
    copy for marching), so no weight is recomputed or cast per call, in
    chunks of 4096 points (larger activations cost page faults here); a call
    of fewer points runs on one torch thread (:func:`_one_thread_below`)."""

    # torch does the work; between its calls Dr.Jit runs small kernels, and a second Dr.Jit
    # worker only takes a core from torch's threads
    drjit_threads = 1

    def __init__(self, field, march_precision: str = "fp32", chunk: int = 4096, portable: bool = False):
        """``portable``: the empty-space grid from the fp32 field on every CPU (``grid_field``)."""
        self.chunk, self.portable = chunk, portable
        self.precise_field = field.for_inference(torch.float32, grouped=True)
        self.march_bf16 = march_precision == "bf16"
        self.march_field = field.for_inference(torch.bfloat16) if self.march_bf16 else self.precise_field
        self._field = field
        self.march_is_precise = not self.march_bf16
        self.march_error = largest_march_error(self.precise_field, self.march_field) if self.march_bf16 else 0.0
        self.name = "torch-bf16" if self.march_bf16 else "torch"
        self._differentiable = dr.wrap(source="drjit", target="torch")(self._sdf_with_graph)

    def _sdf_with_graph(self, points: torch.Tensor) -> torch.Tensor:
        return self.precise_field.in_chunks(points.T, self.chunk)

    @functools.cached_property
    def grid_field(self):
        """The copy the empty-space grid's values come from, made when a grid is first built: a bf16 one
        (the marching copy of torch-bf16) wherever the CPU computes bf16 natively (grids twice as fast,
        2-3% more marching for the corner bound's allowance for their error; bench/HISTORY.md), unless
        ``portable``; else the fp32 field (emulated bf16 is slow: on an AVX2 CPU torch-bf16's grid of the
        paper-size DeepSDF took 47 s from its bf16 copy, torch's 8.6 s from fp32, in one run). The grid
        steers the walk, so grazing rays' images depend on it: renders meant to match on every CPU (visual
        regression) build it in fp32."""
        from sdfrender_model.field import bf16_units

        if self.portable or not bf16_units():
            return self.precise_field
        return self.march_field if self.march_bf16 else self._field.for_inference(torch.bfloat16)

    def grid_sdfs(self):
        """The (N, 3) numpy -> (N,) SDF the empty-space grid is built from, and the precise one beside it
        (None where the two are the same)."""
        precise = None if self.grid_field is self.precise_field else functools.partial(self.precise_field.evaluate, chunk=self.chunk)
        return functools.partial(self.grid_field.evaluate, chunk=self.chunk), precise

    def __call__(self, points, precise: bool = True):
        import mitsuba as mi

        if dr.grad_enabled(points):
            return mi.Float(self._differentiable(points).array)
        dr.eval(points)
        with torch.no_grad(), _one_thread_below(dr.width(points), self.chunk):
            field = self.precise_field if precise else self.march_field
            values = field.in_chunks(points.torch().T.contiguous(), self.chunk)
        return mi.Float(values)


@contextlib.contextmanager
def _one_thread_below(points: int, threshold: int):
    """torch on one thread meanwhile where fewer than ``threshold`` points are evaluated. A march ends in
    many small calls (most of a view fit's trace calls are of fewer than 1024 points): in each, a second
    thread costs a wake-up (the commands let waiting threads sleep after a short spin), and beside a busy
    process a wait for a descheduled peer, for little work to share (bench/HISTORY.md, A busy machine)."""
    threads = torch.get_num_threads()
    if points >= threshold or threads == 1:
        yield
        return
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


class CoopVecEvaluator(SDFEvaluator):
    """The network in Dr.Jit cooperative vectors: an inference-layout copy for marching and
    refinement, a training-layout copy for the reverse-mode normal pass."""

    name = "coopvec"
    march_is_precise = True

    def __init__(self, field):
        from sdfrender.render.coopvec_network import CoopVecNetwork

        tensors = field.export()
        self._inference = CoopVecNetwork(tensors, field.spec, layout="inference")
        self._training = CoopVecNetwork(tensors, field.spec, layout="training")

    def __call__(self, points, precise: bool = True):
        network = self._training if dr.grad_enabled(points) else self._inference
        return network(points)


def largest_march_error(precise_field, march_field, count: int = 65536) -> float:
    """The largest |march - precise| SDF difference over ``count`` seeded random points of
    [-1, 1]^3 whose marching value lies near the surface (:func:`~sdfrender.render.empty_space.largest_error_near_surface`)."""
    from sdfrender.render.empty_space import largest_error_near_surface

    points = (torch.rand(count, 3, generator=torch.Generator().manual_seed(0)) * 2 - 1).numpy()
    return largest_error_near_surface(points, march_field.evaluate(points, 4096), lambda close: precise_field.evaluate(close, 4096))


def resolve_evaluator(name: str) -> str:
    """``name``, with ``auto`` replaced by the evaluator it stands for on this machine."""
    if name != AUTO:
        return name
    return "torch-bf16" if has_amx() else "torch"


def has_amx() -> bool:
    """Whether the CPU has AMX tiles, where bf16 matmuls run several times faster than fp32."""
    from sdfrender_model.field import bf16_units

    return "AMX" in bf16_units()


def make_evaluator(name: str, field, portable: bool = False):
    """The evaluator ``name`` of ``field``; ``portable``: the same images on every CPU (the torch
    evaluator's grid in fp32, not in bf16 where the CPU computes that natively)."""
    if name == "coopvec":
        return CoopVecEvaluator(field)
    if name == "torch":
        return TorchEvaluator(field, portable=portable)
    if name == "torch-bf16":
        from sdfrender_model.field import bf16_units

        if not bf16_units():
            warnings.warn("torch-bf16: this CPU has no native bf16 (AVX-512 BF16 or AMX), so torch emulates it, "
                          "several times slower than the torch evaluator (docs/benchmarks.md)", stacklevel=2)
        return TorchEvaluator(field, march_precision="bf16")
    raise ValueError(f"unknown evaluator {name!r} (choose from {', '.join(EVALUATORS)})")


def prepare_for_tracing(evaluator: SDFEvaluator):
    """The :class:`~sdfrender.render.empty_space.EmptySpaceGrid` of an evaluator's field: from its ``grid_sdfs``
    where it has them (the torch evaluators), else from its marching values."""
    from sdfrender.render.empty_space import EmptySpaceGrid

    sdfs = evaluator.grid_sdfs()
    if sdfs is None:
        return EmptySpaceGrid.from_sdf(lambda points: evaluate_numpy(evaluator, points, precise=False))
    sdf, precise = sdfs
    return EmptySpaceGrid.from_sdf(sdf, precise_sdf=precise)


def evaluate_numpy(evaluator, points: np.ndarray, precise: bool = True) -> np.ndarray:
    """An evaluator on an (N, 3) numpy array."""
    import mitsuba as mi

    values = evaluator(mi.Vector3f(*np.ascontiguousarray(points.T, np.float32)), precise)
    return np.array(values, dtype=np.float32)
