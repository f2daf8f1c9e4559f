"""``sdfrender import`` and ``sdfrender export``: experiments trained with DeepSDF's or the AttentionSDF
paper's code, in and out of sdfrender's experiment folders (formats: :mod:`sdfrender.experiment.deepsdf_format`).

An import writes an ordinary experiment that every command accepts: ``spec.json``, a checkpoint of the
network and the training codes (no optimizer state, so it cannot be resumed), ``import.json`` (where it
came from and what the import changed), ``dataset.json`` with ``--data``, and the peer's reconstructions
of its checkpoint's epoch as ``reconstructions/<split>/imported/`` (codes, meshes: the peer's, or marching cubes of
its code where it has none; a code whose SDF has no surface is recorded as a failed shape). Every file
is read and checked before the first is written.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import torch

from sdfrender.data.shape_ids import ShapeIdError, shape_path
from sdfrender.data.splits import SplitError, check_split_name, read_split, split_shape_ids
from sdfrender.experiment.deepsdf_format import (
    PeerFormatError, code_rows, peer_network, peer_specs, peer_state, peer_training, read_specs, sdfrender_state,
    split_in_peer_order,
)
from sdfrender.experiment.layout import ExperimentLayout, ReconstructionLayout, record_dataset
from sdfrender.utils.atomic_io import atomic_open, copy_file, write_json, write_ply
from sdfrender.utils.folder_lock import exclusive_folder


@dataclass
class ImportedShape:
    shape_id: str
    code: torch.Tensor  # (1, L)
    mesh: Path | None  # the peer's mesh of it, where there is one


def import_experiment(source: Path, out: Path, data: Path | None = None, checkpoint: str = "latest", split: str | None = None,
                      resolution: int = 256, progress: bool = True) -> dict:
    """Import the DeepSDF-style experiment ``source`` into ``out``; return the import record. The peer's
    reconstructions are filed under ``split``, by default the name of its test split file (``prepare
    --split-file`` names a dataset's splits so)."""
    from sdfrender_model.checkpoint import checkpoint_path, load_tensors, save_checkpoint, write_spec
    from sdfrender_model.network import AutoDecoder
    from sdfrender_model.spec import ExperimentSpec

    source, out = Path(source), Path(out)
    specs = read_specs(source)
    where = source / "specs.json"
    peer = peer_network(specs, where)
    spec = ExperimentSpec(peer.spec, peer_training(specs, where))
    train_ids = _split_ids(source, specs, "TrainSplit")
    parameters = _peer_file(source / "ModelParameters", checkpoint)
    saved = load_tensors(parameters, "model parameters file")
    if not isinstance(saved, dict) or "model_state_dict" not in saved:
        raise PeerFormatError(f"{parameters}: no model_state_dict; not a DeepSDF ModelParameters file")
    codes_file = _peer_file(source / "LatentCodes", checkpoint)
    codes = load_tensors(codes_file, "latent codes file")
    if not isinstance(codes, dict) or "latent_codes" not in codes:
        raise PeerFormatError(f"{codes_file}: no latent_codes; not a DeepSDF LatentCodes file")
    state = sdfrender_state(saved["model_state_dict"], peer, parameters)
    state["codes.latent.weight"] = code_rows(codes["latent_codes"], len(train_ids), peer.spec.latent_size, codes_file)
    model = AutoDecoder.build(spec.network, spec.training, len(train_ids))
    try:
        model.load_state_dict(state)
    except RuntimeError as error:
        raise PeerFormatError(f"{parameters}: weights do not fit specs.json ({_first_problem(error)})") from None
    epoch = saved.get("epoch")
    split = split or check_split_name(Path(specs.get("TestSplit") or "test").stem)
    reconstructed = _reconstructions(source, specs, epoch, peer.spec.latent_size) if isinstance(epoch, int) else []
    record = {"source": str(source.resolve()), "architecture": specs["NetworkArch"], "checkpoint": checkpoint, "epoch": epoch,
              "train_split": specs.get("TrainSplit"), "test_split": specs.get("TestSplit"), "reconstructions_split": split,
              "reconstructed": [shape.shape_id for shape in reconstructed], "notes": peer.notes}
    layout = ExperimentLayout(out)

    with exclusive_folder(out, "import"):
        if checkpoint_path(out).exists():
            raise PeerFormatError(f"{out} already holds an experiment's checkpoint; import into a new folder")
        write_spec(out, spec)
        save_checkpoint(out, spec, train_ids, epoch or 0, model, None, float("nan"))
        if data is not None:
            record_dataset(out, data, Path(specs["TrainSplit"]).stem)
        record["failed"] = _write_reconstructions(layout.reconstructions(split, "imported"), model, spec, reconstructed, record, resolution,
                                                  progress)
        write_json(layout.import_record, record)
    return record


def export_experiment(experiment: Path, out: Path) -> dict:
    """Write the DeepSDF-format experiment of ``experiment`` (a DeepSDF-architecture network) into ``out``."""
    from sdfrender.experiment.shapes import reconstructed_field, reconstructed_ids
    from sdfrender_model.checkpoint import checkpoint_path, read_checkpoint, trained_from_state

    experiment, out = Path(experiment), Path(out)
    state = read_checkpoint(experiment)
    model, shape_ids, spec = trained_from_state(state, checkpoint_path(experiment))
    specs = peer_specs(spec.network, spec.training, "train_split.json", "test_split.json")
    epoch = int(state.get("epoch") or 0)
    document, order = split_in_peer_order(shape_ids)
    dataset = next(iter(document))
    latent = model.codes.latent.weight.detach()[order].clone()
    reconstructed = {}
    for shape_id, code_file in reconstructed_ids(experiment).items():
        field = reconstructed_field((model, shape_ids, spec), code_file)
        mesh = ReconstructionLayout.of_code(experiment, code_file).mesh(shape_id)
        reconstructed[shape_id] = (field.model.codes.latent.weight.detach().reshape(1, 1, -1).clone(), mesh)
    with exclusive_folder(out, "export"):
        write_json(out / "specs.json", specs)
        write_json(out / "train_split.json", document)
        write_json(out / "test_split.json", split_in_peer_order(sorted(reconstructed), dataset)[0])
        for folder, content in (("ModelParameters", {"epoch": epoch, "model_state_dict": peer_state(model.state_dict(), spec.network)}),
                                ("LatentCodes", {"epoch": epoch, "latent_codes": {"weight": latent}})):
            with atomic_open(out / folder / "latest.pth") as handle:
                torch.save(content, handle)
        for shape_id, (code, mesh) in reconstructed.items():
            with atomic_open(shape_path(out / "Reconstructions" / str(epoch) / "Codes" / dataset, shape_id, ".pth")) as handle:
                torch.save(code, handle)
            if mesh.is_file():
                copy_file(mesh, shape_path(out / "Reconstructions" / str(epoch) / "Meshes" / dataset, shape_id, ".ply"))
    return {"out": str(out), "shapes": len(shape_ids), "reconstructed": sorted(reconstructed), "epoch": epoch}


def _split_ids(source: Path, specs: dict, key: str) -> list[str]:
    name = specs.get(key)
    if not isinstance(name, str):
        raise PeerFormatError(f"{source / 'specs.json'}: no {key} names the split file")
    path = split_file(source, name)
    if path is None:
        raise PeerFormatError(f"{source / 'specs.json'}: {key} {name!r} is found neither beside specs.json nor in a folder above it")
    try:
        ids = split_shape_ids(read_split(path))
    except (SplitError, ShapeIdError) as error:
        raise PeerFormatError(str(error)) from None
    if len(set(ids)) != len(ids):
        raise PeerFormatError(f"{path}: a <class>/<id> is listed twice (in two datasets?), so codes could not be told apart")
    return ids


def split_file(source: Path, name: str) -> Path | None:
    """The split file ``name`` of ``specs.json``: beside it, or in a folder above it (DeepSDF's examples name
    theirs from the repository's root, ``examples/splits/...``)."""
    for folder in (source.resolve(), *source.resolve().parents):
        if (folder / name).is_file():
            return folder / name
    return None


def _peer_file(folder: Path, checkpoint: str) -> Path:
    path = folder / f"{checkpoint}.pth"
    if not path.is_file():
        known = sorted(p.stem for p in folder.glob("*.pth"))
        raise PeerFormatError(f"{path}: no such file; checkpoints there: {', '.join(known) or 'none'}")
    return path


def _reconstructions(source: Path, specs: dict, epoch: int, latent_size: int) -> list[ImportedShape]:
    """The peer's fitted codes (and meshes) of the test split at ``epoch``, in the split's order."""
    from sdfrender_model.checkpoint import load_tensors

    root = source / "Reconstructions" / str(epoch)
    if not (root / "Codes").is_dir() or not isinstance(specs.get("TestSplit"), str):
        return []
    found = []
    test_split = split_file(source, specs["TestSplit"])
    document = read_split(test_split) if test_split is not None else {}
    for dataset, classes in document.items():
        for shape_class, names in classes.items():
            for name in names:
                code_file = root / "Codes" / dataset / shape_class / f"{name}.pth"
                if not code_file.is_file():
                    continue
                code = load_tensors(code_file, "reconstructed code")
                if not isinstance(code, torch.Tensor) or code.numel() != latent_size or not torch.isfinite(code).all():
                    raise PeerFormatError(f"{code_file}: expected a finite code of {latent_size} values (specs.json CodeLength)")
                mesh = root / "Meshes" / dataset / shape_class / f"{name}.ply"
                found.append(ImportedShape(f"{shape_class}/{name}", code.reshape(1, -1).float(), mesh if mesh.is_file() else None))
    return found


def _write_reconstructions(layout: ReconstructionLayout, model, spec, shapes: list[ImportedShape], record: dict,
                           resolution: int, progress: bool) -> list[str]:
    """The imported codes as reconstructions of ``layout.split``, each with its mesh (the peer's, or one made here);
    the errors of those that have no surface."""
    from tqdm import tqdm

    from sdfrender_model.field import ShapeField, default_precision
    from sdfrender_model.meshing import extract_mesh
    from sdfrender_model.network import AutoDecoder

    if not shapes:
        return []
    manifest = {"settings": {"input": "imported", "resolution": resolution, "fit": None, "source": record["source"]}, "shapes": {}}
    for shape in tqdm(shapes, desc="import reconstructions", unit="shape", disable=not progress, file=sys.stderr):
        fitted = AutoDecoder.one_shape(model.network, spec.training, {"latent.weight": shape.code})
        with atomic_open(layout.code(shape.shape_id)) as handle:
            torch.save({"codes": fitted.codes.state_dict(), "losses": []}, handle)
        entry = {"status": "ok", "fit_losses": None, "mesh": "peer" if shape.mesh else "marching cubes"}
        if shape.mesh is not None:
            copy_file(shape.mesh, layout.mesh(shape.shape_id))
        else:
            mesh = extract_mesh(ShapeField(fitted, 0).meshing_sdf(default_precision(), resolution), resolution)
            entry.update(evaluations=mesh.evaluations, dense_evaluations=mesh.dense_evaluations)
            if mesh.ok:
                write_ply(layout.mesh(shape.shape_id), mesh.vertices, mesh.faces)
            else:
                entry.update(status="failed", error=f"{shape.shape_id}: {mesh.message} (the imported code)")
        manifest["shapes"][shape.shape_id] = entry
    write_json(layout.manifest, manifest)
    return [entry["error"] for entry in manifest["shapes"].values() if entry["status"] != "ok"]


def _first_problem(error: RuntimeError) -> str:
    lines = [line.strip() for line in str(error).splitlines() if line.strip()]
    return lines[1] if len(lines) > 1 else lines[0]
