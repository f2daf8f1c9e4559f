"""Mesh metrics against closed forms: identical sets, parallel planes, concentric spheres."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from sdfrender.cli import main
from sdfrender.eval.mesh_metrics import METRIC_NAMES, mesh_metrics


def plane(shift: float = 0.0, count: int = 100):
    u, v = np.meshgrid(np.linspace(-0.5, 0.5, count), np.linspace(-0.5, 0.5, count))
    points = np.stack([u.ravel(), v.ravel(), np.full(u.size, shift)], axis=1)
    return points, np.tile([0.0, 0.0, 1.0], (len(points), 1))


def sphere(radius: float, count: int = 30000):
    directions = np.random.default_rng(0).normal(size=(count, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    return radius * directions, directions


def test_identical_point_sets_are_perfect():
    points, normals = sphere(0.5)
    metrics = mesh_metrics(points, normals, points, normals)
    assert set(metrics) == set(METRIC_NAMES)
    assert metrics["chamfer_deepsdf"] == 0 and metrics["chamfer_l1"] == 0
    assert metrics["normal_consistency"] == pytest.approx(1) and metrics["fscore@0.01"] == 1


@pytest.mark.parametrize("shift", [0.004, 0.015])
def test_parallel_planes(shift):
    a, na = plane(shift)
    b, nb = plane()
    metrics = mesh_metrics(a, na, b, nb)
    assert metrics["chamfer_deepsdf"] == pytest.approx(1000 * 2 * shift**2)  # a sum of both directions, x1000
    assert metrics["chamfer_l1"] == pytest.approx(shift)
    assert metrics["normal_consistency"] == pytest.approx(1)
    assert metrics["fscore@0.01"] == (1.0 if shift < 0.01 else 0.0)
    assert metrics["fscore@0.02"] == 1.0


def test_concentric_spheres():
    inner, normals = sphere(0.5)
    outer = inner * (0.503 / 0.5)
    metrics = mesh_metrics(outer, normals, inner, normals)
    assert metrics["chamfer_deepsdf"] == pytest.approx(1000 * 2 * 0.003**2, rel=1e-6)
    assert metrics["chamfer_l1"] == pytest.approx(0.003, rel=1e-6)


def test_normals_count_without_orientation_and_penalise_tilt():
    a, na = plane(0.001)
    b, nb = plane()
    assert mesh_metrics(a, -na, b, nb)["normal_consistency"] == pytest.approx(1)
    tilted = np.tile([0.0, np.sin(0.5), np.cos(0.5)], (len(a), 1))
    assert mesh_metrics(a, tilted, b, nb)["normal_consistency"] == pytest.approx(np.cos(0.5))


def test_precision_and_recall_combine_as_a_harmonic_mean():
    b, nb = plane()
    half = b[:, 1] <= 0
    a, na = b[half], nb[half]  # the prediction is half the truth: precision 1
    edge = a[:, 1].max()
    recall = np.mean(b[:, 1] - edge < 0.01)  # truth points beyond the edge are (v - edge) away
    assert mesh_metrics(a, na, b, nb)["fscore@0.01"] == pytest.approx(2 * recall / (1 + recall))


def test_metrics_command_scores_in_the_ground_truths_frame(tmp_path, capsys):
    truth, larger = tmp_path / "sphere.ply", tmp_path / "larger.ply"
    trimesh.creation.icosphere(subdivisions=5, radius=2.0).export(truth)
    trimesh.creation.icosphere(subdivisions=5, radius=2.2).export(larger)
    assert main(["metrics", str(larger), str(truth), "--points", "20000"]) == 0
    report = json.loads(capsys.readouterr().out)
    # In the GT's unit-sphere frame the radii are 1/1.03 and 1.1/1.03: 0.097 apart.
    assert report["metrics"]["chamfer_l1"] == pytest.approx(0.1 / 1.03, abs=0.004)
    assert report["metrics"]["normal_consistency"] > 0.99 and report["metrics"]["fscore@0.02"] == 0
    assert "x1000" in report["conventions"]["chamfer_deepsdf"]
    assert main(["metrics", str(tmp_path / "missing.obj"), str(truth)]) == 2
