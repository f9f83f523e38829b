"""Compiled loops (numba) for the fusion's passes over every pixel, each equal bit for bit to NumPy's.

Done with NumPy, each step of the least-weight search is its own pass over arrays of the image's size:
one try alone makes about 25, and the query's logits (14 MB at 480x360) are read again and again just
after the network's forward has emptied the caches. Each loop here makes one pass. They do the same
float32 operations in the same order as the NumPy expressions they replace (numba compiles without
fast-math, so a multiply and an add are never fused into one rounding), so their results are equal bit
for bit; the tests compare them on random inputs with ties. Ties go to the lower class, as in
``ndarray.argmax``. Compiled code is cached on disk (``cache=True``): a process compiles once per
machine, and ``warm_up`` does it before the first request.
"""

from __future__ import annotations

import numpy as np
from numba import njit
from numpy.typing import NDArray


@njit(cache=True, nogil=True)
def argmax_rows(x: NDArray[np.float32]) -> NDArray[np.int64]:  # pragma: no cover - compiled
    """(C, P) C-contiguous -> (P,) int64 index of the largest of each column (the lowest on ties)."""
    n_classes, n = x.shape
    top = x[0].copy()
    lab = np.zeros(n, np.int64)
    for c in range(1, n_classes):
        row = x[c]
        for p in range(n):
            v = row[p]
            if v > top[p]:
                top[p] = v
                lab[p] = c
    return lab


@njit(cache=True, nogil=True)
def all_finite(x: NDArray[np.float32]) -> bool:  # pragma: no cover - compiled
    """True if no element of the C-contiguous array is NaN or infinite (``np.isfinite(x).all()``)."""
    flat = x.reshape(-1)
    bad = False
    for i in range(flat.size):
        v = flat[i]
        bad |= (v - v) != 0  # NaN - NaN and inf - inf are NaN; a finite v gives 0
    return not bad


@njit(cache=True, nogil=True)
def columns_and_step(
    query: NDArray[np.float32],
    wide: NDArray[np.float32],
    lo: NDArray[np.int64],
    hi: NDArray[np.int64],
    frac: NDArray[np.float32],
    idx: NDArray[np.int64],
    width: int,
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:  # pragma: no cover - compiled
    """The query's (C, N) logit columns at flat pixels ``idx`` and the template's minus them there.

    ``query`` is (C, H * width); ``wide`` is a ``ResizedLogits``' width pass, (C, h * width), whose rows
    ``lo[y]`` and ``hi[y]`` output row ``y`` mixes with weight ``frac[y]``: ``a + (b - a) * frac``, as
    ``ResizedLogits.at`` computes it.
    """
    n_classes = query.shape[0]
    n = idx.size
    top = np.empty(n, np.int64)  # each pixel's two taps in the width pass, and its weight (once for all classes)
    bottom = np.empty(n, np.int64)
    weight = np.empty(n, np.float32)
    for i in range(n):
        y = idx[i] // width
        x = idx[i] - y * width
        top[i] = lo[y] * width + x
        bottom[i] = hi[y] * width + x
        weight[i] = frac[y]
    cols = np.empty((n_classes, n), np.float32)
    step = np.empty((n_classes, n), np.float32)
    for c in range(n_classes):
        qc = query[c]
        wc = wide[c]
        for i in range(n):
            a = wc[top[i]]
            s = a + (wc[bottom[i]] - a) * weight[i]
            v = qc[idx[i]]
            cols[c, i] = v
            step[c, i] = s - v
    return cols, step


@njit(cache=True, nogil=True)
def lerp_last(
    x: NDArray[np.float32], lo: NDArray[np.int64], hi: NDArray[np.int64], frac: NDArray[np.float32]
) -> NDArray[np.float32]:  # pragma: no cover - compiled
    """(C, h, w) -> (C, h, W): output column ``i`` is ``a + (b - a) * frac[i]``, a and b input columns lo[i], hi[i]."""
    n_classes, h, _ = x.shape
    n = lo.size
    out = np.empty((n_classes, h, n), np.float32)
    for c in range(n_classes):
        for y in range(h):
            row = x[c, y]
            dst = out[c, y]
            for i in range(n):
                a = row[lo[i]]
                dst[i] = a + (row[hi[i]] - a) * frac[i]
    return out


@njit(cache=True, nogil=True)
def pooled_argmax(
    cols: NDArray[np.float32], step: NDArray[np.float32], beta: np.float32
) -> NDArray[np.int64]:  # pragma: no cover - compiled
    """(N,) ``argmax_c beta * step + cols`` over (C, N) arrays: one try of the least-weight search."""
    n_classes, n = cols.shape
    best = np.empty(n, np.float32)
    lab = np.zeros(n, np.int64)
    s0 = step[0]
    c0 = cols[0]
    for i in range(n):
        best[i] = beta * s0[i] + c0[i]
    for c in range(1, n_classes):
        sc = step[c]
        cc = cols[c]
        for i in range(n):
            v = beta * sc[i] + cc[i]
            if v > best[i]:
                best[i] = v
                lab[i] = c
    return lab


def warm_up() -> None:
    """Compile (or load from the cache) every loop for the types the fusion uses."""
    x = np.zeros((2, 4), np.float32)
    argmax_rows(x)
    all_finite(x)
    taps, weights = np.zeros(2, np.int64), np.zeros(2, np.float32)
    cols, step = columns_and_step(x, x, taps, taps, weights, np.arange(4, dtype=np.int64), 2)
    pooled_argmax(cols, step, np.float32(0.5))
    lerp_last(x.reshape(1, 2, 4), taps, taps, weights)
