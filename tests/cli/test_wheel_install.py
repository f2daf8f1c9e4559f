"""A non-editable install works: the wheel, installed into a fresh venv, runs from outside the checkout.

The wheel is built and installed without dependencies; the fresh venv reads those (torch, drjit,
mitsuba, ...) from the test's own environment through a ``.pth`` line, which adds that folder to the
path without running its ``.pth`` files, so the checkout's editable install stays out of it.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

from tests.paths import REPO


@pytest.fixture(scope="module")
def installed_wheel(tmp_path_factory) -> Path:
    """The ``bin`` folder of a fresh venv with sdfrender installed from its wheel."""
    root = tmp_path_factory.mktemp("wheel")
    source = root / "source"  # built from a copy, so the build leaves nothing in the checkout
    source.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(REPO / name, source / name)
    for name in ("sdfrender", "model", "scenes"):
        shutil.copytree(REPO / name, source / name, ignore=shutil.ignore_patterns("__pycache__"))
    wheels = root / "wheels"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(wheels), str(source)],
                   check=True, cwd=root)
    venv = root / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    python = venv / "bin" / "python"
    target = Path(subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                                 check=True, capture_output=True, text=True).stdout.strip())
    (target / "test_dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    wheel, = wheels.glob("sdfrender-*.whl")
    subprocess.run([str(python), "-m", "pip", "install", "-q", "--no-deps", "--no-index", str(wheel)], check=True)
    return venv / "bin"


def run_outside(bin_folder: Path, cwd: Path, *arguments: str) -> subprocess.CompletedProcess:
    environment = {key: value for key, value in os.environ.items() if key not in ("PYTHONPATH", "VIRTUAL_ENV")}
    return subprocess.run([str(bin_folder / "sdfrender"), *arguments], cwd=cwd, env=environment, capture_output=True,
                          text=True, timeout=600)


def test_the_wheel_carries_the_scenes_and_renders_a_shipped_mesh_outside_the_checkout(installed_wheel, tmp_path):
    python = installed_wheel / "python"
    where = subprocess.run([str(python), "-c", "import sdfrender, sdfrender_model, sdfrender_scenes; "
                            "print(sdfrender.__file__, sdfrender_model.__file__, sdfrender_scenes.__file__)"],
                           cwd=tmp_path, check=True, capture_output=True, text=True).stdout.split()
    assert all(not Path(path).is_relative_to(REPO) for path in where), where  # not the checkout's files
    scenes = Path(where[2]).parent
    assert (scenes / "rigs" / "turntable.json").is_file() and (scenes / "default" / "checkpoints" / "latest.pt").is_file()
    spot = scenes / "meshes" / "cc0" / "spot.obj"

    doctor = run_outside(installed_wheel, tmp_path, "doctor")
    assert doctor.returncode == 0, doctor.stdout + doctor.stderr
    rendered = run_outside(installed_wheel, tmp_path, "render", "--mesh", str(spot), "--frames", "2", "--resolution", "32",
                           "--quiet", "--out", "spot")
    assert rendered.returncode == 0, rendered.stdout + rendered.stderr
    record = json.loads((tmp_path / "spot" / "render.json").read_text())
    assert [frame["gt_pixels_hit"] > 0 for frame in record["frames"]] == [True, True]  # the mesh is in view
    assert sorted(path.parent.name for path in (tmp_path / "spot" / "frames").glob("*/gt_depth.exr")) == ["000", "001"]


def test_a_user_module_named_model_is_not_shadowed(installed_wheel, tmp_path):
    (tmp_path / "model.py").write_text("WHO = 'the user'\n")
    probe = ("import model, sdfrender.experiment.shipped_default as default, sdfrender_model.field; "
             "print(model.WHO, default.SHIPPED_EXPERIMENT.is_dir())")
    output = subprocess.run([str(installed_wheel / "python"), "-c", probe], cwd=tmp_path, check=True,
                            capture_output=True, text=True).stdout.split()
    assert output == ["the", "user", "True"]


@pytest.mark.slow
def test_the_demo_runs_from_the_wheel_outside_the_checkout(installed_wheel, tmp_path):
    demo = run_outside(installed_wheel, tmp_path, "demo", "--out", "demo", "--quiet")
    assert demo.returncode == 0, demo.stdout + demo.stderr
    metrics = json.loads((tmp_path / "demo" / "experiment" / "eval" / "train" / "learned" / "metrics.json").read_text())
    assert metrics["shapes_failed"] == 0 and metrics["shapes_ok"] == 7
