"""Search at fleet scale: latency and recall@l of the store's FAISS index types on synthetic descriptors,
and resident memory of the memory-mapped logits store against its size on disk.

    python benchmarks/performance/scale.py [--sizes 1000,10000,100000,1000000] [--dim 256]

Synthetic descriptors are clustered unit vectors (places with look-alikes), queries are perturbed
members. Recall@l is the share of the exact top-l (IndexFlatIP) that the index returns. ``--sweep`` also
measures each approximate type over its recall knob (HNSW efSearch, IVF nprobe): the store's defaults come
from that trade-off. Writes scale.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[1]))

import faiss  # noqa: E402
import numpy as np  # noqa: E402

from app.store.search import build_search_index, choose_search  # noqa: E402

L = 20
QUERIES = 200
#: The recall knob of each approximate type, and the values ``--sweep`` tries.
KNOBS = {"hnsw": ("efSearch", (32, 64, 128, 256, 512, 1024, 2048)), "ivf": ("nprobe", (4, 8, 16, 32, 64, 128)),
         "ivfpq": ("nprobe", (4, 8, 16, 32, 64, 128))}  # fmt: skip


def set_knob(index: Any, kind: str, value: int) -> None:
    if kind == "hnsw":
        index.hnsw.efSearch = value
    else:
        index.nprobe = min(value, index.nlist)


def recall_at_l(ids: np.ndarray, truth: np.ndarray) -> float:
    return float(np.mean([len(set(a) & set(b)) / L for a, b in zip(ids, truth, strict=True)]))


def rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def data(n: int, d: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    centres = rng.normal(size=(max(1, n // 50), d)).astype(np.float32)
    x = centres[rng.integers(0, len(centres), n)] + 0.6 * rng.normal(size=(n, d)).astype(np.float32)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    q = x[rng.integers(0, n, QUERIES)] + 0.2 * rng.normal(size=(QUERIES, d)).astype(np.float32)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return x, q


def similarity_ratio(ids: np.ndarray, x: np.ndarray, q: np.ndarray, truth_sims: np.ndarray) -> float:
    """Mean over queries of (sum of the returned top-l's true similarities) / (sum of the exact top-l's).

    Recall counts a near-identical look-alike returned instead of the exact one as a miss; for a template
    (a mean of look-alikes) what matters is how similar the returned neighbours are: 1 = as good as exact.
    """
    sims = np.einsum("qld,qd->ql", x[np.maximum(ids, 0)], q)  # exact, also where PQ returns estimates
    return float(np.mean(sims.sum(1) / truth_sims.sum(1)))


def search_ms(index: Any, q: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Mean ms per query, and the (queries, l) ids and similarities."""
    ids = np.zeros((len(q), L), dtype=np.int64)
    sims = np.zeros((len(q), L), dtype=np.float32)
    t0 = time.perf_counter()
    for i in range(len(q)):  # one query at a time, as the service searches
        d, j = index.search(q[i : i + 1], L)
        sims[i], ids[i] = d[0], j[0]
    return (time.perf_counter() - t0) * 1e3 / len(q), ids, sims


def logits_memory(n: int, shape: tuple[int, int, int]) -> dict[str, float]:
    """RSS before and after reading 5 random rows of an n-row float16 memory map (sparse on disk)."""
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "logits.npy"
        arr = np.lib.format.open_memmap(path, mode="w+", dtype=np.float16, shape=(n, *shape))
        del arr
        before = rss_mb()
        m = np.load(path, mmap_mode="r", allow_pickle=False)
        rows = np.asarray(m[np.sort(np.random.default_rng(0).integers(0, n, 5))], dtype=np.float32)
        after = rss_mb()
        return {
            "store_gb": round(n * int(np.prod(shape)) * 2 / 1e9, 2),
            "rss_before_mb": round(before, 1),
            "rss_after_reading_k_rows_mb": round(after, 1),
            "rows_sum": float(rows.sum()),
        }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="1000,10000,100000,1000000")
    ap.add_argument("--dim", type=int, default=256)
    ap.add_argument("--kinds", default="flat,hnsw,ivf,ivfpq")
    ap.add_argument("--hnsw-max", type=int, default=200_000, help="skip HNSW above this size (its build is slow)")
    ap.add_argument("--sweep", action="store_true", help="also sweep efSearch / nprobe")
    ap.add_argument("--out", type=Path, default=HERE / "scale.json")
    args = ap.parse_args()
    faiss.omp_set_num_threads(os.cpu_count() or 1)
    rng = np.random.default_rng(0)
    results: dict[str, Any] = {
        "machine": {"cpu": platform.machine(), "cores": os.cpu_count()},
        "dim": args.dim,
        "l": L,
        "queries": QUERIES,
        "command": " ".join(sys.argv),
        "sizes": {},
    }
    for n in (int(s) for s in args.sizes.split(",")):
        x, q = data(n, args.dim, rng)
        exact = build_search_index(x, "flat")
        flat_ms, truth, truth_sims = search_ms(exact, q)
        row: dict[str, Any] = {
            "auto_choice": choose_search(n, dim=args.dim),
            "flat": {"ms": round(flat_ms, 3), "recall": 1.0},
        }
        for kind in args.kinds.split(","):
            if kind == "flat" or (kind == "hnsw" and n > args.hnsw_max):
                continue
            t0 = time.perf_counter()
            index = build_search_index(x, kind)
            build_s = time.perf_counter() - t0
            ms, ids, _ = search_ms(index, q)
            row[kind] = {"ms": round(ms, 3), "recall": round(recall_at_l(ids, truth), 3),
                         "similarity_ratio": round(similarity_ratio(ids, x, q, truth_sims), 4),
                         "build_s": round(build_s, 1)}  # fmt: skip
            if args.sweep:
                knob, values = KNOBS[kind]
                sweep = {}
                for v in values:
                    set_knob(index, kind, v)
                    ms_v, ids_v, _ = search_ms(index, q)
                    ratio = similarity_ratio(ids_v, x, q, truth_sims)
                    sweep[str(v)] = {"ms": round(ms_v, 3), "recall": round(recall_at_l(ids_v, truth), 3),
                                     "similarity_ratio": round(ratio, 4)}  # fmt: skip
                row[kind]["sweep"] = {knob: sweep}
            del index
        row["logits_store"] = logits_memory(n, (20, 45, 60))
        results["sizes"][str(n)] = row
        print(n, json.dumps(row), flush=True)
        del x, exact
    args.out.write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
