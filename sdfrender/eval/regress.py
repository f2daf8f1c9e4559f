"""``sdfrender regress EXP``: guard an experiment's renders against unintended change.

Renders each of the experiment's training shapes (its learned codes) with
the neural tracer over the ``regression`` rig and compares the depth and
normal images with references stored in ``EXP/regress/references/<id>/``
(:mod:`sdfrender.eval.image_regression`, the comparison of the project's own
suite). The first run, or ``--update``, stores the references; later runs
exit 1 when any shape changed and write a diff page per changed shape into
``EXP/regress/changes/<id>/index.html``. A missing or unreadable reference is
no change: it stops the run before any rendering (exit 2), and ``--update``
replaces it. One process writes ``EXP/regress`` at a time, or the shards of one
run (``--shard``, torchrun: :mod:`sdfrender.utils.shards`), each with its part of
the shapes; :func:`merge_regression` joins what they found.
"""

from __future__ import annotations

import shutil
import sys
from dataclasses import dataclass
from pathlib import Path

from sdfrender.data.shape_ids import check_shape_id
from sdfrender.eval.image_regression import (
    SET_FILE, Comparison, RenderSet, RenderSetError, Tolerance, compare_render_sets, load_render_set, save_render_set,
    write_diff_page,
)
from sdfrender.experiment.layout import ExperimentLayout
from sdfrender.render.image_metrics import view_metrics
from sdfrender.utils.atomic_io import write_json
from sdfrender.utils.folder_lock import exclusive_folder
from sdfrender.utils.shards import WHOLE, Shard, locked_for, remove_shard_folders, shard_records

DEFAULT_RIG = "regression"
OUTCOME_FILE = "regress.json"  # a shard's outcome, in its shard folder


class RegressError(ValueError):
    """References that cannot be compared with this run, with what to do."""


@dataclass
class RegressResult:
    stored: list[str]               # shapes whose references this run wrote
    comparisons: list[Comparison]   # against the references found (with --update: what the update changed)
    pages: dict[str, Path]          # diff page of each changed shape (not with --update)

    @property
    def changed(self) -> list[Comparison]:
        return [comparison for comparison in self.comparisons if not comparison.passed]

    def outcome(self) -> dict:
        """What the run found, as JSON: the shapes stored, and per shape compared whether it passed, the
        comparison's summary and its diff page."""
        return {"stored": self.stored, "compared": [
            {"shape": comparison.name, "passed": comparison.passed, "summary": comparison.summary(),
             "page": str(self.pages[comparison.name]) if comparison.name in self.pages else None}
            for comparison in self.comparisons]}


def neural_about(rig, evaluator) -> dict:
    """What a neural render set records about how it was made."""
    return {"rig": rig.to_dict(), "evaluator": evaluator if isinstance(evaluator, str) else evaluator.name}


def render_views(rig, field=None, gt_mesh=None, evaluator="torch") -> tuple[RenderSet | None, RenderSet | None]:
    """The neural and GT render sets of one shape over ``rig``; with both, the neural views' derived
    metrics are their image metrics against GT. Rendered to be the same on every CPU (``portable``), so
    references made on one compare with renders on another."""
    from sdfrender.render.turntable import ShapeRenderer

    renderer = ShapeRenderer(rig, field, gt_mesh, evaluator, portable=True)
    views = [renderer.view(frame) for frame in range(rig.frames)]
    about = neural_about(rig, evaluator)
    neural = gt = None
    if renderer.evaluator is not None:
        derived = [view_metrics(view.neural, view.gt) for view in views] if gt_mesh is not None else []
        neural = RenderSet([view.neural for view in views], about, derived)
    if gt_mesh is not None:
        gt = RenderSet([view.gt for view in views], {"rig": rig.to_dict(), "renderer": "mitsuba"})
    return neural, gt


def regress(experiment: Path, update: bool = False, shapes: list[str] | None = None, evaluator: str = "torch",
            rig_name: str = DEFAULT_RIG, tolerance: Tolerance = Tolerance(), progress: bool = True,
            shard: Shard = WHOLE) -> dict:
    """Render and compare (or with ``update`` store) ``shapes`` (default: every training shape; a ``shard``'s
    part of them); return :meth:`RegressResult.outcome`, which a shard also records in its shard folder's
    ``regress.json`` for :func:`merge_regression`."""
    from tqdm import tqdm

    from sdfrender.experiment.shapes import ShapeNotFound
    from sdfrender.render.rigs import load_rig
    from sdfrender_model.checkpoint import checkpoint_path, load_trained
    from sdfrender_model.field import ShapeField

    experiment = Path(experiment)
    rig = load_rig(rig_name)
    model, shape_ids, _ = load_trained(experiment)
    unknown = sorted(set(shapes or []) - set(shape_ids))
    if unknown:
        raise ShapeNotFound(f"{experiment}: no training shape {unknown[0]!r} (regress renders training shapes)")
    folders = ExperimentLayout(experiment)
    selected = shard.take(shapes or shape_ids)
    for shape_id in selected:  # before anything is rendered or written
        check_shape_id(shape_id, str(checkpoint_path(experiment)))
    references = {} if update else _references(folders, selected, neural_about(rig, evaluator))
    stored, comparisons, pages = [], [], {}
    with locked_for(shard, folders.regress, "regress") as records:
        for shape_id in tqdm(selected, desc="regress", unit="shape", disable=not progress, file=sys.stderr):
            result, _ = render_views(rig, ShapeField(model, shape_ids.index(shape_id)), None, evaluator)
            reference_folder = folders.reference(shape_id)
            if update or shape_id not in references:
                try:
                    comparisons.append(compare_render_sets(shape_id, load_render_set(reference_folder), result, tolerance))
                except RenderSetError:  # none yet, or one that cannot be read: replaced all the same
                    pass
                save_render_set(reference_folder, result)
                stored.append(shape_id)
                continue
            comparison = compare_render_sets(shape_id, references[shape_id], result, tolerance)
            comparisons.append(comparison)
            change_folder = folders.changes(shape_id)
            if comparison.passed:
                shutil.rmtree(change_folder, ignore_errors=True)
            else:
                pages[shape_id] = write_diff_page(change_folder, references[shape_id], result, comparison, *rig.depth_range())
        outcome = RegressResult(stored, comparisons, pages).outcome()
        if shard.whole:
            remove_shard_folders(folders.regress)  # superseded by this run
        else:
            write_json(records / OUTCOME_FILE, outcome)
    return outcome


def merge_regression(experiment: Path) -> dict:
    """The outcomes of the shards of a regress run as one (:meth:`RegressResult.outcome`); their folders are removed."""
    regress_folder = ExperimentLayout(Path(experiment)).regress
    merged = {"stored": [], "compared": []}
    with exclusive_folder(regress_folder, "merge"):
        for _, outcome in shard_records(regress_folder, OUTCOME_FILE, {"stored": list, "compared": list}):
            merged["stored"] += outcome["stored"]
            merged["compared"] += outcome["compared"]
        remove_shard_folders(regress_folder)
    return merged


def _references(folders: ExperimentLayout, shape_ids: list[str], about: dict) -> dict[str, RenderSet]:
    """The stored references of ``shape_ids`` (shapes without one are left out: theirs is stored); refused,
    before anything is rendered, when one cannot be read or was made with another rig or evaluator."""
    found = {}
    for shape_id in shape_ids:
        folder = folders.reference(shape_id)
        if not (folder / SET_FILE).is_file() and not any(folder.glob("*.exr")):
            continue
        try:
            found[shape_id] = load_render_set(folder)
        except RenderSetError as error:
            raise RegressError(f"{error}; run 'sdfrender regress --update' to replace the references") from None
        if found[shape_id].about != about:
            raise RegressError(f"{folder}: references made with {found[shape_id].about}, this run uses {about}; "
                               "pass the same --evaluator/--rig, or --update to replace them")
    return found
