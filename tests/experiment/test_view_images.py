"""``reconstruct --input views --images DIR``: a user's own depth, normal and mask images as fitting targets."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from sdfrender.cli import main
from sdfrender.demo import install_shipped
from sdfrender.experiment.shipped_default import shipped_experiment
from sdfrender.experiment.view_fitting import mesh_views
from sdfrender.experiment.view_images import image_shapes, image_views
from sdfrender.render.backend import use_backend
from sdfrender.render.image_files import write_exr, write_png
from sdfrender.render.rigs import load_rig

SIZE, FRAMES = 24, 2


@pytest.fixture(scope="module")
def spot_views(shipped_meshes):
    """Mitsuba's images of the shipped Spot mesh over the first frames of the fitting rig at 24 px."""
    use_backend("cpu")
    mesh = shipped_meshes / "cc0" / "spot.obj"
    rig = load_rig("fitting").with_overrides(resolution=SIZE)
    return rig, mesh_views(mesh, "fitting", list(range(FRAMES)))(SIZE)


def write_images(folder, rig, views, cameras="rig", normals=True):
    """The views as a user's image folder: cameras.json (the whole rig, or the views' to_world matrices) and
    NNN_*.exr files of the first views."""
    folder.mkdir(parents=True, exist_ok=True)
    if cameras == "rig":
        (folder / "cameras.json").write_text(json.dumps({key: value for key, value in rig.to_dict().items() if key != "name"}))
    else:
        matrices = [rig.sensor_dict(frame)["to_world"].matrix.numpy().tolist() for frame in range(FRAMES)]
        (folder / "cameras.json").write_text(json.dumps({"views": [
            {"to_world": matrix, "fov_deg": rig.fov_deg, "width": SIZE, "height": SIZE} for matrix in matrices]}))
    for index, view in enumerate(views):
        write_exr(folder / f"{index:03d}_depth.exr", {"Z": view.depth.numpy().reshape(SIZE, SIZE)})
        if normals:
            write_exr(folder / f"{index:03d}_normal.exr", {"RGB": view.normals.numpy().reshape(SIZE, SIZE, 3)})
    return folder


@pytest.mark.parametrize("cameras", ["rig", "matrices"])
def test_images_and_cameras_give_the_targets_of_the_views_they_were_rendered_from(spot_views, tmp_path, cameras):
    rig, views = spot_views
    write_images(tmp_path / "images" / "cc0" / "spot", rig, views, cameras)
    assert image_shapes(tmp_path / "images") == ["cc0/spot"]
    read = image_views(tmp_path / "images", "cc0/spot", list(range(FRAMES)))(SIZE)
    assert len(read) == FRAMES
    for mine, theirs in zip(read, views):
        hit = theirs.depth > 0
        assert torch.equal(mine.depth > 0, hit)
        assert torch.allclose(mine.depth, theirs.depth, atol=1e-6)  # written as float32
        assert torch.allclose(mine.normals[hit], theirs.normals[hit], atol=1e-6)
        assert torch.allclose(mine.origins, theirs.origins, atol=1e-5) and torch.allclose(mine.directions, theirs.directions, atol=1e-5)
        assert mine.footprint == pytest.approx(rig.pixel_footprint())


def test_a_mask_sets_the_silhouette_and_views_without_normals_leave_the_normal_term_out(spot_views, tmp_path):
    rig, views = spot_views
    folder = write_images(tmp_path / "images" / "cc0" / "spot", rig, views, normals=False)
    depth = views[0].depth.numpy().reshape(SIZE, SIZE)
    mask = depth > 0
    mask[: SIZE // 2] = False  # the upper half is not the shape's
    write_png(folder / "000_mask.png", np.where(mask, 255, 0).astype(np.uint8)[..., None].repeat(3, axis=-1))
    first = image_views(tmp_path / "images", "cc0/spot", [0])(SIZE)[0]
    assert torch.equal(first.depth.reshape(SIZE, SIZE) > 0, torch.from_numpy(mask))
    assert torch.isnan(first.normals).all()


def test_users_images_are_fitted_and_meshed(spot_views, tmp_path):
    rig, views = spot_views
    images = tmp_path / "images"
    write_images(images / "cc0" / "spot", rig, views)
    shipped_experiment()
    experiment = tmp_path / "exp"
    install_shipped(experiment)
    assert main(["reconstruct", str(experiment), "--input", "views", "--images", str(images), "--views", "1",
                 "--schedule", "16:4", "--resolution", "32", "--split", "mine", "--quiet"]) == 0
    root = experiment / "reconstructions" / "mine" / "views"
    manifest = json.loads((root / "reconstruct.json").read_text())
    assert manifest["shapes"]["cc0/spot"]["status"] == "ok" and (root / "meshes" / "cc0" / "spot.ply").is_file()
    assert manifest["settings"]["fit"]["images"] == str(images.resolve())
    losses = torch.load(root / "codes" / "cc0" / "spot.pt", weights_only=True)["losses"]
    assert len(losses) == 4 and losses[-1] < losses[0]


def damage(folder, problem):
    """One of the problems a user's image folder can have, and the text its one-line error must hold."""
    depth = folder / "000_depth.exr"
    if problem == "no cameras":
        (folder / "cameras.json").unlink()
        return "no <class>/<id>/cameras.json found"
    if problem == "bad cameras":
        (folder / "cameras.json").write_text(json.dumps({"views": [{"to_world": [[1, 0], [0, 1]], "fov_deg": 40,
                                                                    "width": SIZE, "height": SIZE}]}))
        return "cameras.json: view 0: to_world must be a 4 x 4 matrix"
    if problem == "missing depth":
        depth.unlink()
        return "000_depth.exr: missing"
    if problem == "wrong size":
        write_exr(depth, {"Z": np.ones((SIZE, SIZE + 2), np.float32)})
        return f"000_depth.exr: {SIZE + 2} x {SIZE} pixels, but its camera has {SIZE} x {SIZE}"
    if problem == "NaN":
        write_exr(depth, {"Z": np.full((SIZE, SIZE), np.nan, np.float32)})
        return "000_depth.exr: NaN or infinite values"
    if problem == "empty":
        write_exr(depth, {"Z": np.zeros((SIZE, SIZE), np.float32)})
        return "000_depth.exr: empty silhouette"
    if problem == "not unit normals":
        write_exr(folder / "000_normal.exr", {"RGB": np.full((SIZE, SIZE, 3), 2.0, np.float32)})
        return "000_normal.exr: normals at covered pixels must be of unit length"
    if problem == "no EXR":
        depth.write_bytes(b"not an image")
        return "000_depth.exr: not a readable EXR"
    raise AssertionError(problem)


@pytest.mark.parametrize("problem", ["no cameras", "bad cameras", "missing depth", "wrong size", "NaN", "empty",
                                     "not unit normals", "no EXR"])
def test_bad_images_are_refused_in_one_line_before_any_output(spot_views, tmp_path, capsys, problem):
    rig, views = spot_views
    images = tmp_path / "images"
    expected = damage(write_images(images / "cc0" / "spot", rig, views), problem)
    experiment = tmp_path / "exp"
    install_shipped(experiment)
    assert main(["reconstruct", str(experiment), "--input", "views", "--images", str(images), "--views", str(FRAMES),
                 "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert expected in err and len(err.splitlines()) == 1, err
    assert not (experiment / "reconstructions").exists()
    shutil.rmtree(images)
