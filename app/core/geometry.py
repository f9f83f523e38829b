"""How a reference's stored grid is laid onto a query of another camera geometry.

The references' logits are kept on one grid with the references' aspect. A query of the same aspect
takes the whole grid, resized. A query of another aspect (a wide camera's 3.3:1 frame against CamVid's
4:3) would take it stretched, so that the road of a 4:3 frame lands where a wide frame shows sky or
bonnet. The rule here instead takes the grid's centred window of the query's aspect (fit ``"crop"``):
the reference's scene at the query's field of view, under the assumption that both cameras look straight
ahead with the horizon near the middle. ``"stretch"`` keeps the old mapping for comparison.

The references' class coverages are read through the same window (``window_coverages``): a band's
proportions are compared with bands', never with whole frames'. The same window defines the geometry
test: a query is of the references' geometry when the crop keeps the whole stored grid (the aspects
agree to within one stored row or column, the precision at which the references are kept), and of
another geometry otherwise. Retrieval may look through it too (``RetrievalFit`` ``"window"``): the
query is then described on the cells of a descriptor's layout that the window holds whole
(``whole_cells``, ``query_part``) and compared with the references' values there alone.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from app.core.checks import CoreInputError
from app.core.fusion import argmax_labels, coverage

Fit = Literal["crop", "stretch"]
FITS: tuple[Fit, ...] = ("crop", "stretch")
#: How references are laid onto a query of another aspect (module docstring).
DEFAULT_FIT: Fit = "crop"
RetrievalFit = Literal["frame", "window"]
RETRIEVAL_FITS: tuple[RetrievalFit, ...] = ("frame", "window")
#: What a query of another aspect is retrieved by: its whole frame's descriptor, or the cells of the
#: references' layout that its window holds (``window_fractions``).
DEFAULT_RETRIEVAL_FIT: RetrievalFit = "frame"


def aspect_window(grid: tuple[int, int], reference_aspect: float, query_size: tuple[int, int]) -> tuple[slice, slice]:
    """(rows, cols) of the centred window of an (h, w) grid, made from images of ``reference_aspect``
    (width / height), that has the aspect of a ``query_size`` (H, W) image; the whole grid where they agree."""
    h, w = int(grid[0]), int(grid[1])
    qh, qw = int(query_size[0]), int(query_size[1])
    if min(h, w, qh, qw) < 1 or not reference_aspect > 0:
        raise CoreInputError(f"need positive sizes and aspect: grid {grid}, aspect {reference_aspect}, {query_size}")
    query_aspect = qw / qh
    if query_aspect > reference_aspect:  # a wider query sees a band of the reference's rows
        rows = min(h, max(1, round(h * reference_aspect / query_aspect)))
        top = (h - rows) // 2
        return slice(top, top + rows), slice(0, w)
    cols = min(w, max(1, round(w * query_aspect / reference_aspect)))
    left = (w - cols) // 2
    return slice(0, h), slice(left, left + cols)


def partial_window(
    grid: tuple[int, int], reference_aspect: float, query_size: tuple[int, int]
) -> tuple[slice, slice] | None:
    """``aspect_window``, or None where it is the whole grid (a query of the references' geometry)."""
    rows, cols = aspect_window(grid, reference_aspect, query_size)
    whole = (rows.stop - rows.start, cols.stop - cols.start) == (int(grid[0]), int(grid[1]))
    return None if whole else (rows, cols)


def same_geometry(grid: tuple[int, int], reference_aspect: float, query_size: tuple[int, int]) -> bool:
    """Whether a query of ``query_size`` has the references' geometry: its window is the whole grid."""
    return partial_window(grid, reference_aspect, query_size) is None


def fit_reference(
    logits: NDArray[np.floating], reference_aspect: float, query_size: tuple[int, int], fit: Fit = DEFAULT_FIT
) -> NDArray[np.floating]:
    """(..., h, w) stored logits -> the part laid onto the query (a view; resizing is the caller's)."""
    if fit not in FITS:
        raise CoreInputError(f"fit must be one of {FITS}, got {fit!r}")
    arr = np.asarray(logits)
    if fit == "stretch":
        return arr
    rows, cols = aspect_window(arr.shape[-2:], reference_aspect, query_size)
    return arr[..., rows, cols]


def window_coverages(logits: NDArray[np.floating], window: tuple[slice, slice], n_classes: int) -> NDArray[np.float64]:
    """(k, C, h, w) stored logits -> (k, C) the class coverage of each one's argmax inside ``window``."""
    rows, cols = window
    return np.stack([coverage(argmax_labels(np.asarray(x[:, rows, cols], np.float32)), n_classes) for x in logits])


#: A part of the reference frame a query sees, as fractions of its height and width: (top, bottom, left, right).
Window = tuple[float, float, float, float]


def window_fractions(window: tuple[slice, slice], grid: tuple[int, int]) -> Window:
    """A window of an (h, w) grid as fractions of the frame: (top, bottom, left, right)."""
    rows, cols = window
    return rows.start / grid[0], rows.stop / grid[0], cols.start / grid[1], cols.stop / grid[1]


def whole_cells(window: Window, grid: tuple[int, int]) -> tuple[slice, slice] | None:
    """The (rows, cols) of a descriptor's ``grid`` of cells lying wholly inside ``window``; None where none does."""
    top, bottom, left, right = window
    eps = 1e-9
    r0, r1 = math.ceil(top * grid[0] - eps), math.floor(bottom * grid[0] + eps)
    c0, c1 = math.ceil(left * grid[1] - eps), math.floor(right * grid[1] + eps)
    if r1 <= r0 or c1 <= c0:
        return None
    return slice(r0, r1), slice(c0, c1)


def query_part(window: Window, cells: tuple[slice, slice], grid: tuple[int, int]) -> Window:
    """The part of a query, as fractions of its height and width, that shows ``cells`` of the reference frame
    when the query shows ``window`` of it."""
    top, bottom, left, right = window
    rows, cols = cells
    return ((rows.start / grid[0] - top) / (bottom - top), (rows.stop / grid[0] - top) / (bottom - top),
            (cols.start / grid[1] - left) / (right - left), (cols.stop / grid[1] - left) / (right - left))  # fmt: skip
