"""Input guards shared by the core functions: they say what was expected, not only what failed."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from app.core import kernels
from app.errors import UserError


class HasShape(Protocol):
    """An array, or a template evaluated where needed (``fusion.ResizedLogits``)."""

    @property
    def shape(self) -> tuple[int, ...]: ...


class CoreInputError(UserError, ValueError):
    """An array handed to the core has the wrong shape, dtype or values."""

    code = "invalid_array"


def logits_shape(shape: tuple[int, ...], name: str) -> None:
    """Check the shape of a (C, H, W) logit map: at least 2 classes and one pixel."""
    if len(shape) != 3:
        raise CoreInputError(f"{name} must be a (C, H, W) logit array, got shape {shape} (rank {len(shape)})")
    if shape[0] < 2 or shape[1] < 1 or shape[2] < 1:
        raise CoreInputError(f"{name} needs at least 2 classes and 1x1 pixels, got shape {shape}")


#: What a non-finite logit map is told (the same words wherever the map is held).
NOT_FINITE = "contains NaN or inf; the segmenter output must be finite"


def logits_chw(x: NDArray[np.floating], name: str) -> NDArray[np.floating]:
    """Check a (C, H, W) float logit map and return it (no copy)."""
    arr = np.asarray(x)
    if arr.ndim == 3 and not np.issubdtype(arr.dtype, np.floating):
        raise CoreInputError(f"{name} must be a float array, got dtype {arr.dtype}")
    logits_shape(arr.shape, name)
    finite = kernels.all_finite(arr) if arr.dtype == np.float32 and arr.flags.c_contiguous else np.isfinite(arr).all()
    if not finite:
        raise CoreInputError(f"{name} {NOT_FINITE}")
    return arr


def class_vector(x: NDArray[np.floating] | Sequence[float], n_classes: int, name: str) -> NDArray[np.float64]:
    """Check a per-class (C,) vector of finite floats and return it as float64."""
    arr = np.asarray(x, dtype=np.float64)
    if arr.shape != (n_classes,):
        raise CoreInputError(f"{name} must have shape ({n_classes},) (one value per class), got {arr.shape}")
    if not np.isfinite(arr).all():
        raise CoreInputError(f"{name} contains NaN or inf")
    return arr


def coverage_vector(x: NDArray[np.floating] | Sequence[float], n_classes: int, name: str) -> NDArray[np.float64]:
    """Check a coverage vector: one fraction in [0, 1] per class."""
    arr = class_vector(x, n_classes, name)
    if (arr < 0).any() or (arr > 1).any():
        raise CoreInputError(f"{name} holds fractions of pixels and must lie in [0, 1], got {arr.min()}..{arr.max()}")
    return arr


def target_classes(road_class: int | Sequence[int], n_classes: int) -> tuple[int, ...]:
    """Normalise the road class (or a sequence of target classes) to a non-empty tuple of valid indices."""
    targets = (road_class,) if isinstance(road_class, int | np.integer) else tuple(road_class)
    if not targets:
        raise CoreInputError("road_class must be a class index or a non-empty sequence of them")
    out: list[int] = []
    for t in targets:
        if not isinstance(t, int | np.integer) or isinstance(t, bool):
            raise CoreInputError(f"target class {t!r} is not an integer index")
        if not 0 <= int(t) < n_classes:
            raise CoreInputError(f"target class {t} is outside 0..{n_classes - 1}")
        if int(t) not in out:
            out.append(int(t))
    return tuple(out)


def same_shape(a: HasShape, b: HasShape, name_a: str, name_b: str) -> None:
    if a.shape != b.shape:
        raise CoreInputError(
            f"{name_a} {a.shape} and {name_b} {b.shape} must have the same (C, H, W); "
            "resize the template to the query's logit size first (app.core.fusion.make_template)"
        )
