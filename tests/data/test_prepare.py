"""`sdfrender prepare` end to end: the dataset contract, bad input, resume, ShapeNet trees, splits."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import trimesh

from sdfrender.cli import main
from sdfrender.data.dataset_layout import DatasetLayout
from sdfrender.data.mesh_loading import TriangleMesh
from sdfrender.data.normalization import DEEPSDF_MARGIN
from sdfrender.data.sdf_samples import SamplingConfig, sample_sdf_points
from sdfrender.data.signed_distance import unsigned_distance
from tests.bad_meshes import BAD_MESHES, write_bad_meshes
from tests.geometry import icosphere

SMALL = ["--samples", "20000", "--surface-samples", "2000", "--quiet"]
SHAPES = ["cc0/bob", "cc0/spot"]


def prepare(*args) -> int:
    return main(["prepare", *map(str, args), *SMALL])


@pytest.fixture(scope="module")
def dataset(shipped_meshes, tmp_path_factory):
    out = tmp_path_factory.mktemp("dataset")
    assert prepare(shipped_meshes, "--out", out, "--workers", "2") == 0
    return DatasetLayout(out)


def test_dataset_follows_the_deepsdf_contract(dataset, shipped_meshes):
    for shape_id in SHAPES:
        samples = np.load(dataset.samples(shape_id))
        assert samples["pos"].dtype == np.float32 and samples["pos"].shape[1] == 4
        assert (samples["pos"][:, 3] > 0).all() and (samples["neg"][:, 3] <= 0).all()
        assert len(samples["pos"]) + len(samples["neg"]) == 20000
        surface = np.load(dataset.surface(shape_id))
        assert surface["points"].shape == surface["normals"].shape == (2000, 3)
        np.testing.assert_allclose(np.linalg.norm(surface["normals"], axis=1), 1, atol=1e-5)

        normalization = np.load(dataset.normalization(shape_id))
        original = trimesh.load(shipped_meshes / f"{shape_id}.obj", force="mesh", process=False).vertices
        moved = (original + normalization["offset"]) * normalization["scale"]
        assert np.linalg.norm(moved, axis=1).max() == pytest.approx(1 / DEEPSDF_MARGIN, rel=1e-9)
        np.testing.assert_allclose(0.5 * (moved.min(0) + moved.max(0)), 0, atol=1e-12)

        mesh = trimesh.load(dataset.mesh(shape_id), process=False)
        assert mesh.is_watertight
        assert np.abs(mesh.vertices).max() <= 1 / DEEPSDF_MARGIN + 1e-6
        on_surface = unsigned_distance(TriangleMesh(np.asarray(mesh.vertices), np.asarray(mesh.faces, np.int64)), surface["points"])
        assert on_surface.max() < 1e-5


def test_manifest_and_splits(dataset):
    manifest = json.loads(dataset.manifest.read_text())
    assert manifest["settings"]["sampling"]["samples"] == 20000
    for shape_id in SHAPES:
        record = manifest["shapes"][shape_id]
        assert record["status"] == "ok" and record["watertight"] and record["pos"] + record["neg"] == 20000
        assert record["seconds"]["total"] > 0
    train = json.loads(dataset.split("train").read_text())
    test = json.loads(dataset.split("test").read_text())
    name = dataset.root.name
    assert sorted(train[name]["cc0"] + test[name]["cc0"]) == ["bob", "spot"] and len(test[name]["cc0"]) == 1


def test_perturbations_use_variances_not_standard_deviations():
    sphere = icosphere(0.5, subdivisions=5)
    config = SamplingConfig(samples=40000, near_fraction=1.0)
    points = sample_sdf_points(sphere, config, np.random.default_rng(0))
    radial = np.linalg.norm(points, axis=1) - 0.5
    for group, variance in zip(np.split(radial, 2), config.variances):
        assert np.std(group) == pytest.approx(np.sqrt(variance), rel=0.05)


def test_uniform_samples_fill_the_unit_cube():
    config = SamplingConfig(samples=10000)
    points = sample_sdf_points(icosphere(0.5), config, np.random.default_rng(0))
    uniform = points[int(round(config.samples * config.near_fraction)):]
    assert len(uniform) == 600 and np.abs(uniform).max() <= 1 and np.abs(uniform).max() > 0.95


def test_results_do_not_depend_on_worker_count(dataset, shipped_meshes, tmp_path):
    assert prepare(shipped_meshes, "--out", tmp_path, "--workers", "1") == 0
    for shape_id in SHAPES:
        np.testing.assert_array_equal(np.load(dataset.samples(shape_id))["neg"], np.load(DatasetLayout(tmp_path).samples(shape_id))["neg"])


def test_bad_meshes_fail_alone_with_one_line_each(shipped_meshes, tmp_path, capsys):
    sources = tmp_path / "in"
    write_bad_meshes(sources / "broken")
    shutil.copy(shipped_meshes / "cc0" / "spot.obj", sources / "broken" / "spot.obj")
    out = tmp_path / "out"
    code = prepare(sources, tmp_path / "missing_folder", "--out", out)
    err = capsys.readouterr().err
    assert code == 1
    supported = [name for name in BAD_MESHES if not name.endswith(".xyz")]
    for name in supported:
        assert any(line.startswith("error:") and f"broken/{name}:" in line for line in err.splitlines()), name
    assert "missing_folder: no such file or folder" in err
    layout = DatasetLayout(out)
    assert layout.samples("broken/spot").is_file()
    written = {path.stem for path in out.rglob("*.npz")}
    assert written == {"spot"}, "a failed mesh left output behind"
    manifest = json.loads(layout.manifest.read_text())
    assert {shape_id for shape_id, r in manifest["shapes"].items() if r["status"] == "failed"} == {
        f"broken/{name.rsplit('.', 1)[0]}" for name in supported
    }


def test_resume_redoes_only_unfinished_shapes(shipped_meshes, tmp_path, capsys):
    out = tmp_path / "data"
    assert prepare(shipped_meshes, "--out", out) == 0
    layout = DatasetLayout(out)
    layout.samples("cc0/spot").unlink()  # as if killed between writes
    stale = layout.surface("cc0/spot").with_name("spot.tmp-999.npz")
    stale.write_bytes(b"half written")
    before = layout.samples("cc0/bob").stat().st_mtime_ns
    capsys.readouterr()
    assert prepare(shipped_meshes, "--out", out) == 0
    assert "prepared 1 shapes, 1 already done" in capsys.readouterr().out
    assert layout.samples("cc0/spot").is_file() and not stale.exists()
    assert layout.samples("cc0/bob").stat().st_mtime_ns == before


def test_unusable_llvm_backend_stops_before_any_work(shipped_meshes, tmp_path, capsys, monkeypatch):
    import sdfrender.utils.llvm_backend

    problem = "Dr.Jit loaded libLLVM 15, which aborts on fmaximum; install libllvm19"
    monkeypatch.setattr(sdfrender.utils.llvm_backend, "llvm_backend_problem", lambda: problem)
    out = tmp_path / "data"
    assert prepare(shipped_meshes, "--out", out) == 2
    assert capsys.readouterr().err.strip() == f"sdfrender prepare: error: {problem}"
    assert not out.exists()


def test_changed_settings_are_refused_unless_overwrite(shipped_meshes, tmp_path, capsys):
    out = tmp_path / "data"
    assert prepare(shipped_meshes, "--out", out) == 0
    assert main(["prepare", str(shipped_meshes), "--out", str(out), "--samples", "1000", "--quiet"]) == 2
    assert "prepared with other settings" in capsys.readouterr().err
    assert main(["prepare", str(shipped_meshes), "--out", str(out), "--samples", "1000", "--quiet", "--overwrite"]) == 0
    assert len(np.load(DatasetLayout(out).samples("cc0/spot"))["pos"]) < 1000


def test_killed_run_resumes_to_a_complete_dataset(shipped_meshes, tmp_path):
    sources = tmp_path / "in" / "cc0"
    sources.mkdir(parents=True)
    for index in range(6):
        shutil.copy(shipped_meshes / "cc0" / ("spot.obj" if index % 2 else "bob.obj"), sources / f"shape{index}.obj")
    out = tmp_path / "out"
    command = [sys.executable, "-m", "sdfrender", "prepare", str(sources), "--out", str(out), "--workers", "1", *SMALL]
    process = subprocess.Popen(command, start_new_session=True)
    manifest = DatasetLayout(out).manifest
    deadline = time.time() + 120
    while time.time() < deadline and not (manifest.exists() and '"ok"' in manifest.read_text()):
        time.sleep(0.05)
    os.killpg(process.pid, signal.SIGKILL)
    process.wait()
    done_before = json.loads(manifest.read_text())["shapes"]
    assert 0 < len(done_before) < 6, "the run was not interrupted half-way; make the shapes larger"
    result = subprocess.run(command, capture_output=True, text=True, check=True)
    assert f"{len(done_before)} already done, 0 failed" in result.stdout
    shapes = json.loads(manifest.read_text())["shapes"]
    assert len(shapes) == 6 and all(record["status"] == "ok" for record in shapes.values())
    assert not list(out.rglob("*.tmp-*"))


def test_shapenet_tree_maps_synsets_to_class_names(shipped_meshes, tmp_path):
    model = tmp_path / "ShapeNetCore.v2" / "02691156" / "1a04e3eab45ca15dd86060f189eb133" / "models"
    model.mkdir(parents=True)
    shutil.copy(shipped_meshes / "cc0" / "spot.obj", model / "model_normalized.obj")
    assert prepare(tmp_path / "ShapeNetCore.v2", "--out", tmp_path / "out") == 0
    assert DatasetLayout(tmp_path / "out").samples("airplane/1a04e3eab45ca15dd86060f189eb133").is_file()


def test_given_split_file_selects_shapes_and_is_kept(shipped_meshes, tmp_path):
    split = tmp_path / "cc0_train.json"
    split.write_text(json.dumps({"ShapeNetV2": {"cc0": ["bob"]}}))
    out = tmp_path / "out"
    assert prepare(shipped_meshes, "--out", out, "--split-file", split) == 0
    layout = DatasetLayout(out)
    assert layout.samples("cc0/bob").is_file() and not layout.samples("cc0/spot").exists()
    assert json.loads(layout.split("cc0_train").read_text()) == {"ShapeNetV2": {"cc0": ["bob"]}}
