"""Write files so that a crash or Ctrl-C never leaves a half-written one.

Everything is written to ``<name>.tmp-<pid><suffix>`` beside the target and
renamed over it; leftovers of interrupted runs are found by
:func:`stale_temporaries`, which recognizes only names of that form, inside
the folders sdfrender writes, so a user's own ``notes.tmp-final.tex`` is
never taken for one.
"""

from __future__ import annotations

import json
import os
import re
import shutil
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Iterator

import numpy as np

TEMP_MARK = ".tmp-"
# <stem>.tmp-<pid><suffix> (temporary_path) and <name>.tmp-<pid> (sdfrender_model.checkpoint.atomic_write)
TEMPORARY_NAME = re.compile(re.escape(TEMP_MARK) + r"[0-9]+(\.[A-Za-z0-9]+)?$")


def temporary_path(path: Path) -> Path:
    return path.with_name(f"{path.stem}{TEMP_MARK}{os.getpid()}{path.suffix}")


@contextmanager
def atomic_open(path: Path | str, mode: str = "wb") -> Iterator[IO]:
    """Open a temporary beside ``path``; rename it over ``path`` only on success."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = temporary_path(path)
    try:
        with open(temporary, mode) as handle:
            yield handle
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(temporary, path)
    finally:
        temporary.unlink(missing_ok=True)


def write_json(path: Path | str, data) -> None:
    with atomic_open(path, "w") as handle:
        json.dump(data, handle, indent=2, sort_keys=False)
        handle.write("\n")


def write_npz(path: Path | str, **arrays: np.ndarray) -> None:
    with atomic_open(path, "wb") as handle:
        np.savez(handle, **arrays)


def copy_file(source: Path | str, target: Path | str) -> None:
    """``source``'s bytes as ``target``, written as every other output is (a temporary, then a rename)."""
    with open(source, "rb") as original, atomic_open(target, "wb") as handle:
        shutil.copyfileobj(original, handle)


def write_npy(path: Path | str, array: np.ndarray) -> None:
    with atomic_open(path, "wb") as handle:
        np.save(handle, array)


def write_ply(path: Path | str, vertices: np.ndarray, faces: np.ndarray) -> None:
    """A triangle mesh as binary PLY, vertices and faces exactly as given."""
    import trimesh

    data = trimesh.Trimesh(vertices, faces, process=False).export(file_type="ply")
    with atomic_open(path, "wb") as handle:
        handle.write(data)


def is_temporary(path: Path) -> bool:
    """Whether ``path`` is named as sdfrender names its temporaries."""
    return TEMPORARY_NAME.search(Path(path).name) is not None


def stale_temporaries(root: Path, subfolders: tuple[str, ...], files: tuple[str, ...] = ()) -> list[Path]:
    """Temporaries left behind by interrupted writes: anywhere below ``root``'s ``subfolders`` (the
    folders sdfrender writes there), and those of the ``files`` it writes in ``root`` itself; nowhere else."""
    root = Path(root)
    candidates = [path for name in files for path in root.glob(f"{Path(name).stem}{TEMP_MARK}*{Path(name).suffix}")]
    for name in subfolders:
        candidates += (root / name).rglob(f"*{TEMP_MARK}*")
    return sorted(path for path in candidates if path.is_file() and not path.is_symlink() and is_temporary(path))
