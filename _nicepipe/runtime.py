"""Process settings that make torch fast on small shared CPUs; applied once, on import of nicepipe.

- ``OMP_WAIT_POLICY=PASSIVE``: OpenMP threads sleep instead of spinning while they wait. With
  spinning, a thread that waits starves its partner on a busy 2-core machine (measured: a
  mapping step took 3.2 s spinning vs 1.4 s passive under load 6). libgomp reads it when torch
  loads it, so it must be set before ``import torch``; a value the user set is kept.
- glibc ``mallopt``: keep freed memory for reuse instead of returning it to the system, so the
  large per-iteration gradient tables land on pages that are already mapped (zeroing a 25 MB
  table: 130 ms on fresh pages, 5 ms on reused ones).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os

_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4


def tune_malloc() -> bool:
    """Ask glibc to keep freed memory mapped; False where there is no glibc."""
    name = ctypes.util.find_library("c")
    if name is None:
        return False
    try:
        libc = ctypes.CDLL(name)
        return bool(libc.mallopt(_M_MMAP_MAX, 0)) and bool(libc.mallopt(_M_TRIM_THRESHOLD, 1 << 30))
    except (OSError, AttributeError):
        return False


def apply() -> None:
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    tune_malloc()
