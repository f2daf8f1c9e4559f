"""``sdfrender reconstruct``: fit codes to the shapes of a split with the network frozen, and mesh them.

Outputs, per split, in ``EXP/reconstructions/<split>/``:
``codes/<class>/<id>.pt`` (the fitted codes' state and the fit's losses),
``meshes/<class>/<id>.ply`` (unit-sphere frame; ``--original-frame`` also
writes ``meshes_original/`` in the mesh's input frame) and
``reconstruct.json`` (per shape: status or error, seconds for fit and mesh,
SDF evaluations used by meshing and by a dense grid). Every file is written
atomically and finished shapes are skipped, so a run resumes.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .atomic_io import atomic_open, write_json, write_ply
from .dataset_layout import DatasetLayout
from .normalization import Normalization

DATASET_RECORD = "dataset.json"


class ReconstructError(RuntimeError):
    """A problem with the whole run, with a one-line message."""


@dataclass(frozen=True)
class ReconstructionLayout:
    experiment: Path
    split: str

    @property
    def root(self) -> Path:
        return self.experiment / "reconstructions" / self.split

    @property
    def manifest(self) -> Path:
        return self.root / "reconstruct.json"

    def code(self, shape_id: str) -> Path:
        return self.root / "codes" / f"{shape_id}.pt"

    def mesh(self, shape_id: str, original_frame: bool = False) -> Path:
        return self.root / ("meshes_original" if original_frame else "meshes") / f"{shape_id}.ply"


def record_dataset(experiment: Path, data: Path, split: str) -> None:
    """Remember which dataset an experiment was trained on (read by reconstruct and evaluate)."""
    write_json(Path(experiment) / DATASET_RECORD, {"data": str(Path(data).resolve()), "split": split})


def experiment_dataset(experiment: Path, data: Path | None) -> DatasetLayout:
    if data is not None:
        return DatasetLayout(Path(data))
    record = Path(experiment) / DATASET_RECORD
    if not record.is_file():
        raise ReconstructError(f"{experiment}: no {DATASET_RECORD} says which dataset it was trained on; pass --data")
    return DatasetLayout(Path(json.loads(record.read_text())["data"]))


def reconstruct(experiment: Path, split: str, data: Path | None, source: str, resolution: int,
                fit, original_frame: bool = False, progress: bool = True) -> dict:
    """Fit and mesh every shape of ``split``; return the manifest."""
    from tqdm import tqdm

    from model.checkpoint import load_trained
    from model.field import ShapeField, default_precision
    from model.fitting import fit_shape
    from model.meshing import extract_mesh

    model, trained_ids, spec = load_trained(experiment)
    dataset = experiment_dataset(experiment, data)
    shape_ids = dataset.split_shapes(split)
    untrained = sorted(set(shape_ids) - set(trained_ids))
    if source == "learned" and untrained:
        raise ReconstructError(f"--input learned meshes training shapes only; split {split!r} has shapes the experiment "
                               f"was not trained on, e.g. {', '.join(untrained[:3])}")
    layout = ReconstructionLayout(Path(experiment), split)
    manifest = json.loads(layout.manifest.read_text()) if layout.manifest.is_file() else {"shapes": {}}
    settings = {"input": source, "resolution": resolution, "fit": fit.__dict__ if fit is not None else None}
    if manifest.get("settings", settings) != settings:
        raise ReconstructError(f"{layout.root} holds reconstructions with other settings ({manifest['settings']}); delete it first")
    manifest["settings"] = settings
    precision = fit.precision if fit is not None else default_precision()
    bar = tqdm(shape_ids, desc=f"reconstruct {split}", unit="shape", disable=not progress, file=sys.stderr)
    for shape_id in bar:
        if manifest["shapes"].get(shape_id, {}).get("status") == "ok" and layout.mesh(shape_id).is_file():
            continue
        record = {"status": "ok"}
        start = time.perf_counter()
        if source == "learned":
            fitted, losses = _learned_shape(model, spec, trained_ids, shape_id), []
        else:
            try:
                positive, negative = _fit_samples(dataset, shape_id, source)
            except (OSError, KeyError, ValueError) as error:
                manifest["shapes"][shape_id] = {"status": "failed", "error": f"{shape_id}: cannot read its samples ({error})"}
                bar.write(f"error: {manifest['shapes'][shape_id]['error']}", file=sys.stderr)
                write_json(layout.manifest, manifest)
                continue
            fitted, losses = fit_shape(model.network, spec.training, positive, negative, fit)
        fitted_at = time.perf_counter()
        with atomic_open(layout.code(shape_id)) as handle:
            torch.save({"codes": fitted.codes.state_dict(), "losses": losses}, handle)
        mesh = extract_mesh(ShapeField(fitted, 0).meshing_sdf(precision, resolution), resolution)
        record.update(fit_loss=losses[-1] if losses else None, fit_seconds=round(fitted_at - start, 2),
                      mesh_seconds=round(time.perf_counter() - fitted_at, 2),
                      evaluations=mesh.evaluations, dense_evaluations=mesh.dense_evaluations)
        if mesh.ok:
            write_ply(layout.mesh(shape_id), mesh.vertices, mesh.faces)
            if original_frame:
                normalization = Normalization.from_npz(np.load(dataset.normalization(shape_id)))
                write_ply(layout.mesh(shape_id, True), normalization.invert(mesh.vertices), mesh.faces)
        else:
            record.update(status="failed", error=f"{shape_id}: {mesh.message}")
            bar.write(f"error: {record['error']}", file=sys.stderr)
        manifest["shapes"][shape_id] = record
        write_json(layout.manifest, manifest)
    return manifest


def _learned_shape(model, spec, trained_ids: list[str], shape_id: str):
    """A one-shape auto-decoder holding the code (and local MLP) that training learned for ``shape_id``."""
    from model.network import AutoDecoder, new_codes

    index = trained_ids.index(shape_id)
    learned = AutoDecoder(model.network, new_codes(model.network, spec.training, 1))
    state = {name: value[index:index + 1].clone() for name, value in model.codes.state_dict().items()}
    learned.codes.load_state_dict(state)
    return learned.eval()


def _fit_samples(dataset: DatasetLayout, shape_id: str, source: str) -> tuple[torch.Tensor, torch.Tensor]:
    from model.fitting import surface_point_samples

    if source == "sdf":
        with np.load(dataset.samples(shape_id)) as data:
            return torch.from_numpy(data["pos"].astype(np.float32)), torch.from_numpy(data["neg"].astype(np.float32))
    with np.load(dataset.surface(shape_id)) as data:
        points, normals = (torch.from_numpy(data[key].astype(np.float32)) for key in ("points", "normals"))
    return surface_point_samples(points, normals)
