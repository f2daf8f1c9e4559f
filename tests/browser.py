"""Headless Chromium for the report tests (Debian's ``chromium`` package; ``make test`` installs it when root)."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

ARTIFACTS = Path(__file__).parent / "artifacts"
BROWSERS = ("chromium", "chromium-browser", "google-chrome")
FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--allow-file-access-from-files")


def browser() -> str:
    found = next((shutil.which(name) for name in BROWSERS if shutil.which(name)), None)
    if found is None:
        pytest.skip("no headless Chromium found (apt-get install chromium)")
    return found


def load_in_browser(page: Path, screenshot: Path) -> str:
    """The page's DOM after its load handlers ran (offline, file://); also saves a full-width screenshot."""
    url = Path(page).resolve().as_uri()
    screenshot.parent.mkdir(parents=True, exist_ok=True)
    run = [browser(), *FLAGS, "--virtual-time-budget=10000"]
    subprocess.run([*run, "--window-size=1400,2400", f"--screenshot={screenshot}", url], check=True, timeout=120,
                   capture_output=True)
    return subprocess.run([*run, "--dump-dom", url], check=True, timeout=120, capture_output=True, text=True).stdout
