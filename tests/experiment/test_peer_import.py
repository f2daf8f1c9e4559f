"""``sdfrender import``, ``export`` and ``query`` on experiments written by the peers' own code (../shared/peers).

Each peer folder holds the SDF its own network gives at 4096 points for every training code and for the
fitted code of ``cc0/bob``; the imported experiment must give the same values within 1e-5 (fp32).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from sdfrender.cli import main
from sdfrender.demo import demo_meshes
from tests.paths import REPO

PEERS = REPO.parent / "shared" / "peers"
PEER_NAMES = ("deepsdf-small", "attention-paper-small")
TOLERANCE = 1e-5

pytestmark = pytest.mark.skipif(not PEERS.is_dir(), reason="../shared/peers is not beside the checkout")


def reference(peer: str) -> dict[str, np.ndarray]:
    with np.load(PEERS / peer / "peer_reference_sdf.npz") as archive:
        return {name: archive[name] for name in archive.files}


def query(experiment: Path, shape_id: str, points: Path, out: Path) -> np.ndarray:
    assert main(["query", str(experiment), "--shape", shape_id, "--points", str(points), "--out", str(out)]) == 0
    return np.load(out)


def import_peer(source: Path, out: Path, *options: str) -> int:
    """``sdfrender import``, meshing reconstructed codes the peer has no mesh of on a 64^3 grid (quick)."""
    return main(["import", str(source), "--out", str(out), "--quiet", "--resolution", "64", *options])


def train_ids(peer: str) -> list[str]:
    return [name.removeprefix("sdf/") for name in reference(peer) if name.startswith("sdf/")]


@pytest.fixture(scope="module")
def imported(tmp_path_factory) -> dict[str, Path]:
    """Each peer folder imported (without a dataset)."""
    root = tmp_path_factory.mktemp("imported")
    experiments = {}
    for peer in PEER_NAMES:
        status = import_peer(PEERS / peer, root / peer)
        assert status == (1 if peer == "attention-paper-small" else 0)  # its fitted code has no surface: reported
        experiments[peer] = root / peer
    return experiments


@pytest.mark.parametrize("peer", PEER_NAMES)
def test_imported_sdf_equals_the_peers_values_for_every_code(peer, imported, tmp_path):
    values = reference(peer)
    points = tmp_path / "points.npy"
    np.save(points, values["points"])
    for shape_id in train_ids(peer):
        sdf = query(imported[peer], shape_id, points, tmp_path / "sdf.npy")
        assert sdf.dtype == np.float32 and sdf.shape == (4096,)
        assert np.abs(sdf - values[f"sdf/{shape_id}"]).max() <= TOLERANCE, shape_id
    fitted = query(imported[peer], "cc0/bob", points, tmp_path / "bob.npy")
    assert np.abs(fitted - values["sdf_reconstructed/cc0/bob"]).max() <= TOLERANCE


def test_the_import_records_its_source_and_keeps_the_peers_reconstruction_split(imported):
    record = json.loads((imported["attention-paper-small"] / "import.json").read_text())
    assert record["architecture"] == "models" and record["epoch"] == 400 and record["reconstructed"] == ["cc0/bob"]
    manifest = json.loads((imported["attention-paper-small"] / "reconstructions" / "test_split" / "imported" / "reconstruct.json").read_text())
    assert manifest["shapes"]["cc0/bob"]["status"] == "failed" and "no surface" in manifest["shapes"]["cc0/bob"]["error"]
    assert (imported["deepsdf-small"] / "reconstructions" / "test_split" / "imported" / "meshes" / "cc0" / "bob.ply").is_file()


def peer_copy(peer: str, tmp_path: Path) -> Path:
    copy = tmp_path / f"{peer}-copy"
    shutil.copytree(PEERS / peer, copy)
    return copy


def test_older_latent_code_tensors_and_names_without_the_data_parallel_prefix_import_the_same(imported, tmp_path):
    copy = peer_copy("deepsdf-small", tmp_path)
    codes = torch.load(copy / "LatentCodes" / "latest.pth", weights_only=True)
    codes["latent_codes"] = codes["latent_codes"]["weight"][:, None, :].clone()  # DeepSDF's older (N, 1, L) tensor
    torch.save(codes, copy / "LatentCodes" / "latest.pth")
    parameters = torch.load(copy / "ModelParameters" / "latest.pth", weights_only=True)
    parameters["model_state_dict"] = {name.removeprefix("module."): value for name, value in parameters["model_state_dict"].items()}
    torch.save(parameters, copy / "ModelParameters" / "latest.pth")
    assert import_peer(copy, tmp_path / "again") == 0
    first = torch.load(imported["deepsdf-small"] / "checkpoints" / "latest.pt", weights_only=True)["model"]
    second = torch.load(tmp_path / "again" / "checkpoints" / "latest.pt", weights_only=True)["model"]
    assert first.keys() == second.keys() and all(torch.equal(first[name], second[name]) for name in first)


def test_export_writes_the_peers_own_files_back_and_import_of_the_export_is_exact(imported, tmp_path):
    assert main(["export", str(imported["deepsdf-small"]), "--out", str(tmp_path / "deepsdf")]) == 0
    original = torch.load(PEERS / "deepsdf-small" / "ModelParameters" / "latest.pth", weights_only=True)
    exported = torch.load(tmp_path / "deepsdf" / "ModelParameters" / "latest.pth", weights_only=True)
    # the same tensor names (DeepSDF's Decoder under DataParallel), shapes and values as DeepSDF's own file
    assert exported["epoch"] == original["epoch"] and exported["model_state_dict"].keys() == original["model_state_dict"].keys()
    assert all(torch.equal(exported["model_state_dict"][name], value) for name, value in original["model_state_dict"].items())
    assert torch.equal(torch.load(tmp_path / "deepsdf" / "LatentCodes" / "latest.pth", weights_only=True)["latent_codes"]["weight"],
                       torch.load(PEERS / "deepsdf-small" / "LatentCodes" / "latest.pth", weights_only=True)["latent_codes"]["weight"])
    specs = json.loads((tmp_path / "deepsdf" / "specs.json").read_text())
    assert specs["NetworkSpecs"] == {**json.loads((PEERS / "deepsdf-small" / "specs.json").read_text())["NetworkSpecs"]}
    assert (tmp_path / "deepsdf" / "Reconstructions" / "700" / "Codes" / "data" / "cc0" / "bob.pth").is_file()

    assert import_peer(tmp_path / "deepsdf", tmp_path / "round-trip", "--split", "test_split") == 0
    before = torch.load(imported["deepsdf-small"] / "checkpoints" / "latest.pt", weights_only=True)
    after = torch.load(tmp_path / "round-trip" / "checkpoints" / "latest.pt", weights_only=True)
    assert before["shape_ids"] == after["shape_ids"] and before["spec"] == after["spec"]
    assert all(torch.equal(before["model"][name], after["model"][name]) for name in before["model"])
    manifest = json.loads((tmp_path / "round-trip" / "reconstructions" / "test_split" / "imported" / "reconstruct.json").read_text())
    assert manifest["shapes"]["cc0/bob"]["mesh"] == "peer"  # the exported Reconstructions/.../Meshes/ file, copied
    code = "reconstructions/test_split/imported/codes/cc0/bob.pt"
    assert torch.equal(torch.load(imported["deepsdf-small"] / code, weights_only=True)["codes"]["latent.weight"],
                       torch.load(tmp_path / "round-trip" / code, weights_only=True)["codes"]["latent.weight"])


def test_export_refuses_a_network_deepsdf_cannot_hold(imported, tmp_path, capsys):
    assert main(["export", str(imported["attention-paper-small"]), "--out", str(tmp_path / "out")]) == 2
    assert "only a DeepSDF decoder" in capsys.readouterr().err and not (tmp_path / "out").exists()


@pytest.fixture(scope="module")
def peer_dataset(tmp_path_factory) -> Path:
    """The seven demo shapes prepared with the peers' own split files (splits train_split and test_split)."""
    root = tmp_path_factory.mktemp("peer-data")
    sources = demo_meshes(root / "meshes")
    splits = [str(PEERS / "deepsdf-small" / name) for name in ("train_split.json", "test_split.json")]
    assert main(["prepare", *map(str, sources), "--out", str(root / "data"), "--samples", "20000", "--surface-samples", "2000",
                 "--split-file", *splits, "--quiet"]) == 0
    return root / "data"


def test_every_command_runs_on_imported_experiments(peer_dataset, tmp_path):
    experiments = {}
    for peer in PEER_NAMES:
        experiments[peer] = tmp_path / peer
        import_peer(PEERS / peer, experiments[peer], "--data", str(peer_dataset))
    deepsdf, attention = experiments["deepsdf-small"], experiments["attention-paper-small"]
    rig = tmp_path / "small.json"  # a few small views: the commands' work, not their image quality, is tested
    rig.write_text(json.dumps({"frames": 2, "elevation_deg": 20, "distance": 3.0, "fov_deg": 40, "resolution": 48}))
    assert main(["evaluate", str(deepsdf), "--split", "test_split", "--rig", str(rig), "--quiet"]) == 0
    assert main(["evaluate", str(attention), "--split", "test_split", "--quiet", "--no-images"]) == 1  # the failed fit
    metrics = json.loads((attention / "eval" / "test_split" / "imported" / "metrics.json").read_text())
    assert metrics["shapes"]["cc0/bob"]["status"] == "failed"
    assert "Imported from a <b>models</b>" in (attention / "eval" / "test_split" / "imported" / "report.html").read_text()
    assert main(["reconstruct", str(attention), "--split", "train_split", "--input", "sdf", "--iterations", "5",
                 "--samples", "512", "--resolution", "32", "--quiet"]) in (0, 1)
    assert (attention / "reconstructions" / "train_split" / "sdf" / "codes" / "cc0" / "spot.pt").is_file()
    assert main(["render", "--experiment", str(attention), "--shape", "cc0/spot", "--frames", "1", "--resolution", "32",
                 "--quiet"]) == 0
    assert main(["compare", str(deepsdf), str(attention), "--split", "test_split", "--out", str(tmp_path / "compare")]) == 0
    assert main(["regress", str(deepsdf), "--shapes", "cc0/spot", "--rig", str(rig), "--quiet"]) == 0  # stores references
    assert main(["regress", str(deepsdf), "--shapes", "cc0/spot", "--rig", str(rig), "--quiet"]) == 0  # and matches them
    # an import has no optimizer state: training refuses to resume it rather than start the optimizer afresh
    assert main(["train", "--spec", str(deepsdf / "spec.json"), "--data", str(peer_dataset), "--split", "train_split",
                 "--out", str(deepsdf), "--resume", "--quiet"]) == 2


def test_split_files_named_from_a_folder_above_are_found(imported, tmp_path):
    """DeepSDF's examples name their splits from the repository root: examples/splits/..."""
    repository = tmp_path / "DeepSDF"
    experiment = repository / "examples" / "mine"
    shutil.copytree(PEERS / "deepsdf-small", experiment)
    (repository / "examples" / "splits").mkdir()
    specs = json.loads((experiment / "specs.json").read_text())
    for key in ("TrainSplit", "TestSplit"):
        (experiment / specs[key]).rename(repository / "examples" / "splits" / specs[key])
        specs[key] = f"examples/splits/{specs[key]}"
    (experiment / "specs.json").write_text(json.dumps(specs))
    assert import_peer(experiment, tmp_path / "exp") == 0
    assert (tmp_path / "exp" / "reconstructions" / "test_split" / "imported" / "codes" / "cc0" / "bob.pt").is_file()


# --- bad input: one line, exit 2, nothing written --------------------------------------------------------------

def refused(source: Path, tmp_path: Path, capsys, expected: str) -> None:
    out = tmp_path / "out"
    assert import_peer(source, out) == 2
    error = capsys.readouterr().err.strip()
    assert len(error.splitlines()) == 1 and expected in error, error
    assert not out.exists()


def test_a_code_running_pickle_is_refused_and_runs_nothing(tmp_path, capsys):
    copy = peer_copy("deepsdf-small", tmp_path)
    marker = tmp_path / "ran"

    class Payload:
        def __reduce__(self):
            return (Path.touch, (marker,))

    torch.save({"epoch": 700, "model_state_dict": Payload()}, copy / "ModelParameters" / "latest.pth")
    refused(copy, tmp_path, capsys, "could run code")
    assert not marker.exists()


@pytest.mark.parametrize("damage, expected", [
    ("truncated", "truncated or corrupt"),
    ("wider_specs", "weights do not fit specs.json"),
    ("fewer_shapes", "codes, but the train split lists"),
    ("unknown_key", "is not one of deep_sdf_decoder's"),
    ("unknown_arch", "is not importable"),
    ("no_specs", "no specs.json"),
    ("no_checkpoint", "no such file"),
    ("nan_code", "NaN"),
])
def test_bad_peer_folders_are_refused_in_one_line(damage, expected, tmp_path, capsys):
    copy = peer_copy("deepsdf-small", tmp_path)
    specs = json.loads((copy / "specs.json").read_text())
    parameters = copy / "ModelParameters" / "latest.pth"
    if damage == "truncated":
        parameters.write_bytes(parameters.read_bytes()[:1000])
    elif damage == "wider_specs":
        specs["NetworkSpecs"]["dims"] = [256] * 4
    elif damage == "fewer_shapes":
        split = json.loads((copy / "train_split.json").read_text())
        split["data"]["generated"].pop()
        (copy / "train_split.json").write_text(json.dumps(split))
    elif damage == "unknown_key":
        specs["NetworkSpecs"]["dimz"] = [128]
    elif damage == "unknown_arch":
        specs["NetworkArch"] = "my_decoder"
    elif damage == "no_specs":
        (copy / "specs.json").unlink()
    elif damage == "no_checkpoint":
        parameters.unlink()
    elif damage == "nan_code":
        codes = torch.load(copy / "LatentCodes" / "latest.pth", weights_only=True)
        codes["latent_codes"]["weight"][2, 3] = float("nan")
        torch.save(codes, copy / "LatentCodes" / "latest.pth")
    if (copy / "specs.json").exists():
        (copy / "specs.json").write_text(json.dumps(specs))
    refused(copy, tmp_path, capsys, expected)


def test_import_never_replaces_an_experiment(imported, tmp_path, capsys):
    target = tmp_path / "exp"
    shutil.copytree(imported["deepsdf-small"], target)
    before = (target / "checkpoints" / "latest.pt").read_bytes()
    assert import_peer(PEERS / "attention-paper-small", target) == 2
    assert "already holds" in capsys.readouterr().err
    assert (target / "checkpoints" / "latest.pt").read_bytes() == before


@pytest.mark.parametrize("points, expected", [
    (np.zeros((5, 2)), "expected an (N, 3) array"),
    (np.array([[0.0, np.nan, 0.0]]), "NaN"),
    (np.array([{"a": 1}], dtype=object), "object data"),
])
def test_query_refuses_bad_points_in_one_line(points, expected, imported, tmp_path, capsys):
    path = tmp_path / "points.npy"
    np.save(path, points, allow_pickle=True)
    out = tmp_path / "sdf.npy"
    assert main(["query", str(imported["deepsdf-small"]), "--shape", "cc0/spot", "--points", str(path), "--out", str(out)]) == 2
    error = capsys.readouterr().err.strip()
    assert len(error.splitlines()) == 1 and expected in error and not out.exists()
