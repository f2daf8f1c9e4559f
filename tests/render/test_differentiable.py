"""Differentiable images (sdfrender.render.differentiable): AD gradients of each image loss against central
finite differences through the whole pipeline (trace again, attach again), on an analytic sphere whose
radius and centre are the parameters and on a code of the shipped default model."""

from __future__ import annotations

import pytest
import torch
from torch.nn import functional as F

from sdfrender.render.backend import use_backend
from sdfrender.render.differentiable import differentiable_view, rays_as_tensors, silhouette_loss
from sdfrender.render.evaluators import AnalyticSphere, TorchEvaluator
from sdfrender.render.rigs import load_rig

RESOLUTION = 32


@pytest.fixture(scope="module")
def cameras():
    use_backend("cpu")
    rig = load_rig("evaluation").with_overrides(resolution=RESOLUTION)
    return [rig.camera(frame) for frame in range(2)]


def sphere_views(cameras, radius: torch.Tensor, centre: torch.Tensor):
    evaluator = AnalyticSphere(float(radius.detach()), tuple(float(v) for v in centre.detach()))
    return [differentiable_view(lambda x: (x - centre).norm(dim=-1) - radius, evaluator, camera.rays, (RESOLUTION,) * 2)
            for camera in cameras]


def fixed_pixels(views, cameras):
    """Pixels hit at the start and seen at least 17 degrees off grazing: the losses over them are smooth
    in the parameters, so finite differences measure the same derivative."""
    return [view.hit & ((view.normals * rays_as_tensors(camera.rays)[1]).sum(dim=-1) < -0.3) for view, camera in zip(views, cameras)]


def image_losses(views, pixels, depth_targets, normal_targets) -> dict[str, torch.Tensor]:
    return {"depth": sum((view.depth[p] - target[p]).abs().mean() for view, p, target in zip(views, pixels, depth_targets)),
            "normal": sum((1 - (view.normals[p] * target[p]).sum(dim=-1)).mean()
                          for view, p, target in zip(views, pixels, normal_targets))}


def relative_error(ad: torch.Tensor, fd: torch.Tensor) -> float:
    return float((ad - fd).norm() / fd.norm())


@pytest.mark.parametrize("term", ["depth", "normal"])
def test_sphere_image_gradients_equal_finite_differences(cameras, term):
    radius, centre = torch.tensor(0.5, dtype=torch.float64), torch.tensor([0.05, -0.03, 0.02], dtype=torch.float64)
    start = sphere_views(cameras, radius, centre)
    pixels = fixed_pixels(start, cameras)
    depth_targets = [view.depth.detach() * 1.05 for view in start]
    normal_targets = [F.normalize(view.normals.detach() + 0.2, dim=-1) for view in start]

    def loss(radius, centre):
        return image_losses(sphere_views(cameras, radius, centre), pixels, depth_targets, normal_targets)[term]

    parameters = radius.clone().requires_grad_(True), centre.clone().requires_grad_(True)
    ad = torch.cat([g.reshape(-1) for g in torch.autograd.grad(loss(*parameters), parameters)])
    h = 3e-4
    steps = [(h, torch.zeros(3))] + [(0.0, h * axis) for axis in torch.eye(3, dtype=torch.float64)]
    fd = torch.tensor([(loss(radius + dr, centre + dc) - loss(radius - dr, centre - dc)).item() / (2 * h) for dr, dc in steps])
    assert relative_error(ad, fd) <= 1e-3, (ad, fd)


@pytest.mark.parametrize("start_radius, sign", [(0.4, -1), (0.6, 1)])
def test_the_silhouette_term_grows_a_small_sphere_and_shrinks_a_large_one(cameras, start_radius, sign):
    centre = torch.zeros(3, dtype=torch.float64)
    targets = [view.hit for view in sphere_views(cameras, torch.tensor(0.5, dtype=torch.float64), centre)]
    radius = torch.tensor(start_radius, dtype=torch.float64, requires_grad=True)
    loss = sum(silhouette_loss(view, target) for view, target in zip(sphere_views(cameras, radius, centre), targets))
    gradient, = torch.autograd.grad(loss, radius)
    assert loss.item() > 0 and torch.sign(gradient).item() == sign  # gradient descent moves the radius towards 0.5


@pytest.fixture(scope="module")
def shipped_code():
    from sdfrender.experiment.shipped_default import SHIPPED_EXPERIMENT
    from sdfrender_model.checkpoint import load_trained

    model, shape_ids, spec = load_trained(SHIPPED_EXPERIMENT)
    code = model.shape_codes(shape_ids.index("cc0/spot"))["latent.weight"].double()  # float64: steps of 1e-6 stay exact
    return model.network.eval().requires_grad_(False), spec.training, code


def neural_views(cameras, network, training, code: torch.Tensor, normal_spacing=None):
    """The tracer marches the fp32 network; the images are attached through a float64 copy, so that
    finite differences of 3e-4 in the code resolve them (fp32 SDF values round at about 1e-7)."""
    import copy

    from sdfrender_model.field import ShapeField
    from sdfrender_model.network import AutoDecoder

    evaluator = TorchEvaluator(ShapeField(AutoDecoder.one_shape(network, training, {"latent.weight": code.detach().float()}), 0))
    precise = copy.deepcopy(network).double()

    def sdf(points):
        return precise(code[None], precise.encoding(points[None]))[0]

    return [differentiable_view(sdf, evaluator, camera.rays, (RESOLUTION,) * 2, normal_spacing=normal_spacing)
            for camera in cameras]


@pytest.mark.parametrize("term", ["depth", "normal"])
def test_shipped_code_image_gradients_equal_finite_differences(cameras, shipped_code, term):
    """Directional derivatives along three random directions of the code. The normals are central
    differences at 0.01 (the ReLU network's own gradient has no derivative in the code; next test)."""
    network, training, code = shipped_code
    cameras = cameras[:1]
    spacing = 0.01 if term == "normal" else None
    start = neural_views(cameras, network, training, code, spacing)
    pixels = fixed_pixels(start, cameras)
    depth_targets = [view.depth.detach() * 1.02 for view in start]
    normal_targets = [F.normalize(view.normals.detach() + 0.2, dim=-1) for view in start]

    def loss(code):
        return image_losses(neural_views(cameras, network, training, code, spacing), pixels, depth_targets, normal_targets)[term]

    variable = code.clone().requires_grad_(True)
    gradient, = torch.autograd.grad(loss(variable), variable)
    generator = torch.Generator().manual_seed(0)
    directions = [F.normalize(torch.randn(code.shape, generator=generator).flatten(), dim=0).view(code.shape) for _ in range(3)]
    h = 1e-8  # float64 resolves it; a ReLU network is piecewise linear in the code too, and larger steps cross its kinks
    ad = torch.tensor([float((gradient * d).sum()) for d in directions])
    fd = torch.tensor([(loss(code + h * d) - loss(code - h * d)).item() / (2 * h) for d in directions])
    assert relative_error(ad, fd) <= 1e-3, (ad, fd)


def test_a_relu_networks_own_normals_have_no_derivative_in_the_code(cameras, shipped_code):
    network, training, code = shipped_code
    variable = code.clone().requires_grad_(True)
    view = neural_views(cameras[:1], network, training, variable)[0]
    gradient, = torch.autograd.grad(view.normals[view.hit].sum(), variable)
    assert gradient.abs().max() < 1e-9  # piecewise linear: the gradient is constant on each linear region
