"""Shape ids, ``<class>/<id>``, checked wherever they enter, and the files they name inside a folder.

A shape id becomes part of file paths (``samples/<class>/<id>.npz``,
``EXP/renders/<class>/<id>/``), so one read from a shared split file, a
checkpoint or the command line must not be able to name a file elsewhere:
it has exactly two parts, neither empty, ``.`` or ``..``, with no path
separator, NUL or other control character, and no leading or trailing space.
Every path built from an id goes through :func:`shape_path`, which checks it.
"""

from __future__ import annotations

from pathlib import Path

from sdfrender.utils.option_types import checked_text

FORBIDDEN_PARTS = ("", ".", "..")


class ShapeIdError(ValueError):
    """A shape id that could name a file outside its folder, or is no ``<class>/<id>``."""


def id_problem(shape_id) -> str | None:
    """Why ``shape_id`` is not a valid shape id, or None."""
    if not isinstance(shape_id, str):
        return "not a string"
    parts = shape_id.split("/")
    if len(parts) != 2:
        return "must be <class>/<id>, two parts joined by one '/'"
    for part in parts:
        if part in FORBIDDEN_PARTS:
            return f"part {part!r} is not allowed (empty, '.' or '..')"
        if "\\" in part or any(ord(character) < 32 or ord(character) == 127 for character in part):
            return "holds a backslash or a control character"
        if part != part.strip():
            return "a part begins or ends with white space"
    return None


def check_shape_id(shape_id, where: str = "") -> str:
    """``shape_id`` itself when valid; else a :class:`ShapeIdError` naming ``where`` it came from."""
    problem = id_problem(shape_id)
    if problem:
        raise ShapeIdError(f"{where + ': ' if where else ''}invalid shape id {shape_id!r}: {problem}")
    return shape_id


shape_id_argument = checked_text(id_problem, "shape id")  # argparse type= of options that take a shape id


def shape_path(folder: Path, shape_id: str, suffix: str = "") -> Path:
    """``folder/<class>/<id><suffix>`` of a checked id: always inside ``folder``."""
    return Path(folder) / f"{check_shape_id(shape_id)}{suffix}"
