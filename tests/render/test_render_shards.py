"""render and regress split across processes (--shard I/N) give what one process gives."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from sdfrender.cli import main
from sdfrender.experiment.shipped_default import SHIPPED_EXPERIMENT
from sdfrender.render.image_files import read_exr
from sdfrender_model.checkpoint import checkpoint_path, load_trained

# a frame's seconds and SDF evaluations are its share of the frames traced together, which a shard changes
SHARES = ("seconds_neural", "seconds_gt", "sdf_evaluations")


@pytest.fixture(scope="module")
def small_rig(tmp_path_factory):
    """Four 32-pixel views."""
    path = tmp_path_factory.mktemp("rig") / "small.json"
    path.write_text(json.dumps({"frames": 4, "elevation_deg": [25, -10], "distance": 3.0, "fov_deg": 40, "resolution": 32}))
    return str(path)


def frames_without_shares(out) -> list[dict]:
    report = json.loads((out / "render.json").read_text())
    assert report["complete"]
    return [{key: value for key, value in frame.items() if key not in SHARES} for frame in report["frames"]]


def test_shards_of_a_render_and_the_render_after_them_equal_one_render(small_rig, tmp_path, capsys):
    shape = ["render", "--shape", "cc0/spot", "--rig", small_rig, "--evaluator", "torch", "--quiet"]
    assert main([*shape, "--out", str(tmp_path / "whole")]) == 0
    sharded = tmp_path / "sharded"
    for shard in ("0/2", "1/2"):
        assert main([*shape, "--out", str(sharded), "--shard", shard]) == 0
    out = capsys.readouterr().out
    assert "rendered 2 frames of shard 1/2 of cc0/spot" in out and "without --shard renders what they left" in out
    assert not (sharded / "render.json").exists() and not (sharded / "turntable.gif").exists()
    stamps = {path: path.stat().st_mtime_ns for path in sharded.glob("frames/*/*.exr")}
    assert len(stamps) == 4 * 4  # neural and GT depth and normals of 4 frames
    assert main([*shape, "--out", str(sharded)]) == 0
    assert {path: path.stat().st_mtime_ns for path in sharded.glob("frames/*/*.exr")} == stamps  # nothing rendered again
    assert (sharded / "turntable.gif").is_file() and not (sharded / "shards").exists()
    # other frames traced together: the same images up to the order of float sums
    for got, expected in zip(frames_without_shares(sharded), frames_without_shares(tmp_path / "whole"), strict=True):
        assert set(got) == set(expected)
        for key, value in expected.items():
            assert got[key] == (pytest.approx(value, rel=1e-5) if isinstance(value, float) else value), (got["frame"], key)
    for frame in range(4):
        for name in ("neural_depth.exr", "neural_normal.exr"):
            for a, b in zip(read_exr(sharded / "frames" / f"{frame:03d}" / name).values(),
                            read_exr(tmp_path / "whole" / "frames" / f"{frame:03d}" / name).values()):
                np.testing.assert_allclose(a, b, atol=1e-5)


def test_regress_shards_merge_into_one_verdict(small_rig, tmp_path, capsys):
    experiment = tmp_path / "experiment"
    for relative in ("spec.json", "checkpoints/latest.pt"):
        (experiment / relative).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(SHIPPED_EXPERIMENT / relative, experiment / relative)
    command = ["regress", str(experiment), "--shapes", "cc0/spot", "cc0/bob", "--rig", small_rig, "--quiet"]
    assert main(command) == 0  # stores the references
    for shard in ("0/2", "1/2"):
        assert main([*command, "--shard", shard]) == 0
    assert "1 of 1 shapes (shard 1/2) render as their references" in capsys.readouterr().out
    assert main(["merge", str(experiment)]) == 0
    assert "2 of 2 shapes render as their references" in capsys.readouterr().out
    assert not (experiment / "regress" / "shards").exists()

    state = torch.load(checkpoint_path(experiment), weights_only=True)
    model, shape_ids, _ = load_trained(experiment)
    with torch.no_grad():
        model.codes.latent.weight[shape_ids.index("cc0/bob")] += 0.5  # bob's code moved
    state["model"] = model.state_dict()
    torch.save(state, checkpoint_path(experiment))
    statuses = [main([*command, "--shard", shard]) for shard in ("0/2", "1/2")]
    assert sorted(statuses) == [0, 1]  # the shard with bob exits 1
    capsys.readouterr()
    assert main(["merge", str(experiment)]) == 1
    out = capsys.readouterr().out
    assert "cc0/bob: CHANGED" in out and "cc0/spot: CHANGED" not in out and "1 of 2 shapes render as their references" in out
    assert (experiment / "regress" / "changes" / "cc0" / "bob" / "index.html").is_file()
