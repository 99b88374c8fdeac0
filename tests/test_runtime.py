"""Process settings of nicepipe.runtime: the scoped denormal flush and the OpenMP wait choice."""

from __future__ import annotations

import subprocess
import sys

import torch

from nicepipe.runtime import flush_denormals

TINY = 1e-40  # a float32 denormal


def test_denormals_are_flushed_inside_the_block_only_and_nesting_is_safe():
    x = torch.tensor([TINY], dtype=torch.float32)
    assert float(x * 1.0) != 0.0
    with flush_denormals():
        assert float(x * 1.0) == 0.0
        with flush_denormals():
            assert float(x * 1.0) == 0.0
        assert float(x * 1.0) == 0.0  # the inner block does not switch it off for the outer one
    assert float(x * 1.0) != 0.0


def test_a_wait_policy_the_user_set_is_kept():
    code = "import os, nicepipe; print(os.environ.get('OMP_WAIT_POLICY'), os.environ.get('GOMP_SPINCOUNT'))"
    env = {"OMP_WAIT_POLICY": "ACTIVE", "PATH": "/usr/bin:/bin"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True).stdout.split()
    assert out == ["ACTIVE", "None"]
