"""The query's logits kept where the network left them, with the passes over every pixel run there.

With the network on a GPU, its (C, H, W) float32 logits (13 MB at 480x360) would be copied to the host
and read there several times (labels, confidence, finiteness), which costs more than a small network's
forward. ``DeviceLogits`` keeps them on the device (any torch device: the CPU in the tests) and runs
those passes there in torch; the host receives the labels (one byte a pixel) and the class counts, and,
where the fusion runs, the logit columns at the pixels it may change (``app.core.fusion.LogitMap``). The
rest of the fusion runs on the host on those small arrays, in the NumPy core, so there is one fusion.

Equal to the NumPy core: labels (ties to the lower class, as ``argmax_labels``), counts and columns
exactly; the mean confidence to float32 rounding (another summation order; tests/test_device_logits.py),
so where a query's confidence ties a reference's (a reference queried as itself) the confidence test's
p-value may count that reference on the other side.
"""

from __future__ import annotations

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor

from app.core.checks import NOT_FINITE, CoreInputError, logits_shape


class DeviceLogits:
    """One query's (C, H, W) logits as a torch tensor on its device (a ``LogitMap`` for the core's fusion)."""

    def __init__(self, logits: Tensor, name: str = "query_logits") -> None:
        logits_shape(tuple(logits.shape), name)
        self.tensor = logits.detach().float().contiguous()
        self.name = name
        c, h, w = (int(v) for v in self.tensor.shape)
        self.shape: tuple[int, int, int] = (c, h, w)
        self._labels: NDArray[np.int64] | None = None
        self._counts: NDArray[np.int64] | None = None

    @property
    def device(self) -> torch.device:
        return self.tensor.device

    def wait(self) -> None:
        """Wait until the device has finished computing the logits (nothing to wait for on the CPU)."""
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)

    @torch.inference_mode()
    def _summarise(self) -> None:
        """Labels, class counts and the finiteness check in two copies from the device: the check with the counts,
        then (where it passed) the labels."""
        t = self.tensor
        n_classes = self.shape[0]
        lab = t.argmax(0)  # the first of equal maxima: the lower class, as argmax_labels
        counts = torch.bincount(lab.reshape(-1), minlength=n_classes)[:n_classes]
        head = torch.cat([torch.isfinite(t).all().reshape(1).long(), counts]).cpu().numpy()
        if not head[0]:
            raise CoreInputError(f"{self.name} {NOT_FINITE}")
        small = lab.to(torch.uint8) if n_classes <= 256 else lab  # a byte a pixel over the bus
        self._labels = small.cpu().numpy().astype(np.int64)
        self._counts = head[1:].astype(np.int64)

    def labels(self) -> NDArray[np.int64]:
        """(H, W) argmax over classes, ties to the lower class (``app.core.fusion.argmax_labels``)."""
        if self._labels is None:
            self._summarise()
        assert self._labels is not None
        return self._labels

    def coverage(self) -> NDArray[np.float64]:
        """(C,) fraction of pixels per label (``app.core.fusion.coverage`` of ``labels()``)."""
        if self._counts is None:
            self._summarise()
        assert self._counts is not None
        return self._counts.astype(np.float64) / (self.shape[1] * self.shape[2])

    @torch.inference_mode()
    def confidence(self, stride: int = 1) -> float:
        """Mean largest class probability over every ``stride``-th row and column (``mean_confidence``)."""
        a = self.tensor[:, ::stride, ::stride]
        z = a - a.amax(0, keepdim=True)
        return float((1.0 / torch.exp(z).sum(0)).mean().cpu())

    @torch.inference_mode()
    def columns(self, idx: NDArray[np.int64]) -> NDArray[np.float32]:
        """(C, N) float32 logits at the flat pixels ``idx``: gathered on the device, only they copied back."""
        ix = torch.from_numpy(np.ascontiguousarray(idx, dtype=np.int64)).to(self.device, non_blocking=True)
        cols = self.tensor.reshape(self.shape[0], -1).index_select(1, ix)
        return np.ascontiguousarray(cols.cpu().numpy(), dtype=np.float32)

    def dense(self) -> NDArray[np.float32]:
        """The whole (C, H, W) map on the host (for the paper's variants and the fused logits)."""
        return np.ascontiguousarray(self.tensor.cpu().numpy(), dtype=np.float32)
