"""The command sets OpenMP's wait policy before torch loads (bench/contention.py measures why)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from tests.paths import REPO


@pytest.mark.parametrize("given, expected", [(None, "PASSIVE"), ("ACTIVE", "ACTIVE")])
def test_threads_sleep_while_they_wait_unless_the_user_says_otherwise(given, expected):
    env = {key: value for key, value in os.environ.items() if key != "OMP_WAIT_POLICY"}
    if given:
        env["OMP_WAIT_POLICY"] = given
    # the command's modules import torch: the policy must be in the environment before they do
    probe = "import sys, os; import sdfrender.cli; assert 'torch' in sys.modules; print(os.environ['OMP_WAIT_POLICY'])"
    output = subprocess.run([sys.executable, "-c", probe], env=env, cwd=REPO, capture_output=True, text=True, check=True)
    assert output.stdout.strip() == expected
