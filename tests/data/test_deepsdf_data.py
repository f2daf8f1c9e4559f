"""``prepare --deepsdf-data``: a DeepSDF data folder's normalization, SDF samples and surface points become
the dataset's ground truth, the meshes normalized with the peer's offset and scale."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import trimesh

from sdfrender.cli import main
from sdfrender.data.dataset_layout import DatasetLayout
from sdfrender.data.mesh_loading import load_mesh
from sdfrender.data.normalization import Normalization
from sdfrender_model.samples import read_samples


def write_deepsdf_ply(path, points: np.ndarray) -> None:
    """Points as DeepSDF's SampleVisibleMeshSurface writes them: ASCII, with a face per three points."""
    path.parent.mkdir(parents=True, exist_ok=True)
    faces = len(points) // 3
    lines = ["ply", "format ascii 1.0", f"element vertex {len(points)}", "property float x", "property float y",
             "property float z", f"element face {faces}", "property list uchar int vertex_index", "end_header"]
    lines += [f"{x} {y} {z}" for x, y, z in points] + [f"3 {3 * i} {3 * i + 1} {3 * i + 2}" for i in range(faces)]
    path.write_text("\n".join(lines) + "\n")


@pytest.fixture
def deepsdf_folder(shipped_meshes, tmp_path):
    """Spot and Bob as a DeepSDF data folder (dataset key ``ShapeNetV2``) with a scale 0.9 times
    sdfrender's own, so the test can tell whose normalization the dataset holds."""
    meshes = tmp_path / "meshes" / "cc0"
    meshes.mkdir(parents=True)
    root = tmp_path / "deepsdf"
    rng = np.random.default_rng(0)
    expected = {}
    for name in ("spot", "bob"):
        shutil.copy(shipped_meshes / "cc0" / f"{name}.obj", meshes / f"{name}.obj")
        vertices = load_mesh(meshes / f"{name}.obj").vertices
        own = Normalization.fit(vertices)
        offset, scale = own.offset.astype(np.float32), np.array([own.scale * 0.9], np.float32)
        (root / "NormalizationParameters" / "ShapeNetV2" / "cc0").mkdir(parents=True, exist_ok=True)
        np.savez(root / "NormalizationParameters" / "ShapeNetV2" / "cc0" / f"{name}.npz", offset=offset, scale=scale)
        pos = np.c_[rng.uniform(-1, 1, (300, 3)), rng.uniform(0, 0.1, 300)].astype(np.float32)
        neg = np.c_[rng.uniform(-1, 1, (200, 3)), rng.uniform(-0.1, 0, 200)].astype(np.float32)
        (root / "SdfSamples" / "ShapeNetV2" / "cc0").mkdir(parents=True, exist_ok=True)
        np.savez(root / "SdfSamples" / "ShapeNetV2" / "cc0" / f"{name}.npz", pos=pos, neg=neg)
        mesh = load_mesh(meshes / f"{name}.obj")
        surface = trimesh.sample.sample_surface(trimesh.Trimesh(mesh.vertices, mesh.faces, process=False), 300, seed=1)[0]
        write_deepsdf_ply(root / "SurfaceSamples" / "ShapeNetV2" / "cc0" / f"{name}.ply", surface)
        expected[f"cc0/{name}"] = (offset, scale, pos, neg, surface)
    split = tmp_path / "cc0_train.json"
    split.write_text(json.dumps({"ShapeNetV2": {"cc0": ["spot", "bob"]}}))
    return meshes, root, split, expected


def test_a_deepsdf_data_folder_is_the_datasets_ground_truth(deepsdf_folder, tmp_path):
    meshes, root, split, expected = deepsdf_folder
    out = tmp_path / "data"
    assert main(["prepare", str(meshes), "--out", str(out), "--split-file", str(split), "--deepsdf-data", str(root),
                 "--quiet"]) == 0
    layout = DatasetLayout(out)
    assert layout.split_shapes("cc0_train") == ["cc0/bob", "cc0/spot"]
    for shape_id, (offset, scale, pos, neg, surface) in expected.items():
        with np.load(layout.normalization(shape_id)) as saved:
            assert np.allclose(saved["offset"], offset) and np.isclose(float(saved["scale"]), scale[0])
        ours_pos, ours_neg = read_samples(layout.samples(shape_id))
        assert np.array_equal(ours_pos, pos) and np.array_equal(ours_neg, neg)  # the peer's samples, as they are
        normalization = Normalization(offset.astype(np.float64), float(scale[0]))
        with np.load(layout.surface(shape_id)) as saved:
            saved_points, normals = saved["points"], saved["normals"]
        assert np.allclose(saved_points, normalization.apply(surface), atol=1e-6)
        assert np.allclose(np.linalg.norm(normals, axis=1), 1, atol=1e-5)
        original = load_mesh(meshes / f"{shape_id.split('/')[1]}.obj").vertices
        mesh = load_mesh(layout.mesh(shape_id))
        # each point's normal is that of its nearest triangle of the dataset's (outward-oriented) mesh
        _, _, triangles = trimesh.proximity.closest_point(trimesh.Trimesh(mesh.vertices, mesh.faces, process=False), saved_points)
        face_normals = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False).face_normals[triangles]
        agreement = np.sum(face_normals * normals, axis=1)
        assert np.mean(agreement > 0.99) > 0.95 and np.mean(agreement > 0) > 0.99  # near edges either face may be nearest
        assert np.allclose(mesh.vertices, normalization.apply(original), atol=1e-5)  # normalized the peer's way
        assert np.linalg.norm(mesh.vertices, axis=1).max() == pytest.approx(0.9 / 1.03, rel=1e-4)


def test_missing_or_bad_deepsdf_files_fail_their_shape_by_name(deepsdf_folder, tmp_path, capsys):
    meshes, root, split, _ = deepsdf_folder
    (root / "SdfSamples" / "ShapeNetV2" / "cc0" / "bob.npz").unlink()
    np.savez(root / "NormalizationParameters" / "ShapeNetV2" / "cc0" / "spot.npz", offset=np.zeros(2), scale=np.ones(1))
    out = tmp_path / "data"
    assert main(["prepare", str(meshes), "--out", str(out), "--split-file", str(split), "--deepsdf-data", str(root),
                 "--quiet"]) == 1
    err = capsys.readouterr().err
    assert "SdfSamples/ShapeNetV2/cc0/bob.npz" in err and "NormalizationParameters/ShapeNetV2/cc0/spot.npz" in err
    assert not any((out / "samples").rglob("*.npz"))  # a failed shape leaves none of its files


def test_deepsdf_data_needs_split_files(deepsdf_folder, tmp_path, capsys):
    meshes, root, _, _ = deepsdf_folder
    assert main(["prepare", str(meshes), "--out", str(tmp_path / "data"), "--deepsdf-data", str(root), "--quiet"]) == 2
    assert "needs --split-file" in capsys.readouterr().err and not (tmp_path / "data").exists()
