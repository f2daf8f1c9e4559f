"""Arrays read from ``.npz`` files that may be corrupt, truncated or not ``.npz`` at all.

Every failure becomes one :class:`ArrayFileError` naming the file and the
reason (never a traceback, never advice to allow pickles: object arrays are
refused, since loading them could run code).
"""

from __future__ import annotations

import zipfile
import zlib
from pathlib import Path

import numpy as np


class ArrayFileError(ValueError):
    """An ``.npz`` file that cannot be read as the arrays asked for."""


def read_npz(path: Path | str, names: tuple[str, ...]) -> dict[str, np.ndarray]:
    """The arrays ``names`` of the ``.npz`` at ``path``, read whole."""
    path = Path(path)
    if not path.is_file():
        raise ArrayFileError(f"{path}: missing")
    if path.stat().st_size == 0:
        raise ArrayFileError(f"{path}: empty file")
    try:
        data = np.load(path, allow_pickle=False)
        if not isinstance(data, np.lib.npyio.NpzFile):
            raise ArrayFileError(f"{path}: not an .npz archive (a single array)")
        with data:
            absent = [name for name in names if name not in data.files]
            if absent:
                raise ArrayFileError(f"{path}: no array {absent[0]!r} (it holds {', '.join(data.files) or 'none'})")
            return {name: data[name] for name in names}
    except ArrayFileError:
        raise
    except ValueError as error:
        if "pickle" in str(error):
            raise ArrayFileError(f"{path}: not an .npz of plain arrays (object data or random bytes)") from None
        raise ArrayFileError(f"{path}: corrupt .npz ({error})") from None
    except (OSError, EOFError, zipfile.BadZipFile, zlib.error, KeyError) as error:
        reason = str(error).splitlines()[0] if str(error) else type(error).__name__
        raise ArrayFileError(f"{path}: corrupt or truncated .npz ({reason})") from None


def read_points(path: Path | str) -> np.ndarray:
    """An ``.npy`` file of (N, 3) finite points, as float32 (N may be 0)."""
    path = Path(path)
    if not path.is_file():
        raise ArrayFileError(f"{path}: missing")
    try:
        points = np.load(path, allow_pickle=False)
    except ValueError as error:
        if "pickle" in str(error):
            raise ArrayFileError(f"{path}: not an .npy of plain numbers (object data)") from None
        raise ArrayFileError(f"{path}: not a readable .npy array ({str(error).splitlines()[0]})") from None
    except (OSError, EOFError) as error:
        raise ArrayFileError(f"{path}: not a readable .npy array ({str(error).splitlines()[0] or type(error).__name__})") from None
    if not isinstance(points, np.ndarray) or points.ndim != 2 or points.shape[1] != 3 or not np.issubdtype(points.dtype, np.number):
        shape = getattr(points, "shape", None)
        raise ArrayFileError(f"{path}: expected an (N, 3) array of numbers, got {'an .npz archive' if shape is None else f'shape {shape}'}")
    if not np.isfinite(points).all():
        raise ArrayFileError(f"{path}: points hold NaN or infinite values")
    return points.astype(np.float32)
