"""Marks that depend on the machine the tests run on."""

import pytest

from sdfrender_model.field import bf16_units

# Where the CPU computes no bf16 natively, bf16 is emulated (several times slower than fp32) and never what auto
# chooses: there the tests that run trained models in bf16 at length run with `make test-slow` (the bf16 visual
# regression and the small networks' bf16 tests stay in the default run)
SLOW_WHERE_BF16_IS_EMULATED = pytest.mark.slow if not bf16_units() else pytest.mark.bf16_native
