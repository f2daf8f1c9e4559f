"""Fit a shape's code to depth, normal and silhouette images through the sphere tracer (DIST's recipe).

The network stays frozen; the code (and, for locally-conditioned models, the shape's MLP) is fitted with
Adam to the images of a set of cameras, coarse to fine: the views are rendered again and fitted at each
resolution of ``ViewFitSpec.levels`` in turn (DIST uses an image pyramid the same way), the learning rate
falling on a half cosine within each level (:func:`level_learning_rate`). Each iteration
traces every view with the current code (:mod:`sdfrender.render.sphere_tracer`, without gradients) and
attaches its images to the code (:mod:`sdfrender.render.differentiable`); the loss is

    depth_weight * mean |t - t_target| + normal_weight * mean (1 - n . n_target)   (pixels hit in both)
    + silhouette_weight * DIST's hinges on the minimum SDF along each wrongly covered ray
    + code_regularization * |z|^2

with the code kept within the training codes' bound (``code_max_norm``) unless ``bounded_code`` is False.

Normals are central differences of the SDF at half a pixel's footprint, since a ReLU network's own
gradient has no derivative with respect to its code (sdfrender.render.differentiable).
"""

from __future__ import annotations

import math
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass, replace
from typing import Callable

import torch

from sdfrender.render.differentiable import depth_loss, normal_loss, rays_as_tensors, silhouette_loss


@dataclass(frozen=True)
class ViewFitSpec:
    levels: tuple[int, ...] = (32, 64, 128)  # image sizes, coarse to fine
    iterations: tuple[int, ...] = (60, 60, 40)  # Adam iterations at each level
    rig: str = "fitting"  # the views (reconstruct --input views renders the dataset's mesh over them) ...
    images: str = ""  # ... or a folder of the user's own images of each shape (sdfrender.experiment.view_images)
    views: int = 0  # the rig's first this many frames; 0: all of them
    lr: float = 5e-3  # Adam's learning rate at the start of each level ...
    lr_floor: float = 0.1  # ... falling on a half cosine to this share of it at the level's last iteration
    depth_weight: float = 10.0  # DIST's weights: depth 10, normal 5, silhouette 1
    normal_weight: float = 5.0
    silhouette_weight: float = 1.0
    code_regularization: float = 1e-4
    bounded_code: bool = True  # the code kept within training's code_max_norm, where the training codes lie
    rays_per_view: int = 256  # pixels of each view per iteration, drawn at random; 0: all of them
    # the march's steps per ray (rendering's: 128). After 40 steps about 2% of a fit's rays are still marching,
    # grazing a silhouette at minimum steps, and each of their next steps is a network call of a few points;
    # cut off, they count as misses, as the tracer counts any ray still marching after its max_steps (pixels
    # finer than the shipped rigs' take proportionally more steps, TraceSettings.for_pixels)
    march_steps: int = 40
    seed: int = 0

    def with_losses(self, weights: dict[str, float]) -> "ViewFitSpec":
        """The spec with the image terms of ``weights`` (of :data:`LOSS_TERMS`) at those weights and the
        others left out (weight 0)."""
        return replace(self, **{f"{term}_weight": weights.get(term, 0.0) for term in LOSS_TERMS})


LOSS_TERMS = ("depth", "normal", "silhouette")  # the image terms of a view fit (reconstruct --losses)


@dataclass
class TargetView:
    """One camera's target images, flat per pixel (row-major)."""

    origins: torch.Tensor      # (N, 3) float64 the camera's rays, one per pixel
    directions: torch.Tensor   # (N, 3) float64 unit directions
    resolution: tuple[int, int]
    depth: torch.Tensor        # (N,) ray distance, 0 where there is no surface
    normals: torch.Tensor      # (N, 3) unit normals
    footprint: float           # a pixel's size at the shape (the rig's), for the normals' spacing


def loss_weights(text: str) -> dict[str, float] | None:
    """The weight of each image term of a ``term[=weight],...`` list (terms of :data:`LOSS_TERMS`, each once,
    weights finite and above 0; a term without one keeps :class:`ViewFitSpec`'s), or None where it is none."""
    weights = {}
    for item in text.split(","):
        term, equals, number = item.partition("=")
        if term not in LOSS_TERMS or term in weights:
            return None
        try:
            weights[term] = float(number) if equals else getattr(ViewFitSpec, f"{term}_weight")
        except ValueError:
            return None
        if not (math.isfinite(weights[term]) and weights[term] > 0):
            return None
    return weights


def schedule_levels(text: str) -> list[tuple[int, int]] | None:
    """The (image size, iterations) levels of a ``size:iterations,...`` schedule, or None where it is none."""
    try:
        levels = [tuple(int(number) for number in level.split(":")) for level in text.split(",")]
    except ValueError:
        return None
    if not levels or any(len(level) != 2 or not 8 <= level[0] <= 1024 or level[1] < 1 for level in levels):
        return None
    return levels


def fit_views(network, training, initial_codes: dict, views_at: Callable[[int], list[TargetView]], fit: ViewFitSpec = ViewFitSpec(),
              progress: bool = False, label: str = "views", timings: dict | None = None,
              term_gradients: dict | None = None) -> tuple[object, list[float]]:
    """A one-shape auto-decoder around the frozen ``network`` fitted to ``views_at(resolution)`` for each
    level, starting from ``initial_codes`` (a one-shape codes state); and the loss per iteration.
    ``timings``, where given, gathers the seconds spent in each part of the iterations (:data:`FIT_PARTS`);
    ``term_gradients`` the norm of each weighted term's gradient with respect to the fitted parameters per
    iteration, a list per term (``code`` and the image terms of nonzero weight) and ``total`` for the whole
    loss's: how much each term steers the fit (at the cost of a backward pass per term)."""
    from tqdm import tqdm

    from sdfrender_model.network import AutoDecoder
    from sdfrender_model.random_state import private_rng

    network.eval().requires_grad_(False)
    # the code within training's bound (code_max_norm), as the SDF-sample fits' (sdfrender_model.fitting) and
    # as ``evaluate`` and ``render`` read a fitted code: the image loss (1.4-2.7 at the end of 8-view fits
    # of airplanes, against training's SDF loss of 0.0095) leaves the 1e-4 |z|^2 prior almost no weight,
    # and unbounded fits left the ball of the training codes (norms up to 1.24 against a bound of 1) with
    # a worse median Chamfer (bench/HISTORY.md)
    model = AutoDecoder.one_shape(network, training if fit.bounded_code else replace(training, code_max_norm=0.0), initial_codes)
    optimizer = torch.optim.Adam(model.codes.parameters(), lr=fit.lr)
    clock = _PartClock(timings if timings is not None else {})
    losses = []
    with private_rng(fit.seed):
        bar = tqdm(total=sum(fit.iterations), desc=f"fit {label}", unit="it", disable=not progress, file=sys.stderr)
        for level, iterations in zip(fit.levels, fit.iterations):
            targets = views_at(level)
            footprint = min(target.footprint for target in targets)  # the finest view's pixels set the steps
            for iteration in range(iterations):
                for group in optimizer.param_groups:
                    group["lr"] = level_learning_rate(fit, iteration, iterations)
                rays = _draw(targets, fit.rays_per_view)
                with clock("trace"):
                    rays.traced = _traced_depth(model, rays, footprint, fit.march_steps)
                with clock("attach"):
                    terms = _loss_terms(model, rays, fit, footprint)
                    loss = sum(terms.values())
                if term_gradients is not None:
                    _record_term_gradients(term_gradients, terms, list(model.codes.parameters()))
                with clock("backward"):
                    optimizer.zero_grad(set_to_none=True)
                    loss.backward()
                with clock("step"):
                    if _finite(loss, model.codes.parameters()):  # a degenerate batch leaves the code as it was
                        optimizer.step()
                losses.append(loss.item())
                bar.update()
                bar.set_postfix(level=level, loss=f"{losses[-1]:.4f}")
        bar.close()
    model.codes.apply_max_norm()  # the code as the last iteration's lookup would have held it (no-op unbounded)
    return model.eval(), losses


FIT_PARTS = ("trace", "attach", "backward", "step")  # where a fit iteration's time goes


def level_learning_rate(fit: ViewFitSpec, iteration: int, iterations: int) -> float:
    """The learning rate of a level's ``iteration`` (from 0) of ``iterations``: a half cosine from ``fit.lr``
    at the first to ``fit.lr * fit.lr_floor`` at the last, starting again at each level. Each iteration's loss
    is a draw of a few pixels per view, so at a constant rate the code keeps wandering about the level's best
    and ends wherever the last draws took it; the falling rate settles it (bench/HISTORY.md has the Chamfer
    of both)."""
    progress = iteration / max(1, iterations - 1)
    return fit.lr * (fit.lr_floor + (1 - fit.lr_floor) * (1 + math.cos(math.pi * progress)) / 2)


def _record_term_gradients(record: dict, terms: dict[str, torch.Tensor], parameters: list[torch.Tensor]) -> None:
    """Append to ``record`` the norm of each term's gradient with respect to ``parameters`` and, as
    ``total``, of their sum (the loss's), keeping the graph for the loss's own backward pass."""
    total = [torch.zeros_like(parameter) for parameter in parameters]
    for name, term in terms.items():
        gradients = torch.autograd.grad(term, parameters, retain_graph=True, allow_unused=True)
        gradients = [torch.zeros_like(p) if g is None else g for g, p in zip(gradients, parameters)]
        record.setdefault(name, []).append(_norm(gradients))
        total = [whole + part for whole, part in zip(total, gradients)]
    record.setdefault("total", []).append(_norm(total))


def _norm(gradients: list[torch.Tensor]) -> float:
    """The norm of a set of gradients taken together."""
    return math.sqrt(sum(float(g.pow(2).sum()) for g in gradients))


def _finite(loss: torch.Tensor, parameters) -> bool:
    """Whether the loss and every gradient are finite: one NaN in a step would make the code NaN for good."""
    return bool(torch.isfinite(loss)) and all(bool(torch.isfinite(p.grad).all()) for p in parameters if p.grad is not None)


@dataclass
class _Rays:
    """The pixels an iteration fits: their rays and target images, flat, and the current code's hit depth."""

    origins: torch.Tensor
    directions: torch.Tensor
    depth: torch.Tensor
    normals: torch.Tensor
    traced: torch.Tensor | None = None  # (N,) the current code's hit depth (0: a miss)


def _draw(targets: list[TargetView], count: int) -> _Rays:
    """Every view's pixels (all, or ``count`` of each drawn at random), in one batch."""
    picks = [_pixels(target, count) for target in targets]
    return _Rays(*(torch.cat([getattr(target, name)[pick] for target, pick in zip(targets, picks)])
                   for name in ("origins", "directions", "depth", "normals")))


def _traced_depth(model, rays: _Rays, footprint: float, march_steps: int) -> torch.Tensor:
    """The rays traced in one wavefront with the current code, ``march_steps`` steps each at most (for
    pixels of the shipped rigs' size; no normals: the fit attaches its own)."""
    from sdfrender.render.sphere_tracer import TraceSettings, trace

    settings = TraceSettings(normals=False, max_steps=march_steps).for_pixels(footprint)
    image = trace(*_drjit_rays(rays.origins, rays.directions), _evaluator(model), (len(rays.depth), 1), settings).image
    return torch.from_numpy(image.depth.reshape(-1).astype("float64"))


def _drjit_rays(origins: torch.Tensor, directions: torch.Tensor) -> tuple:
    """Rays (N, 3) as the tracer's Dr.Jit Vector3f origins and directions."""
    import mitsuba as mi

    return tuple(mi.Vector3f(part.T.float().numpy()) for part in (origins, directions))


def _evaluator(model):
    """The tracer's evaluator of the one-shape ``model``'s current code (an inference copy, without gradients)."""
    from sdfrender.render.evaluators import TorchEvaluator
    from sdfrender_model.field import ShapeField

    return TorchEvaluator(ShapeField(model, 0))


def _loss_terms(model, rays: _Rays, fit: ViewFitSpec, footprint: float) -> dict[str, torch.Tensor]:
    """The iteration's loss, term by term, each with its weight: the rays' images attached to the code at
    their traced hits, compared with the targets (the image terms of nonzero weight, of :data:`LOSS_TERMS`),
    and ``code``, the code's regularization; the loss is their sum."""
    from sdfrender.render.differentiable import attach

    index = torch.zeros(1, dtype=torch.long)

    def sdf(points: torch.Tensor) -> torch.Tensor:
        return model(points[None].float(), index)[0]

    target_hit = rays.depth > 0
    # a term left out (weight 0) costs nothing: no silhouette rays are marched for it
    view = attach(sdf, rays.origins, rays.directions, rays.traced, normal_spacing=footprint / 2,
                  silhouette_rays=target_hit if fit.silhouette_weight else torch.zeros_like(target_hit))
    terms = {"code": fit.code_regularization * model.codes.regularization(index).pow(2).sum()}
    if fit.depth_weight:
        terms["depth"] = fit.depth_weight * depth_loss(view, rays.depth)
    if fit.normal_weight:
        terms["normal"] = fit.normal_weight * normal_loss(view, rays.normals, target_hit)
    if fit.silhouette_weight:
        terms["silhouette"] = fit.silhouette_weight * silhouette_loss(view, target_hit)
    return terms


def _pixels(target: TargetView, count: int) -> torch.Tensor:
    """Indices of ``count`` of the view's pixels drawn without replacement (every pixel where ``count`` is 0 or more)."""
    pixels = len(target.depth)
    return torch.arange(pixels) if not count or count >= pixels else torch.randperm(pixels)[:count]


class _PartClock:
    """``with clock(part):`` adds the block's seconds to ``seconds[part]``."""

    def __init__(self, seconds: dict):
        self.seconds = seconds

    @contextmanager
    def __call__(self, part: str):
        start = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[part] = self.seconds.get(part, 0.0) + time.perf_counter() - start


def fitted_images(model, targets: list[TargetView]) -> list[tuple]:
    """Per target view, its (target, fitted) :class:`~sdfrender.render.depth_normals.DepthNormals`: the
    fitted code traced through every pixel of the views, the views of one size and pixel footprint in one
    wavefront (a user's cameras may differ), depth alone (the fitting views show depth and its error; the
    fitted images carry no normals), through the code's empty-space grid as ``render`` traces (for 8 views
    at 128^2 of an airplane: grid and trace 2.0 s, the trace without a grid 6.1 s; bench/HISTORY.md)."""
    import numpy as np

    from sdfrender.render.depth_normals import DepthNormals
    from sdfrender.render.evaluators import prepare_for_tracing
    from sdfrender.render.sphere_tracer import TraceSettings, trace_views

    evaluator = _evaluator(model)
    grid = prepare_for_tracing(evaluator)
    groups, fitted = {}, {}
    for index, target in enumerate(targets):
        groups.setdefault((target.resolution, target.footprint), []).append(index)
    for (resolution, footprint), group in groups.items():
        rays = [_drjit_rays(targets[index].origins, targets[index].directions) for index in group]
        images, _ = trace_views(rays, evaluator, resolution, TraceSettings(normals=False).for_pixels(footprint), grid)
        fitted.update(zip(group, images))
    pairs = []
    for index, target in enumerate(targets):
        width, height = target.resolution
        normals = np.nan_to_num(target.normals.numpy()).reshape(height, width, 3).astype(np.float32)
        pairs.append((DepthNormals(target.depth.numpy().reshape(height, width).astype(np.float32), normals), fitted[index]))
    return pairs


def write_fitting_views(folder, pairs: list[tuple]) -> None:
    """``NNN_target.png``, ``NNN_fitted.png`` (depth previews over one range) and ``NNN_depth_error.png``
    (:data:`~sdfrender.render.turntable.DEPTH_ERROR_SCALE` as red; magenta where only one has surface) per view."""
    from pathlib import Path

    from sdfrender.render.image_files import depth_error_map, depth_preview, write_png
    from sdfrender.render.turntable import DEPTH_ERROR_SCALE

    for index, (target, fitted) in enumerate(pairs):
        depths = [image.depth[image.hit] for image in (target, fitted) if image.hit.any()]
        near, far = min(d.min() for d in depths), max(d.max() for d in depths)
        for name, image in (("target", target), ("fitted", fitted)):
            write_png(Path(folder) / f"{index:03d}_{name}.png", depth_preview(image.depth, near, far))
        write_png(Path(folder) / f"{index:03d}_depth_error.png", depth_error_map(target, fitted, DEPTH_ERROR_SCALE))


def loss_summary(losses: list[float], levels: list[tuple[int, int]] = ()) -> dict | None:
    """First, final and best loss of a fit and the iteration (from 0) of the best; None for no fit. With a
    view fit's ``levels`` ((resolution, iterations) each, in order), also per level the mean loss of its
    first and of its last :func:`level_window` iterations (each iteration's loss is of a random draw of
    pixels, so single iterations are too noisy to compare)."""
    if not losses:
        return None
    best = min(range(len(losses)), key=losses.__getitem__)
    summary = {"first": losses[0], "final": losses[-1], "best": losses[best], "best_iteration": best}
    if levels:
        summary["levels"], start = [], 0
        for resolution, iterations in levels:
            part, start = losses[start:start + iterations], start + iterations
            window = level_window(iterations)
            summary["levels"].append({"resolution": resolution, "iterations": iterations,
                                      "first": sum(part[:window]) / window, "final": sum(part[-window:]) / window})
    return summary


def level_window(iterations: int) -> int:
    """Iterations averaged at each end of a level of ``iterations``: 10, or a quarter of a shorter level."""
    return min(10, max(1, iterations // 4))


def mean_codes(model) -> dict[str, torch.Tensor]:
    """The mean of a trained model's codes (and local MLPs), as a one-shape codes state: where a fit starts."""
    return {name: value.detach().mean(dim=0, keepdim=True) for name, value in model.codes.state_dict().items()}


def mesh_views(mesh, rig_name_or_path: str, frames: list[int] | None = None) -> Callable[[int], list[TargetView]]:
    """``views_at(resolution)``: Mitsuba's depth and normal images of ``mesh`` (a file, or (vertices, faces)) over
    the rig's frames (all, or ``frames``) at that resolution."""
    import numpy as np

    from sdfrender.render.mesh_render import mesh_scene, render_mesh
    from sdfrender.render.rigs import load_rig

    base = load_rig(rig_name_or_path)
    shape = mesh_scene(mesh)

    def views_at(resolution: int) -> list[TargetView]:
        rig = base.with_overrides(resolution=resolution)
        views = []
        for frame in frames if frames is not None else range(rig.frames):
            camera = rig.camera(frame)
            image = render_mesh(shape, camera)
            views.append(TargetView(*rays_as_tensors(camera.rays), (resolution, resolution), torch.from_numpy(image.depth.reshape(-1).astype(np.float64)),
                                    torch.from_numpy(image.normals.reshape(-1, 3).astype(np.float64)), rig.pixel_footprint()))
        return views

    return views_at
