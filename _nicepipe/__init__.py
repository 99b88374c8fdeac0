"""nicepipe: NICE-SLAM as an offline batch pipeline.

The import package is assembled from the top-level folders of the repository
(``pipeline/``, ``datasets/``, ``decoder_pretrain/``, ``tools/``), see ``pyproject.toml``.
"""

__version__ = "0.1.0"

from nicepipe import runtime as _runtime

_runtime.apply()
