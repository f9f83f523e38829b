"""The names of where and how a network runs (devices, runtimes, precisions) and their defaults.

Kept apart from ``app.models.runtime``, which runs them, so that the settings can name them without
importing the models (the layering in tests/test_layout.py).
"""

from __future__ import annotations

from typing import Literal

RuntimeName = Literal["auto", "eager", "onnx", "compile"]
Precision = Literal["fp32", "fp16"]
#: ``auto``: a GPU where one is present, else the CPU.
DEFAULT_DEVICE = "auto"
#: ``auto``: ONNX Runtime on the CPU (measured faster, same labels), eager PyTorch on a GPU.
DEFAULT_RUNTIME: RuntimeName = "auto"
DEFAULT_PRECISION: Precision = "fp32"
