"""Marching cubes on exact grid coordinates, coarse to fine, and clear failures."""

from __future__ import annotations

import numpy as np
import pytest

from sdfrender.eval.mesh_metrics import largest_vertex_gap, mesh_metrics
from sdfrender_model.meshing import extract_mesh
from tests.markers import SLOW_WHERE_BF16_IS_EMULATED


def sphere(radius=0.6, centre=(0.1, -0.05, 0.0)):
    return lambda p: np.linalg.norm(p - np.asarray(centre, np.float32), axis=1) - radius


def torus(p, major=0.5, minor=0.15):
    q = np.stack([np.linalg.norm(p[:, [0, 2]], axis=1) - major, p[:, 1]], axis=1)
    return np.linalg.norm(q, axis=1) - minor


@pytest.mark.parametrize("resolution", [64, 128])
def test_sphere_vertices_lie_within_half_a_voxel_of_the_radius(resolution):
    result = extract_mesh(sphere(), resolution)
    radii = np.linalg.norm(result.vertices - [0.1, -0.05, 0.0], axis=1)
    assert result.ok and np.abs(radii - 0.6).max() < 0.5 * 2.0 / resolution
    v, f = result.vertices, result.faces
    outward = np.einsum("ij,ij->i", np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), v[f].mean(axis=1) - [0.1, -0.05, 0.0])
    assert (outward > 0).all(), "faces must wind counter-clockwise seen from outside"


@pytest.mark.parametrize("sdf", [sphere(), torus], ids=["sphere", "torus"])
def test_coarse_to_fine_gives_the_dense_mesh_with_few_evaluations(sdf):
    fine = extract_mesh(sdf, 128)
    dense = extract_mesh(sdf, 128, coarse_to_fine=False)
    normals = np.zeros_like(fine.vertices)  # Chamfer only
    assert mesh_metrics(fine.vertices, normals, dense.vertices, normals)["chamfer_deepsdf"] < 1e-6
    assert fine.evaluations < 0.2 * dense.evaluations



BLOCK_CENTRE = -1.0 + (np.array([70, 60, 64]) + 0.5) * 2.0 / 128  # the centre of one of 128^3 blocks


@pytest.mark.parametrize("coarse_blocks", [(), (2,), (2, 2)])
@pytest.mark.parametrize("radius, centre", [(0.6, (0.1, -0.05, 0.0)), (0.005, BLOCK_CENTRE)], ids=["sphere", "speck"])
def test_surface_blocks_keep_every_block_the_surface_passes_through(coarse_blocks, radius, centre):
    """Coarse to fine and with values trusted only up to 0.1 (as the renderer's 128^3 grid), no block
    a sphere's surface crosses is called empty, not even for a speck inside one block whose corners
    all lie outside it; each coarser level saves evaluations (at 32^3 blocks only the test of all
    corners beyond 1.5 half-diagonals, 0.081, stays within 0.1)."""
    from sdfrender_model.meshing import grid_coordinates, surface_blocks

    centre, blocks = np.asarray(centre), 128
    low = grid_coordinates(blocks)[:-1]
    gap = [np.maximum(np.maximum(c - (low + 2.0 / blocks), low - c), 0.0) for c in centre]  # block-to-centre per axis
    reach = [np.maximum(np.abs(low - c), np.abs(low + 2.0 / blocks - c)) for c in centre]
    nearest = np.sqrt(gap[0][:, None, None] ** 2 + gap[1][None, :, None] ** 2 + gap[2][None, None, :] ** 2)
    farthest = np.sqrt(reach[0][:, None, None] ** 2 + reach[1][None, :, None] ** 2 + reach[2][None, None, :] ** 2)
    crossed = (nearest <= radius) & (farthest >= radius)
    may_hold, _, _, evaluations = surface_blocks(sphere(radius, centre), blocks, 1.5, coarse_blocks, trusted_distance=0.1)
    assert crossed.any() and may_hold[crossed].all()
    assert may_hold.sum() < max(2.5 * crossed.sum(), 64)
    assert evaluations < {(): 1.01, (2,): 0.25, (2, 2): 0.15}[coarse_blocks] * (blocks + 1) ** 3


@pytest.mark.parametrize("coarse_blocks", [(), (2,), (2, 2)])
def test_every_corner_of_a_block_that_may_hold_surface_is_an_evaluated_value(coarse_blocks):
    """The renderer bounds free space inside such blocks from their corner values, so none of them may be
    a coarse level's stand-in; values beyond the trusted distance are clipped to it."""
    from sdfrender_model.meshing import grid_coordinates, surface_blocks

    blocks, seen = 64, []
    exact = sphere(0.6, (0.1, -0.05, 0.0))

    def recording(points):
        seen.append(points.copy())
        return exact(points)

    found = surface_blocks(recording, blocks, 1.5, coarse_blocks, trusted_distance=0.1)
    axis = grid_coordinates(blocks)
    evaluated = np.zeros((blocks + 1,) * 3, bool)
    index = np.rint((np.concatenate(seen) + 1.0) / (axis[1] - axis[0])).astype(int)
    evaluated[tuple(index.T)] = True
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                corner = evaluated[dx:blocks + dx, dy:blocks + dy, dz:blocks + dz]
                assert corner[found.may_hold_surface].all()
    points = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), axis=-1).reshape(-1, 3).astype(np.float32)
    truth = np.clip(exact(points), -0.1, 0.1).reshape((blocks + 1,) * 3)
    assert np.allclose(found.corners[evaluated], truth[evaluated], atol=1e-6)


def test_no_surface_is_a_result_not_a_crash():
    result = extract_mesh(lambda p: np.full(len(p), 0.5), 32)
    assert result.status == "no_surface" and "every grid point is outside" in result.message
    assert len(result.faces) == 0
    assert extract_mesh(lambda p: np.full(len(p), np.nan), 32).status == "no_surface"


def test_meshing_a_field_evaluates_it_grouped_and_gives_the_same_mesh():
    """Meshing's fp32 field evaluates in runs of nearby points through the units active in each (fewer
    multiply-adds, sdfrender_model.grouped_inference); the mesh is the whole network's up to rounding."""
    import torch

    from sdfrender.experiment.shipped_default import shipped_experiment
    from sdfrender_model.checkpoint import load_trained
    from sdfrender_model.field import ShapeField
    from sdfrender_model.grouped_inference import GroupedDecoder

    model, _, _ = load_trained(shipped_experiment())
    field, resolution = ShapeField(model, 0), 128
    sdf = field.meshing_sdf("fp32", resolution)
    decoder = sdf.precise.model.network.decoder
    assert isinstance(decoder, GroupedDecoder)
    mesh, plain = extract_mesh(sdf, resolution), extract_mesh(field.for_inference(torch.float32).evaluate, resolution)
    assert decoder.multiply_adds < 0.8 * decoder.dense_multiply_adds
    assert mesh.ok and np.array_equal(mesh.faces, plain.faces) and np.abs(mesh.vertices - plain.vertices).max() < 1e-4


@SLOW_WHERE_BF16_IS_EMULATED
def test_bf16_meshing_gives_the_fp32_mesh_of_a_trained_model():
    """Meshing in bf16 with the values near the surface recomputed in fp32 (what reconstruct
    does) places every vertex where fp32 meshing does; bf16 alone does not."""
    from sdfrender.experiment.shipped_default import shipped_experiment
    from sdfrender_model.checkpoint import load_trained
    from sdfrender_model.field import ShapeField

    model, _, _ = load_trained(shipped_experiment())
    field, resolution = ShapeField(model, 0), 64
    fp32 = extract_mesh(field.meshing_sdf("fp32", resolution), resolution)
    mixed = extract_mesh(field.meshing_sdf("bf16", resolution), resolution)
    bf16_alone = extract_mesh(field.meshing_sdf("bf16", resolution, exact_voxels=0.0), resolution)
    assert fp32.ok and len(mixed.vertices) == len(fp32.vertices)
    assert largest_vertex_gap(mixed.vertices, fp32.vertices) < 1e-6
    assert largest_vertex_gap(bf16_alone.vertices, fp32.vertices) > 1e-5
