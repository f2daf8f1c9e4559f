"""``sdfrender reconstruct``: fit codes to the shapes of a split with the network frozen, and mesh them.

Outputs, per split and input, in ``EXP/reconstructions/<split>/<input>/`` (``<input>-<tag>/`` under a
tag; reconstructions of a split from different inputs or settings sit side by side):
``codes/<class>/<id>.pt`` (the fitted codes' state and the fit's losses),
``meshes/<class>/<id>.ply`` (unit-sphere frame; ``--original-frame`` also
writes ``meshes_original/`` in the mesh's input frame) and
``fitting_views/<class>/<id>/`` (view fits: per view the target's and the
fitted code's depth and their depth error, as PNGs) and ``reconstruct.json``
(per shape: status or error, the fit's first, final and best loss and the
iteration of the best, for a view fit each level's mean loss over its first and
last iterations, a ``fit_flag`` where the fit looks wrong
(:mod:`sdfrender.experiment.fit_diagnostics`), seconds for fit and mesh (a shape fitted in a batch
of ``fit_batch`` shapes: its share of the batch's seconds), SDF evaluations used by meshing and by a dense grid). Every file is written
atomically and finished shapes are skipped, so a run resumes; temporaries of
an interrupted run are removed. One process writes a split's folder at a time, or the shards of one
run side by side (:mod:`sdfrender.utils.shards`): each writes its records into its shard folder,
and :func:`merge_reconstruction` folds them into ``reconstruct.json`` (a whole run does that first).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from sdfrender.data.dataset_layout import DatasetLayout
from sdfrender.data.normalization import Normalization
from sdfrender.experiment.layout import (
    ReconstructError, ReconstructionLayout, experiment_dataset, input_name, input_tag, read_manifest, reconstructed_inputs,
)
from sdfrender.utils.atomic_io import atomic_open, stale_temporaries, write_json, write_ply
from sdfrender.utils.folder_lock import exclusive_folder
from sdfrender.utils.shards import WHOLE, Shard, locked_for, remove_shard_folders, shard_folders


def reconstruct(experiment: Path, split: str, data: Path | None, source: str, resolution: int, fit,
                original_frame: bool = False, progress: bool = True, tag: str = "", shard: Shard = WHOLE, batch: int = 1) -> dict:
    """Fit and mesh every shape of ``split`` (of ``shard``) to ``source`` (one of RECONSTRUCTION_INPUTS), into the
    input folder named by ``source`` and ``tag``; return the manifest (a shard's: its own shapes). ``batch``:
    SDF-sample and point fits of that many shapes at once (:func:`sdfrender_model.fitting.fit_shapes`)."""
    from sdfrender_model.checkpoint import load_trained

    trained = model, trained_ids, spec = load_trained(experiment)
    if source == "views" and fit.images:  # the user's own images: every file checked before any fit
        from sdfrender.experiment.view_images import image_shapes, image_views

        if original_frame:
            raise ReconstructError("--original-frame needs the dataset's normalization; images are fitted in the unit-sphere frame")
        dataset, shape_ids = None, image_shapes(Path(fit.images))
        frames = list(range(fit.views)) if fit.views else None
        targets = {shape_id: image_views(Path(fit.images), shape_id, frames) for shape_id in shape_ids}
    else:
        dataset, targets = experiment_dataset(experiment, data), None
        shape_ids = dataset.split_shapes(split)
    untrained = sorted(set(shape_ids) - set(trained_ids))
    if source == "learned" and untrained:
        raise ReconstructError(f"--input learned meshes training shapes only; split {split!r} has shapes the experiment "
                               f"was not trained on, e.g. {', '.join(untrained[:3])}")
    reconstructed_inputs(experiment, split)  # refuses a split folder of the layout without input folders
    layout = ReconstructionLayout(Path(experiment), split, input_name(source, tag))
    with locked_for(shard, layout.root, "reconstruct") as records:
        if shard.whole:
            _merge_shards(layout)
        return _reconstruct_shapes(records / layout.manifest.name, shard.take(shape_ids), layout, dataset, trained, source,
                                   resolution, fit, original_frame, progress, targets, batch)


def merge_reconstruction(layout: ReconstructionLayout) -> dict:
    """Fold the records of the shards of ``layout``'s folder into its reconstruct.json; return the merged manifest."""
    with exclusive_folder(layout.root, "merge"):
        return _merge_shards(layout)


def _merge_shards(layout: ReconstructionLayout) -> dict:
    """:func:`merge_reconstruction` with the folder's exclusive lock held: the records of every shard and of
    reconstruct.json in one manifest (a shape's successful record over a failed one), the shard folders
    and stale temporaries removed."""
    manifests = _every_manifest(layout)
    merged = manifests[0] if layout.manifest.is_file() else {"shapes": {}}
    if len(manifests) > (1 if layout.manifest.is_file() else 0):  # shards have records
        shapes = {}
        for manifest in manifests:
            for shape_id, record in manifest["shapes"].items():
                if shapes.get(shape_id, {}).get("status") != "ok" or record.get("status") == "ok":
                    shapes[shape_id] = record
        merged = {"settings": manifests[0].get("settings"), "shapes": dict(sorted(shapes.items()))}
        write_json(layout.manifest, merged)
    remove_shard_folders(layout.root)
    for temporary in stale_temporaries(layout.root, ReconstructionLayout.SUBFOLDERS, (layout.manifest.name,)):
        temporary.unlink()
    return merged


def _every_manifest(layout: ReconstructionLayout) -> list[dict]:
    """reconstruct.json and each shard's records, those that exist; refuses records made with other settings."""
    paths = [layout.manifest, *(folder / layout.manifest.name for folder in shard_folders(layout.root))]
    manifests = [(path, read_manifest(path)) for path in paths if path.is_file()]
    for path, manifest in manifests[1:]:
        if manifest.get("settings") != manifests[0][1].get("settings"):
            raise ReconstructError(f"{path}: reconstructions with other settings than {manifests[0][0]} "
                                   f"({manifest.get('settings')}); delete one of them")
    return [manifest for _, manifest in manifests]


def _reconstruct_shapes(records: Path, shape_ids, layout, dataset, trained, source, resolution, fit, original_frame, progress,
                        targets, batch: int) -> dict:
    """Reconstruct ``shape_ids`` into ``layout``, recording each in the manifest ``records`` (reconstruct.json, or
    a shard's), skipping those any manifest of the folder records as done; SDF-sample and point fits ``batch``
    shapes at a time. ``targets``: where the views come from the user's images, each shape's ``views_at`` (else
    the views are rendered from the dataset's meshes)."""
    from tqdm import tqdm

    from sdfrender.experiment.fit_diagnostics import fit_flag, training_loss
    from sdfrender.experiment.view_fitting import loss_summary
    from sdfrender_model.field import ShapeField, default_precision
    from sdfrender_model.fitting import FitSpec
    from sdfrender_model.meshing import extract_mesh

    trained_loss = training_loss(layout.experiment)
    manifest = read_manifest(records) if records.is_file() else {"shapes": {}}
    settings = json.loads(json.dumps({"input": source, "resolution": resolution, "fit": fit.__dict__ if fit is not None else None}))
    if input_tag(layout.input):
        settings["tag"] = input_tag(layout.input)
    done = {}
    for other in _every_manifest(layout):
        if other.get("settings", settings) != settings:
            raise ReconstructError(f"{layout.root} holds reconstructions with other settings ({other['settings']}); delete it first")
        done.update((shape_id, record) for shape_id, record in other["shapes"].items() if record.get("status") == "ok")
    manifest["settings"] = settings
    precision = fit.precision if isinstance(fit, FitSpec) else default_precision()  # view fits and learned codes have none
    pending = [shape_id for shape_id in shape_ids if not (shape_id in done and layout.mesh(shape_id).is_file())]
    bar = tqdm(total=len(shape_ids), initial=len(shape_ids) - len(pending), desc=f"reconstruct {layout.split} ({layout.input})",
               unit="shape", disable=not progress, file=sys.stderr)
    for group in [pending[first:first + batch] for first in range(0, len(pending), batch)]:
        inputs = {}
        for shape_id in group:
            try:
                inputs[shape_id] = _shape_inputs(dataset, shape_id, source, original_frame, targets is None)
            except (OSError, ValueError) as error:  # SampleError, MeshError, ArrayFileError: this shape's inputs
                manifest["shapes"][shape_id] = {"status": "failed", "error": f"{shape_id}: cannot read its inputs ({error})"}
                bar.write(f"error: {manifest['shapes'][shape_id]['error']}", file=sys.stderr)
                write_json(records, manifest)
                bar.update()
        for shape_id, (fitted, losses, fit_seconds) in _fit_group(inputs, dataset, trained, source, fit, progress, targets,
                                                                  layout).items():
            record = {"status": "ok"} if len(inputs) == 1 else {"status": "ok", "fit_batch": len(inputs)}
            meshing_start = time.perf_counter()
            with atomic_open(layout.code(shape_id)) as handle:
                torch.save({"codes": fitted.codes.state_dict(), "losses": losses}, handle)
            mesh = extract_mesh(ShapeField(fitted, 0).meshing_sdf(precision, resolution), resolution)
            summary = loss_summary(losses, list(zip(fit.levels, fit.iterations)) if source == "views" else ())
            flag = fit_flag(summary, source, trained_loss)
            if flag:
                record["fit_flag"] = flag
                bar.write(f"warning: {shape_id}: {flag}", file=sys.stderr)
            record.update(fit_losses=summary, fit_seconds=round(fit_seconds, 2),
                          mesh_seconds=round(time.perf_counter() - meshing_start, 2),
                          evaluations=mesh.evaluations, dense_evaluations=mesh.dense_evaluations)
            if mesh.ok:
                write_ply(layout.mesh(shape_id), mesh.vertices, mesh.faces)
                normalization = inputs[shape_id][0]
                if normalization is not None:
                    write_ply(layout.mesh(shape_id, True), normalization.invert(mesh.vertices), mesh.faces)
            else:
                record.update(status="failed", error=f"{shape_id}: {mesh.message}")
                bar.write(f"error: {record['error']}", file=sys.stderr)
            manifest["shapes"][shape_id] = record
            write_json(records, manifest)
            bar.update()
    return manifest


def _shape_inputs(dataset: DatasetLayout | None, shape_id: str, source: str, original_frame: bool, views_from_mesh: bool):
    """(normalization or None, SDF samples or None) of a shape, read before its fit: an OSError or ValueError
    naming the file where they cannot be read."""
    from sdfrender_model.array_files import read_npz

    normalization = Normalization.from_npz(read_npz(dataset.normalization(shape_id), ("offset", "scale"))) \
        if original_frame else None
    samples = None if source in ("learned", "views") else _fit_samples(dataset, shape_id, source)
    if source == "views" and views_from_mesh and not dataset.mesh(shape_id).is_file():
        raise OSError(f"{dataset.mesh(shape_id)}: missing (the views are rendered from the dataset's mesh)")
    return normalization, samples


def _fit_group(inputs: dict, dataset, trained, source: str, fit, progress: bool, targets, layout) -> dict:
    """shape id -> (fitted one-shape model, loss per iteration, seconds of its fit) for the shapes of ``inputs``:
    SDF-sample and point fits of the group in one batch (each shape's seconds its share of the batch's),
    view fits (with their fitting views written) and learned codes one shape at a time."""
    from sdfrender.experiment.view_fitting import fit_views, fitted_images, mean_codes, write_fitting_views
    from sdfrender_model.fitting import fit_shapes

    model, trained_ids, spec = trained
    if source in ("sdf", "points") and inputs:
        start = time.perf_counter()
        fits = fit_shapes(model.network, spec.training, [samples for _, samples in inputs.values()], fit)
        share = (time.perf_counter() - start) / len(inputs)
        return {shape_id: (fitted, losses, share) for shape_id, (fitted, losses) in zip(inputs, fits)}
    fitted_shapes = {}
    for shape_id in inputs:
        start = time.perf_counter()
        if source == "views":
            views_at = targets[shape_id] if targets is not None else _mesh_views(dataset.mesh(shape_id), fit)
            fitted, losses = fit_views(model.network, spec.training, mean_codes(model), views_at, fit, progress, shape_id)
            write_fitting_views(layout.fitting_views(shape_id), fitted_images(fitted, views_at(fit.levels[-1])))
        else:
            fitted, losses = _learned_shape(model, spec, trained_ids, shape_id), []
        fitted_shapes[shape_id] = (fitted, losses, time.perf_counter() - start)
    return fitted_shapes


def _mesh_views(mesh: Path, fit):
    """Mitsuba's images of a shape's mesh over the fit's rig (its first ``fit.views`` frames, or all)."""
    from sdfrender.experiment.view_fitting import mesh_views
    from sdfrender.render.rigs import load_rig

    return mesh_views(mesh, fit.rig, list(range(fit.views or load_rig(fit.rig).frames)))


def _learned_shape(model, spec, trained_ids: list[str], shape_id: str):
    """A one-shape auto-decoder holding the code (and local MLP) that training learned for ``shape_id``."""
    from sdfrender_model.network import AutoDecoder

    return AutoDecoder.one_shape(model.network, spec.training, model.shape_codes(trained_ids.index(shape_id))).eval()


def _fit_samples(dataset: DatasetLayout, shape_id: str, source: str) -> tuple[torch.Tensor, torch.Tensor]:
    from sdfrender.data.surface_samples import read_surface
    from sdfrender_model.fitting import surface_point_samples
    from sdfrender_model.samples import read_samples

    if source == "sdf":
        pos, neg = read_samples(dataset.samples(shape_id))
        return torch.from_numpy(pos), torch.from_numpy(neg)
    points, normals = read_surface(dataset.surface(shape_id), None, None)
    return surface_point_samples(*(torch.from_numpy(array.astype(np.float32)) for array in (points, normals)))
