"""Shared fixtures: the repository's shipped meshes, the read-only ../shared/data, and a four-shape dataset."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import trimesh

from sdfrender.cli import main
from sdfrender.data.dataset_layout import DatasetLayout
from sdfrender_model.samples import ShapeSamples
from tests.paths import SHARED_DATA, SHIPPED_MESHES


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.skip(f"needs the development meshes at {SHARED_DATA} (present in CI, absent in a user's clone)")
    return SHARED_DATA


@pytest.fixture(scope="session")
def shipped_meshes() -> Path:
    return SHIPPED_MESHES


def pytest_addoption(parser):
    parser.addoption("--update-references", action="store_true",
                     help="regenerate the visual regression references in tests/references/ and print what changed")


@pytest.fixture(scope="session")
def four_shapes(shipped_meshes, tmp_path_factory):
    """A dataset of Spot, Bob, a capsule and a box, 20k samples each."""
    root = tmp_path_factory.mktemp("four")
    meshes = root / "in" / "demo"
    meshes.mkdir(parents=True)
    for name in ("spot", "bob"):
        shutil.copy(shipped_meshes / "cc0" / f"{name}.obj", meshes / f"{name}.obj")
    trimesh.creation.capsule(height=1.0, radius=0.4).export(meshes / "capsule.obj")
    trimesh.creation.box(extents=(1.0, 0.6, 0.3)).export(meshes / "box.obj")
    args = ["prepare", str(meshes), "--out", str(root / "data"), "--samples", "20000", "--surface-samples", "1000",
            "--test-fraction", "0", "--quiet"]
    assert main(args) == 0
    layout = DatasetLayout(root / "data")
    ids = layout.split_shapes("train")
    return ShapeSamples.load(ids, [layout.samples(i) for i in ids]), layout
