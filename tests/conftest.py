"""Shared fixtures: the repository's shipped meshes and the read-only ../shared/data."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHIPPED_MESHES = REPO / "scenes" / "meshes"
SHARED_DATA = REPO.parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.skip(f"needs the development meshes at {SHARED_DATA} (present in CI, absent in a user's clone)")
    return SHARED_DATA


@pytest.fixture(scope="session")
def shipped_meshes() -> Path:
    return SHIPPED_MESHES


def pytest_addoption(parser):
    parser.addoption("--update-references", action="store_true",
                     help="regenerate the visual regression references in tests/references/ and print what changed")
