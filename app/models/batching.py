"""Dynamic batching: concurrent single-image forwards of one input shape run as one batched forward.

The service answers each request on its own worker thread, and each calls the network with one image. A
``BatchingForward`` between the segmenter and its runtime holds the first call of a shape for up to
``max_wait_s`` (or until ``max_batch`` calls of that shape have come), runs them as one forward and hands
each caller its own slice. Images of different sizes never share a batch (one bucket per input shape):
padding would change the network's answer at the borders, and a fleet's cameras send a few fixed sizes.

Where a batch pays depends on the device: on a GPU one forward of 8 images costs little more than one of
1; on this project's 2-core CPUs a batch is slower per image and the service measured no faster with it
(benchmarks/performance/RESULTS.md, "Dynamic batching"), so the default (``batch_max="auto"``) batches on
CUDA only.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass, field

import torch
from torch import Tensor

from app.execution import GPU_BATCH_MAX, BatchMax

Forward = Callable[[Tensor], tuple[Tensor, Tensor | None]]


def batch_size_for(batch_max: BatchMax, device: torch.device) -> int:
    """``auto`` -> ``GPU_BATCH_MAX`` on CUDA and 1 (no batching) elsewhere; a number is taken as given."""
    if batch_max == "auto":
        return GPU_BATCH_MAX if device.type == "cuda" else 1
    n = int(batch_max)
    if n < 1:
        raise ValueError(f"batch_max must be 'auto' or at least 1, got {batch_max!r}")
    return n


@dataclass
class _Batch:
    """The calls gathered for one forward: their inputs, then the shared result or error."""

    inputs: list[Tensor] = field(default_factory=list)
    closed: bool = False
    full: threading.Event = field(default_factory=threading.Event)
    done: threading.Event = field(default_factory=threading.Event)
    result: tuple[Tensor, Tensor | None] | None = None
    error: BaseException | None = None


class BatchingForward:
    """A forward that gathers concurrent one-image calls of the same shape into one call of ``inner``.

    The first call of a shape leads its batch: it waits up to ``max_wait_s`` for others (less when the
    batch fills), runs ``inner`` on all of them and wakes the rest. Each caller gets the rows of its own
    image; an error in the batched forward is raised in every caller of that batch. A call of more than
    one image passes straight through.
    """

    def __init__(self, inner: Forward, max_batch: int, max_wait_s: float) -> None:
        if max_batch < 2:
            raise ValueError("a BatchingForward needs max_batch >= 2 (1 means no batching: use the forward itself)")
        self.inner = inner
        self.max_batch = max_batch
        self.max_wait_s = max_wait_s
        self._lock = threading.Lock()
        self._open: dict[tuple[int, ...], _Batch] = {}
        #: batch sizes run so far, for /version and the benchmarks (how often a batch formed)
        self.sizes: dict[int, int] = {}

    def __call__(self, x: Tensor) -> tuple[Tensor, Tensor | None]:
        if x.shape[0] != 1:
            return self.inner(x)
        key = tuple(int(d) for d in x.shape)
        with self._lock:
            batch = self._open.get(key)
            leads = batch is None
            if batch is None:
                batch = self._open[key] = _Batch()
            slot = len(batch.inputs)
            batch.inputs.append(x)
            if len(batch.inputs) >= self.max_batch:
                self._close(key, batch)
        if leads:
            batch.full.wait(self.max_wait_s)
            with self._lock:
                self._close(key, batch)  # no later call joins once the wait is over
            try:
                batch.result = self.inner(torch.cat(batch.inputs) if len(batch.inputs) > 1 else batch.inputs[0])
            except BaseException as e:  # every caller of the batch sees the error, not only the leader
                batch.error = e
            finally:
                with self._lock:
                    self.sizes[len(batch.inputs)] = self.sizes.get(len(batch.inputs), 0) + 1
                batch.done.set()
        else:
            batch.done.wait()
        if batch.error is not None:
            raise batch.error
        assert batch.result is not None
        logits, feats = batch.result
        return logits[slot : slot + 1], (None if feats is None else feats[slot : slot + 1])

    def _close(self, key: tuple[int, ...], batch: _Batch) -> None:
        """Take ``batch`` out of the open ones (called with the lock held)."""
        if not batch.closed:
            batch.closed = True
            if self._open.get(key) is batch:
                del self._open[key]
            batch.full.set()

    def describe(self) -> str:
        inner = getattr(self.inner, "describe", None)
        what = str(inner()) if callable(inner) else "a network"
        return f"{what}, batching up to {self.max_batch} images within {self.max_wait_s * 1e3:g} ms"
