"""Process settings of nicepipe.runtime: the scoped denormal flush and the OpenMP wait choice."""

from __future__ import annotations

import json
import subprocess
import sys

import torch

from nicepipe.runtime import flush_denormals, machine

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


def test_every_vml_backed_function_is_warmed_up():
    """nicepipe.runtime.VML_OPS must name every function the installed torch hands to MKL VML, or
    that function keeps oneMKL's first-call race (pytorch/pytorch#188792)."""
    import os
    import re

    import pytest

    from nicepipe.runtime import VML_OPS

    header = os.path.join(os.path.dirname(torch.__file__), "include", "ATen", "cpu", "vml.h")
    if not os.path.exists(header):
        pytest.skip("this torch ships no ATen headers")
    with open(header) as f:
        text = f.read()
    routed = set(re.findall(r"^IMPLEMENT_VML_MKL\((\w+),", text, flags=re.MULTILINE))
    assert routed, "no IMPLEMENT_VML_MKL lines: the header's layout changed, read it again"
    assert routed <= set(VML_OPS), f"not warmed up: {sorted(routed - set(VML_OPS))}"
    assert all(callable(getattr(torch, name)) for name in VML_OPS)


def test_configure_torch_warms_every_vml_op_on_one_element_in_both_precisions():
    code = (
        "import torch, nicepipe.runtime as r\n"
        "calls = []\n"
        "def spy(name):\n"
        "    orig = getattr(torch, name)\n"
        "    def f(x, *a, **k):\n"
        "        calls.append((name, x.numel(), str(x.dtype)))\n"
        "        return orig(x, *a, **k)\n"
        "    setattr(torch, name, f)\n"
        "for n in r.VML_OPS: spy(n)\n"
        "torch.set_num_threads(2)\n"
        "r.configure_torch()\n"
        "print(sorted(set(calls)) == sorted((n, 1, d) for n in r.VML_OPS for d in ('torch.float32', 'torch.float64')))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["True"]


def test_machine_names_the_cpu_and_the_torch_that_computed_a_result():
    m = machine()
    assert m["cpu"] and m["cpu"] != "unknown"
    assert m["cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    assert m["torch"] == torch.__version__ and m["torch_threads"] == torch.get_num_threads()
    json.dumps(m)
