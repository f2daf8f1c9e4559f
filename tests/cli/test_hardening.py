"""Hardening: files from others never run code, nothing outside the output folder is touched, every bad
value is refused up front in one line with exit status 2, and one writer at a time per output folder."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

from sdfrender.cli import main
from sdfrender.data.mesh_loading import MeshError, load_mesh
from sdfrender.data.shape_ids import ShapeIdError, shape_path
from sdfrender.experiment.layout import record_dataset
from sdfrender.experiment.shipped_default import SHIPPED_EXPERIMENT
from sdfrender.utils.atomic_io import stale_temporaries
from sdfrender.utils.folder_lock import FolderBusy, exclusive_folder
from sdfrender_model.checkpoint import CheckpointError, checkpoint_path, load_tensors, log_path, read_training_log
from sdfrender_model.samples import SampleError, read_samples
from sdfrender_model.training import train
from tests.paths import REPO
from tests.tiny_models import TINY_NETWORK, TINY_TRAINING, quiet, spec


class RunsCode:
    """A pickle that runs a shell command when loaded without ``weights_only``."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


def one_error_line(capsys, *words: str) -> str:
    """The command's stderr, checked to be one line that holds every word."""
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    for word in words:
        assert word in err, (word, err)
    return err


def tree(folder: Path) -> dict[str, int]:
    """Every file below ``folder`` with its modification time: what a command must leave alone."""
    return {str(path.relative_to(folder)): path.stat().st_mtime_ns for path in sorted(folder.rglob("*")) if path.is_file()}


def copy_shipped(target: Path) -> Path:
    for relative in ("spec.json", "checkpoints/latest.pt"):
        (target / relative).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(SHIPPED_EXPERIMENT / relative, target / relative)
    return target


@pytest.fixture(scope="module")
def experiment(four_shapes, tmp_path_factory):
    """A tiny trained experiment of the four shapes with the meshes of its learned codes (split train)."""
    samples, layout = four_shapes
    folder = tmp_path_factory.mktemp("hardened") / "experiment"
    train(spec(training={"epochs": 40}), samples, folder, quiet())
    record_dataset(folder, layout.root, "train")
    assert main(["reconstruct", str(folder), "--split", "train", "--input", "learned", "--resolution", "32", "--quiet"]) == 0
    return folder


# 1. Code execution from checkpoints and fitted codes


def test_a_checkpoint_that_would_run_code_is_refused_and_runs_nothing(tmp_path, capsys):
    marker = tmp_path / "pwned"
    experiment = copy_shipped(tmp_path / "experiment")
    state = torch.load(checkpoint_path(experiment), weights_only=True)
    torch.save({**state, "payload": RunsCode(marker)}, checkpoint_path(experiment))
    for command in (["render", "--shape", "cc0/spot", "--experiment", str(experiment), "--frames", "1", "--resolution", "16",
                     "--out", str(tmp_path / "render"), "--quiet"],
                    ["regress", str(experiment), "--quiet"],
                    ["reconstruct", str(experiment), "--data", str(tmp_path), "--quiet"]):
        assert main(command) == 2
        one_error_line(capsys, "latest.pt", "refused", "could run code")
    assert not marker.exists() and not (tmp_path / "render").exists()


def test_a_fitted_code_that_would_run_code_is_refused_and_runs_nothing(tmp_path, capsys):
    marker = tmp_path / "pwned"
    experiment = copy_shipped(tmp_path / "experiment")
    code = experiment / "reconstructions" / "test" / "sdf" / "codes" / "cc0" / "crafted.pt"
    code.parent.mkdir(parents=True)
    torch.save({"codes": {}, "losses": RunsCode(marker)}, code)
    assert main(["render", "--shape", "cc0/crafted", "--experiment", str(experiment), "--frames", "1", "--resolution", "16",
                 "--out", str(tmp_path / "render"), "--quiet"]) == 2
    one_error_line(capsys, "crafted.pt", "refused")
    assert not marker.exists() and not (tmp_path / "render").exists()


def test_truncated_and_foreign_torch_files_are_refused_in_one_line(tmp_path):
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes((SHIPPED_EXPERIMENT / "checkpoints" / "latest.pt").read_bytes()[:5000])
    empty = tmp_path / "empty.pt"
    empty.write_bytes(b"")
    for path in (truncated, empty):
        with pytest.raises(CheckpointError, match=f"{path.name}: unreadable checkpoint, truncated or corrupt"):
            load_tensors(path)


# 2. prepare deletes only its own temporaries


def test_prepare_leaves_files_that_only_look_like_temporaries(shipped_meshes, tmp_path):
    out = tmp_path / "thesis"
    (out / "docs").mkdir(parents=True)
    users = [out / "docs" / "thesis.tmp-final.tex", out / "notes.tmp-123.txt"]
    for path in users:
        path.write_text("a year of work")
    args = ["prepare", str(shipped_meshes / "cc0" / "bob.obj"), "--out", str(out), "--samples", "2000",
            "--surface-samples", "200", "--quiet"]
    assert main(args) == 0  # a folder prepare did not make: nothing in it is taken for a temporary
    ours = out / "samples" / "cc0" / "bob.tmp-4242.npz"
    ours.write_bytes(b"left by a killed run")
    (out / "samples" / "cc0" / "bob.npz").unlink()
    assert main(args) == 0
    assert all(path.read_text() == "a year of work" for path in users)
    assert not ours.exists()


def test_stale_temporaries_are_only_sdfrenders_names_in_its_own_folders(tmp_path):
    for relative in ("samples/c/a.tmp-12.npz", "samples/c/b.pt.tmp-7", "prepare.tmp-3.json", "samples/c/a.tmp-final.npz",
                     "docs/b.tmp-12.npz", "samples/c/a.npz", "notes.tmp-3.json", "prepare.tmp-3.txt"):
        (tmp_path / relative).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / relative).write_text("")
    found = {str(path.relative_to(tmp_path)) for path in stale_temporaries(tmp_path, ("samples",), ("prepare.json",))}
    assert found == {"samples/c/a.tmp-12.npz", "samples/c/b.pt.tmp-7", "prepare.tmp-3.json"}


# 3. Shape ids never name a file outside their folder


@pytest.mark.parametrize("bad", ["../victim", "..", "a/../../b", "/etc/passwd", "a/b/c", "a/", "a\\..\\b/c", "a/.."])
def test_ids_that_could_leave_their_folder_are_refused(tmp_path, bad):
    with pytest.raises(ShapeIdError, match="invalid shape id"):
        shape_path(tmp_path, bad, ".npz")


def test_a_traversing_id_in_a_split_file_is_refused_before_anything_is_read_or_written(four_shapes, tmp_path, capsys):
    _, layout = four_shapes
    data = tmp_path / "data"
    shutil.copytree(layout.root, data)
    victim = tmp_path / "victim"
    victim.mkdir()
    (victim / "precious.txt").write_text("keep")
    (data / "splits" / "train.json").write_text(json.dumps({"data": {"..": ["..", "../../../victim"]}}))
    before = tree(tmp_path)
    assert main(["train", "--spec", "deepsdf-cpu", "--data", str(data), "--out", str(tmp_path / "exp"), "--quiet"]) == 2
    one_error_line(capsys, "train.json", "invalid shape id")
    assert main(["prepare", str(data / "meshes"), "--out", str(tmp_path / "d2"), "--split-file",
                 str(data / "splits" / "train.json"), "--quiet"]) == 2
    one_error_line(capsys, "train.json", "invalid shape id")
    assert tree(tmp_path) == before and not (tmp_path / "exp").exists()


def test_a_crafted_checkpoints_shape_ids_never_reach_a_path(tmp_path, capsys):
    experiment = copy_shipped(tmp_path / "experiment")
    state = torch.load(checkpoint_path(experiment), weights_only=True)
    state["shape_ids"][0] = "../../../../victim"
    torch.save(state, checkpoint_path(experiment))
    victim = tmp_path / "victim"
    victim.mkdir()
    (victim / "keep.txt").write_text("keep")
    before = tree(tmp_path)
    assert main(["regress", str(experiment), "--quiet"]) == 2
    one_error_line(capsys, "latest.pt", "invalid shape id", "../../../../victim")
    assert main(["regress", str(experiment), "--update", "--quiet"]) == 2
    one_error_line(capsys, "latest.pt", "invalid shape id")
    assert tree(tmp_path) == before


def test_a_crafted_reconstruction_manifest_fails_only_its_bad_entry(experiment, tmp_path, capsys):
    copy = shutil.copytree(experiment, tmp_path / "experiment")
    manifest = copy / "reconstructions" / "train" / "learned" / "reconstruct.json"
    record = json.loads(manifest.read_text())
    record["shapes"]["../../../victim"] = {"status": "ok"}
    manifest.write_text(json.dumps(record))
    assert main(["evaluate", str(copy), "--split", "train", "--no-images", "--quiet"]) == 1
    metrics = json.loads((copy / "eval" / "train" / "learned" / "metrics.json").read_text())
    assert metrics["shapes_ok"] == 4 and "invalid shape id" in metrics["shapes"]["../../../victim"]["error"]
    assert not (tmp_path / "victim").exists()


# 4, 14. Numeric options are checked before any work


def test_bad_command_line_values_are_refused_in_one_line_before_any_output(experiment, shipped_meshes, tmp_path, capsys):
    mesh = str(shipped_meshes / "cc0" / "spot.obj")
    out = tmp_path / "out"
    exp = str(experiment)
    cases = {
        ("prepare", mesh, "--out", str(out)): {
            "--samples": ["0", "-5", "99", "1.5", "nan"], "--near-fraction": ["2", "-0.1", "nan"],
            "--variances": [["-1", "0.1"], ["nan", "0.1"], ["0", "0.1"]], "--surface-samples": ["0", "-1"],
            "--workers": ["0", "-2"], "--test-fraction": ["1.5", "1", "-0.1", "inf"], "--seed": ["-1", "x"]},
        ("train", "--spec", "deepsdf-cpu", "--data", str(tmp_path), "--out", str(out)): {
            "--chunk-samples": ["0", "-5", "x"], "--split": ["../x", ".hidden", "a/b"]},
        ("reconstruct", exp): {
            "--resolution": ["30", "1", "0", "-4", "4096"], "--samples": ["0", "1", "3"], "--lr": ["nan", "0", "-1", "inf"],
            "--iterations": ["-5", "0"], "--split": ["../../x"], "--views": ["0", "-1", "x"],
            "--schedule": ["16", "16:0", "4:10", "a:b", ""], "--rays-per-view": ["-1", "1.5", "x"],
            "--batch": ["0", "-1", "1.5"], "--free-space": ["-0.1", "0.95", "nan"]},
        ("evaluate", exp): {"--split": ["../x"]},
        ("compare", exp, "--out", str(out)): {"--split": ["a/b"]},
        ("regress", exp): {"--shapes": ["../../victim", "a", "a/b/c"]},
        ("metrics", mesh, mesh): {"--points": ["0", "-1"], "--seed": ["-1"]},
        ("render", "--mesh", mesh, "--out", str(out)): {"--frames": ["0", "-1"], "--resolution": ["2", "5000"]},
        ("render", "--out", str(out)): {"--shape": ["../x", "spot"]},
        ("slice", mesh, "--out", str(out / "slice.png")): {"--resolution": ["0", "1"], "--offset": ["nan", "2"]},
        ("import", str(tmp_path), "--out", str(out)): {"--resolution": ["30", "0", "4096"], "--checkpoint": ["../x", "007", ""],
                                                      "--split": ["../x"]},
        ("query", exp, "--points", mesh, "--out", str(out / "sdf.npy")): {"--shape": ["../x", "spot"]},
    }
    assert {(command[0], option) for command, options in cases.items() for option in options} >= numeric_options()
    before = tree(experiment)
    for command, options in cases.items():
        for option, values in options.items():
            for value in values:
                assert main([*command, option, *([value] if isinstance(value, str) else value)]) == 2, (command, option, value)
                one_error_line(capsys, option)
                assert not out.exists(), (command, option, value)
    assert tree(experiment) == before


def numeric_options() -> set[tuple[str, str]]:
    """(command, option) of every option that takes a number, read from the parser itself."""
    import argparse

    from sdfrender.cli import build_parser

    commands = next(action for action in build_parser()._actions if isinstance(action, argparse._SubParsersAction))
    return {(name, action.option_strings[0]) for name, parser in commands.choices.items() for action in parser._actions
            if action.option_strings and getattr(action.type, "__name__", "") in ("integer", "number", "int", "float")}


# 12. Spec keys


INVALID_SPEC_VALUES = {
    "network": {
        "latent_size": [0, -1, 1.5, "x", True, 10**6], "hidden": [[], [0], [64, -1], "x", [64] * 100],
        "latent_in": [[0], [99], 2], "dropout": [-0.1, 1, float("nan")], "weight_norm": ["yes", 1],
        "positional_frequencies": [-1, 99], "attention": ["cross", 3], "attention_tokens": [0, -2],
        "attention_width": [0, -8], "attention_heads": [0, -1], "local_codes": ["no"], "local_hidden": [0, -1],
        "layer_norm": [[4], [-1], 1], "xyz_in_all": [1, "no"], "extra_tanh": [None], "encoding_order": ["sideways", 1],
        "attention_blocks": [0, 65],
    },
    "training": {
        "epochs": [0, -1], "scenes_per_batch": [0], "samples_per_scene": [0, 3, 1.5], "clamp_distance": [0, -1, float("nan")],
        "code_init_std": [-1, float("inf")], "code_max_norm": [-1], "code_regularization": [-1],
        "code_regularization_ramp_epochs": [-1], "network_lr": [0, float("inf")], "codes_lr": [-1],
        "lr_step_epochs": [0], "lr_step_factor": [0, 1e300, -0.5], "checkpoint_every": [0], "seed": [-1, "x"],
    },
}


def test_every_spec_key_refuses_invalid_values_in_one_line_before_any_output(tmp_path, capsys):
    out = tmp_path / "exp"
    spec_file = tmp_path / "spec.json"
    base = {"network": {**TINY_NETWORK, "latent_size": 16}, "training": TINY_TRAINING}
    checked = set()
    for section, keys in INVALID_SPEC_VALUES.items():
        for key, values in keys.items():
            for value in values:
                document = json.loads(json.dumps(base))
                document[section][key] = value
                spec_file.write_text(json.dumps(document))
                assert main(["train", "--spec", str(spec_file), "--data", str(tmp_path), "--out", str(out), "--quiet"]) == 2
                one_error_line(capsys, f"{section}.{key}")
                assert not out.exists()
            checked.add(key)
    from sdfrender_model.spec import NetworkSpec, TrainingSpec

    assert checked == {field for kind in (NetworkSpec, TrainingSpec) for field in kind.__dataclass_fields__}


def test_attention_settings_must_divide_in_attention_specs():
    from sdfrender_model.spec import SpecError, spec_from_dict

    with pytest.raises(SpecError, match="network.attention_tokens"):
        spec_from_dict({"network": {"latent_size": 16, "attention": "self", "attention_tokens": 3}})
    with pytest.raises(SpecError, match="network.attention_heads"):
        spec_from_dict({"network": {"attention": "self", "attention_width": 32, "attention_heads": 3}})


# 13. Rig keys

INVALID_RIG_VALUES = {
    "frames": [0, -1, 1.5, "3", None, True], "elevation_deg": [[], [90], ["x"], None, [float("nan")], "up"],
    "distance": [0.5, float("inf"), float("nan"), "far", None, 1e9], "fov_deg": [0, 170, -5, float("nan"), "x"],
    "resolution": [4, 5000, 64.5, True], "azimuth_start_deg": [float("nan"), float("inf"), "x", None],
    "near_clip": [0, 1, float("nan"), None],
}


def test_every_rig_key_refuses_invalid_values_in_one_line_before_any_output(shipped_meshes, tmp_path, capsys):
    from sdfrender.render.rigs import Rig

    mesh = str(shipped_meshes / "cc0" / "spot.obj")
    rig_file, out = tmp_path / "rig.json", tmp_path / "out"
    base = json.loads((REPO / "scenes" / "rigs" / "turntable.json").read_text())
    for key, values in INVALID_RIG_VALUES.items():
        for value in values:
            rig_file.write_text(json.dumps({**base, key: value}))
            assert main(["render", "--mesh", mesh, "--rig", str(rig_file), "--out", str(out), "--quiet"]) == 2, (key, value)
            one_error_line(capsys, key)
            assert not out.exists()
    for document in ([], "turntable", None, 3):
        rig_file.write_text(json.dumps(document))
        assert main(["render", "--mesh", mesh, "--rig", str(rig_file), "--out", str(out), "--quiet"]) == 2
        one_error_line(capsys, "rig.json", "JSON object")
    assert set(INVALID_RIG_VALUES) == set(Rig.__dataclass_fields__) - {"name"}


# 5. One writer per output folder


def test_a_second_writer_of_a_folder_is_refused(four_shapes, shipped_meshes, tmp_path, capsys):
    _, layout = four_shapes
    spec_file = tmp_path / "spec.json"
    spec_file.write_text(json.dumps({"network": TINY_NETWORK, "training": {**TINY_TRAINING, "epochs": 1}}))
    out = tmp_path / "exp"
    with exclusive_folder(out, "train"):  # as another process running 'train --out exp' would
        assert main(["train", "--spec", str(spec_file), "--data", str(layout.root), "--out", str(out), "--quiet"]) == 2
        one_error_line(capsys, str(out), "another sdfrender train", f"pid {os.getpid()}")
    assert not log_path(out).exists() and not checkpoint_path(out).exists()
    data = tmp_path / "data"
    with exclusive_folder(data, "prepare"):
        assert main(["prepare", str(shipped_meshes / "cc0" / "bob.obj"), "--out", str(data), "--quiet"]) == 2
        one_error_line(capsys, "another sdfrender prepare")
    assert not (data / "prepare.json").exists()


def test_a_killed_writer_leaves_its_folder_free(tmp_path):
    holder = subprocess.Popen([sys.executable, "-c", "import sys, time; from sdfrender.utils.folder_lock import exclusive_folder\n"
                               f"with exclusive_folder({str(tmp_path)!r}, 'train'):\n    print('held', flush=True); time.sleep(60)"],
                              stdout=subprocess.PIPE, text=True, cwd=REPO)
    assert holder.stdout.readline().strip() == "held"
    with pytest.raises(FolderBusy, match=f"another sdfrender train \\(pid {holder.pid}\\)"):
        with exclusive_folder(tmp_path, "train"):
            pass
    holder.send_signal(signal.SIGKILL)
    holder.wait()
    with exclusive_folder(tmp_path, "train"):
        pass


# 6. A cut-short training log


def test_a_training_log_cut_short_mid_write_is_tolerated(four_shapes, tmp_path):
    samples, _ = four_shapes
    train(spec(), samples, tmp_path, quiet(stop_after_epoch=2))
    with open(log_path(tmp_path), "a") as log:
        log.write('{"epoch": 3, "lo')  # killed mid-write
    assert [record["epoch"] for record in read_training_log(tmp_path)] == [1, 2]
    train(spec(), samples, tmp_path, quiet(resume=True, stop_after_epoch=3))
    assert [record["epoch"] for record in read_training_log(tmp_path)] == [1, 2, 3]
    lines = log_path(tmp_path).read_text().splitlines()
    lines.insert(1, "garbage")
    log_path(tmp_path).write_text("\n".join(lines) + "\n")
    with pytest.warns(UserWarning, match="train.jsonl:2: not a training record"):
        assert [record["epoch"] for record in read_training_log(tmp_path)] == [1, 2, 3]


def test_a_failing_evaluation_leaves_the_previous_complete_outputs(experiment, tmp_path, monkeypatch):
    import sdfrender.eval.evaluate

    copy = shutil.copytree(experiment, tmp_path / "experiment")
    assert main(["evaluate", str(copy), "--split", "train", "--no-images", "--quiet"]) == 0
    outputs = {name: (copy / "eval" / "train" / "learned" / name).read_bytes() for name in ("metrics.json", "metrics.csv", "report.html")}
    shutil.rmtree(copy / "reconstructions" / "train" / "learned" / "meshes" / "demo")  # the next run's metrics differ

    def broken(*_):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(sdfrender.eval.evaluate, "report_page", broken)
    assert main(["evaluate", str(copy), "--split", "train", "--no-images", "--quiet"]) == 2
    assert {name: (copy / "eval" / "train" / "learned" / name).read_bytes() for name in outputs} == outputs


# 7. Killing prepare leaves no worker behind


def _children(pid: int) -> set[int]:
    found = set()
    for task in Path(f"/proc/{pid}/task").glob("*"):
        found |= {int(child) for child in (task / "children").read_text().split()}
    return found


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="reads /proc (Linux)")
def test_killing_prepare_leaves_no_worker_running(shipped_meshes, tmp_path):
    meshes = tmp_path / "meshes"
    meshes.mkdir()
    for index in range(6):
        shutil.copy(shipped_meshes / "cc0" / "spot.obj", meshes / f"spot{index}.obj")
    main_process = subprocess.Popen([sys.executable, "-m", "sdfrender", "prepare", str(meshes), "--out", str(tmp_path / "data"),
                                     "--workers", "2", "--quiet"], cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 60
    workers: set[int] = set()
    while time.monotonic() < deadline and len(workers) < 2:
        time.sleep(0.2)
        workers = {pid for pid in _children(main_process.pid) if "spawn_main" in Path(f"/proc/{pid}/cmdline").read_text()}
    assert len(workers) == 2, "prepare started no workers"
    main_process.kill()
    main_process.wait()
    deadline = time.monotonic() + 15
    while time.monotonic() < deadline and any(Path(f"/proc/{pid}").exists() for pid in workers):
        time.sleep(0.2)
    alive = [pid for pid in workers if Path(f"/proc/{pid}").exists() and "Z" not in _state(pid)]
    assert not alive, f"workers {alive} outlived prepare"


def _state(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return "Z"


# 8. Unwritable output, and a finished dataset re-run writes nothing


def test_an_output_folder_that_cannot_be_made_is_one_line(shipped_meshes, tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert main(["prepare", str(shipped_meshes / "cc0" / "bob.obj"), "--out", str(blocker / "data"), "--quiet"]) == 2
    one_error_line(capsys, "cannot write here")
    assert main(["render", "--mesh", str(shipped_meshes / "cc0" / "bob.obj"), "--frames", "1", "--resolution", "16",
                 "--out", str(blocker / "render"), "--quiet"]) == 2
    one_error_line(capsys, str(blocker / "render"))


def test_a_finished_dataset_run_again_writes_nothing(four_shapes, tmp_path):
    _, layout = four_shapes
    data = shutil.copytree(layout.root, tmp_path / "data")
    sources = [record["source"] for record in json.loads((data / "prepare.json").read_text())["shapes"].values()]
    before = tree(data)
    settings = json.loads((data / "prepare.json").read_text())["settings"]
    assert main(["prepare", *sources, "--out", str(data), "--samples", str(settings["sampling"]["samples"]),
                 "--surface-samples", str(settings["sampling"]["surface_samples"]), "--test-fraction", "0", "--quiet"]) == 0
    assert tree(data) == before  # read-only storage would do


def test_on_read_only_storage_a_finished_dataset_runs_again_and_new_work_is_one_line(four_shapes, tmp_path, capsys):
    """A real read-only file system (a read-only bind mount; needs root, as CI runs)."""
    _, layout = four_shapes
    data = shutil.copytree(layout.root, tmp_path / "source" / "data")
    mount = tmp_path / "mount" / "data"  # the same folder name: the dataset's key in its split files
    mount.mkdir(parents=True)
    if os.geteuid() != 0 or subprocess.run(["mount", "--bind", str(data), str(mount)], capture_output=True).returncode:
        pytest.skip("needs root and mount(8) for a read-only bind mount")
    try:
        if subprocess.run(["mount", "-o", "remount,bind,ro", str(mount)], capture_output=True).returncode:
            pytest.skip("the bind mount cannot be made read-only here")
        settings = json.loads((mount / "prepare.json").read_text())["settings"]["sampling"]
        sources = [record["source"] for record in json.loads((mount / "prepare.json").read_text())["shapes"].values()]
        common = ["--out", str(mount), "--samples", str(settings["samples"]), "--surface-samples",
                  str(settings["surface_samples"]), "--test-fraction", "0", "--quiet"]
        assert main(["prepare", *sources, *common]) == 0
        capsys.readouterr()
        assert main(["prepare", *sources, str(REPO / "scenes" / "meshes" / "cc0" / "bob.obj"), *common]) == 2
        one_error_line(capsys, str(mount), "cannot write here")
    finally:
        subprocess.run(["umount", str(mount)], capture_output=True)


# 9. Regression references: corrupt ones, and replacing them


def fake_views(rig, field=None, gt_mesh=None, evaluator="torch"):
    from sdfrender.eval.image_regression import RenderSet
    from sdfrender.eval.regress import neural_about
    from sdfrender.render.depth_normals import DepthNormals

    depth = np.full((8, 8), 2.0, np.float32)
    normals = np.zeros((8, 8, 3), np.float32)
    normals[..., 2] = 1.0
    return RenderSet([DepthNormals(depth, normals)] * 2, neural_about(rig, evaluator)), None


def test_a_corrupt_reference_has_its_own_message_and_update_repairs_it(tmp_path, capsys, monkeypatch):
    import sdfrender.eval.regress

    monkeypatch.setattr(sdfrender.eval.regress, "render_views", fake_views)
    experiment = copy_shipped(tmp_path / "experiment")
    command = ["regress", str(experiment), "--shapes", "cc0/spot", "--quiet"]
    assert main(command) == 0
    out = capsys.readouterr().out
    assert "stored references of 1 shapes" in out and "0 of 0" not in out
    record = experiment / "regress" / "references" / "cc0" / "spot" / "render_set.json"
    record.write_text(record.read_text()[:40])
    assert main(command) == 2
    one_error_line(capsys, "unreadable render set", "regress --update")
    assert main([*command, "--update"]) == 0
    assert main(command) == 0 and "1 of 1 shapes render as their references" in capsys.readouterr().out
    for image in (experiment / "regress" / "references" / "cc0" / "spot").glob("*_normal.*.exr"):
        image.unlink()
    assert main(command) == 2
    one_error_line(capsys, "incomplete render set")


def test_replacing_a_render_set_never_leaves_the_folder_without_a_complete_one(tmp_path, monkeypatch):
    import sdfrender.eval.image_regression as image_regression
    from sdfrender.eval.image_regression import load_render_set, save_render_set

    old, _ = fake_views(_Rig())
    new, _ = fake_views(_Rig())
    new.views = [type(view)(view.depth * 1.5, view.normals) for view in new.views]
    save_render_set(tmp_path, old)
    real_write_json = image_regression.write_json
    seen = []

    def switch(path, data):  # the moment the set changes: before it the old one is complete, after it the new
        seen.append(float(load_render_set(tmp_path).views[0].depth[0, 0]))
        real_write_json(path, data)
        seen.append(float(load_render_set(tmp_path).views[0].depth[0, 0]))

    monkeypatch.setattr(image_regression, "write_json", switch)
    save_render_set(tmp_path, new)
    assert seen == [2.0, 3.0]
    assert len(list(tmp_path.glob("*.exr"))) == 4  # the old images are gone


class _Rig:
    def to_dict(self):
        return {"rig": "test"}


# 10. Corrupt samples files


@pytest.mark.parametrize("damage", ["truncated", "bad crc", "empty", "n x 3", "random bytes", "single array", "pickled"])
def test_corrupt_samples_files_are_one_line_naming_the_file(tmp_path, damage):
    path = tmp_path / "shape.npz"
    rows = np.random.default_rng(0).normal(size=(500, 4)).astype(np.float32)
    np.savez(path, pos=rows, neg=rows)
    data = path.read_bytes()
    if damage == "truncated":
        path.write_bytes(data[: len(data) // 2])
    elif damage == "bad crc":
        with zipfile.ZipFile(path) as archive:
            offset = archive.getinfo("pos.npy").header_offset + 200
        path.write_bytes(data[:offset] + bytes([data[offset] ^ 0xFF]) + data[offset + 1:])
    elif damage == "empty":
        path.write_bytes(b"")
    elif damage == "n x 3":
        np.savez(path, pos=rows[:, :3], neg=rows)
    elif damage == "random bytes":
        path.write_bytes(np.random.default_rng(1).bytes(4000))
    elif damage == "single array":
        with open(path, "wb") as handle:
            np.save(handle, rows)
    else:
        np.savez(path, pos=np.array([{"a": 1}], dtype=object), neg=rows)
    with pytest.raises(SampleError) as caught:
        read_samples(path)
    message = str(caught.value)
    assert message.startswith(str(path)) and "\n" not in message and "allow_pickle" not in message


# 11. Meshes with text in other encodings, and corrupt meshes


def test_an_obj_with_latin1_comments_loads_and_random_bytes_say_what_they_are(tmp_path):
    latin = tmp_path / "latin.obj"
    latin.write_bytes("# mod\u00e8le caf\u00e9\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n".encode("latin-1"))
    assert load_mesh(latin).faces.shape == (1, 3)
    noise = tmp_path / "noise.obj"
    noise.write_bytes(np.random.default_rng(0).bytes(3000))
    with pytest.raises(MeshError, match="noise.obj: no triangles") as caught:
        load_mesh(noise)
    assert "charset" not in str(caught.value)


# 15. evaluate's exit status, and shapes whose files are missing


def test_evaluate_fails_a_shape_whose_files_are_missing_and_exits_1(experiment, tmp_path, capsys):
    copy = shutil.copytree(experiment, tmp_path / "experiment")
    meshes = sorted((copy / "reconstructions" / "train" / "learned" / "meshes").rglob("*.ply"))
    meshes[0].unlink()
    assert main(["evaluate", str(copy), "--split", "train", "--no-images", "--quiet"]) == 1
    metrics = json.loads((copy / "eval" / "train" / "learned" / "metrics.json").read_text())
    assert metrics["shapes_ok"] == 3 and metrics["shapes_failed"] == 1
    for mesh in meshes[1:]:
        mesh.unlink()
    assert main(["evaluate", str(copy), "--split", "train", "--no-images", "--quiet"]) == 1
    assert "0 shapes of split 'train' from learned scored, 4 failed" in capsys.readouterr().out


def test_evaluate_fails_a_shape_whose_gt_mesh_is_missing_without_stopping(experiment, four_shapes, tmp_path, capsys):
    _, layout = four_shapes
    data = shutil.copytree(layout.root, tmp_path / "data")
    (data / "meshes" / "demo" / "box.ply").unlink()
    copy = shutil.copytree(experiment, tmp_path / "experiment")
    rig = tmp_path / "small.json"
    rig.write_text(json.dumps({"frames": 1, "elevation_deg": [20], "distance": 3.0, "fov_deg": 40, "resolution": 16}))
    assert main(["evaluate", str(copy), "--split", "train", "--data", str(data), "--rig", str(rig), "--quiet"]) == 1
    metrics = json.loads((copy / "eval" / "train" / "learned" / "metrics.json").read_text())
    assert "box.ply is missing" in metrics["shapes"]["demo/box"]["error"] and metrics["shapes_ok"] == 3


# 16. Report links of ids with # ? %


def test_report_links_of_ids_with_url_characters_are_encoded(tmp_path):
    from sdfrender.eval.report import write_report

    shape_id = "cls/a#1?b%"
    frame = tmp_path / "eval" / "test" / "sdf" / "renders" / "cls" / "a#1?b%" / "frames" / "000"
    frame.mkdir(parents=True)
    (frame / "gt_shaded.png").write_bytes(b"")
    metrics = {"split": "test", "shapes_ok": 1, "shapes_failed": 0, "conventions": {}, "summary": {},
               "shapes": {shape_id: {"status": "ok"}}}
    page = write_report(tmp_path, metrics).read_text()
    assert 'src="renders/cls/a%231%3Fb%25/frames/000/gt_shaded.png"' in page
    assert 'href="renders/cls/a%231%3Fb%25/turntable.gif"' in page


# 17. Smaller ones


def test_a_shape_that_fails_on_an_io_error_leaves_none_of_its_files(shipped_meshes, tmp_path, monkeypatch):
    import sdfrender.data.prepare
    from sdfrender.data.dataset_layout import DatasetLayout
    from sdfrender.data.mesh_sources import ShapeSource
    from sdfrender.data.sdf_samples import SamplingConfig

    def full_disk(*_):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(sdfrender.data.prepare, "write_ply", full_disk)
    shape = ShapeSource("cc0", "bob", shipped_meshes / "cc0" / "bob.obj")
    record = sdfrender.data.prepare.prepare_shape(shape, tmp_path, SamplingConfig(samples=2000, surface_samples=100), 0)
    assert record["status"] == "failed" and "No space left" in record["error"]
    assert not any(path.exists() for path in DatasetLayout(tmp_path).shape_files("cc0/bob"))


def test_reconstruct_removes_its_stale_temporaries_and_render_never_lists_them(experiment, tmp_path, capsys):
    from sdfrender.experiment.shapes import reconstructed_ids

    copy = shutil.copytree(experiment, tmp_path / "experiment")
    stale = copy / "reconstructions" / "train" / "learned" / "codes" / "demo" / "box.tmp-999.pt"
    stale.write_bytes(b"cut short")
    assert "demo/box.tmp-999" not in reconstructed_ids(copy)
    assert main(["reconstruct", str(copy), "--split", "train", "--input", "learned", "--resolution", "32", "--quiet"]) == 0
    assert not stale.exists()


def test_a_missing_or_foreign_dataset_folder_is_named_as_such(tmp_path, capsys):
    common = ["train", "--spec", "deepsdf-cpu", "--out", str(tmp_path / "exp"), "--quiet"]
    assert main([*common, "--data", str(tmp_path / "nowhere")]) == 2
    one_error_line(capsys, "no such dataset folder")
    (tmp_path / "photos").mkdir()
    assert main([*common, "--data", str(tmp_path / "photos")]) == 2
    one_error_line(capsys, "not a dataset", "sdfrender prepare")


def test_a_truncated_checkpoint_says_how_to_start_over(four_shapes, tmp_path, capsys):
    _, layout = four_shapes
    spec_file = tmp_path / "spec.json"
    spec_file.write_text(json.dumps({"network": TINY_NETWORK, "training": {**TINY_TRAINING, "epochs": 1}}))
    out = tmp_path / "exp"
    command = ["train", "--spec", str(spec_file), "--data", str(layout.root), "--out", str(out), "--quiet"]
    assert main(command) == 0
    checkpoint_path(out).write_bytes(checkpoint_path(out).read_bytes()[:3000])
    for resume in ([], ["--resume"]):
        assert main([*command, *resume]) == 2
        one_error_line(capsys, "unreadable checkpoint", "delete it to train from scratch")


def test_ctrl_c_in_train_says_to_resume(four_shapes, tmp_path, capsys, monkeypatch):
    import sdfrender_model.training

    def interrupted(*_):
        raise KeyboardInterrupt

    monkeypatch.setattr(sdfrender_model.training, "_train", interrupted)
    _, layout = four_shapes
    assert main(["train", "--spec", "deepsdf-cpu", "--data", str(layout.root), "--out", str(tmp_path), "--quiet"]) == 130
    one_error_line(capsys, "interrupted", "--resume")


def test_a_corrupt_dataset_record_is_one_line(experiment, tmp_path, capsys):
    copy = shutil.copytree(experiment, tmp_path / "experiment")
    (copy / "dataset.json").write_text("{not json")
    assert main(["reconstruct", str(copy), "--split", "train", "--quiet"]) == 2
    one_error_line(capsys, "dataset.json", "unreadable", "--data")


def test_regress_help_says_how_references_and_evaluators_go_together(capsys):
    assert main(["regress", "--help"]) == 0
    out = " ".join(capsys.readouterr().out.split())
    assert "kept per evaluator" not in out and "record the one they were made with" in out


def test_compare_refuses_experiments_of_different_datasets(experiment, tmp_path, capsys):
    assert main(["evaluate", str(experiment), "--split", "train", "--no-images", "--quiet"]) == 0
    other = shutil.copytree(experiment, tmp_path / "other")
    (other / "dataset.json").write_text(json.dumps({"data": str(tmp_path / "another-dataset"), "split": "train"}))
    assert main(["compare", str(experiment), str(other), "--split", "train", "--out", str(tmp_path / "table")]) == 2
    one_error_line(capsys, "different datasets")
    assert not (tmp_path / "table").exists()


def test_render_refuses_a_mesh_and_a_shape_together(shipped_meshes, tmp_path, capsys):
    assert main(["render", "--mesh", str(shipped_meshes / "cc0" / "bob.obj"), "--shape", "cc0/spot",
                 "--out", str(tmp_path / "out")]) == 2
    one_error_line(capsys, "either --shape", "not both")
    assert not (tmp_path / "out").exists()


def test_render_of_the_shipped_model_writes_into_the_working_directory_not_the_installation(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    before = tree(SHIPPED_EXPERIMENT)
    assert main(["render", "--shape", "generated/box", "--frames", "1", "--resolution", "16", "--quiet"]) == 0
    assert (tmp_path / "renders" / "generated" / "box" / "turntable" / "render.json").is_file()
    assert tree(SHIPPED_EXPERIMENT) == before


# The exit-status contract (README, "Exit status")


def test_the_exit_status_contract_holds(experiment, shipped_meshes, tmp_path, capsys):
    assert main(["metrics", str(shipped_meshes / "cc0" / "bob.obj"), str(shipped_meshes / "cc0" / "bob.obj"),
                 "--points", "500"]) == 0
    assert main(["metrics", str(tmp_path / "missing.obj"), str(shipped_meshes / "cc0" / "bob.obj")]) == 2
    assert main(["frobnicate"]) == 2
    assert main(["prepare", str(tmp_path / "no-such-mesh.obj"), str(shipped_meshes / "cc0" / "bob.obj"),
                 "--out", str(tmp_path / "data"), "--samples", "2000", "--surface-samples", "100", "--quiet"]) == 1
