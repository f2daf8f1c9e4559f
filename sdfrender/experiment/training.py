"""Train an experiment on a split of a prepared dataset: the samples read and checked, the experiment
folder locked against a second writer, and the dataset recorded for reconstruct and evaluate."""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

from sdfrender.data.dataset_layout import DatasetLayout
from sdfrender.experiment.layout import record_dataset
from sdfrender.utils.folder_lock import exclusive_folder


def train_on_dataset(spec, data: Path, split: str, out: Path, options) -> dict:
    """Train (or with ``options.resume`` resume) ``spec`` on ``split`` of the dataset ``data`` into
    ``out``; return :func:`sdfrender_model.training.train`'s summary plus ``shapes`` and ``writer`` (whether this
    process writes: under torchrun only rank 0 locks the folder, records the dataset and reports)."""
    from sdfrender_model.samples import SampleError, ShapeSamples
    from sdfrender_model.training import train

    layout = DatasetLayout(Path(data))
    shape_ids = layout.split_shapes(split)
    missing = [shape_id for shape_id in shape_ids if not layout.samples(shape_id).is_file()]
    if missing:
        raise SampleError(f"{layout.samples(missing[0])}: missing ({len(missing)} shapes of split {split!r} have no "
                          "samples); run prepare")
    samples = ShapeSamples.load(shape_ids, [layout.samples(shape_id) for shape_id in shape_ids])
    writes = os.environ.get("RANK", "0") == "0"
    with exclusive_folder(out, "train") if writes else contextlib.nullcontext():
        summary = train(spec, samples, Path(out), options)
        if writes:
            record_dataset(out, data, split)
    return {**summary, "shapes": len(shape_ids), "writer": writes}
