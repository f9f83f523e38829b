"""The fusion's full-resolution steps at night, each against the plain NumPy way of doing it, in one run.

    python benchmarks/performance/fusion_stages.py --index INDEX --images DIR [--weights-dir W] [--n 12]

On synthetic-night queries (where the default builds the template and fuses), one thread: the query's
argmax (``argmax_labels`` against ``ndarray.argmax(0)``), the template's labels (``resized_labels``
against the argmax of the resized template), and the resize (``resize_logits`` against two dense
matrix products). Each pair is checked equal before it is timed. Prints medians over the frames and
writes fusion_stages.json beside this file.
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
from app.engine import Engine  # noqa: E402
from index_builder.conditions import apply_condition  # noqa: E402

REPEATS = 5


def ms(fn: Callable[[], Any]) -> float:
    """Median wall time of ``fn`` in ms."""
    times = []
    for _ in range(REPEATS):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def dense_resize(small: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """The earlier resize: a matrix product on each axis."""
    return fu._interp_matrix(size[0], small.shape[1]) @ (small @ fu._interp_matrix(size[1], small.shape[2]).T)


def frame_times(q: np.ndarray, small: np.ndarray, big: np.ndarray) -> dict[str, float]:
    """Each step both ways for one frame, after checking that both ways agree."""
    size = (big.shape[1], big.shape[2])
    assert np.array_equal(fu.argmax_labels(q), q.argmax(0))
    assert np.array_equal(fu.resized_labels(small, big), big.argmax(0))
    assert np.allclose(dense_resize(small, size), big, atol=1e-5)
    return {
        "query argmax: numpy": ms(lambda: q.argmax(0)),
        "query argmax: argmax_labels": ms(lambda: fu.argmax_labels(q)),
        "template labels: argmax of the resized": ms(lambda: big.argmax(0)),
        "template labels: resized_labels": ms(lambda: fu.resized_labels(small, big)),
        "resize: two matrix products": ms(lambda: dense_resize(small, size)),
        "resize: resize_logits": ms(lambda: fu.resize_logits(small, size)),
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
        small = fu.template_mean(eng.index.stored_logits([n.id for n in a.top_k]))
        big = fu.resize_logits(small, a.image_size)
        for name, t in frame_times(q, small, big).items():
            rows.setdefault(name, []).append(t)
    result = {name: round(statistics.median(v), 2) for name, v in rows.items()}
    for name, v in result.items():
        print(f"{name:<42} {v:7.2f} ms")
    args.out.write_text(json.dumps({"command": " ".join(sys.argv), "frames": args.n, "median_ms": result}, indent=2))


if __name__ == "__main__":
    main()
