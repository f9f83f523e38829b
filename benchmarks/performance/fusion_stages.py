"""The template's and the fusion's steps at night, each against the plain NumPy way of doing it, in one run.

    python benchmarks/performance/fusion_stages.py --index INDEX --images DIR [--weights-dir W] [--n 12]

On synthetic-night queries (where the default builds the template and fuses), one thread: the mean of
the top-k stored float16 maps (NumPy's float16 mean against the store's float32 decoding, then the
mean), the query's argmax (``argmax_labels`` against ``ndarray.argmax(0)``), the resize (two dense
matrix products against ``ResizedLogits``), the template's labels (the argmax of the whole resized map
against ``ResizedLogits.labels``) and the template at the pixels the least-weight search reads (the
whole map, then a gather, against ``ResizedLogits.at``); and the compiled loops (``app/core/kernels.py``)
against the NumPy they replaced: the argmax over class planes, the finiteness check, the template's
width pass, the query's columns and S - Q at the search's pixels, and one try of the least-weight search.
Each pair is checked equal before it is timed.
Last, the confidence test's statistic: the query's mean max-softmax after an area resize to the store
resolution (how the exploration measured it) against every 4th pixel at full resolution (the product's
``mean_confidence``); these are two statistics, not one, so they are not compared.
Prints medians over the frames and writes fusion_stages.json beside this file.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[1]))

import numpy as np  # noqa: E402

from app import imaging  # noqa: E402
from app.core import fusion as fu  # noqa: E402
from app.core import kernels  # noqa: E402
from app.core.calibrated import CONFIDENCE_STRIDE, mean_confidence  # noqa: E402
from app.engine import Engine  # noqa: E402
from app.evaluation.conditions import apply_condition  # noqa: E402
from index_builder.rows import downsample_logits  # noqa: E402

REPEATS = 5


def ms(fn: Callable[[], Any]) -> float:
    """Median wall time of ``fn`` in ms."""
    times = []
    for _ in range(REPEATS):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def interp_matrix(n_out: int, n_in: int) -> np.ndarray:
    """(n_out, n_in) bilinear weights (half-pixel centres), for the plain way of resizing."""
    lo, hi, frac = fu._taps(n_out, n_in)
    m = np.zeros((n_out, n_in), dtype=np.float64)
    np.add.at(m, (np.arange(n_out), lo), 1.0 - frac)
    np.add.at(m, (np.arange(n_out), hi), frac)
    return m.astype(np.float32)


def dense_resize(small: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """The plain resize: a matrix product on each axis."""
    return interp_matrix(size[0], small.shape[1]) @ (small @ interp_matrix(size[1], small.shape[2]).T)


def numpy_argmax(x: np.ndarray) -> np.ndarray:
    """The NumPy way over class planes: the maximum, then one comparison per class (before the compiled loop)."""
    top = x.max(axis=0)
    labels = np.full(x.shape[1:], x.shape[0] - 1, dtype=np.int64)
    for c in range(x.shape[0] - 2, -1, -1):
        np.copyto(labels, c, where=x[c] == top)
    return labels


def numpy_try(cols: np.ndarray, step: np.ndarray, beta: np.float32) -> np.ndarray:
    """One try of the least-weight search in NumPy: a product, a sum, the argmax."""
    scores = beta * step
    scores += cols
    return numpy_argmax(scores)


def frame_times(
    q: np.ndarray, rows: np.ndarray, rows32: np.ndarray, road: int, store: tuple[int, int]
) -> dict[str, float]:
    """Each step both ways for one frame, after checking that both ways agree."""
    size = (q.shape[1], q.shape[2])
    small = fu.template_mean(rows32)
    assert np.array_equal(small, rows.mean(axis=0, dtype=np.float32))
    whole = fu.resize_logits(small, size)
    assert np.allclose(dense_resize(small, size), whole, atol=1e-5)
    a_q, a_s = fu.argmax_labels(q), fu.ResizedLogits(small, size).labels()
    assert np.array_equal(a_q, q.argmax(0)) and np.array_equal(a_s, whole.argmax(0))
    hot = np.flatnonzero(fu.union_mask(a_q, a_s, [road]) & (a_q != a_s))  # what the least-weight search reads
    assert np.array_equal(fu.ResizedLogits(small, size).at(hot), whole.reshape(len(q), -1)[:, hot])
    assert np.array_equal(numpy_argmax(q), a_q)
    flat = q.reshape(len(q), -1)
    resized = fu.ResizedLogits(small, size)
    cols, step = resized.columns_and_step(q, hot)
    assert np.array_equal(cols, flat[:, hot]) and np.array_equal(step, resized.at(hot) - flat[:, hot])
    beta = np.float32(0.25)
    assert np.array_equal(kernels.pooled_argmax(cols, step, beta), numpy_try(cols, step, beta))
    lo, hi, frac = fu._taps(size[1], small.shape[2])
    assert np.array_equal(kernels.lerp_last(small, lo, hi, frac.astype(np.float32)), fu._lerp(small, lo, hi, frac, 2))
    return {
        "template mean: numpy float16": ms(lambda: rows.mean(axis=0, dtype=np.float32)),
        "template mean: decoded rows": ms(lambda: fu.template_mean(rows32)),
        "query argmax: numpy": ms(lambda: q.argmax(0)),
        "query argmax: max, one comparison per class": ms(lambda: numpy_argmax(q)),
        "query argmax: argmax_labels (compiled)": ms(lambda: fu.argmax_labels(q)),
        "finiteness check: numpy": ms(lambda: np.isfinite(q).all()),
        "finiteness check: compiled": ms(lambda: kernels.all_finite(q)),
        "width pass: numpy": ms(lambda: fu._lerp(small, lo, hi, frac, 2)),
        "width pass: compiled": ms(lambda: kernels.lerp_last(small, lo, hi, frac.astype(np.float32))),
        "query and S - Q at the search's pixels: take, at, subtract": ms(
            lambda: resized.at(hot) - np.take(flat, hot, axis=1)
        ),
        "query and S - Q at the search's pixels: compiled": ms(lambda: resized.columns_and_step(q, hot)),
        "one try of the search: numpy": ms(lambda: numpy_try(cols, step, beta)),
        "one try of the search: compiled": ms(lambda: kernels.pooled_argmax(cols, step, beta)),
        "resize: two matrix products": ms(lambda: dense_resize(small, size)),
        "resize: ResizedLogits.dense": ms(lambda: fu.ResizedLogits(small, size).dense()),
        "template labels: argmax of the resized": ms(lambda: fu.resize_logits(small, size).argmax(0)),
        "template labels: ResizedLogits.labels": ms(lambda: fu.ResizedLogits(small, size).labels()),
        "template at the search's pixels: whole map, gather": ms(
            lambda: fu.resize_logits(small, size).reshape(len(q), -1)[:, hot]
        ),
        "template at the search's pixels: ResizedLogits.at": ms(lambda: fu.ResizedLogits(small, size).at(hot)),
        "share of the image the search reads": 100.0 * hot.size / a_q.size,
        "query confidence: area resize, then all pixels": ms(
            lambda: mean_confidence(downsample_logits(q[None], store)[0])
        ),
        "query confidence: every 4th pixel": ms(lambda: mean_confidence(q, CONFIDENCE_STRIDE)),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--index", type=Path, required=True)
    ap.add_argument("--images", type=Path, required=True)
    ap.add_argument("--weights-dir", type=Path, default=None)
    ap.add_argument("--n", type=int, default=12)
    ap.add_argument("--out", type=Path, default=HERE / "fusion_stages.json")
    args = ap.parse_args()
    eng = Engine.from_index(args.index, args.weights_dir, threads=1, verify=False)  # BLAS held to 1 thread too
    rows: dict[str, list[float]] = {}
    for f in imaging.list_images(args.images)[: args.n]:
        a = eng.analyse(apply_condition(imaging.decode(f), "night", 3, 0, f.name), 5, 20)
        q = a.query_logits
        ids = [n.id for n in a.top_k]
        both = (eng.index.stored_logits(ids), eng.index.stored_logits(ids, float32=True))
        store = tuple(eng.index.manifest["store_resolution"])
        for name, t in frame_times(q, *both, eng.road, (store[0], store[1])).items():
            rows.setdefault(name, []).append(t)
    result = {name: round(statistics.median(v), 2) for name, v in rows.items()}
    for name, v in result.items():
        print(f"{name:<52} {v:7.2f}{' %' if name.startswith('share') else ' ms'}")
    args.out.write_text(json.dumps({"command": " ".join(sys.argv), "frames": args.n, "median_ms": result}, indent=2))


if __name__ == "__main__":
    main()
