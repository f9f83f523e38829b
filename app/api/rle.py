"""COCO run-length encoding of binary masks (the compressed string form of the COCO API).

Runs are counted in column-major order, starting with a run of zeros; the string stores each count
(after the first two, as the difference to the count two places back) in 5-bit groups, offset by 48.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray


def encode(mask: NDArray[np.bool_]) -> dict[str, object]:
    """(H, W) bool -> {"size": [H, W], "counts": str}."""
    m = np.asarray(mask, dtype=bool)
    h, w = m.shape
    flat = m.ravel(order="F").astype(np.int8)
    change = np.flatnonzero(np.diff(flat)) + 1
    bounds = np.concatenate([[0], change, [flat.size]])
    counts = np.diff(bounds).tolist()
    if flat.size and flat[0] == 1:
        counts = [0, *counts]
    return {"size": [int(h), int(w)], "counts": _counts_to_string(counts)}


#: 5-bit groups an int64 can need (13 * 5 >= 64).
_MAX_GROUPS = 13


def _counts_to_string(counts: list[int]) -> str:
    """The COCO string: all counts at once, one 5-bit group (least significant first) per step.

    A count's groups stop where the rest of its bits is the sign extension of the last group sent;
    every group but the last carries the continuation bit 0x20, and each is offset by 48.
    """
    c = np.asarray(counts, dtype=np.int64)
    x = c.copy()
    if c.size > 3:  # the COCO API's deltas start at the fourth count
        x[3:] -= c[1:-2]
    chars = np.zeros((c.size, _MAX_GROUPS), dtype=np.uint8)
    sent = np.zeros((c.size, _MAX_GROUPS), dtype=bool)
    alive = np.ones(c.size, dtype=bool)
    for k in range(_MAX_GROUPS):
        if not alive.any():
            break
        ch = x & 0x1F
        x >>= 5  # arithmetic: a negative count's rest runs to -1
        more = np.where(ch & 0x10, x != -1, x != 0)
        chars[:, k] = ch + 48 + 0x20 * more
        sent[:, k] = alive
        alive &= more
    return chars[sent].tobytes().decode("ascii")  # row by row: each count's groups in order


def decode(rle: dict[str, object]) -> NDArray[np.bool_]:
    """Inverse of ``encode``."""
    h, w = (int(v) for v in rle["size"])  # type: ignore[attr-defined]
    s = str(rle["counts"])
    counts: list[int] = []
    p = 0
    while p < len(s):
        x, k, more = 0, 0, True
        while more:
            c = ord(s[p]) - 48
            x |= (c & 0x1F) << (5 * k)
            more = bool(c & 0x20)
            p += 1
            k += 1
            if not more and (c & 0x10):
                x |= -1 << (5 * k)
        if len(counts) > 2:
            x += counts[-2]
        counts.append(x)
    flat = np.zeros(h * w, dtype=bool)
    pos, val = 0, False
    for c in counts:
        if val:
            flat[pos : pos + c] = True
        pos += c
        val = not val
    if pos != h * w:
        raise ValueError(f"RLE counts cover {pos} pixels, the size {h}x{w} has {h * w}")
    return flat.reshape((w, h)).T
