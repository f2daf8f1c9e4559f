"""DeepSDF split files: ``{"<dataset>": {"<class>": ["<id>", ...]}}``."""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

import numpy as np

from sdfrender.data.shape_ids import ShapeIdError, check_shape_id
from sdfrender.utils.option_types import checked_text


class SplitError(ValueError):
    """A split file that cannot be read, with a one-line reason."""


def split_name_problem(name) -> str | None:
    """Why ``name`` cannot name a split (it becomes a file and a folder name), or None."""
    if not isinstance(name, str) or not name or name.startswith(".") or any(c in name for c in "/\\\0"):
        return "a split is named by a file name: not empty, no '/', '\\' or NUL, not beginning with '.'"
    return None


def check_split_name(name: str) -> str:
    problem = split_name_problem(name)
    if problem:
        raise SplitError(f"invalid split name {name!r}: {problem}")
    return name


split_name_argument = checked_text(split_name_problem, "split name")  # argparse type= of --split


def split_document(dataset: str, shape_ids: list[str]) -> dict:
    by_class: dict[str, list[str]] = defaultdict(list)
    for shape_id in sorted(shape_ids):
        shape_class, name = shape_id.split("/", 1)
        by_class[shape_class].append(name)
    return {dataset: dict(by_class)}


def random_split(shape_ids: list[str], test_fraction: float, seed: int) -> tuple[list[str], list[str]]:
    """Seeded train/test split, per class, so every class with 2+ shapes has a test shape."""
    train, test = [], []
    by_class: dict[str, list[str]] = defaultdict(list)
    for shape_id in sorted(shape_ids):
        by_class[shape_id.split("/", 1)[0]].append(shape_id)
    for index, shape_class in enumerate(sorted(by_class)):
        members = by_class[shape_class]
        order = np.random.default_rng([seed, index]).permutation(len(members))
        test_count = int(round(test_fraction * len(members)))
        if test_fraction > 0 and len(members) >= 2:
            test_count = min(max(test_count, 1), len(members) - 1)
        test += [members[i] for i in order[:test_count]]
        train += [members[i] for i in order[test_count:]]
    return sorted(train), sorted(test)


def read_split(path: Path | str) -> dict:
    """A validated DeepSDF split document."""
    path = Path(path)
    try:
        document = json.loads(path.read_text())
    except FileNotFoundError:
        raise SplitError(f"{path}: no such split file") from None
    except (OSError, json.JSONDecodeError) as error:
        raise SplitError(f"{path}: not a readable JSON split file ({error})") from None
    valid = isinstance(document, dict) and all(
        isinstance(classes, dict) and all(isinstance(ids, list) for ids in classes.values())
        for classes in document.values()
    )
    if not valid:
        raise SplitError(f'{path}: expected {{"<dataset>": {{"<class>": ["<id>", ...]}}}}')
    try:
        for shape_class, ids in ((c, ids) for classes in document.values() for c, ids in classes.items()):
            for name in ids:
                check_shape_id(f"{shape_class}/{name}" if isinstance(name, str) else name, str(path))
    except ShapeIdError as error:
        raise SplitError(str(error)) from None
    return document


def split_shape_ids(document: dict) -> list[str]:
    """The shape ids a split document lists, all datasets merged."""
    return [f"{shape_class}/{name}" for classes in document.values() for shape_class, ids in classes.items() for name in ids]


def keep_shapes(document: dict, shape_ids: set[str]) -> dict:
    """The split document restricted to ``shape_ids``, dataset keys unchanged."""
    return {
        dataset: {cls: [name for name in ids if f"{cls}/{name}" in shape_ids] for cls, ids in classes.items()}
        for dataset, classes in document.items()
    }
