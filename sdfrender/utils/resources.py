"""Files shipped with sdfrender: ``scenes/`` (camera rigs, the shipped default model, CC0 meshes).

The folder is the data package ``sdfrender_scenes`` (pyproject.toml), so the same path works in a
checkout (editable install) and in an installed wheel."""

from __future__ import annotations

from pathlib import Path

import sdfrender_scenes

SCENES = Path(sdfrender_scenes.__file__).resolve().parent
