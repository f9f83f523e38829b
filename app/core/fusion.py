"""Similar place fusion (Malone et al., RA-L 2022), as specified in docs/METHOD.md.

Pure NumPy: arrays in, arrays out. Shapes follow the paper's notation: ``C`` classes, logits
``(C, H, W)``, per-class vectors ``(C,)``. Scalars that feed the gain (sigma, coverage, omega) are
computed in float64; the per-pixel work stays in float32.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np
from numpy.typing import NDArray

from app.core import checks, kernels
from app.core.checks import CoreInputError

Variant = Literal["bayes", "paper-literal"]
VARIANTS: tuple[str, ...] = ("bayes", "paper-literal")

#: Floor for every class spread, so that a gain never divides by zero (METHOD.md, sigma decision).
SIGMA_FLOOR = 1e-3
#: A class spread needs at least this share of the image's pixels (and at least 2) to be trusted.
SIGMA_MIN_PIXEL_SHARE = 0.001


@dataclass(frozen=True)
class FusionResult:
    """Everything the fusion computed for one query.

    Attributes:
        logits: (C, H, W) float32, fused logits (query logits outside the union); None where the
            caller asked for labels only.
        labels: (H, W) int64, argmax of the fused logits.
        road_mask: (H, W) bool, ``labels == road`` (the first target class).
        union: (H, W) bool, the pixels the update touched.
        omega: (C,) float64, tempering factor; large = trust the query.
        gain: (C,) float64 in [0, 1], weight of the template inside the union.
        sigma_query, sigma_template: (C,) float64, class-wise spreads used (None where the caller asked
            for labels only).
        coverage_query: (C,) float64, fraction of query pixels per argmax class.
        p_value, prior_weight: the calibrated method's evidence (None for the paper's variants).
        confidence_p_value: the confidence test's p-value, where it was run.
        correction_p_value: the correction test's p-value, where it was run (the trigger of the default).
        pixel_weights: (H, W) float32, the prior's weight per pixel where the confidence test fused per pixel
            (``prior_weight`` is then its mean over the union); None otherwise.
    """

    logits: NDArray[np.float32] | None
    labels: NDArray[np.int64]
    road_mask: NDArray[np.bool_]
    union: NDArray[np.bool_]
    omega: NDArray[np.float64]
    gain: NDArray[np.float64]
    sigma_query: NDArray[np.float64] | None
    sigma_template: NDArray[np.float64] | None
    coverage_query: NDArray[np.float64]
    p_value: float | None = None
    prior_weight: float | None = None
    correction_p_value: float | None = None
    confidence_p_value: float | None = None
    pixel_weights: NDArray[np.float32] | None = None


# ----------------------------------------------------------------------------- resizing and template


def _taps(n_out: int, n_in: int) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float64]]:
    """Bilinear taps along one axis, half-pixel centres (``align_corners=False``, as torch's default).

    Output ``i`` is ``(1 - frac[i]) * x[lo[i]] + frac[i] * x[hi[i]]``, with ``hi = lo + 1`` except at the
    clamped last edge (``hi = lo``).
    """
    scale = n_in / n_out
    src = np.clip((np.arange(n_out, dtype=np.float64) + 0.5) * scale - 0.5, 0.0, n_in - 1)
    lo = np.floor(src).astype(np.int64)
    return lo, np.minimum(lo + 1, n_in - 1), src - lo


def _lerp(
    x: NDArray[np.float32],
    lo: NDArray[np.int64],
    hi: NDArray[np.int64],
    frac: NDArray[np.floating],
    axis: int,
) -> NDArray[np.float32]:
    """``x[lo] + frac (x[hi] - x[lo])`` along ``axis``: two gathers and three in-place passes.

    Each output mixes its two taps only, where a matrix product with the (n_out, n_in) weights would
    also multiply by all the zeros; the same order of operations everywhere, so a subset of outputs
    equals the whole map's bit for bit.
    """
    out = np.take(x, lo, axis=axis)
    step = np.take(x, hi, axis=axis)
    step -= out
    shape = [1] * x.ndim
    shape[axis] = -1
    step *= np.asarray(frac, dtype=np.float32).reshape(shape)
    out += step
    return out


class ResizedLogits:
    """(C, h, w) logits bilinearly resized to (C, H, W), evaluated only where they are asked for.

    Logits are resized as logits, never as labels (METHOD.md). The resize is separable: across the
    width at the stored height (done once, on construction, where it is cheap), then each output pixel
    mixes two of those rows down the height. ``dense()`` does the second step for every pixel, ``at(idx)``
    for the listed pixels only, with the same operations in the same order, so that its columns equal
    ``dense()``'s bit for bit. Where only labels and some pixels' scores are wanted (the product's
    fusion), most of the full-resolution map is never formed.
    """

    def __init__(self, logits: NDArray[np.floating], size: tuple[int, int]) -> None:
        arr = np.asarray(logits)
        if arr.ndim != 3:
            raise CoreInputError(f"logits must be (C, h, w), got shape {arr.shape}")
        h_out, w_out = size
        if h_out < 1 or w_out < 1:
            raise CoreInputError(f"target size must be positive, got {size}")
        self.small = np.ascontiguousarray(arr, dtype=np.float32)
        n_classes, h, w = self.small.shape
        self.shape = (n_classes, int(h_out), int(w_out))
        if w_out != w:  # (C, h, W), as _lerp along the width computes it, in one compiled pass
            lo, hi, frac = _taps(w_out, w)
            self._wide = kernels.lerp_last(self.small, lo, hi, frac.astype(np.float32))
        else:
            self._wide = self.small
        self._lo, self._hi, frac = _taps(h_out, h)
        self._frac = frac.astype(np.float32)
        self._dense: NDArray[np.float32] | None = None

    def dense(self) -> NDArray[np.float32]:
        """The whole (C, H, W) map (computed once)."""
        if self._dense is None:
            _, h, _ = self.small.shape
            if self.shape[1] == h:
                self._dense = np.ascontiguousarray(self._wide)
            else:
                self._dense = _lerp(self._wide, self._lo, self._hi, self._frac, axis=1)
        return self._dense

    def at(self, idx: NDArray[np.integer]) -> NDArray[np.float32]:
        """(C, N) logits at the flat pixel indices ``idx`` of the (H, W) map (C-contiguous)."""
        if self._dense is not None:
            return np.take(self._dense.reshape(self.shape[0], -1), idx, axis=1)
        n_classes, h, _ = self.small.shape
        w_out = self.shape[2]
        rows, cols = np.divmod(np.asarray(idx, dtype=np.int64), w_out)
        flat = self._wide.reshape(n_classes, -1)
        if self.shape[1] == h:
            return np.take(flat, rows * w_out + cols, axis=1)
        return _lerp(flat, self._lo[rows] * w_out + cols, self._hi[rows] * w_out + cols, self._frac[rows], axis=1)

    def columns_and_step(
        self, query: NDArray[np.float32], idx: NDArray[np.integer]
    ) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
        """``query``'s (C, N) columns at the flat pixels ``idx`` and ``self.at(idx)`` minus them, in one pass.

        ``query`` is a (C, H, W) float32 map of this size. Equal bit for bit to ``take`` and ``at`` (the
        same operations in the same order), without forming either separately.
        """
        q = np.ascontiguousarray(query, dtype=np.float32).reshape(self.shape[0], -1)
        ix = np.ascontiguousarray(idx, dtype=np.int64)
        if self._dense is not None:
            cols = np.take(q, ix, axis=1)
            return cols, self.at(ix) - cols
        wide = self._wide.reshape(self.shape[0], -1)
        return kernels.columns_and_step(q, wide, self._lo, self._hi, self._frac, ix, self.shape[2])

    def labels(self) -> NDArray[np.int64]:
        """``argmax_labels(self.dense())``, mostly read off the stored resolution.

        A bilinear output is a convex combination of at most 2 x 2 stored pixels, and a class that is
        the argmax of every one of them is the argmax of any convex combination of them (ties included:
        a lower class tying in the mix would have to tie, and so win, in every term). So wherever the
        2 x 2 source block agrees, the label is the stored one; the full-resolution logits are evaluated
        only at the pixels whose block does not (class boundaries, a small share of the image). Equal to
        the full argmax up to float rounding at exact ties.
        """
        _, h, w = self.small.shape
        h_out, w_out = self.shape[1:]
        lab = argmax_labels(self.small)
        # Edge-replicated so that a clamped tap (hi = lo) compares a pixel with itself.
        pad = np.pad(lab, ((0, 1), (0, 1)), mode="edge")
        top = pad[:-1, :-1]
        agree = np.ones((h, w), dtype=bool)
        if h_out != h:
            agree &= top == pad[1:, :-1]
        if w_out != w:
            agree &= top == pad[:-1, 1:]
        if h_out != h and w_out != w:
            agree &= top == pad[1:, 1:]
        ly, lx = self._lo, _taps(w_out, w)[0]
        out = lab[ly][:, lx].astype(np.int64, order="C")  # fancy indexing may hand back another layout
        mixed = np.flatnonzero(~agree[ly][:, lx])
        if mixed.size:
            out.reshape(-1)[mixed] = argmax_labels(self.at(mixed))
        return out


#: A template as the fusion takes it: a full (C, H, W) array, or a ``ResizedLogits`` evaluated where needed.
Logits = NDArray[np.floating] | ResizedLogits


def dense_logits(x: Logits) -> NDArray[np.floating]:
    """The whole (C, H, W) map of either form."""
    return x.dense() if isinstance(x, ResizedLogits) else np.asarray(x)


def logit_columns(x: Logits, idx: NDArray[np.integer]) -> NDArray[np.float32]:
    """(C, N) float32 logits of either form at flat pixel indices ``idx`` (C-contiguous)."""
    if isinstance(x, ResizedLogits):
        return x.at(idx)
    arr = np.asarray(x, dtype=np.float32)
    return np.take(arr.reshape(arr.shape[0], -1), idx, axis=1)


class LogitMap(Protocol):
    """A (C, H, W) map of finite float32 logits kept where the network left them (a GPU's memory, say).

    The fusion reads the query's logits only at the pixels it may change, so such a map hands out
    columns (one gather there, and a copy of those alone) and the whole map only where a caller asks for
    the fused logits. Its holder checks that it is finite, as ``checks.logits_chw`` does for an array.
    """

    @property
    def shape(self) -> tuple[int, int, int]: ...

    def columns(self, idx: NDArray[np.int64]) -> NDArray[np.float32]:
        """(C, N) float32 logits at flat pixel indices ``idx``, C-contiguous (``np.take`` of the array)."""
        ...

    def dense(self) -> NDArray[np.float32]:
        """The whole (C, H, W) map as a float32 array."""
        ...


#: The query as the fusion takes it: an array, or a ``LogitMap`` read where needed.
QueryLogits = NDArray[np.floating] | LogitMap


def query_dense(q: QueryLogits) -> NDArray[np.float32]:
    """The whole (C, H, W) float32 map of either form."""
    return np.asarray(q, dtype=np.float32) if isinstance(q, np.ndarray) else q.dense()


def query_columns(q: QueryLogits, idx: NDArray[np.integer]) -> NDArray[np.float32]:
    """(C, N) float32 query logits of either form at flat pixel indices ``idx`` (C-contiguous)."""
    ix = np.asarray(idx, dtype=np.int64)
    if isinstance(q, np.ndarray):
        arr = np.asarray(q, dtype=np.float32)
        return np.take(arr.reshape(arr.shape[0], -1), ix, axis=1)
    return q.columns(ix)


def fusion_inputs(
    query_logits: QueryLogits,
    template_logits: Logits,
    coverage_k: NDArray[np.floating] | Sequence[float],
    coverage_l: NDArray[np.floating] | Sequence[float],
    road_class: int | Sequence[int],
    sigma_fallback: NDArray[np.floating] | Sequence[float] | None,
) -> tuple[
    QueryLogits,
    Logits,
    NDArray[np.float64],
    NDArray[np.float64],
    tuple[int, ...],
    NDArray[np.float64] | None,
]:
    """The checks every fusion entry point makes: (Q, S, C_k, C_l, targets, sigma fallback)."""
    q: QueryLogits
    if isinstance(query_logits, np.ndarray) or not hasattr(query_logits, "columns"):
        q = checks.logits_chw(query_logits, "query_logits")  # type: ignore[arg-type]
    else:  # a LogitMap: its holder checked it is finite
        checks.logits_shape(tuple(query_logits.shape), "query_logits")
        q = query_logits
    s: Logits
    if isinstance(template_logits, ResizedLogits):  # finite where stored, so finite once resized
        checks.logits_chw(template_logits.small, "template_logits")
        s = template_logits
    else:
        s = checks.logits_chw(template_logits, "template_logits")
    checks.same_shape(q, s, "query_logits", "template_logits")
    n = q.shape[0]
    fb = None if sigma_fallback is None else checks.class_vector(sigma_fallback, n, "sigma_fallback")
    ck = checks.coverage_vector(coverage_k, n, "coverage_k")
    cl = checks.coverage_vector(coverage_l, n, "coverage_l")
    return q, s, ck, cl, checks.target_classes(road_class, n), fb


def resize_logits(logits: NDArray[np.floating], size: tuple[int, int]) -> NDArray[np.float32]:
    """Bilinearly resize (C, h, w) logits to (C, H, W) (``ResizedLogits(logits, size).dense()``).

    The weights are separable and fixed, so resizing a mean equals the mean of the resized maps.
    """
    return ResizedLogits(logits, size).dense()


def template_mean(reference_logits: NDArray[np.floating]) -> NDArray[np.float32]:
    """(k, C, h, w) stored logits of the top-k references (any float dtype) -> (C, h, w) float32 mean."""
    refs = np.asarray(reference_logits)
    if refs.ndim != 4 or refs.shape[0] < 1:
        raise CoreInputError(f"reference_logits must be (k, C, h, w) with k >= 1, got shape {refs.shape}")
    return refs.mean(axis=0, dtype=np.float32)


def make_template(reference_logits: NDArray[np.floating], size: tuple[int, int]) -> NDArray[np.float32]:
    """Similar place template ``S``: mean of the top-k reference logits, resized to ``size``.

    Args:
        reference_logits: (k, C, h, w) stored logits of the top-k references (any float dtype).
        size: (H, W) of the query's logits.

    Returns:
        (C, H, W) float32.
    """
    return resize_logits(template_mean(reference_logits), size)  # averaging first: the resize is linear


# ----------------------------------------------------------------------------- statistics


def argmax_labels(logits: NDArray[np.floating]) -> NDArray[np.int64]:
    """(C, ...) finite logits -> (...) int64 argmax over classes, axis 0 (ties go to the lower class index).

    The same answer as ``logits.argmax(axis=0)``. For class planes laid one after another (C order, as
    the network's maps are) at a fraction of its cost: NumPy's argmax over a leading axis first copies
    the array into class-last order, while a running maximum streams through the planes as they lie (one
    compiled pass for float32, else the maximum over the planes and one comparison per class). Arrays
    whose classes are already adjacent in memory (a column gather such as ``x[:, idx]`` hands back that
    layout) go to NumPy's argmax, which is fast for them.
    """
    x = np.asarray(logits)
    if x.ndim < 2 or x.shape[0] == 0 or not x.flags.c_contiguous:
        return x.argmax(axis=0).astype(np.int64)
    if x.dtype == np.float32:
        return kernels.argmax_rows(x.reshape(x.shape[0], -1)).reshape(x.shape[1:])
    top = x.max(axis=0)
    labels = np.full(x.shape[1:], x.shape[0] - 1, dtype=np.int64)
    for c in range(x.shape[0] - 2, -1, -1):  # downwards, so that a tie ends on the lower class
        np.copyto(labels, c, where=x[c] == top)
    return labels


def coverage(labels: NDArray[np.integer], n_classes: int) -> NDArray[np.float64]:
    """(H, W) labels -> (C,) fraction of pixels per class."""
    lab = np.asarray(labels).ravel()
    if lab.size == 0:
        raise CoreInputError("coverage of an empty label map is undefined")
    return np.bincount(lab, minlength=n_classes)[:n_classes].astype(np.float64) / lab.size


def class_sigma(
    logits: NDArray[np.floating],
    labels: NDArray[np.integer] | None = None,
    fallback: NDArray[np.floating] | None = None,
    floor: float = SIGMA_FLOOR,
    min_pixel_share: float = SIGMA_MIN_PIXEL_SHARE,
) -> NDArray[np.float64]:
    """Class-wise spread: ``sigma[n]`` = std (ddof 1) of ``logits[n]`` over the pixels labelled ``n``.

    Args:
        logits: (C, H, W).
        labels: (H, W) argmax of ``logits`` (computed when omitted).
        fallback: (C,) spread used where a class has fewer than ``max(2, min_pixel_share*H*W)`` pixels
            or a non-finite spread; ``floor`` where no fallback is given.
        floor: every returned sigma is at least this.

    Returns:
        (C,) float64, all finite and >= ``floor``.
    """
    x = np.asarray(logits)
    n_classes, h, w = x.shape
    lab = argmax_labels(x) if labels is None else np.asarray(labels, dtype=np.int64)
    flat = lab.ravel()
    # The logit of each pixel's own class: one gather instead of a loop over classes.
    vals = np.take_along_axis(x.reshape(n_classes, -1), flat[None, :], axis=0)[0].astype(np.float64)
    counts = np.bincount(flat, minlength=n_classes)[:n_classes].astype(np.float64)
    sums = np.bincount(flat, weights=vals, minlength=n_classes)[:n_classes]
    means = np.divide(sums, counts, out=np.zeros(n_classes), where=counts > 0)
    sq = np.bincount(flat, weights=(vals - means[flat]) ** 2, minlength=n_classes)[:n_classes]
    with np.errstate(divide="ignore", invalid="ignore"):
        sigma = np.sqrt(sq / (counts - 1.0))
    min_pixels = max(2.0, min_pixel_share * h * w)
    fb = (
        np.full(n_classes, floor, dtype=np.float64)
        if fallback is None
        else checks.class_vector(fallback, n_classes, "sigma_fallback")
    )
    undefined = (counts < min_pixels) | ~np.isfinite(sigma)
    sigma = np.where(undefined, fb, sigma)
    return np.maximum(sigma, floor)


def omega_and_gain(
    coverage_query: NDArray[np.floating],
    coverage_k: NDArray[np.floating],
    coverage_l: NDArray[np.floating],
    sigma_query: NDArray[np.floating],
    sigma_template: NDArray[np.floating],
    n_pixels: int,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Safe tempering factor and gain (METHOD.md).

    ``omega = (a + eps) / (d + eps)`` with ``a = |C_l - C_k|``, ``d = |C_q - C_l|``, ``eps = 1/n_pixels``;
    ``g = sq^2 (d+eps)^2 / (sq^2 (d+eps)^2 + ss^2 (a+eps)^2)`` = ``sq^2 / (sq^2 + (omega ss)^2)``.

    Returns:
        omega (C,), gain (C,) in [0, 1], both float64.
    """
    eps = 1.0 / float(n_pixels)
    a = np.abs(np.asarray(coverage_l, np.float64) - np.asarray(coverage_k, np.float64)) + eps
    d = np.abs(np.asarray(coverage_query, np.float64) - np.asarray(coverage_l, np.float64)) + eps
    omega = a / d
    sq2 = np.asarray(sigma_query, np.float64) ** 2
    ss2 = np.asarray(sigma_template, np.float64) ** 2
    num = sq2 * d * d
    gain = num / (num + ss2 * a * a)
    return omega, np.clip(gain, 0.0, 1.0)


def gain_from_omega(
    omega: NDArray[np.floating], sigma_query: NDArray[np.floating], sigma_template: NDArray[np.floating]
) -> NDArray[np.float64]:
    """``g = sq^2 / (sq^2 + (omega*ss)^2)`` for an omega given directly (in [0, 1] for omega >= 0)."""
    with np.errstate(over="ignore"):  # an omega past ~1e154 (given directly) squares to inf: gain 0
        sq2 = np.asarray(sigma_query, np.float64) ** 2
        tau2 = (np.asarray(omega, np.float64) * np.asarray(sigma_template, np.float64)) ** 2
        return np.clip(sq2 / (sq2 + tau2), 0.0, 1.0)


def union_mask(
    query_labels: NDArray[np.integer], template_labels: NDArray[np.integer], targets: Sequence[int]
) -> NDArray[np.bool_]:
    """Pixels where the query or the template predicts any target class: ``(a_q in T) or (a_s in T)``."""
    a_q, a_s = np.asarray(query_labels), np.asarray(template_labels)
    out = np.zeros(np.broadcast_shapes(a_q.shape, a_s.shape), dtype=bool)
    for t in np.unique(np.asarray(targets, dtype=np.int64)):  # one comparison per target: T is one or two classes
        out |= a_q == t
        out |= a_s == t
    return out


def bayes_update(
    query_logits: NDArray[np.floating],
    template_logits: NDArray[np.floating],
    gain: NDArray[np.floating],
    mask: NDArray[np.bool_],
) -> NDArray[np.float32]:
    """Posterior mean inside ``mask``: ``x* = Q + g (S - Q)`` per class; ``Q`` unchanged elsewhere.

    Args:
        query_logits, template_logits: (C, H, W).
        gain: (C,) in [0, 1], or (C, H, W) for a per-pixel gain.
        mask: (H, W) bool.
    """
    q = np.asarray(query_logits, dtype=np.float32)
    s = np.asarray(template_logits, dtype=np.float32)
    g = np.asarray(gain, dtype=np.float32)
    if g.ndim == 1:
        g = g[:, None, None]
    out = q.copy()
    fused = q + g * (s - q)
    np.copyto(out, fused, where=mask[None, :, :])
    return out


def paper_literal_update(
    query_logits: NDArray[np.floating],
    template_logits: NDArray[np.floating],
    omega: NDArray[np.floating],
    sigma_query: NDArray[np.floating],
    sigma_template: NDArray[np.floating],
    mask: NDArray[np.bool_],
) -> NDArray[np.float32]:
    """The formula as printed: ``(Q/sq^2 + S/tau^2) / (sq^2 + tau^2)``, ``tau = omega*ss``.

    Kept only to compare with the paper (it rescales each class differently and can flip labels).
    """
    sq2 = np.asarray(sigma_query, np.float64) ** 2
    tau2 = np.maximum((np.asarray(omega, np.float64) * np.asarray(sigma_template, np.float64)) ** 2, 1e-300)
    wq = (1.0 / sq2 / (sq2 + tau2))[:, None, None]
    ws = (1.0 / tau2 / (sq2 + tau2))[:, None, None]
    q = np.asarray(query_logits, dtype=np.float32)
    big = float(np.finfo(np.float32).max)
    with np.errstate(over="ignore", invalid="ignore"):
        wide = wq * q.astype(np.float64) + ws * np.asarray(template_logits, dtype=np.float64)
    fused = np.clip(np.nan_to_num(wide, nan=0.0), -big, big).astype(np.float32)  # stay finite in float32
    out = q.copy()
    np.copyto(out, fused, where=mask[None, :, :])
    return out


# ----------------------------------------------------------------------------- entry point


def similar_place_fusion(
    query_logits: QueryLogits,
    template_logits: Logits,
    coverage_k: NDArray[np.floating] | Sequence[float],
    coverage_l: NDArray[np.floating] | Sequence[float],
    road_class: int | Sequence[int],
    sigma_fallback: NDArray[np.floating] | Sequence[float] | None = None,
    variant: Variant = "bayes",
) -> FusionResult:
    """Fuse a query's logits with its similar place template (METHOD.md, "Prior+Query").

    Args:
        query_logits: (C, H, W) pre-softmax logits of the query.
        template_logits: (C, H, W) mean logits of the top-k references, resized to the query's size.
        coverage_k: (C,) mean per-reference argmax coverage over the top-k.
        coverage_l: (C,) the same over the top-l.
        road_class: the road class index, or a sequence of target classes (road first) for the
            multi-class extension; the update applies on the union of their pixels.
        sigma_fallback: (C,) per-class spread over the reference set, used where a class is too
            small in an image to estimate its spread.
        variant: ``"bayes"`` (the corrected Gaussian product) or ``"paper-literal"`` (as printed).

    Returns:
        FusionResult.

    Example:
        >>> q = np.zeros((2, 2, 2), np.float32); q[1] = 1.0  # query: all class 1
        >>> r = similar_place_fusion(q, q.copy(), [0.0, 1.0], [0.0, 1.0], road_class=1)
        >>> bool(r.road_mask.all()), bool(np.array_equal(r.logits, q))
        (True, True)
    """
    q_in, s_in, ck, cl, targets, fallback = fusion_inputs(
        query_logits, template_logits, coverage_k, coverage_l, road_class, sigma_fallback
    )
    q = query_dense(q_in)
    s = dense_logits(s_in)
    n_classes, h, w = q.shape
    if variant not in VARIANTS:
        raise CoreInputError(f"variant must be one of {VARIANTS}, got {variant!r}")

    a_q = argmax_labels(q)
    a_s = argmax_labels(s)
    sigma_q = class_sigma(q, a_q, fallback)
    sigma_s = class_sigma(s, a_s, fallback)
    cov_q = coverage(a_q, n_classes)
    omega, gain = omega_and_gain(cov_q, ck, cl, sigma_q, sigma_s, h * w)
    union = union_mask(a_q, a_s, targets)
    if variant == "bayes":
        fused = bayes_update(q, s, gain, union)
    else:
        fused = paper_literal_update(q, s, omega, sigma_q, sigma_s, union)
    labels = argmax_labels(fused)
    return FusionResult(
        logits=fused,
        labels=labels,
        road_mask=labels == targets[0],
        union=union,
        omega=omega,
        gain=gain,
        sigma_query=sigma_q,
        sigma_template=sigma_s,
        coverage_query=cov_q,
    )
