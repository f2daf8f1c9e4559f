"""Where the tests find the repository, its shipped meshes and the development meshes beside it."""

from __future__ import annotations

from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SHIPPED_MESHES = REPO / "scenes" / "meshes"
SHARED_DATA = REPO.parent / "shared" / "data"
