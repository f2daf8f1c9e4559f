"""Sphere tracing of a learned SDF in Dr.Jit: one tracer, pluggable evaluators (:class:`SDFEvaluator`).

Per ray (a wavefront loop: each step evaluates only the rays still marching,
compacted with ``dr.compress``); docs/tracer.md explains each choice and
bench/HISTORY.md has what each measured:

1. clip the ray to the unit sphere, where every normalized shape lies;
2. march ``t += max(w * step_factor * min(f, max_step), min_step)``. A
   learned SDF is a distance only up to its training clamp (DeepSDF's 0.1),
   so steps never exceed ``max_step``; ``step_factor < 1`` absorbs small
   overestimates, and the minimum step (at most half a pixel's footprint at
   the shape, ``TraceSettings.for_pixels``) makes the ray cross the surface
   instead of creeping towards it. Steps are over-relaxed (Keinert et al.
   2014) with a step back where the unbounding spheres of two samples leave
   a gap; the first step from a ray's first sample is plain. Where f falls
   along the ray, the secant step to the zero of the line through the last
   two samples is taken when longer. With an empty-space grid, rays skip
   blocks that hold no surface and move through the others by the free
   space their corner values promise; where a ray leaves that walk, the
   grid's interpolated value and slope stand in for a sample;
3. a hit is a sign change between the last two samples; a ray that leaves
   the sphere, or is still marching after ``max_steps``, is a miss. Grazing
   rays that do not cross the surface stay misses, so silhouettes are exact
   up to features thinner along the ray than a step;
4. refine hits with Anderson-Bjorck false position inside the bracket until
   |f| < ``refine_tolerance`` (at most ``refine_steps``);
5. a reverse-mode AD pass at the refined hits (``normal_batch`` at a time,
   which bounds its memory) gives the normals and a last Newton correction
   of the depth.

Depth is the ray distance from the ray origin (Mitsuba's near plane), as
Mitsuba's ``aov`` depth, so images line up with the ground truth. With an
evaluator whose marching is imprecise (bf16), every marching value below the
precise band is evaluated again precisely, so hits, refinement and normals
are decided in fp32: the band is ``precise_band`` or ``band_over_error``
times the evaluator's measured ``march_error``, whichever is wider.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Protocol

import drjit as dr
import numpy as np

from sdfrender.render.depth_normals import DepthNormals
from sdfrender.render.empty_space import TRUSTED_DISTANCE


class SDFEvaluator(Protocol):
    """What the tracer needs of an SDF evaluator, and nothing more. Every evaluator derives from this
    protocol and takes the defaults it does not override."""

    name: str
    march_is_precise: bool = True     # marching values are precise: none is evaluated again near the surface
    march_error: float = 0.0          # the largest error of a marching value near the surface, as measured
    drjit_threads: int | None = None  # Dr.Jit's threads while tracing (None: all; torch evaluators leave the cores to torch)

    def __call__(self, points, precise: bool = True):
        """The SDF at Dr.Jit ``Vector3f`` points as a ``Float``, differentiable with respect to the points
        (``dr.backward`` gives the normals); ``precise=False`` is the marching value, which may be cheaper."""

    def grid_sdfs(self):
        """``(sdf, precise_sdf)``: numpy functions the empty-space grid is built from, ``precise_sdf`` None
        where ``sdf`` is precise; or None, and the grid is built from the marching values."""
        return None


@dataclass(frozen=True)
class TraceSettings:
    max_steps: int = 128
    step_factor: float = 0.9
    max_step: float = TRUSTED_DISTANCE  # the training clamp, beyond which a learned SDF may overestimate
    min_step: float = 4e-3
    over_relaxation: float = 1.6
    max_secant_step: float = 3.2e-2  # 8 minimum steps
    min_secant_slope: float = 0.05   # rays nearly parallel to the surface keep sphere steps
    refine_steps: int = 4
    refine_tolerance: float = 2e-5  # refinement stops where |f| is below this; a Newton step finishes
    # (tight enough that evaluators of different marching precision end at the same points)
    precise_band: float = 1e-3  # imprecise (bf16) marching values below this are evaluated again precisely; the
    # largest bf16 error near the surface of trained DeepSDFs, points kept in fp32, was 6.4e-4 to 1.3e-3 (docs/tracer.md)
    band_over_error: float = 2.0  # ... and below this times the evaluator's own measured march_error
    normal_batch: int = 2**17  # points per reverse-mode pass of the normals (half of 4 frames' pixels at 256^2)
    normals: bool = True  # False: depth from the refinement alone and no normals (for callers that attach their own)
    # rays traced in one wavefront at most (4 frames of 1024^2): its memory grows with its rays, about 660 bytes
    # a ray for the paper-size DeepSDF (a 4-frame trace at 1024^2 peaked at 2.9 GB; bench/HISTORY.md)
    wavefront_rays: int = 4 * 1024**2

    def for_pixels(self, footprint: float) -> "TraceSettings":
        """These settings with a minimum step of at most half a pixel's ``footprint`` at the shape (a rig's
        :meth:`~sdfrender.render.rigs.Rig.pixel_footprint`), the secant cap and step limit scaled with it: finer
        renders cross only thinner features unseen. The shipped rigs (8.5e-3 at 256^2) keep 4e-3 up to
        256^2; finer renders take proportionally smaller steps (bench/HISTORY.md has the trade-off)."""
        min_step = min(self.min_step, footprint / 2)
        finer = self.min_step / min_step
        return replace(self, min_step=min_step, max_secant_step=self.max_secant_step / finer,
                       max_steps=math.ceil(self.max_steps * finer))

    def precise_band_of(self, evaluator: SDFEvaluator) -> float:
        """The band below which ``evaluator``'s marching values are evaluated again precisely."""
        return max(self.precise_band, self.band_over_error * evaluator.march_error)


@dataclass
class TraceResult:
    image: DepthNormals
    evaluations: int           # point evaluations of the SDF (marching and refinement)
    unconverged: int           # rays still marching after max_steps (drawn as misses)
    stages: dict[str, int]     # where they went, and the rays that hit or missed (:func:`_stage_counts`)


def trace(origins, directions, evaluator: SDFEvaluator, resolution: tuple[int, int], settings: TraceSettings = TraceSettings(),
          empty_space=None) -> TraceResult:
    """Trace rays (Dr.Jit Vector3f, row-major pixels) through ``evaluator``; return images of (height, width).

    ``empty_space``: an optional :class:`~sdfrender.render.empty_space.EmptySpaceGrid` of the same shape.
    Dr.Jit runs on at most ``evaluator.drjit_threads`` threads meanwhile, where the evaluator says so."""
    threads = dr.thread_count()
    dr.set_thread_count(min(threads, evaluator.drjit_threads or threads))
    try:
        return _trace(origins, directions, evaluator, resolution, settings, empty_space)
    finally:
        dr.set_thread_count(threads)


def trace_views(rays, evaluator, resolution: tuple[int, int], settings: TraceSettings = TraceSettings(),
                empty_space=None) -> tuple[list[DepthNormals], int]:
    """Trace several views' rays ([(origins, directions)], each of ``resolution``) in one wavefront:
    the last rays of every view share the evaluator's calls. Their images and the evaluations of all.
    Beyond ``settings.wavefront_rays`` rays, the views' rows are traced in tiles of at most that many."""
    import mitsuba as mi

    origins, directions = (mi.Vector3f([dr.concat([ray[part][axis] for ray in rays]) for axis in range(3)]) for part in (0, 1))
    width, height = resolution
    depth, normals, evaluations = [], [], 0
    for part in _index_batches(width * height * len(rays), max(1, settings.wavefront_rays // width) * width):  # whole rows
        result = trace(dr.gather(mi.Vector3f, origins, part), dr.gather(mi.Vector3f, directions, part), evaluator,
                       (width, dr.width(part) // width), settings, empty_space)
        depth.append(result.image.depth)
        normals.append(result.image.normals)
        evaluations += result.evaluations
    images = [DepthNormals(*view) for view in zip(np.split(np.concatenate(depth), len(rays)),
                                                    np.split(np.concatenate(normals), len(rays)))]
    return images, evaluations


def _trace(origins, directions, evaluator, resolution, settings, empty_space) -> TraceResult:
    import mitsuba as mi

    Float = mi.Float
    count = dr.width(origins)
    # 1. clip to the unit sphere: |o + t d| = 1 with |d| = 1
    b = dr.dot(origins, directions)
    discriminant = b * b - (dr.squared_norm(origins) - 1.0)
    root = dr.safe_sqrt(discriminant)
    near, far = dr.maximum(-b - root, 0.0), -b + root
    ray = dr.compress((discriminant > 0) & (far > 0))
    t, far = dr.gather(Float, near, ray), dr.gather(Float, far, ray)
    t_before, f_before = Float(t), dr.full(Float, dr.inf, dr.width(ray))
    relax = dr.full(Float, settings.over_relaxation, dr.width(ray))
    risky = dr.zeros(mi.Bool, dr.width(ray))  # the last step was over-relaxed beyond the plain one
    receding = dr.zeros(mi.Bool, dr.width(ray))  # the SDF rose over the last step: the ray leaves the surface

    hit = dr.zeros(mi.Bool, count)
    hit_t, hit_f, hit_t_before, hit_f_before, hit_t_outer = (dr.zeros(Float, count) for _ in range(5))
    marched = dr.zeros(mi.UInt32, count)  # marching evaluations per ray
    evaluations = 0
    band = settings.precise_band_of(evaluator)
    for _ in range(settings.max_steps):  # 2.-3. march the still active rays
        if dr.width(ray) == 0:
            break
        o, d = dr.gather(mi.Vector3f, origins, ray), dr.gather(mi.Vector3f, directions, ray)
        if empty_space is not None:
            advanced = empty_space.advance(o, d, t, far, settings.step_factor, settings.min_step, along_chords=receding)
            f_before = dr.select(advanced > t, dr.inf, f_before)  # the last sample is not adjacent any more
            t = advanced
            live = dr.compress(t < far)
            if dr.width(live) < dr.width(ray):
                ray, far, t, t_before, f_before, relax, risky, receding, o, d = (
                    dr.gather(type(a), a, live) for a in (ray, far, t, t_before, f_before, relax, risky, receding, o, d))
            if dr.width(ray) == 0:
                break
        adjacent = dr.isfinite(f_before)  # the last sample is the one just before this one
        jumped = dr.zeros(mi.Bool, dr.width(ray))
        t_outer = t_before  # where a bracket from a grid sample falls back to (the last sample, or the sphere)
        if empty_space is not None:
            grid_f, grid_slope, jump = _grid_samples(empty_space, o + d * t, d, ~adjacent, settings)
            jumped = dr.isfinite(jump) & (t + jump < far)
            t_before, f_before = dr.select(jumped, t, t_before), dr.select(jumped, grid_f, f_before)
            t = dr.select(jumped, t + jump, t)
            risky &= ~jumped
            adjacent |= jumped
        points = o + d * t
        f = evaluator(points, False)
        evaluations += dr.width(ray)
        dr.scatter_add(marched, 1, ray)
        if not evaluator.march_is_precise:  # near the surface the march's own precision decides nothing
            near = dr.compress(f < band)
            if dr.width(near):
                dr.scatter(f, evaluator(dr.gather(mi.Vector3f, points, near), True), near)
                evaluations += dr.width(near)
                dr.scatter_add(marched, 1, dr.gather(mi.UInt32, ray, near))
        # an over-relaxed step is only safe if the spheres of the two samples overlap; else step back
        failed = risky & adjacent & (f + f_before < t - t_before)
        crossed = ~failed & (f < 0)
        for target, value in ((hit_t, t), (hit_f, f), (hit_t_before, t_before), (hit_f_before, f_before),
                              (hit_t_outer, dr.select(jumped, t_outer, dr.nan))):
            dr.scatter(target, value, ray, crossed)
        dr.scatter(hit, True, ray, crossed)
        relax = dr.select(failed, 1.0, relax)
        base_t, base_f = dr.select(failed, t_before, t), dr.select(failed, f_before, f)
        sphere_step = settings.step_factor * dr.minimum(base_f, settings.max_step)
        plain_step = dr.maximum(sphere_step, settings.min_step)
        relaxed_step = dr.maximum(dr.select(adjacent, relax, 1.0) * sphere_step, settings.min_step)
        # how fast the SDF falls along the ray: from its last two samples, or at a first sample from the
        # grid's corners (without a grid a first sample has none: f_before is inf, and so is the slope)
        slope = (f_before - f) / (t - t_before)
        if empty_space is not None:
            slope = dr.select(adjacent, slope, grid_slope)
        secant_step = dr.minimum(f / slope + 0.5 * settings.min_step, settings.max_secant_step)
        secant = ~failed & dr.isfinite(slope) & (slope > settings.min_secant_slope) & (secant_step > relaxed_step)
        step = dr.select(secant, secant_step, relaxed_step)
        risky = ~secant & (relaxed_step > plain_step)
        receding = adjacent & ~failed & (f > f_before)
        keep = dr.compress(~crossed & (t < far))
        ray, far, t_before, f_before, relax, risky, receding = (
            dr.gather(type(a), a, keep) for a in (ray, far, base_t, base_f, relax, risky, receding))
        t = dr.minimum(t_before + dr.gather(Float, step, keep), far)
        dr.eval(ray, far, t, t_before, f_before, relax, risky, receding, hit, hit_t, hit_f, hit_t_before, hit_f_before, hit_t_outer)
    unconverged = dr.width(ray)

    # 4. refine the hits inside their brackets [t0 (f0 >= 0), t1 (f1 < 0)]
    ray = dr.compress(hit)
    width, height = resolution
    depth, normals = np.zeros(count, np.float32), np.zeros((count, 3), np.float32)
    if dr.width(ray) == 0:
        return TraceResult(DepthNormals(depth.reshape(height, width), normals.reshape(height, width, 3)), evaluations,
                           int(unconverged), _stage_counts(marched, hit, evaluations))
    o, d = dr.gather(mi.Vector3f, origins, ray), dr.gather(mi.Vector3f, directions, ray)
    t1, f1, t0, f0, t_outer = (dr.gather(Float, a, ray) for a in (hit_t, hit_f, hit_t_before, hit_f_before, hit_t_outer))
    f0 = dr.select(dr.isfinite(f0), f0, -f1)  # a ray that starts inside: no sample before it

    def sdf_at(active, t):
        return evaluator(dr.gather(mi.Vector3f, o, active) + dr.gather(mi.Vector3f, d, active) * t, True)

    t_grid = Float(t0)
    t0, f0, t1, f1, refinements = refine_brackets(sdf_at, t0, f0, t1, f1, settings)
    evaluations += refinements
    evaluations += _rebracket_below_grid_samples(sdf_at, t_grid, t_outer, t0, f0, t1, f1, settings)
    t_estimate = dr.clip(t1 - f1 * (t1 - t0) / (f1 - f0), dr.minimum(t0, t1), dr.maximum(t0, t1))
    t_estimate = dr.select(dr.isfinite(t_estimate), t_estimate, t1)
    bracket = dr.abs(t1 - t0)

    index = np.array(ray)
    if not settings.normals:
        depth[index] = np.array(t_estimate)
        return TraceResult(DepthNormals(depth.reshape(height, width), normals.reshape(height, width, 3)), evaluations,
                           int(unconverged), _stage_counts(marched, hit, evaluations))

    # 5. normals and a last Newton step from reverse-mode passes
    f, gradient = _values_and_gradients(evaluator, o + d * t_estimate, settings.normal_batch)
    slope = dr.dot(gradient, d)
    correction = dr.select(slope < -1e-3, -f / slope, 0.0)
    t_final = t_estimate + dr.clip(correction, -bracket, bracket)
    depth[index] = np.array(t_final)
    normals[index] = np.array(dr.normalize(gradient)).T
    image = DepthNormals(depth.reshape(height, width), normals.reshape(height, width, 3))
    return TraceResult(image, evaluations, int(unconverged), _stage_counts(marched, hit, evaluations))


def _stage_counts(marched, hit, evaluations: int) -> dict[str, int]:
    """Where a trace's ``evaluations`` went, from each ray's marching evaluations (``marched``) and whether it
    hit: marching on rays that hit and on rays that miss, and refinement (the rest); the rays that hit
    (each also one forward and one backward pass for its normal, not among the evaluations) and that
    missed after evaluating."""
    marched, hit = np.array(marched), np.array(hit, bool)
    return {"marching, rays that hit": int(marched[hit].sum()), "marching, rays that miss": int(marched[~hit].sum()),
            "refinement": evaluations - int(marched.sum()),
            "rays that hit": int(hit.sum()), "rays that miss after evaluating": int((marched[~hit] > 0).sum())}


def _values_and_gradients(evaluator, points, batch_size: int):
    """The SDF and its gradient at ``points``, from reverse-mode passes of at most ``batch_size`` points
    each: what a pass keeps for its backward step grows with its points (0.7 kB a point for a paper-size
    DeepSDF through the torch evaluator), and a large render's hits would otherwise all be in one."""
    import mitsuba as mi

    count = dr.width(points)
    values, gradients = dr.zeros(mi.Float, count), dr.zeros(mi.Vector3f, count)
    for batch in _index_batches(count, batch_size):
        part = dr.gather(mi.Vector3f, points, batch)
        dr.enable_grad(part)
        f = evaluator(part, True)
        dr.backward(f)
        dr.scatter(values, dr.detach(f), batch)
        dr.scatter(gradients, dr.grad(part), batch)
        dr.eval(values, gradients)
    return values, gradients


def _index_batches(count: int, size: int):
    """The indices 0 .. count - 1 as consecutive Dr.Jit UInt32 arrays of at most ``size``."""
    import mitsuba as mi

    for start in range(0, count, size):
        yield dr.arange(mi.UInt32, start, min(start + size, count))


def _grid_samples(empty_space, points, directions, active, settings: TraceSettings):
    """The empty-space grid's stand-in for a sample at ``active`` rays' points, which have none just
    before them: its corners' interpolation less their measured error, its slope along the ray, and the
    secant step that promises where it is longer than a plain step (else inf), which the ray takes
    without evaluating the SDF there."""
    value, slope = empty_space.interpolate(points, directions, active)
    value = value - empty_space.value_error
    secant = dr.minimum(value / slope + 0.5 * settings.min_step, settings.max_secant_step)
    plain = dr.maximum(settings.step_factor * dr.minimum(value, settings.max_step), settings.min_step)
    takes = active & (value > 0) & (slope > settings.min_secant_slope) & (secant > plain)
    return value, slope, dr.select(takes, secant, dr.inf)


def refine_brackets(sdf_at, t0, f0, t1, f1, settings: TraceSettings):
    """Narrow brackets [t0 (f0 >= 0), t1 (f1 < 0)] of the surface along rays by false position until
    |f| < ``settings.refine_tolerance`` (at most ``settings.refine_steps`` evaluations per ray);
    ``sdf_at(active, t)`` evaluates the rays ``active`` (indices) at t. The brackets and the evaluations."""
    import mitsuba as mi

    evaluations = 0
    active = dr.arange(mi.UInt32, dr.width(t0))
    last_inside = dr.full(mi.Bool, True, dr.width(t0))  # which end the newest point is: the crossing sample
    for _ in range(settings.refine_steps):  # only rays not yet converged are evaluated again
        if dr.width(active) == 0:
            break
        a0, b0, a1, b1 = (dr.gather(mi.Float, value, active) for value in (t0, f0, t1, f1))
        was_inside = dr.gather(mi.Bool, last_inside, active)
        t_new = dr.clip(a1 - b1 * (a1 - a0) / (b1 - b0), dr.minimum(a0, a1), dr.maximum(a0, a1))
        f_new = sdf_at(active, t_new)
        evaluations += dr.width(active)
        inside = f_new < 0
        # Anderson-Bjorck: where the new point replaces the same end as the one before it, the end that
        # stays has its value scaled by m = 1 - f_new / f_replaced (0.5 where m <= 0), so both ends move
        scale_outside = _anderson_bjorck(f_new, b1)
        scale_inside = _anderson_bjorck(f_new, b0)
        dr.scatter(f0, dr.select(inside, dr.select(was_inside, b0 * scale_outside, b0), f_new), active)
        dr.scatter(t0, dr.select(inside, a0, t_new), active)
        dr.scatter(f1, dr.select(inside, f_new, dr.select(was_inside, b1, b1 * scale_inside)), active)
        dr.scatter(t1, dr.select(inside, t_new, a1), active)
        dr.scatter(last_inside, inside, active)
        active = dr.gather(mi.UInt32, active, dr.compress(dr.abs(f_new) > settings.refine_tolerance))
        dr.eval(t0, f0, t1, f1, last_inside, active)
    return t0, f0, t1, f1, evaluations


def _rebracket_below_grid_samples(sdf_at, t_grid, t_outer, t0, f0, t1, f1, settings: TraceSettings) -> int:
    """Brackets whose outer end is a grid sample (``t_outer`` finite: the ray jumped from it) hold the
    surface only if the SDF there is >= 0, as the empty-space walk trusts. Where refinement never moved
    that end and did not converge, evaluate it; where it is inside after all, refine [t_outer, t_grid]
    instead, as for a ray whose first sample is inside. Updates the brackets in place; the evaluations."""
    import mitsuba as mi

    doubtful = dr.compress(dr.isfinite(t_outer) & (t0 == t_grid) & (dr.abs(f1) > settings.refine_tolerance))
    if dr.width(doubtful) == 0:
        return 0
    t_sample = dr.gather(mi.Float, t_grid, doubtful)
    f_sample = sdf_at(doubtful, t_sample)
    inside = dr.compress(f_sample < 0)
    rays = dr.gather(mi.UInt32, doubtful, inside)
    if dr.width(rays) == 0:
        return dr.width(doubtful)
    t_in, f_in = dr.gather(mi.Float, t_sample, inside), dr.gather(mi.Float, f_sample, inside)
    brackets = refine_brackets(lambda active, t: sdf_at(dr.gather(mi.UInt32, rays, active), t),
                               dr.gather(mi.Float, t_outer, rays), -f_in, t_in, f_in, settings)
    for target, value in zip((t0, f0, t1, f1), brackets):
        dr.scatter(target, value, rays)
    return dr.width(doubtful) + brackets[4]


def _anderson_bjorck(f_new, f_replaced):
    """Anderson and Bjorck's (1973) scale for the value of the bracket's end that stays while the other
    end is replaced a second time running."""
    scale = 1.0 - f_new / f_replaced
    return dr.select(scale > 0, scale, 0.5)
