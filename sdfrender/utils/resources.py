"""Files shipped with sdfrender: ``scenes/`` (camera rigs, the shipped default model, CC0 meshes)."""

from __future__ import annotations

from pathlib import Path

SCENES = Path(__file__).resolve().parents[2] / "scenes"
