"""The names of where and how a network runs (devices, runtimes, precisions) and their defaults.

Kept apart from ``app.models.runtime``, which runs them, so that the settings can name them without
importing the models (the layering in tests/test_layout.py).
"""

from __future__ import annotations

from typing import Literal

RuntimeName = Literal["auto", "eager", "openvino", "onnx", "compile"]
#: Every ``RuntimeName``, for the commands' ``--runtime`` choices.
RUNTIMES: tuple[RuntimeName, ...] = ("auto", "eager", "openvino", "onnx", "compile")
Precision = Literal["fp32", "fp16"]
#: Every ``Precision``, for the commands' ``--precision`` choices.
PRECISIONS: tuple[Precision, ...] = ("fp32", "fp16")
#: ``auto``: a GPU where one is present, else the CPU.
DEFAULT_DEVICE = "auto"
#: ``auto``: OpenVINO on the CPU (measured the fastest there, same labels; ONNX Runtime where OpenVINO is not
#: installed), eager PyTorch on a GPU.
DEFAULT_RUNTIME: RuntimeName = "auto"
DEFAULT_PRECISION: Precision = "fp32"
#: ``auto``: dynamic batching on a GPU (up to ``GPU_BATCH_MAX`` images), none on the CPU, where a batch measured
#: slower per image (benchmarks/performance/RESULTS.md, "Dynamic batching"). A number: at most that many.
BatchMax = int | Literal["auto"]
DEFAULT_BATCH_MAX: BatchMax = "auto"
GPU_BATCH_MAX = 8
#: Where the priors' passes over every pixel of the query run: ``numpy`` (the core, on the host), ``torch`` (on the
#: network's device, ``app.models.device_logits``, the logits never copied whole), or ``auto``: torch where the
#: network runs on a GPU, NumPy on the CPU (there the compiled NumPy passes measured faster than torch's,
#: benchmarks/performance/RESULTS.md "The priors on the device").
PriorsBackend = Literal["auto", "numpy", "torch"]
PRIORS_BACKENDS: tuple[PriorsBackend, ...] = ("auto", "numpy", "torch")
DEFAULT_PRIORS: PriorsBackend = "auto"
#: How long the first request of a batch waits for others to join it, in milliseconds.
DEFAULT_BATCH_WAIT_MS = 5.0
