"""Signed distances: exact distances, and signs robust to open, multi-part, misoriented meshes."""

from __future__ import annotations

import numpy as np
import pytest

from sdfrender.data.exact_winding_number import exact_winding_number, triangle_strips
from sdfrender.data.mesh_loading import TriangleMesh, load_mesh
from sdfrender.data.morton_order import MORTON_BITS, morton_code
from sdfrender.data.nearest_triangle import nearest_triangle_distance
from sdfrender.data.normalization import Normalization
from sdfrender.data.sdf_samples import SamplingConfig, sample_sdf_points, sample_surface
from sdfrender.data.signed_distance import _cheaper_winding_number, inside_mask, orient_faces, signed_distance, unsigned_distance
from tests.geometry import brute_force_distance, icosphere

WATERTIGHT = [
    "single/bunny.off", "single/spot.obj", "single/armadillo.off", "single/cow.obj", "single/fandisk.obj",
    "single/homer.obj", "single/fertility.off", "single/horse.ply", "cc0/spot.obj", "cc0/bob.obj",
]


def normalized(path) -> TriangleMesh:
    mesh = load_mesh(path)
    return TriangleMesh(Normalization.fit(mesh.vertices).apply(mesh.vertices), mesh.faces)


def exact_inside(mesh: TriangleMesh, points: np.ndarray) -> np.ndarray:
    """Exact generalized winding number of the mesh as given (no reorientation): |w| = 1 inside a closed mesh."""
    import igl

    return np.abs(igl.winding_number(mesh.vertices, mesh.faces, points)) > 0.5


@pytest.mark.parametrize("name", WATERTIGHT)
def test_signs_match_exact_inside_test_on_watertight_meshes(shared_data, name):
    mesh = normalized(shared_data / name)
    points = sample_sdf_points(mesh, SamplingConfig(samples=20_000), np.random.default_rng(1))
    sdf = signed_distance(orient_faces(mesh), points)
    checked = np.abs(sdf) > 1e-3
    subset = np.flatnonzero(checked)[:: max(1, checked.sum() // 5000)]
    agreement = np.mean((sdf[subset] < 0) == exact_inside(mesh, points[subset]))
    assert agreement >= 0.999, f"{name}: only {agreement:.4%} of signs agree with the exact inside test"


@pytest.mark.parametrize("name", ["cc0/bob.obj", "single/fandisk.obj", "shapes/airplane/psb_1151.obj"])
def test_distances_match_brute_force_search(shared_data, name):
    mesh = normalized(shared_data / name)
    points = sample_sdf_points(mesh, SamplingConfig(samples=400), np.random.default_rng(2))
    np.testing.assert_allclose(unsigned_distance(mesh, points), brute_force_distance(points, mesh), atol=1e-5, rtol=0)


def test_distances_equal_libigl_next_to_long_slivers_in_any_order(shared_data):
    """The neighbours' bounds only make the search fast: Morton order or not, the distances are libigl's."""
    import igl

    mesh = normalized(shared_data / "shapes/table/psb_872.obj")
    points = sample_sdf_points(mesh, SamplingConfig(samples=20_000), np.random.default_rng(9))
    expected = np.sqrt(igl.point_mesh_squared_distance(points, mesh.vertices, mesh.faces)[0])
    np.testing.assert_allclose(unsigned_distance(mesh, points), expected, atol=1e-12, rtol=0)
    np.testing.assert_allclose(nearest_triangle_distance(mesh.vertices[mesh.faces], points), expected, atol=1e-12, rtol=0)


def test_points_on_long_slivers_keep_their_own_triangle(shared_data):
    """Points on the triangles themselves: the plane test (rounding, a sliver's tilted normal) never prunes their own
    triangle, so the distances are libigl's (both ~0; up to 1e-7 on slivers 5e4 times longer than wide)."""
    import igl

    mesh = normalized(shared_data / "shapes/table/psb_872.obj")
    corners = mesh.vertices[mesh.faces]
    weights = np.random.default_rng(4).dirichlet(np.ones(3), len(corners))
    points = np.concatenate([np.einsum("fi,fij->fj", weights, corners), corners[:, 0], 0.5 * (corners[:, 1] + corners[:, 2])])
    expected = np.sqrt(igl.point_mesh_squared_distance(points, mesh.vertices, mesh.faces)[0])
    np.testing.assert_allclose(nearest_triangle_distance(corners, points), expected, atol=1e-12, rtol=0)


def test_points_on_needles_keep_their_own_triangle():
    """Needles 1e6-1e9 times longer than wide, in any direction: rounding tilts their normals, which the plane
    test's margin covers."""
    import igl

    rng = np.random.default_rng(5)
    start, direction, across = rng.uniform(-1, 1, (3, 300, 3))
    width = 10.0 ** rng.uniform(-9, -6, (300, 1))
    corners = np.stack([start, start + direction, start + direction + width * across], axis=1)
    points = np.einsum("fi,fij->fj", rng.dirichlet(np.ones(3), 300), corners)
    vertices, faces = corners.reshape(-1, 3), np.arange(900).reshape(-1, 3)
    expected = np.sqrt(igl.point_mesh_squared_distance(points, vertices, faces)[0])
    np.testing.assert_allclose(nearest_triangle_distance(corners, points), expected, atol=1e-12, rtol=0)


def test_distances_to_degenerate_triangles():
    """Repeated corners (a zero-length edge) and collinear corners: the distance to the segment they span."""
    import igl

    rng = np.random.default_rng(0)
    vertices = np.concatenate([rng.uniform(-1, 1, (30, 3)), [[0.0, 0.0, 0.0], [0.5, 0.5, 0.5], [1.0, 1.0, 1.0]]])
    faces = np.concatenate([rng.integers(0, 30, (40, 3)), [[30, 31, 32]]])
    faces[:5, 1] = faces[:5, 0]
    faces[5:8, 2] = faces[5:8, 1]
    faces[8:10] = faces[8:10, :1]
    points = rng.uniform(-1.5, 1.5, (5000, 3))
    expected = np.sqrt(igl.point_mesh_squared_distance(points, vertices, faces)[0])
    np.testing.assert_allclose(nearest_triangle_distance(vertices[faces], points), expected, atol=1e-12, rtol=0)
    assert nearest_triangle_distance(vertices[faces], np.zeros((0, 3))).shape == (0,)


def test_inconsistent_winding_is_repaired():
    sphere = icosphere(0.5)
    flipped = sphere.faces.copy()
    chosen = np.random.default_rng(0).random(len(flipped)) < 0.5
    flipped[chosen] = flipped[chosen][:, ::-1]
    points = np.random.default_rng(1).uniform(-1, 1, (5000, 3))
    sdf = signed_distance(orient_faces(TriangleMesh(sphere.vertices, flipped)), points)
    inverted = signed_distance(orient_faces(TriangleMesh(sphere.vertices, sphere.faces[:, ::-1])), points)
    truth = np.linalg.norm(points, axis=1) < 0.5
    assert np.mean((sdf < 0) == truth) > 0.999
    assert np.mean((inverted < 0) == truth) > 0.999


def test_holes_and_overlapping_parts_keep_signs():
    """An open sphere (faces removed) and two interpenetrating spheres: a part soup in miniature."""
    a, b = icosphere(0.4, centre=(-0.2, 0, 0)), icosphere(0.4, centre=(0.2, 0, 0))
    faces_b = b.faces + len(a.vertices)
    keep = np.ones(len(faces_b), bool)
    keep[:12] = False  # a hole in the second sphere
    soup = TriangleMesh(np.concatenate([a.vertices, b.vertices]), np.concatenate([a.faces, faces_b[keep]]))
    points = np.random.default_rng(3).uniform(-0.8, 0.8, (8000, 3))
    inside = (np.linalg.norm(points - [-0.2, 0, 0], axis=1) < 0.4) | (np.linalg.norm(points - [0.2, 0, 0], axis=1) < 0.4)
    sdf = signed_distance(orient_faces(soup), points)
    far_from_surface = np.abs(sdf) > 0.02
    assert np.mean((sdf < 0)[far_from_surface] == inside[far_from_surface]) > 0.995


@pytest.mark.parametrize("name", ["shapes/airplane/psb_1173.obj", "shapes/chair/psb_786.obj", "cc0/bob.obj"])
def test_signs_shared_within_empty_balls_equal_direct_winding_numbers(shared_data, name):
    mesh = orient_faces(normalized(shared_data / name))
    points = sample_sdf_points(mesh, SamplingConfig(samples=30_000), np.random.default_rng(4))
    distance = unsigned_distance(mesh, points)
    direct = exact_winding_number(mesh.vertices, mesh.faces, points) > 0.5
    shared = inside_mask(mesh, points, distance)
    assert np.mean(shared == direct) >= 0.9995


def test_exact_winding_number_is_one_inside_a_closed_mesh_and_zero_outside():
    sphere = icosphere(0.5)
    points = np.random.default_rng(6).uniform(-1, 1, (3000, 3))
    radius = np.linalg.norm(points, axis=1)
    points = points[np.abs(radius - 0.5) > 0.02]  # clear of the faceted surface
    w = exact_winding_number(sphere.vertices, sphere.faces, points)
    np.testing.assert_allclose(w, (np.linalg.norm(points, axis=1) < 0.5).astype(float), atol=1e-9)
    assert exact_winding_number(sphere.vertices, sphere.faces, np.zeros((0, 3))).shape == (0,)


def test_triangle_strips_hold_every_face_once_with_its_own_corners():
    sphere = icosphere(0.5)
    corners, triangle_faces = triangle_strips(sphere.faces)
    real = np.flatnonzero(triangle_faces >= 0)
    assert sorted(triangle_faces[real]) == list(range(len(sphere.faces)))
    for slot in real:
        assert set(corners[slot : slot + 3]) == set(sphere.faces[triangle_faces[slot]])
    assert len(triangle_faces) < 1.5 * len(sphere.faces)  # a closed mesh strips well: few joins


def test_exact_winding_number_without_shared_corners_and_with_flipped_faces():
    """Faces that share no vertex make strips of one triangle; orientation comes from each face's own normal."""
    corners = icosphere(0.5).vertices[icosphere(0.5).faces]
    corners[::3] = corners[::3, ::-1]  # every third face flipped
    points = np.random.default_rng(9).uniform(-1, 1, (2000, 3))
    points = points[np.abs(np.linalg.norm(points, axis=1) - 0.5) > 0.02]
    w = exact_winding_number(corners.reshape(-1, 3), np.arange(3 * len(corners)).reshape(-1, 3), points)
    a, b, c = (corners[None, :, k] - points[:, None] for k in range(3))  # Van Oosterom-Strackee, triangle by triangle
    length = [np.linalg.norm(x, axis=2) for x in (a, b, c)]
    det = np.einsum("pfk,pfk->pf", a, np.cross(b, c))
    den = length[0] * length[1] * length[2] + (a * b).sum(2) * length[2] + (a * c).sum(2) * length[1] + (b * c).sum(2) * length[0]
    np.testing.assert_allclose(w, np.arctan2(det, den).sum(1) / (2 * np.pi), atol=1e-9)
    assert np.abs(w).max() < 1.0  # the flipped faces cancel part of the sphere


def test_exact_winding_number_matches_libigl_next_to_long_slivers(shared_data):
    """Float64 with per-triangle normals: exact even 1e-4 from CAD slivers, where a float32 sum is off by whole units."""
    import igl

    mesh = orient_faces(normalized(shared_data / "shapes/table/psb_872.obj"))
    surface, _ = sample_surface(mesh, 4000, np.random.default_rng(7))
    points = surface + np.random.default_rng(8).normal(0.0, 1e-3, surface.shape)
    w = exact_winding_number(mesh.vertices, mesh.faces, points)
    np.testing.assert_allclose(w, igl.winding_number(mesh.vertices, mesh.faces, points), atol=1e-8, rtol=0)


def test_morton_order_makes_every_coarser_cell_one_run():
    points = np.random.default_rng(5).uniform(-1.0, 1.0, (20_000, 3))
    code = np.sort(morton_code(points))
    for cells in (8, 64, 1024):
        coarse = code >> (3 * (MORTON_BITS - (cells.bit_length() - 1)))
        starts = np.flatnonzero(np.r_[True, coarse[1:] != coarse[:-1]])
        assert len(starts) == len(np.unique(coarse))  # no cell appears in two runs
    cell = np.clip(((points[:1] + 1.0) * 512).astype(np.int64), 0, 1023)[0]
    decoded = [sum(((int(morton_code(points[:1])[0]) >> (3 * bit + 2 - axis)) & 1) << bit for bit in range(10)) for axis in range(3)]
    assert decoded == list(cell)


@pytest.mark.parametrize(("name", "sums_slivers_exactly"), [("shapes/airplane/psb_1173.obj", True), ("cc0/bob.obj", False)])
def test_long_slivers_are_summed_exactly(shared_data, name, sums_slivers_exactly):
    """CAD slivers defeat the hierarchy, so their part of w is summed exactly; a smooth scan's is not."""
    mesh = orient_faces(normalized(shared_data / name))
    points = sample_sdf_points(mesh, SamplingConfig(samples=30_000), np.random.default_rng(4))
    evaluate = _cheaper_winding_number(mesh, points, unsigned_distance(mesh, points))
    exact = evaluate.args[1]
    assert exact.any() == sums_slivers_exactly
    if sums_slivers_exactly:
        corners = mesh.vertices[mesh.faces]
        longest = np.linalg.norm(corners - np.roll(corners, 1, axis=1), axis=2).max(axis=1)
        if (~exact).any():
            assert longest[exact].min() > longest[~exact].max()
        np.testing.assert_allclose(evaluate(points[:3000]), exact_winding_number(mesh.vertices, mesh.faces, points[:3000]), atol=0.02)
