"""The command sets OpenMP's spin count before torch loads (bench/contention.py measures why)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from tests.paths import REPO

SETTINGS = ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT")


@pytest.mark.parametrize("given, expected", [
    ({}, {"GOMP_SPINCOUNT": "1000"}),
    ({"GOMP_SPINCOUNT": "5"}, {"GOMP_SPINCOUNT": "5"}),
    ({"OMP_WAIT_POLICY": "ACTIVE"}, {"OMP_WAIT_POLICY": "ACTIVE"}),
    ({"OMP_WAIT_POLICY": "PASSIVE"}, {"OMP_WAIT_POLICY": "PASSIVE"}),
])
def test_waiting_threads_spin_briefly_unless_the_user_says_otherwise(given, expected):
    env = {key: value for key, value in os.environ.items() if key not in SETTINGS} | given
    # the command's modules import torch: the setting must be in the environment before they do
    probe = ("import sys, os, json; import sdfrender.cli; assert 'torch' in sys.modules; "
             f"print(json.dumps({{key: os.environ[key] for key in {SETTINGS!r} if key in os.environ}}))")
    output = subprocess.run([sys.executable, "-c", probe], env=env, cwd=REPO, capture_output=True, text=True, check=True)
    assert output.stdout.strip().splitlines()[-1] == json.dumps(expected)
