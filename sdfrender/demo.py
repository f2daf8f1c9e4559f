"""``sdfrender demo``: the whole loop on the shipped default model, offline, in a few minutes.

Steps, all into OUT (default ``out/demo``), each resumable:
1. ``OUT/meshes``: the shipped CC0 meshes (Spot, Bob) and the generated
   solids (:mod:`sdfrender.data.generated_shapes`): the shapes of the default model;
2. ``OUT/data``: ``prepare`` of those meshes (all in split ``train``);
3. ``OUT/experiment``: a copy of the shipped default (``scenes/default``),
   or with ``--retrain`` a model trained from scratch by the command that
   made the shipped one (docs/commands.md, 'sdfrender demo');
4. ``reconstruct --input learned``: the meshes of the model's own codes;
5. ``evaluate``: mesh metrics, renders over the ``evaluation`` rig (the
   turntables: GT, neural and error maps) and image metrics, in
   ``OUT/experiment/eval/train/learned/``.
"""

from __future__ import annotations

import shutil
from pathlib import Path

from sdfrender.experiment.shipped_default import SHIPPED_EXPERIMENT, SHIPPED_FILES
from sdfrender.utils.resources import SCENES

DEFAULT_SPEC = SHIPPED_EXPERIMENT / "default.json"


def train_precision() -> str:
    """That of the command that made the shipped model (``train --spec scenes/default/default.json --data
    OUT/data --precision bf16``): bf16, fp32 on a CPU that computes no bf16 natively (emulated bf16 is far
    slower)."""
    from sdfrender_model.field import default_precision

    return default_precision()


def demo_meshes(folder: Path) -> list[Path]:
    """The default model's shapes as mesh folders (class = folder name)."""
    from sdfrender.data.generated_shapes import write_generated_meshes

    cc0 = folder / "cc0"
    cc0.mkdir(parents=True, exist_ok=True)
    for mesh in sorted((SCENES / "meshes" / "cc0").glob("*.obj")):
        shutil.copy2(mesh, cc0 / mesh.name)
    write_generated_meshes(folder / "generated")
    return [cc0, folder / "generated"]


def install_shipped(experiment: Path) -> None:
    """Copy the shipped default's spec, checkpoint and training log into a fresh experiment folder."""
    for relative in SHIPPED_FILES:
        target = experiment / relative
        if not target.is_file():
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(SHIPPED_EXPERIMENT / relative, target)


def run_demo(out: Path, retrain: bool = False, progress: bool = True) -> dict:
    from sdfrender.data.prepare import PrepareConfig, PrepareError, prepare_dataset
    from sdfrender.eval.evaluate import evaluate
    from sdfrender.experiment.layout import record_dataset
    from sdfrender.experiment.reconstruct import reconstruct
    from sdfrender.experiment.shipped_default import shipped_experiment
    from sdfrender.render.evaluators import resolve_evaluator
    from sdfrender.render.turntable import DEFAULT_EVALUATOR
    from sdfrender.utils.folder_lock import exclusive_folder

    out = Path(out)
    with exclusive_folder(out, "demo"):
        sources = demo_meshes(out / "meshes")
        data = out / "data"
        summary = prepare_dataset(PrepareConfig(sources=sources, out=data, test_fraction=0.0), progress=progress)
        if summary.failed:
            raise PrepareError(f"prepare failed on {summary.failures}")
        experiment = out / "experiment"
        if retrain:
            _retrain(experiment, data, progress)
        else:
            shipped_experiment()
            install_shipped(experiment)
        record_dataset(experiment, data, "train")
        reconstruct(experiment, "train", None, "learned", 256, None, progress=progress)
        return evaluate(experiment, "train", images=True, evaluator=resolve_evaluator(DEFAULT_EVALUATOR), progress=progress,
                        input="learned")


def _retrain(experiment: Path, data: Path, progress: bool) -> None:
    """Train the default spec from scratch as the shipped model was made (resuming a run cut short)."""
    from sdfrender.experiment.training import train_on_dataset
    from sdfrender_model.spec import load_spec
    from sdfrender_model.training import TrainOptions

    options = TrainOptions(precision=train_precision(), progress=progress,
                           resume=(experiment / "checkpoints" / "latest.pt").is_file())
    train_on_dataset(load_spec(DEFAULT_SPEC), data, "train", experiment, options)
