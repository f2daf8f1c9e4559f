"""Differentiable depth, normal and silhouette images of an SDF, attached to the sphere tracer's hits.

The march stays without gradients: the tracer of ``render``
(:mod:`sdfrender.render.sphere_tracer`) finds every ray's hit t* with its
evaluator. The images are then attached to the SDF's parameters (a shape's
code, its local MLP, any torch leaf the SDF reads) in torch, where those
parameters live:

- **depth** by implicit differentiation at the hit: with f(x*) = 0,
  t = t* - (f(x*) - f*) / (grad f(x*) . d), f* and the slope detached, has
  the value t* and the exact first-order gradient -(df/dtheta) / (grad f . d).
  The tracer's hit (fp32, |f| below its tolerance) is taken one Newton step
  closer to the root in the same expression (f not detached there), in the
  SDF's own precision: images of a float64 SDF are float64-accurate;
- **normals** grad f / |grad f| at x = o + t d, which moves with the
  parameters, through second derivatives (torch's double backward). A ReLU
  network (DeepSDF) is piecewise linear: its gradient is constant on each
  linear region, so these normals have no derivative with respect to a code
  (measured on the shipped default: 1e-17, while finite differences jump
  across regions). With ``normal_spacing`` the normals are central
  differences of f at that spacing instead, the average slope over a
  neighbourhood of about a pixel, which moves with the code;
- **silhouette**: on rays the tracer hits, the SDF at the hit; on rays it
  misses, the smallest SDF among ``samples`` points spread over the ray's
  chord of the unit sphere (chosen without gradients), then evaluated with
  them (DIST, Liu et al. 2020). :func:`silhouette_loss` pulls it below zero
  where the target has surface and above a margin where it has none.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch

TorchSDF = Callable[[torch.Tensor], torch.Tensor]  # (N, 3) points -> (N,) SDF, differentiable in its parameters
MIN_SLOPE = 1e-3  # |grad f . d| below this is a grazing hit: no Newton step there, and the depth's gradient bounded


@dataclass
class DifferentiableView:
    """One view's images as flat per-pixel tensors (row-major), differentiable in the SDF's parameters."""

    hit: torch.Tensor      # (N,) bool: the tracer hit the surface (no gradient)
    depth: torch.Tensor    # (N,) ray distance from the origin at hits, 0 elsewhere
    normals: torch.Tensor  # (N, 3) unit normals (grad f / |grad f|) at hits, 0 elsewhere
    min_sdf: torch.Tensor  # (N,) the SDF at the hit, or its smallest sampled value along a missing ray


def rays_as_tensors(rays) -> tuple[torch.Tensor, torch.Tensor]:
    """A camera's Dr.Jit (origins, directions) as (N, 3) float64 tensors."""
    return tuple(torch.from_numpy(np.array(part, dtype=np.float64).T.copy()) for part in rays)


def differentiable_view(sdf: TorchSDF, evaluator, rays, resolution: tuple[int, int], settings=None,
                        samples: int = 64, normal_spacing: float | None = None,
                        silhouette_rays: torch.Tensor | None = None) -> DifferentiableView:
    """Trace ``rays`` (a camera's Dr.Jit origins and directions, ``resolution`` = (width, height)) through
    ``evaluator`` and attach the images to ``sdf``, the same function in torch (its parameters with
    gradients; the evaluator marches a copy without them). ``silhouette_rays``: the rays whose minimum
    SDF is wanted where the trace misses (a fit's: those the target hits); by default every ray."""
    from sdfrender.render.sphere_tracer import TraceSettings, trace

    result = trace(*rays, evaluator, resolution, settings or TraceSettings())
    origins, directions = rays_as_tensors(rays)
    hit_depth = torch.from_numpy(result.image.depth.reshape(-1).astype(np.float64))
    return attach(sdf, origins, directions, hit_depth, samples, normal_spacing, silhouette_rays)


def attach(sdf: TorchSDF, origins: torch.Tensor, directions: torch.Tensor, hit_depth: torch.Tensor,
           samples: int = 64, normal_spacing: float | None = None, silhouette_rays: torch.Tensor | None = None) -> DifferentiableView:
    """The differentiable images of rays whose hits the tracer found at ``hit_depth`` (0: a miss);
    normals from the SDF's gradient, or from central differences at ``normal_spacing``; the minimum SDF
    of the missing rays among ``silhouette_rays`` (all by default; 0 for the others)."""
    hit = hit_depth > 0
    count = len(hit)
    depth, min_sdf = origins.new_zeros(count), origins.new_zeros(count)
    normals = origins.new_zeros(count, 3)
    if hit.any():
        o, d = origins[hit], directions[hit]
        t_traced = hit_depth[hit]
        at_hit = (o + t_traced[:, None] * d).requires_grad_(True)
        value = sdf(at_hit).double()
        gradient, = torch.autograd.grad(value.sum(), at_hit, retain_graph=True)
        slope = (gradient * d).sum(dim=-1)
        # a Newton step to the root where the ray meets the surface head-on enough, in the SDF's own
        # precision, whose gradient is the hit's (the slope detached): -(df/dtheta) / (grad f . d); at
        # grazing hits no step, and the slope bounded away from 0
        newton = slope < -MIN_SLOPE
        t = t_traced - torch.where(newton, value, value - value.detach()) / torch.where(newton, slope, -MIN_SLOPE)
        moved = o + t[:, None] * d
        if normal_spacing is None:
            moved_gradient, = torch.autograd.grad(sdf(moved).double().sum(), moved, create_graph=True)
        else:
            moved_gradient = _central_differences(sdf, moved, normal_spacing)
        depth = depth.index_put((hit,), t)
        # (a zero gradient, as at a ReLU network's flat spots, gives a zero normal rather than NaN, whose
        # backward pass would put NaN into every parameter's gradient even where the loss leaves it out)
        normals = normals.index_put((hit,), moved_gradient / moved_gradient.norm(dim=-1, keepdim=True).clamp(min=1e-12))
        min_sdf = min_sdf.index_put((hit,), value)
    missed = ~hit if silhouette_rays is None else ~hit & silhouette_rays
    if missed.any():
        min_sdf = min_sdf.index_put((missed,), _smallest_along(sdf, origins[missed], directions[missed], samples))
    return DifferentiableView(hit, depth, normals, min_sdf)


def _central_differences(sdf: TorchSDF, points: torch.Tensor, spacing: float) -> torch.Tensor:
    """(f(x + s e_i) - f(x - s e_i)) / 2s for each axis i: (N, 3), differentiable in the points and parameters."""
    offsets = torch.eye(3, dtype=points.dtype) * spacing
    shifted = torch.cat([points[:, None] + offsets, points[:, None] - offsets], dim=1).reshape(-1, 3)
    values = sdf(shifted).double().reshape(-1, 2, 3)
    return (values[:, 0] - values[:, 1]) / (2 * spacing)


def _smallest_along(sdf: TorchSDF, origins: torch.Tensor, directions: torch.Tensor, samples: int) -> torch.Tensor:
    """The SDF, with gradients, at the smallest of ``samples`` values spread over each ray's chord of the
    unit sphere (rays that miss the sphere: its point nearest the centre)."""
    b = (origins * directions).sum(dim=-1)
    discriminant = b * b - ((origins * origins).sum(dim=-1) - 1.0)
    root = discriminant.clamp(min=0).sqrt()
    near, far = (-b - root).clamp(min=0), (-b + root).clamp(min=0)
    near, far = torch.where(discriminant > 0, near, -b), torch.where(discriminant > 0, far, -b)
    fraction = (torch.arange(samples, dtype=origins.dtype) + 0.5) / samples
    ts = near[:, None] + (far - near)[:, None] * fraction
    with torch.no_grad():
        values = sdf((origins[:, None] + ts[..., None] * directions[:, None]).reshape(-1, 3)).double().reshape(-1, samples)
    t = ts.gather(1, values.argmin(dim=1, keepdim=True))[:, 0]
    return sdf(origins + t[:, None] * directions).double()


def depth_loss(view: DifferentiableView, target_depth: torch.Tensor) -> torch.Tensor:
    """Mean |depth - target| over the pixels hit in both (ray distance, unit-sphere units); 0 where none."""
    both = view.hit & (target_depth > 0)
    return (view.depth[both] - target_depth[both]).abs().mean() if both.any() else view.depth.sum() * 0


def normal_loss(view: DifferentiableView, target_normals: torch.Tensor, target_hit: torch.Tensor) -> torch.Tensor:
    """Mean (1 - n . n_target) over the pixels hit in both whose target normal is known (not NaN); 0 where none."""
    both = view.hit & target_hit & torch.isfinite(target_normals).all(dim=-1)
    if not both.any():
        return view.normals.sum() * 0
    return (1 - (view.normals[both] * target_normals[both]).sum(dim=-1)).mean()


def silhouette_loss(view: DifferentiableView, target_hit: torch.Tensor, margin: float = 0.01) -> torch.Tensor:
    """Mean over the pixels whose coverage is wrong: relu(min_sdf) where the target has surface and the
    trace none, relu(margin - min_sdf) where the target has none and the trace does (DIST's hinges)."""
    wrong = view.hit != target_hit
    if not wrong.any():
        return view.min_sdf.sum() * 0
    pull = torch.where(target_hit, view.min_sdf.clamp(min=0), (margin - view.min_sdf).clamp(min=0))
    return pull[wrong].sum() / len(wrong)
