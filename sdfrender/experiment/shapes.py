"""Find a shape of an experiment by id: a training shape (its learned code) or a reconstructed one (its fitted code)."""

from __future__ import annotations

import difflib
from dataclasses import dataclass
from pathlib import Path


class ShapeNotFound(LookupError):
    """An unknown shape id; the message lists near matches."""


@dataclass
class ExperimentShape:
    shape_id: str
    field: object            # sdfrender_model.field.ShapeField
    source: str              # "train" or "reconstructions/<split>/<input>"
    gt_mesh: object          # the normalized GT mesh, when at hand: the dataset's file, or (vertices, faces)
    gt_source: str | None    # where the GT mesh came from (for render.json)


def reconstructed_ids(experiment: Path) -> dict[str, Path]:
    """Every fitted code below EXP/reconstructions, by shape id (the first split's and input's where
    several hold the shape, in sorted order)."""
    from sdfrender.utils.atomic_io import is_temporary

    found = {}
    for code in sorted(Path(experiment).glob("reconstructions/*/*/codes/*/*.pt")):
        if not is_temporary(code):  # a write that was interrupted, not a shape
            found.setdefault(f"{code.parent.name}/{code.stem}", code)
    return found


def reconstructed_field(trained, code: Path):
    """The field of a fitted code file (``EXP/reconstructions/<split>/<input>/codes/...``) around the trained network."""
    from sdfrender_model.checkpoint import CheckpointError, load_tensors
    from sdfrender_model.field import ShapeField
    from sdfrender_model.network import AutoDecoder

    model, _, spec = trained
    state = load_tensors(code, "fitted code file")
    try:
        fitted = AutoDecoder.one_shape(model.network, spec.training, state["codes"])
    except (KeyError, TypeError, RuntimeError, AttributeError):
        raise CheckpointError(f"{code}: not a fitted code of this experiment's network") from None
    return ShapeField(fitted, 0)


def load_shape(experiment: Path, shape_id: str, trained=None) -> ExperimentShape:
    """The field of ``shape_id`` (``<class>/<id>``); ``trained`` = load_trained(experiment) if already loaded."""
    from sdfrender.experiment.layout import ReconstructError, ReconstructionLayout, experiment_dataset
    from sdfrender.experiment.shipped_default import SHIPPED_EXPERIMENT, shipped_gt_mesh
    from sdfrender_model.checkpoint import load_trained
    from sdfrender_model.field import ShapeField

    trained = trained or load_trained(Path(experiment))
    model, shape_ids, _ = trained
    reconstructed = reconstructed_ids(experiment)
    if shape_id in shape_ids:
        field, source = ShapeField(model, shape_ids.index(shape_id)), "train"
    elif shape_id in reconstructed:
        field = reconstructed_field(trained, reconstructed[shape_id])
        layout = ReconstructionLayout.of_code(Path(experiment), reconstructed[shape_id])
        source = f"reconstructions/{layout.split}/{layout.input}"
    else:
        known = sorted(set(shape_ids) | set(reconstructed))
        near = difflib.get_close_matches(shape_id, known, n=5, cutoff=0.5)
        hint = f"; did you mean {', '.join(near)}?" if near else f"; it has {len(known)} shapes, e.g. {', '.join(known[:3])}"
        raise ShapeNotFound(f"{experiment}: no shape {shape_id!r} among its training or reconstructed shapes{hint}")
    try:
        mesh = experiment_dataset(Path(experiment), None).mesh(shape_id)
    except ReconstructError:
        mesh = None
    if mesh is not None and mesh.is_file():
        return ExperimentShape(shape_id, field, source, mesh, str(mesh))
    if Path(experiment).resolve() == SHIPPED_EXPERIMENT.resolve():  # no dataset: its meshes are shipped or generated
        found = shipped_gt_mesh(shape_id)
        if found is not None:
            return ExperimentShape(shape_id, field, source, (found[0].vertices, found[0].faces), found[1])
    return ExperimentShape(shape_id, field, source, None, None)
