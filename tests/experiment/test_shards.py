"""Reconstruct and evaluate split across processes: --shard I/N with merge, and torchrun, equal one process."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
import trimesh

from sdfrender.cli import main
from sdfrender.experiment.layout import EvaluationLayout, ReconstructionLayout
from sdfrender.utils.folder_lock import shared_folder

FAST = ["--iterations", "30", "--resolution", "32", "--quiet", "--split", "train"]
TIMINGS = ("fit_seconds", "mesh_seconds")


@pytest.fixture(scope="module")
def small_rig(tmp_path_factory):
    """Two 24-pixel views: image metrics at a fraction of the evaluation rig's cost."""
    path = tmp_path_factory.mktemp("rig") / "small.json"
    path.write_text(json.dumps({"frames": 2, "elevation_deg": [30, -15], "distance": 3.0, "fov_deg": 40, "resolution": 24}))
    return str(path)


def records_without_timings(layout: ReconstructionLayout) -> dict:
    """reconstruct.json's records of each shape, seconds left out (they differ run to run)."""
    shapes = json.loads(layout.manifest.read_text())["shapes"]
    return {shape_id: {key: value for key, value in record.items() if key not in TIMINGS} for shape_id, record in shapes.items()}


def metrics_of(experiment, input) -> dict:
    report = json.loads(EvaluationLayout(experiment, "train", input).metrics.read_text())
    assert report.pop("input") == input
    return report


def assert_same_numbers(got, expected, relative=0.0):
    """Equal JSON documents, numbers within ``relative`` of each other (0: exactly)."""
    if isinstance(expected, dict):
        assert isinstance(got, dict) and set(got) == set(expected), (sorted(got), sorted(expected))
        for key in expected:
            assert_same_numbers(got[key], expected[key], relative)
    elif isinstance(expected, list):
        assert isinstance(got, list) and len(got) == len(expected)
        for a, b in zip(got, expected):
            assert_same_numbers(a, b, relative)
    elif isinstance(expected, float):
        assert got == pytest.approx(expected, rel=relative, abs=relative * 1e-3)
    else:
        assert got == expected


def test_two_shards_merged_equal_one_run(trained, capsys):
    experiment, samples = trained
    assert main(["reconstruct", str(experiment), *FAST, "--tag", "whole"]) == 0
    whole, sharded = (ReconstructionLayout(experiment, "train", f"sdf-{name}") for name in ("whole", "sharded"))
    assert main(["reconstruct", str(experiment), *FAST, "--tag", "sharded", "--shard", "0/2"]) == 0
    assert f"once every shard of 2 has ended: sdfrender merge {experiment} --split train" in capsys.readouterr().out
    assert not sharded.manifest.is_file()  # the shard's records wait in its shard folder for the merge
    shard_records = json.loads((sharded.root / "shards" / "0-of-2" / "reconstruct.json").read_text())["shapes"]
    assert sorted(shard_records) == samples.shape_ids[0::2]
    assert main(["reconstruct", str(experiment), *FAST, "--tag", "sharded", "--shard", "1/2"]) == 0
    assert main(["merge", str(experiment), "--split", "train"]) == 0
    assert not (sharded.root / "shards").exists()
    merged = records_without_timings(sharded)
    assert merged == records_without_timings(whole) and sorted(merged) == samples.shape_ids
    for shape_id in samples.shape_ids:  # one process, the same threads: the same meshes
        np.testing.assert_array_equal(trimesh.load(sharded.mesh(shape_id)).vertices, trimesh.load(whole.mesh(shape_id)).vertices)

    stamp = sharded.mesh(samples.shape_ids[0]).stat().st_mtime_ns
    assert main(["reconstruct", str(experiment), *FAST, "--tag", "sharded", "--shard", "0/3"]) == 0  # merged shapes are done
    assert sharded.mesh(samples.shape_ids[0]).stat().st_mtime_ns == stamp

    # mesh metrics here; test_torchrun_of_two_processes_equals_one merges image metrics too
    assert main(["evaluate", str(experiment), "--split", "train", "--input", "sdf-whole", "--no-images", "--quiet"]) == 0
    for shard in ("0/2", "1/2"):
        assert main(["evaluate", str(experiment), "--split", "train", "--input", "sdf-sharded", "--no-images",
                     "--shard", shard, "--quiet"]) == 0
    assert not EvaluationLayout(experiment, "train", "sdf-sharded").metrics.is_file()
    assert main(["merge", str(experiment), "--split", "train", "--input", "sdf-sharded"]) == 0
    expected = metrics_of(experiment, "sdf-whole")
    assert expected["shapes_ok"] == 4
    assert_same_numbers(metrics_of(experiment, "sdf-sharded"), expected)
    tables = [EvaluationLayout(experiment, "train", name).table.read_text() for name in ("sdf-whole", "sdf-sharded")]
    assert tables[0] == tables[1]
    assert EvaluationLayout(experiment, "train", "sdf-sharded").report.is_file()


def test_a_running_shard_holds_off_a_merge_and_a_whole_run(trained, capsys):
    experiment, samples = trained
    assert main(["reconstruct", str(experiment), *FAST, "--tag", "busy", "--shard", "0/2"]) == 0
    layout = ReconstructionLayout(experiment, "train", "sdf-busy")
    with shared_folder(layout.root, "reconstruct --shard 1/2"):  # the other shard, still running
        assert main(["merge", str(experiment), "--split", "train", "--input", "sdf-busy"]) == 2
        assert "another sdfrender reconstruct --shard 1/2" in capsys.readouterr().err
        assert main(["reconstruct", str(experiment), *FAST, "--tag", "busy"]) == 2
        assert main(["reconstruct", str(experiment), *FAST, "--tag", "busy", "--shard", "1/2"]) == 0  # shards run side by side
    assert main(["merge", str(experiment), "--split", "train", "--input", "sdf-busy"]) == 0
    assert sorted(json.loads(layout.manifest.read_text())["shapes"]) == samples.shape_ids

    assert main(["evaluate", str(experiment), "--split", "train", "--input", "sdf-busy", "--no-images", "--shard", "1/2",
                 "--quiet"]) == 0
    capsys.readouterr()
    assert main(["merge", str(experiment), "--split", "train", "--input", "sdf-busy"]) == 2  # shard 0/2 never ran
    error = capsys.readouterr().err
    assert "its shards scored 2 of the 4 reconstructed shapes" in error and samples.shape_ids[0] in error
    assert not EvaluationLayout(experiment, "train", "sdf-busy").metrics.is_file()
    assert main(["evaluate", str(experiment), "--split", "train", "--input", "sdf-busy", "--no-images", "--quiet"]) == 0
    assert not (EvaluationLayout(experiment, "train", "sdf-busy").root / "shards").exists()  # the whole run supersedes them


@pytest.mark.parametrize("shard", ["2/2", "0/0", "1", "a/2", "-1/2", "0/2/3"])
def test_a_bad_shard_is_refused_in_one_line(trained, shard, capsys):
    experiment, _ = trained
    assert main(["reconstruct", str(experiment), *FAST, "--tag", "bad", f"--shard={shard}"]) == 2
    error = capsys.readouterr().err.strip()
    assert len(error.splitlines()) == 1 and "--shard" in error and "0 <= I < N" in error
    assert not ReconstructionLayout(experiment, "train", "sdf-bad").root.exists()


def test_merge_without_shards_says_so(trained, capsys):
    experiment, _ = trained
    assert main(["merge", str(experiment), "--split", "train", "--input", "points"]) == 2
    assert "no shards of split 'train' from input 'points' to merge" in capsys.readouterr().err


def torchrun(*arguments, processes=2, nodes=1, node_rank=0, port=None):
    """``torchrun ... -m sdfrender ARGUMENTS`` on this machine, started (not waited for)."""
    launch = [sys.executable, "-m", "torch.distributed.run", f"--nproc-per-node={processes}"]
    launch += [f"--nnodes={nodes}", f"--node-rank={node_rank}", "--master-addr=127.0.0.1", f"--master-port={port}"] \
        if nodes > 1 else ["--standalone"]
    return subprocess.Popen([*launch, "-m", "sdfrender", *arguments], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})


def finished(process, timeout=300) -> str:
    output, _ = process.communicate(timeout=timeout)
    assert process.returncode == 0, output
    return output


def test_torchrun_of_two_processes_equals_one(trained, small_rig):
    experiment, samples = trained
    if not ReconstructionLayout(experiment, "train", "sdf-whole").manifest.is_file():
        assert main(["reconstruct", str(experiment), *FAST, "--tag", "whole"]) == 0
    assert main(["evaluate", str(experiment), "--split", "train", "--input", "sdf-whole", "--rig", small_rig, "--quiet"]) == 0
    finished(torchrun("reconstruct", str(experiment), *FAST, "--tag", "ranks"))
    layout = ReconstructionLayout(experiment, "train", "sdf-ranks")
    assert not (layout.root / "shards").exists()  # rank 0 merged
    ranks, whole = records_without_timings(layout), records_without_timings(ReconstructionLayout(experiment, "train", "sdf-whole"))
    assert sorted(ranks) == samples.shape_ids
    # one thread per process instead of two: equal up to the order of float sums
    assert_same_numbers({shape_id: record["fit_losses"] for shape_id, record in ranks.items()},
                        {shape_id: record["fit_losses"] for shape_id, record in whole.items()}, relative=1e-4)
    output = finished(torchrun("evaluate", str(experiment), "--split", "train", "--input", "sdf-ranks", "--rig", small_rig, "--quiet"))
    assert "4 shapes of split 'train' from sdf-ranks scored, 0 failed" in output
    report, expected = metrics_of(experiment, "sdf-ranks"), metrics_of(experiment, "sdf-whole")
    assert report["images"] == expected["images"] and expected["images"]["rig"] == small_rig
    for shape_id, entry in expected["shapes"].items():
        for name, value in entry.items():
            if isinstance(value, float):
                assert report["shapes"][shape_id][name] == pytest.approx(value, rel=0.02, abs=1e-3), (shape_id, name)


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@pytest.mark.slow
def test_torchrun_over_two_nodes_on_one_machine(trained):
    experiment, samples = trained
    port = free_port()
    nodes = [torchrun("reconstruct", str(experiment), *FAST, "--input", "learned", "--tag", "nodes", processes=1, nodes=2,
                      node_rank=rank, port=port) for rank in (0, 1)]
    outputs = [finished(node) for node in nodes]
    assert "reconstructed 4 shapes of split 'train' from learned-nodes, 0 failed" in outputs[0]
    layout = ReconstructionLayout(experiment, "train", "learned-nodes")
    assert sorted(json.loads(layout.manifest.read_text())["shapes"]) == samples.shape_ids


@pytest.mark.slow
def test_a_rank_killed_mid_run_leaves_its_finished_shapes_and_a_rerun_does_the_rest(trained):
    experiment, samples = trained
    slow = [*FAST, "--iterations", "400", "--tag", "killed"]
    layout = ReconstructionLayout(experiment, "train", "sdf-killed")
    run = torchrun("reconstruct", str(experiment), *slow)
    records = layout.root / "shards" / "1-of-2" / "reconstruct.json"
    deadline = time.monotonic() + 240
    while not records.is_file() and time.monotonic() < deadline:  # rank 1 has finished a shape
        time.sleep(0.2)
    assert records.is_file(), run.communicate()[0]
    holder = (layout.root / "shards" / "1-of-2" / ".sdfrender.lock").read_text()
    os.kill(int(holder.split("pid ")[1].rstrip(")\n")), signal.SIGKILL)
    run.communicate(timeout=120)
    assert run.returncode != 0  # torchrun stops the other rank and fails
    done = json.loads(records.read_text())["shapes"]
    assert done and all(record["status"] == "ok" for record in done.values())
    stamps = {shape_id: layout.mesh(shape_id).stat().st_mtime_ns for shape_id in done}

    finished(torchrun("reconstruct", str(experiment), *slow))
    manifest = json.loads(layout.manifest.read_text())["shapes"]
    assert sorted(manifest) == samples.shape_ids and all(record["status"] == "ok" for record in manifest.values())
    assert {shape_id: layout.mesh(shape_id).stat().st_mtime_ns for shape_id in done} == stamps  # not fitted again
    assert sorted(path.stem for path in layout.root.glob("codes/*/*.pt")) == sorted(s.split("/")[1] for s in samples.shape_ids)
