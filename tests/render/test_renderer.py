"""The Dr.Jit sphere tracer against Mitsuba, the evaluators against each other, rigs and image metrics."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
import torch

mi = pytest.importorskip("mitsuba")

from sdfrender.render.backend import use_backend  # noqa: E402
from sdfrender.render.depth_normals import DepthNormals  # noqa: E402
from sdfrender.render.image_metrics import normal_angles_deg, view_metrics  # noqa: E402
from sdfrender.render.rigs import Rig, RigError, load_rig  # noqa: E402
from sdfrender_model.field import ShapeField  # noqa: E402
from sdfrender_model.network import AutoDecoder  # noqa: E402
from sdfrender_model.spec import NetworkSpec, resolve_spec  # noqa: E402
from tests.geometry import ray_cosines  # noqa: E402

CENTRE, RADIUS = (0.1, 0.05, -0.1), 0.5


@pytest.fixture(scope="module", autouse=True)
def backend():
    use_backend("cpu")


def mitsuba_sphere(rig: Rig, frame: int) -> DepthNormals:
    scene = mi.load_dict({"type": "scene", "integrator": {"type": "aov", "aovs": "dd.y:depth,ng:geo_normal"},
                          "sensor": rig.sensor_dict(frame), "sphere": {"type": "sphere", "radius": RADIUS, "center": list(CENTRE)}})
    image = np.array(mi.render(scene, spp=1))
    return DepthNormals(image[..., 0], image[..., 1:4])


def trace_view(evaluator, rig: Rig, frame: int, empty_space=None, **settings):
    from sdfrender.render.sphere_tracer import TraceSettings, trace

    origins, directions = rig.camera(frame).rays
    return trace(origins, directions, evaluator, (rig.resolution, rig.resolution), TraceSettings(**settings),
                 empty_space=empty_space)


def analytic(shape: str):
    """The analytic test shape named "sphere" or "torus"."""
    from sdfrender.render.evaluators import AnalyticSphere, AnalyticTorus

    return AnalyticSphere(RADIUS, CENTRE) if shape == "sphere" else AnalyticTorus()


def exact_grid(sdf):
    """The empty-space grid of an analytic SDF, from its exact values."""
    from sdfrender.render.empty_space import EmptySpaceGrid
    from sdfrender.render.evaluators import evaluate_numpy

    return EmptySpaceGrid.from_sdf(lambda points: evaluate_numpy(sdf, points))


def occupied_and_corner_bound(grid, points: np.ndarray, step_factor: float, directions: np.ndarray | None = None):
    """For (N, 3) points: whether each lies in a block that may hold surface, and the grid's corner bound
    there (with (N, 3) ``directions``, along those rays: the chords)."""
    import drjit as dr

    at = mi.Vector3f(points.T)
    cell, index = grid._block(at)
    occupied = np.array(dr.gather(mi.Float, grid.clearance, index)) == 0
    along = {} if directions is None else {"directions": mi.Vector3f(directions.T), "along_ray": True}
    return occupied, np.array(grid._corner_bound(at, cell, mi.Vector3f(cell) * grid.size - 1.0, step_factor, **along))


def random_directions(rng, count: int) -> np.ndarray:
    """(count, 3) float32 unit vectors, uniform over the sphere."""
    directions = rng.normal(size=(count, 3))
    return (directions / np.linalg.norm(directions, axis=1, keepdims=True)).astype(np.float32)


@pytest.mark.parametrize("frame", [0, 5])
def test_traced_analytic_sphere_matches_mitsuba_sphere(frame):
    from sdfrender.render.evaluators import AnalyticSphere

    rig = load_rig("turntable")
    truth = mitsuba_sphere(rig, frame)
    result = trace_view(AnalyticSphere(RADIUS, CENTRE), rig, frame)
    image = result.image
    assert truth.hit.sum() > 5000
    assert (image.hit != truth.hit).sum() == 0
    both = image.hit & truth.hit
    assert np.sqrt(np.mean((image.depth[both] - truth.depth[both]) ** 2)) < 1e-4
    assert normal_angles_deg(image.normals[both], truth.normals[both]).mean() < 0.01
    assert result.unconverged == 0


def test_empty_space_grid_changes_nothing_but_the_cost():
    from sdfrender.render.empty_space import EmptySpaceGrid
    from sdfrender.render.evaluators import AnalyticSphere, evaluate_numpy

    rig = load_rig("turntable").with_overrides(resolution=128)
    sphere = AnalyticSphere(RADIUS, CENTRE)
    plain = trace_view(sphere, rig, 2)
    grid = EmptySpaceGrid.from_sdf(lambda points: evaluate_numpy(sphere, points))
    skipping = trace_view(sphere, rig, 2, grid)
    assert (plain.image.hit == skipping.image.hit).all()
    assert np.abs(plain.image.depth - skipping.image.depth).max() < 1e-4
    assert skipping.evaluations < 0.5 * plain.evaluations


@pytest.mark.parametrize("shape", ["sphere", "torus"])
def test_the_corner_bound_never_exceeds_the_free_space(shape):
    """Inside blocks that may hold surface the walk moves by max_c(0.9 f(c) - |p - c|), which for an
    exact SDF is at most the distance to the surface (a mix-up of the corners' order would break it)."""
    from sdfrender.render.evaluators import evaluate_numpy

    sdf = analytic(shape)
    points = np.random.default_rng(0).uniform(-1.0, 1.0, (200_000, 3)).astype(np.float32)
    occupied, bound = occupied_and_corner_bound(exact_grid(sdf), points, 0.9)
    distance = np.abs(evaluate_numpy(sdf, points))
    assert occupied.sum() > 1000 and (bound[occupied] > 0.01).any()
    assert (bound[occupied] <= distance[occupied] + 1e-6).all()


@pytest.mark.parametrize("shape", ["sphere", "torus"])
def test_the_corner_chords_stay_in_free_space(shape):
    """A ray leaving the surface moves from p to where it leaves a corner's ball (the chord's far end):
    never less than the ball around p, often more, and for an exact SDF every point on the way is
    outside the surface (a wrong sign of the ray's direction or of the offset from the corner would
    step into it)."""
    from sdfrender.render.evaluators import evaluate_numpy

    sdf = analytic(shape)
    grid = exact_grid(sdf)
    rng = np.random.default_rng(0)
    points = rng.uniform(-1.0, 1.0, (200_000, 3)).astype(np.float32)
    directions = random_directions(rng, 200_000)
    occupied, around = occupied_and_corner_bound(grid, points, 0.9)
    _, chord = occupied_and_corner_bound(grid, points, 0.9, directions)
    inside_a_ball = occupied & (around > 0)
    assert inside_a_ball.sum() > 1000
    assert (chord[inside_a_ball] >= around[inside_a_ball] - 1e-6).all()
    assert (chord[inside_a_ball] > 2 * around[inside_a_ball]).mean() > 1 / 3
    assert (chord[occupied & ~inside_a_ball] == around[occupied & ~inside_a_ball]).all()
    start, direction, length = points[inside_a_ball], directions[inside_a_ball], chord[inside_a_ball, None]
    for fraction in np.linspace(0.0, 1.0, 17):
        assert (evaluate_numpy(sdf, start + fraction * length * direction) > 0).all()


@pytest.mark.parametrize("shape", ["sphere", "torus"])
def test_corner_chords_for_rays_leaving_the_surface_change_nothing_but_the_cost(shape, monkeypatch):
    """Without chords (every ray walks by the ball around its point) the same image, from more evaluations."""
    from sdfrender.render.empty_space import EmptySpaceGrid

    rig = load_rig("turntable").with_overrides(resolution=128)
    sdf = analytic(shape)
    grid = exact_grid(sdf)
    chords = trace_view(sdf, rig, 2, grid)
    advance = EmptySpaceGrid.advance
    monkeypatch.setattr(EmptySpaceGrid, "advance", lambda *arguments, along_chords: advance(*arguments))
    balls = trace_view(sdf, rig, 2, grid)
    assert (chords.image.hit == balls.image.hit).all()
    assert np.abs(chords.image.depth - balls.image.depth)[balls.image.hit].max() < 1e-5
    assert chords.evaluations < 0.97 * balls.evaluations


def test_a_grid_of_approximate_values_allows_for_their_measured_error():
    """Built from an SDF that overestimates the sphere's by 2e-3, with the exact one beside it, the grid
    measures that error on its corners and its corner bound stays within the true free space; without the
    exact SDF it trusts the values as they are and exceeds it."""
    from sdfrender.render.empty_space import EmptySpaceGrid
    from sdfrender.render.evaluators import AnalyticSphere, evaluate_numpy

    sphere = AnalyticSphere(RADIUS, CENTRE)

    def exact(points):
        return evaluate_numpy(sphere, points)

    def overestimate(points):
        return exact(points) + 2e-3

    allowing = EmptySpaceGrid.from_sdf(overestimate, precise_sdf=exact)
    trusting = EmptySpaceGrid.from_sdf(overestimate)
    assert allowing.value_error == pytest.approx(2e-3, rel=1e-3) and trusting.value_error == 0.0
    # a finer grid, whose unevaluated corners hold stand-ins (0.04) within NEAR_SURFACE, measures the same
    finer = EmptySpaceGrid.from_sdf(overestimate, blocks=256, coarse_blocks=(2, 2, 2), precise_sdf=exact)
    assert finer.value_error == pytest.approx(2e-3, rel=1e-3)
    points = np.random.default_rng(0).uniform(-1.0, 1.0, (200_000, 3)).astype(np.float32)
    distance = np.abs(exact(points))
    for grid, within in ((allowing, True), (trusting, False)):
        occupied, bound = occupied_and_corner_bound(grid, points, 1.0)
        assert (bound[occupied] <= distance[occupied] + 1e-6).all() == within


def test_the_torch_evaluators_build_their_grids_in_bf16_only_where_the_cpu_computes_it(monkeypatch):
    """Where bf16 is native the grid's values come from a bf16 copy (torch-bf16's marching copy), measured
    against fp32; elsewhere from the fp32 field itself, with nothing to allow for, and torch-bf16 warns
    that it emulates bf16; always from fp32 for portable renders."""
    import warnings

    import sdfrender_model.field
    from sdfrender.render.evaluators import TorchEvaluator, make_evaluator

    field = random_field(resolve_spec("deepsdf-cpu").network)
    points = np.random.default_rng(0).uniform(-1, 1, (1000, 3)).astype(np.float32)
    for units, bf16 in ((["AVX-512 BF16"], True), ([], False)):
        monkeypatch.setattr(sdfrender_model.field, "bf16_units", lambda: units)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            evaluators = TorchEvaluator(field), make_evaluator("torch-bf16", field)
        assert [str(warning.message).split(":")[0] for warning in caught] == ([] if bf16 else ["torch-bf16"])
        for evaluator in evaluators:
            sdf, precise = evaluator.grid_sdfs()
            assert (evaluator.grid_field.dtype == torch.bfloat16) == bf16 and (precise is not None) == bf16
            assert (evaluator.grid_field is evaluator.march_field) == (evaluator.march_bf16 == bf16)
            assert np.abs(sdf(points) - evaluator.precise_field.evaluate(points)).max() < (0.05 if bf16 else 1e-6)
        portable = make_evaluator("torch", field, portable=True)
        assert portable.grid_field is portable.precise_field and portable.grid_sdfs()[1] is None


@pytest.mark.parametrize("shape", ["sphere", "torus"])
def test_the_corner_bound_changes_nothing_but_the_cost(shape):
    """With the corner values hidden (zero: no bound) rays evaluate the SDF as soon as they reach a block
    that may hold surface; with them, the same image from fewer evaluations."""
    from sdfrender.render.empty_space import EmptySpaceGrid
    from sdfrender.render.evaluators import evaluate_numpy
    from sdfrender_model.meshing import surface_blocks

    rig = load_rig("turntable").with_overrides(resolution=128)
    sdf = analytic(shape)
    found = surface_blocks(lambda points: evaluate_numpy(sdf, points), 128, 1.5, (2, 2), 0.1)
    bounded = trace_view(sdf, rig, 2, EmptySpaceGrid(found.may_hold_surface, found.corners, 0))
    unbounded = trace_view(sdf, rig, 2, EmptySpaceGrid(found.may_hold_surface, np.zeros_like(found.corners), 0))
    assert (bounded.image.hit == unbounded.image.hit).all()
    assert np.abs(bounded.image.depth - unbounded.image.depth).max() < 1e-4
    assert bounded.evaluations < 0.85 * unbounded.evaluations


@pytest.mark.parametrize("shape", ["sphere", "torus"])
def test_secant_steps_change_nothing_but_the_cost(shape):
    """Secant steps near the surface (off when capped at 0) give the same image from fewer evaluations.

    Depths agree to 1e-5 wherever a ray meets the surface at more than 3 degrees; on rays grazing it
    refinement stops at |f| < refine_tolerance, which leaves the depth uncertain by that over the cosine."""
    from sdfrender.render.sphere_tracer import TraceSettings

    rig = load_rig("turntable").with_overrides(resolution=128)
    sdf = analytic(shape)
    grid = exact_grid(sdf)
    sphere_steps = trace_view(sdf, rig, 2, grid, max_secant_step=0.0)
    secant_steps = trace_view(sdf, rig, 2, grid)
    hit = secant_steps.image.hit
    assert (sphere_steps.image.hit == hit).all()
    cosine = ray_cosines(rig, 2, secant_steps.image.normals)[hit]
    difference = np.abs(sphere_steps.image.depth - secant_steps.image.depth)[hit]
    assert difference[cosine > np.sin(np.radians(3))].max() < 1e-5
    assert (difference < TraceSettings().refine_tolerance / cosine).all()
    assert secant_steps.evaluations < 0.8 * sphere_steps.evaluations


def test_the_grid_interpolation_is_exact_for_a_linear_field():
    """The trilinear interpolation of corner values reproduces a linear field, so its value and its slope
    along any direction are the field's own, at any point of any block (a mix-up of axes or corners would
    break it)."""
    from sdfrender.render.empty_space import EmptySpaceGrid

    blocks, gradient, offset = 16, np.array([0.3, -0.7, 0.5]), 0.05
    axis = np.linspace(-1.0, 1.0, blocks + 1)
    corners = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), axis=-1) @ gradient + offset
    grid = EmptySpaceGrid(np.ones((blocks,) * 3, bool), corners, 0)
    rng = np.random.default_rng(0)
    points = rng.uniform(-1.0, 1.0, (10_000, 3)).astype(np.float32)
    directions = random_directions(rng, 10_000)
    value, falloff = (np.array(part) for part in grid.interpolate(mi.Vector3f(points.T), mi.Vector3f(directions.T)))
    assert np.abs(value - (points @ gradient + offset)).max() < 1e-5
    assert np.abs(falloff + directions @ gradient).max() < 1e-4


@pytest.mark.parametrize("shape", ["sphere", "torus"])
def test_grid_samples_where_rays_leave_the_walk_change_nothing_but_the_cost(shape, monkeypatch):
    """Where a ray leaves the empty-space walk, the grid's interpolated value and slope stand in for a
    sample: with the value hidden (no jump to the secant step's end without evaluating) and then the
    slope too (no secant step from the ray's first sample either), the same image from more evaluations."""
    import drjit as dr

    from sdfrender.render.empty_space import EmptySpaceGrid

    rig = load_rig("turntable").with_overrides(resolution=128)
    sdf = analytic(shape)
    grid = exact_grid(sdf)
    interpolate = EmptySpaceGrid.interpolate
    with_jumps = trace_view(sdf, rig, 2, grid)
    monkeypatch.setattr(EmptySpaceGrid, "interpolate", lambda self, points, directions, active=True: (
        dr.full(mi.Float, -1.0, dr.width(points)), interpolate(self, points, directions, active)[1]))
    without_jumps = trace_view(sdf, rig, 2, grid)
    monkeypatch.setattr(EmptySpaceGrid, "interpolate", lambda self, points, directions, active=True: (
        interpolate(self, points, directions, active)[0], dr.zeros(mi.Float, dr.width(points))))
    without_slopes = trace_view(sdf, rig, 2, grid)
    hit = with_jumps.image.hit
    for other in (without_jumps, without_slopes):
        assert (other.image.hit == hit).all()
        assert np.abs(other.image.depth - with_jumps.image.depth)[hit].max() < 1e-4
    assert with_jumps.evaluations < 0.95 * without_jumps.evaluations
    assert without_jumps.evaluations < 0.9 * without_slopes.evaluations


def test_a_jump_from_a_grid_sample_inside_the_surface_is_bracketed_again(monkeypatch):
    """A grid whose values exceed the SDF's lets the walk end just inside the surface, where the grid's
    value still says outside; the bracket from there holds no root, and the tracer refines
    [last sample, grid sample] instead. Without that, depth is off by millimetres."""
    import sdfrender.render.sphere_tracer as sphere_tracer
    from sdfrender.render.empty_space import EmptySpaceGrid
    from sdfrender.render.evaluators import AnalyticSphere, evaluate_numpy

    rig = load_rig("turntable").with_overrides(resolution=128)
    truth = mitsuba_sphere(rig, 2)
    sdf = AnalyticSphere(RADIUS, CENTRE)
    grid = EmptySpaceGrid.from_sdf(lambda points: evaluate_numpy(sdf, points) + 0.004)
    image = trace_view(sdf, rig, 2, grid).image
    monkeypatch.setattr(sphere_tracer, "_rebracket_below_grid_samples", lambda *arguments: 0)
    unbracketed = trace_view(sdf, rig, 2, grid).image
    assert (image.hit == truth.hit).all() and (unbracketed.hit == truth.hit).all()
    assert np.abs(image.depth - truth.depth)[truth.hit].max() < 1e-4
    assert np.abs(unbracketed.depth - truth.depth)[truth.hit].max() > 1e-3


def test_refinement_brackets_curved_roots_within_its_steps():
    """Anderson-Bjorck false position narrows brackets of curved SDF profiles along rays to |f| below the
    tolerance within refine_steps; halving the staying end's value at every step (the Illinois variant
    the tracer used before) leaves about half of them short of it."""
    import drjit as dr

    from sdfrender.render.sphere_tracer import TraceSettings, refine_brackets

    rng = np.random.default_rng(0)
    count = 20_000
    root, slope, curvature = rng.uniform(0.002, 0.03, count), rng.uniform(0.3, 1.0, count), rng.uniform(-10, 10, count)
    outside = -slope * (0.0 - root) + curvature * root**2 > 0
    root, slope, curvature = root[outside], slope[outside], curvature[outside]
    inner = root + rng.uniform(5e-4, 4e-3, len(root))
    values = {name: mi.Float(array.astype(np.float32)) for name, array in (("root", root), ("slope", slope), ("curvature", curvature))}

    def profile(t, active=None):
        root, slope, curvature = (values[name] if active is None else dr.gather(mi.Float, values[name], active)
                                  for name in ("root", "slope", "curvature"))
        return -slope * (t - root) + curvature * (t - root) * (t - root)

    t0, t1 = dr.zeros(mi.Float, len(root)), mi.Float(inner.astype(np.float32))
    f0, f1 = profile(t0), profile(t1)
    assert (np.array(f1) < 0).all()
    settings = TraceSettings()
    t0, f0, t1, f1, evaluations = refine_brackets(lambda active, t: profile(t, active), t0, f0, t1, f1, settings)
    # the last point a ray evaluated is one of its ends (whose stored value may have been scaled since)
    converged = np.minimum(np.abs(np.array(profile(t0))), np.abs(np.array(profile(t1)))) < settings.refine_tolerance
    assert converged.mean() > 0.99
    assert (np.array(t0) <= root + 1e-6).all() and (root <= np.array(t1) + 1e-6).all()  # the root stays inside
    assert evaluations < 2.5 * len(root)


def test_the_precise_band_widens_with_the_evaluators_measured_march_error():
    """Imprecise marching values are evaluated again below max(precise_band, band_over_error * march_error)."""
    import drjit as dr

    from sdfrender.render.evaluators import AnalyticSphere

    class ImpreciseSphere(AnalyticSphere):
        march_is_precise = False

        def __init__(self, march_error: float):
            super().__init__(RADIUS, CENTRE)
            self.march_error, self.precise_values = march_error, []

        def __call__(self, points, precise: bool = True):
            values = super().__call__(points, precise)
            if precise and not dr.grad_enabled(points):
                self.precise_values.append(np.array(values))
            return values

    rig = load_rig("turntable").with_overrides(resolution=64)
    images = []
    for march_error, band in ((0.0, 3e-3), (0.02, 0.04)):
        sphere = ImpreciseSphere(march_error)
        result = trace_view(sphere, rig, 0, precise_band=3e-3, band_over_error=2.0, refine_steps=0)
        values = np.concatenate(sphere.precise_values)
        assert values.max() < band and values.max() > 0.5 * band  # re-evaluated up to the band, and no further
        images.append(result.image)
    assert np.array_equal(images[0].hit, images[1].hit)


def test_the_tracer_runs_drjit_on_the_threads_the_evaluator_asks_for_and_restores_them():
    import drjit as dr

    from sdfrender.render.evaluators import AnalyticSphere, TorchEvaluator

    class CountingThreads(AnalyticSphere):
        drjit_threads = 1

        def __init__(self, *args):
            super().__init__(*args)
            self.seen = set()

        def __call__(self, points, precise: bool = True):
            self.seen.add(dr.thread_count())
            return super().__call__(points, precise)

    assert TorchEvaluator.drjit_threads == 1
    rig = load_rig("turntable").with_overrides(resolution=64)
    before = dr.thread_count()
    sphere = CountingThreads(RADIUS, CENTRE)
    one_thread = trace_view(sphere, rig, 0)
    assert sphere.seen == {1} and dr.thread_count() == before
    all_threads = trace_view(AnalyticSphere(RADIUS, CENTRE), rig, 0)
    assert np.array_equal(one_thread.image.depth, all_threads.image.depth)


WALK_OUTSIDE_ITS_CELL = """
import numpy as np, mitsuba as mi
from sdfrender.render.backend import use_backend
use_backend()
from sdfrender.render.empty_space import EmptySpaceGrid
occupied = np.zeros((8, 8, 8), bool)
occupied[6, 4, 4] = occupied[1, 4, 4] = True  # so the outermost cells beside them have clearance 1
grid = EmptySpaceGrid(occupied, np.zeros((9, 9, 9)), 0)  # zero at the corners: no bound to move by
# points beyond the grid's outermost cells, moving outwards: the clipped cell's exit lies behind them
t = grid.advance(mi.Vector3f([1.5, -1.2], [0.01, 0.01], [0.01, 0.01]), mi.Vector3f([1, -1], [0, 0], [0, 0]),
                 mi.Float(0, 0), mi.Float(0.01, 0.02), 0.9, 4e-3)
print(list(t))
"""


def test_the_empty_space_walk_always_moves_forward():
    """A point outside its cell once made a zero step, and the Dr.Jit loop never ended."""
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", WALK_OUTSIDE_ITS_CELL], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    far = [0.01, 0.02]
    assert all(value >= limit for value, limit in zip(eval(out.stdout), far))


def small_spec(**network) -> NetworkSpec:
    base = dict(latent_size=16, hidden=(48, 48, 48, 48), latent_in=(2,), dropout=0.0, attention_tokens=4,
                attention_width=16, attention_heads=2, local_hidden=8)
    return NetworkSpec(**{**base, **network})


VARIANTS = {
    "deepsdf": {},
    "attention-self": {"attention": "self"},
    "attention-cross-coords": {"attention": "cross_coords"},
    "attention-cross-latent": {"attention": "cross_latent"},
    "attention-single-token": {"attention": "single_token"},
    "attention-self-pe": {"attention": "self", "positional_frequencies": 3},
    "local-attention-self-pe": {"attention": "self", "positional_frequencies": 3, "local_codes": True},
    "local-pe": {"positional_frequencies": 3, "local_codes": True},
}


def random_field(network: NetworkSpec, seed: int = 0) -> ShapeField:
    torch.manual_seed(seed)
    training = resolve_spec("deepsdf-cpu").training
    model = AutoDecoder.build(network, training, 3)
    with torch.no_grad():  # move every parameter off its initial value (zero last layers, zero embeddings)
        for parameter in model.parameters():
            parameter.add_(torch.randn_like(parameter) * 0.05)
    return ShapeField(model, 1)


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_coopvec_network_equals_the_torch_module_and_its_gradient(variant):
    import drjit as dr

    from sdfrender.render.evaluators import CoopVecEvaluator

    field = random_field(small_spec(**VARIANTS[variant]))
    points = np.random.default_rng(1).uniform(-1, 1, (2000, 3)).astype(np.float32)
    torch_points = torch.from_numpy(points).requires_grad_(True)
    expected = field(torch_points)
    expected.sum().backward()
    drjit_points = mi.Vector3f(*points.T)
    dr.enable_grad(drjit_points)
    values = CoopVecEvaluator(field)(drjit_points)
    dr.backward(values)
    assert np.abs(np.array(values) - expected.detach().numpy()).max() < 1e-6
    assert np.abs(np.array(dr.grad(drjit_points)).T - torch_points.grad.numpy()).max() < 1e-5


def test_coopvec_network_at_cpu_size_equals_torch():
    from sdfrender.render.evaluators import CoopVecEvaluator, evaluate_numpy

    field = random_field(resolve_spec("deepsdf-cpu").network)
    points = np.random.default_rng(2).uniform(-1, 1, (3000, 3)).astype(np.float32)
    assert np.abs(evaluate_numpy(CoopVecEvaluator(field), points) - field.evaluate(points)).max() < 1e-5


def test_a_field_that_is_never_hit_gives_empty_images_and_a_warning(tmp_path):
    from sdfrender.render.turntable import render_turntable

    field = random_field(small_spec())
    with torch.no_grad():
        field.model.network.decoder.layers[-1].bias.fill_(3.0)  # tanh(...) > 0 everywhere: no surface
    rig = replace(load_rig("turntable"), frames=2, resolution=32)
    with pytest.warns(UserWarning) as warned:
        report = render_turntable(rig, tmp_path, field, None, "torch", progress=False)
    assert [str(warning.message) for warning in warned] == [
        "the SDF has no surface inside the unit sphere: neural images will be empty",
        "the SDF: no frame hit the neural surface; its images are empty"]
    assert all(frame["neural_pixels_hit"] == 0 for frame in report["frames"])
    assert (tmp_path / "frames" / "001" / "neural_depth.exr").is_file()


def test_the_minimum_step_is_at_most_half_a_pixel_at_the_shape(monkeypatch):
    """The shipped rigs keep the default steps up to 256^2; finer renders take finer steps, and the
    renderer traces with them."""
    import sdfrender.render.sphere_tracer
    from sdfrender.render.evaluators import AnalyticSphere
    from sdfrender.render.sphere_tracer import TraceSettings
    from sdfrender.render.turntable import ShapeRenderer

    default = TraceSettings()
    for name in ("turntable", "evaluation", "regression"):
        assert default.for_pixels(load_rig(name).pixel_footprint()) == default
    rig = load_rig("turntable").with_overrides(frames=1, resolution=1024)
    assert rig.pixel_footprint() == pytest.approx(6 * np.tan(np.radians(20)) / 1024)
    finer = default.for_pixels(rig.pixel_footprint())
    assert finer.min_step == pytest.approx(rig.pixel_footprint() / 2) and finer.min_step < default.min_step / 3
    assert finer.max_secant_step / finer.min_step == pytest.approx(default.max_secant_step / default.min_step)
    assert finer.max_steps * finer.min_step >= default.max_steps * default.min_step
    traced = []
    trace_views = sdfrender.render.sphere_tracer.trace_views
    monkeypatch.setattr(sdfrender.render.sphere_tracer, "trace_views",
                        lambda rays, evaluator, resolution, settings, **kwargs: traced.append(settings) or
                        trace_views(rays, evaluator, resolution, settings, **kwargs))
    ShapeRenderer(rig.with_overrides(resolution=64), evaluator=AnalyticSphere(0.5)).view(0)
    ShapeRenderer(rig, evaluator=AnalyticSphere(0.5)).view(0)
    assert traced == [default, finer]


def test_rig_values_are_checked(tmp_path):
    with pytest.raises(RigError, match="resolution"):
        load_rig("turntable").with_overrides(resolution=3)
    with pytest.raises(RigError, match="frames"):
        load_rig("turntable").with_overrides(frames=0)
    with pytest.raises(RigError, match="shipped: evaluation, fitting, regression, turntable"):
        load_rig("orbit")
    bad = tmp_path / "rig.json"
    bad.write_text(json.dumps({"frames": 4, "elevation_deg": 20, "distance": 0.5, "fov_deg": 40, "resolution": 64}))
    with pytest.raises(RigError, match="distance must exceed"):
        load_rig(str(bad))
    bad.write_text(json.dumps({"frames": 4, "elevation": 20}))
    with pytest.raises(RigError, match="unknown rig keys"):
        load_rig(str(bad))


def test_rig_cameras_circle_the_origin_at_the_given_elevations():
    rig = load_rig("evaluation")
    origins = np.array([rig.origin(frame) for frame in range(rig.frames)])
    assert np.allclose(np.linalg.norm(origins, axis=1), rig.distance)
    elevations = np.degrees(np.arcsin(origins[:, 1] / rig.distance))
    assert np.allclose(elevations, [30, -15] * 4)


def test_image_metrics_on_known_cases():
    rng = np.random.default_rng(0)
    depth = np.where(rng.random((32, 32)) < 0.5, 2.0, 0.0).astype(np.float32)
    normals = np.zeros((32, 32, 3), np.float32)
    normals[..., 2] = 1
    truth = DepthNormals(depth, normals)
    same = view_metrics(truth, truth)
    assert same["silhouette_iou"] == 1 and same["depth_rmse"] == 0 and same["normal_angle_mean_deg"] == 0
    angle = np.radians(10.0)
    tilted = np.zeros_like(normals)
    tilted[..., 1], tilted[..., 2] = np.sin(angle), np.cos(angle)
    shifted = view_metrics(DepthNormals(np.where(depth > 0, depth + 0.01, 0), tilted), truth)
    assert shifted["depth_abs_mean"] == pytest.approx(0.01, rel=1e-4)
    assert shifted["normal_angle_mean_deg"] == pytest.approx(10.0, rel=1e-5)
    assert shifted["normal_within_11.25"] == 1 and shifted["normal_within_30"] == 1
    half = depth.copy()
    half[:16] = 0
    assert view_metrics(DepthNormals(half, normals), truth)["silhouette_iou"] == pytest.approx((half > 0).sum() / (depth > 0).sum())
    assert normal_angles_deg(np.array([1.0, 0, 0]), np.array([1.0, 1e-6, 0])) == pytest.approx(np.degrees(1e-6), rel=1e-3)


def test_render_command_renders_a_mesh_alone_and_names_near_matches_of_an_unknown_shape(tmp_path, capsys, shipped_meshes):
    from sdfrender.cli import main
    from sdfrender.render.image_files import read_exr

    out = tmp_path / "spot"
    assert main(["render", "--mesh", str(shipped_meshes / "cc0" / "spot.obj"), "--frames", "2", "--resolution", "32",
                 "--out", str(out), "--quiet"]) == 0
    depth = read_exr(out / "frames" / "001" / "gt_depth.exr")["Z"]
    assert depth.shape == (32, 32) and (depth > 0).any()
    assert (out / "turntable.gif").is_file()
    assert json.loads((out / "render.json").read_text())["gt_mesh"] == str(shipped_meshes / "cc0" / "spot.obj")
    assert main(["render", "--shape", "cc0/spott", "--frames", "1", "--resolution", "16", "--out", str(tmp_path / "x")]) == 2
    assert "did you mean cc0/spot" in capsys.readouterr().err
    assert main(["render", "--shape", "cc0/spot", "--resolution", "2", "--out", str(tmp_path / "y")]) == 2
    assert "argument --resolution: expected an integer >= 8" in capsys.readouterr().err


@pytest.mark.parametrize(("shape", "source", "experiment"), [("generated/box", "sdfrender.data.generated_shapes: box", []),
                                                            ("cc0/bob", "bob.obj", ["--experiment", "scenes/default"])])
def test_rendering_a_shape_of_the_shipped_default_renders_its_gt_beside_it(tmp_path, capsys, monkeypatch, shape, source, experiment):
    """The shipped default records no dataset; its shapes' GT comes from the meshes it was prepared from."""
    from sdfrender.cli import main
    from sdfrender.experiment.shipped_default import SHIPPED_EXPERIMENT

    monkeypatch.chdir(SHIPPED_EXPERIMENT.parents[1])  # where scenes/default names it
    assert main(["render", "--shape", shape, *experiment, "--frames", "1", "--resolution", "32", "--out", str(tmp_path),
                 "--quiet"]) == 0
    assert "warning" not in capsys.readouterr().err
    report = json.loads((tmp_path / "render.json").read_text())
    assert report["gt_mesh"].endswith(source) and report["frames"][0]["gt_pixels_hit"] > 0
    assert report["image_metrics"]["silhouette_iou"] > 0.9  # the GT lies where the model learned it
    assert (tmp_path / "frames" / "000" / "gt_depth.exr").is_file() and (tmp_path / "frames" / "000" / "normal_error.png").is_file()


def test_the_commands_print_python_warnings_on_one_line(tmp_path, capsys, monkeypatch):
    import warnings

    import sdfrender.cli
    import sdfrender.cli.render

    def warns(args):
        warnings.warn("the SDF has no surface inside the unit sphere", stacklevel=2)
        return 0

    monkeypatch.setattr(sdfrender.cli.render, "run", warns)
    assert sdfrender.cli.main(["render", "--mesh", "spot.obj", "--out", str(tmp_path)]) == 0
    assert capsys.readouterr().err == "warning: the SDF has no surface inside the unit sphere\n"
    assert warnings.showwarning is warnings._showwarning_orig  # restored


def test_doctor_says_which_evaluator_auto_stands_for(monkeypatch):
    import sdfrender.render.evaluators
    from sdfrender.render.doctor import bf16_check

    for amx, evaluator in ((True, "torch-bf16"), (False, "torch")):
        monkeypatch.setattr(sdfrender.render.evaluators, "has_amx", lambda amx=amx: amx)
        check = bf16_check()
        assert check.ok and check.detail.endswith(f"render --evaluator auto is {evaluator}")


@pytest.mark.parametrize(("amx", "expected"), [(True, "torch-bf16"), (False, "torch")])
def test_auto_evaluator_marches_in_bf16_only_where_the_cpu_has_amx(monkeypatch, amx, expected):
    import sdfrender.render.evaluators
    from sdfrender.render.evaluators import resolve_evaluator

    monkeypatch.setattr(sdfrender.render.evaluators, "has_amx", lambda: amx)
    assert resolve_evaluator("auto") == expected
    assert resolve_evaluator("coopvec") == "coopvec"


def test_an_interrupted_render_resumes_with_the_frames_it_finished(tmp_path, monkeypatch):
    """Frames an interrupted run finished are kept (not traced or written again); a finished render is
    neither prepared nor written again; another field and GT into the same folder render every frame
    again, fewer frames remove the others' images, a frame with a file missing, a frame record that lists
    no files and an unusable render.json are rendered again."""
    import sdfrender.render.turntable
    from sdfrender.experiment.shapes import load_shape
    from sdfrender.experiment.shipped_default import shipped_experiment

    bob, spot = (load_shape(shipped_experiment(), shape) for shape in ("cc0/bob", "cc0/spot"))
    six = load_rig("turntable").with_overrides(frames=6, resolution=32)
    def render(out, shape, rig=six):  # 4 frames per trace: two groups, so a render can stop between them
        return sdfrender.render.turntable.render_turntable(rig, out, shape.field, shape.gt_mesh, "torch", label="cc0/bob",
                                                           progress=False, frames_per_trace=4)

    traced, views = [], sdfrender.render.turntable.ShapeRenderer.views

    def counted(renderer, frames):
        traced.append(frames)
        return views(renderer, frames)

    def interrupted_after_a_group(renderer, frames):
        if traced:
            raise KeyboardInterrupt
        return counted(renderer, frames)

    whole = render(tmp_path / "whole", bob)
    monkeypatch.setattr(sdfrender.render.turntable.ShapeRenderer, "views", interrupted_after_a_group)
    out = tmp_path / "resumed"
    with pytest.raises(KeyboardInterrupt):
        render(out, bob)
    partial = json.loads((out / "render.json").read_text())
    assert not partial["complete"] and [record["frame"] for record in partial["frames"]] == [0, 1, 2, 3]
    written = {path: path.stat().st_mtime_ns for path in (out / "frames").rglob("*.*")}

    traced.clear()
    monkeypatch.setattr(sdfrender.render.turntable.ShapeRenderer, "views", counted)
    resumed = render(out, bob)
    assert traced == [[4, 5]] and resumed["complete"]
    assert all(path.stat().st_mtime_ns == mtime for path, mtime in written.items())
    assert resumed["image_metrics"] == whole["image_metrics"] and resumed["fingerprint"] == whole["fingerprint"]
    assert resumed["empty_space_grid"]["sdf_evaluations"] == whole["empty_space_grid"]["sdf_evaluations"]

    with monkeypatch.context() as no_renderer:  # a finished render builds and writes nothing
        no_renderer.setattr(sdfrender.render.turntable, "ShapeRenderer", None)
        stamps = {path: path.stat().st_mtime_ns for path in out.rglob("*.*")}
        assert render(out, bob) == resumed
        assert {path: path.stat().st_mtime_ns for path in out.rglob("*.*")} == stamps

    traced.clear()
    other = render(out, spot)  # the same label and rig, another field and GT
    assert traced == [[0, 1, 2, 3], [4, 5]] and other["fingerprint"] != whole["fingerprint"]
    three = six.with_overrides(frames=3)
    assert [record["frame"] for record in render(out, spot, three)["frames"]] == [0, 1, 2]
    assert sorted(path.name for path in (out / "frames").iterdir()) == ["000", "001", "002"]
    (out / "frames" / "001" / "neural_depth.exr").unlink()  # a frame with a file missing is rendered again
    traced.clear()
    assert render(out, spot, three)["complete"] and traced == [[1]]
    report = json.loads((out / "render.json").read_text())
    del report["frames"][2]["files"]
    (out / "render.json").write_text(json.dumps(report))
    traced.clear()
    assert render(out, spot, three)["complete"] and traced == [[2]]
    for unusable in ("[]", "{not json"):
        (out / "render.json").write_text(unusable)
        traced.clear()
        assert render(out, spot, three)["complete"] and traced == [[0, 1, 2]]


def test_a_change_to_the_rendering_code_changes_the_render_fingerprint(tmp_path, monkeypatch):
    import shutil
    from pathlib import Path

    import sdfrender
    import sdfrender.render.turntable
    import sdfrender_model

    packages = []
    for package in (Path(sdfrender.__file__).parent, Path(sdfrender_model.__file__).parent):
        packages.append(shutil.copytree(package, tmp_path / package.name, ignore=shutil.ignore_patterns("__pycache__")))
    copies = tuple(packages)
    assert sdfrender.render.turntable.source_digest(copies) == sdfrender.render.turntable.source_digest()
    tracer = tmp_path / "sdfrender" / "render" / "sphere_tracer.py"
    tracer.write_text(tracer.read_text().replace("step_factor: float = 0.9", "step_factor: float = 0.8"))
    assert sdfrender.render.turntable.source_digest(copies) != sdfrender.render.turntable.source_digest()

    rig = load_rig("turntable").with_overrides(frames=2, resolution=16)
    fingerprint = sdfrender.render.turntable.render_fingerprint(rig, None, None, "torch", "label", False)
    changed = sdfrender.render.turntable.source_digest(copies)
    monkeypatch.setattr(sdfrender.render.turntable, "source_digest", lambda: changed)
    assert sdfrender.render.turntable.render_fingerprint(rig, None, None, "torch", "label", False) != fingerprint


def test_frames_are_traced_together_only_up_to_a_wavefronts_rays(tmp_path, monkeypatch):
    import sdfrender.render.turntable
    from sdfrender.experiment.shapes import load_shape
    from sdfrender.experiment.shipped_default import shipped_experiment
    from sdfrender.render.sphere_tracer import TraceSettings
    from sdfrender.render.turntable import frame_groups

    assert frame_groups(list(range(6)), 1024**2) == [[0, 1, 2, 3], [4, 5]]  # the wavefront's rays run out
    assert frame_groups(list(range(30)), 32**2) == [list(range(24)), list(range(24, 30))] == frame_groups(list(range(30)), 256**2)
    assert frame_groups([0, 1, 2], 2048**2) == [[0], [1], [2]] == frame_groups([0, 1, 2], 4096**2)
    traced, views = [], sdfrender.render.turntable.ShapeRenderer.views
    monkeypatch.setattr(sdfrender.render.turntable.ShapeRenderer, "views", lambda renderer, frames: traced.append(frames) or views(renderer, frames))
    bob = load_shape(shipped_experiment(), "cc0/bob")
    rig = load_rig("turntable").with_overrides(frames=3, resolution=32)
    sdfrender.render.turntable.render_turntable(rig, tmp_path, bob.field, bob.gt_mesh, "torch", progress=False,
                                                trace_settings=TraceSettings(wavefront_rays=2 * 32**2))
    assert traced == [[0, 1], [2]]


def test_a_trace_counts_where_its_evaluations_go():
    from sdfrender.render.evaluators import AnalyticSphere
    from sdfrender.render.sphere_tracer import TraceSettings, trace

    use_backend("cpu")
    rig = load_rig("turntable").with_overrides(resolution=64)
    origins, directions = rig.camera(0).rays
    result = trace(origins, directions, AnalyticSphere(), (64, 64), TraceSettings().for_pixels(rig.pixel_footprint()))
    stages, hits = result.stages, int((result.image.depth > 0).sum())
    assert stages["rays that hit"] == hits > 0
    assert stages["marching, rays that hit"] >= hits  # each hit's crossing sample, at least
    assert 0 < stages["rays that miss after evaluating"] <= 64 * 64 - hits
    assert stages["marching, rays that miss"] >= stages["rays that miss after evaluating"]
    assert hits <= stages["refinement"] <= TraceSettings().refine_steps * hits  # no grid: no hit refined twice
    assert stages["marching, rays that hit"] + stages["marching, rays that miss"] < result.evaluations


def test_the_turntable_gif_shows_large_renders_reduced(tmp_path, shipped_meshes):
    import imageio.v3 as iio

    import sdfrender.render.turntable
    from sdfrender.data.prepare import load_normalized

    mesh, _ = load_normalized(shipped_meshes / "cc0" / "spot.obj")
    out = tmp_path / "spot"
    rig = load_rig("turntable").with_overrides(frames=2, resolution=40)
    sdfrender.render.turntable.render_turntable(rig, out, gt_mesh=(mesh.vertices, mesh.faces), progress=False,
                                                gif_panel_size=16)
    shaded = iio.imread(out / "frames" / "001" / "gt_shaded.png")[..., :3].astype(float)
    assert shaded.shape == (40, 40, 3)  # the frame's own images keep the rig's resolution
    reduced = sdfrender.render.turntable.turntable_frame(out / "frames" / "001", 16)
    assert reduced.shape == (13, 13, 3)  # 40 / 3, the least whole factor that fits in 16
    assert np.abs(reduced - shaded[:39, :39].reshape(13, 3, 13, 3, 3).mean(axis=(1, 3))).max() <= 0.5
    assert iio.imread(out / "turntable.gif", index=None).shape[:3] == (2, 13, 13)


def test_views_beyond_a_wavefront_are_traced_in_tiles_of_rows_with_the_same_images(monkeypatch):
    import drjit as dr

    import sdfrender.render.sphere_tracer
    from sdfrender.render.evaluators import AnalyticTorus
    from sdfrender.render.sphere_tracer import TraceSettings, trace, trace_views

    use_backend("cpu")
    rig = load_rig("turntable").with_overrides(resolution=32)
    rays = [rig.camera(frame).rays for frame in (0, 1)]
    settings = TraceSettings().for_pixels(rig.pixel_footprint())
    whole, whole_evaluations = trace_views(rays, AnalyticTorus(), (32, 32), settings)
    traced = []
    monkeypatch.setattr(sdfrender.render.sphere_tracer, "trace", lambda origins, *args: traced.append(dr.width(origins)) or trace(origins, *args))
    tiled, tiled_evaluations = trace_views(rays, AnalyticTorus(), (32, 32),
                                           replace(settings, wavefront_rays=10 * 32))  # tiles of 10 rows, one across the views
    assert traced == [320] * 6 + [4 * 32]
    assert tiled_evaluations == whole_evaluations
    for one, other in zip(whole, tiled):
        assert one.hit.any() and np.array_equal(one.depth, other.depth) and np.array_equal(one.normals, other.normals)
