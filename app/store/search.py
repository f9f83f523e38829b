"""The FAISS search an index keeps: which kind for how many references, and its recall knobs."""

from __future__ import annotations

import math
from typing import Any

import faiss
import numpy as np
from numpy.typing import NDArray

from app.store.format import StoreError

#: Below this many references the search is exact (IndexFlatIP); above, HNSW (see choose_search).
AUTO_EXACT_MAX = 100_000
#: Above this many references "auto" compresses with IVF-PQ to keep the descriptors in RAM.
AUTO_HNSW_MAX = 2_000_000
#: ... and above this many bytes of raw float32 descriptors (every replica holds them in RAM: 1e5 thumbnail
#: descriptors of 3072 values are 1.2 GB, see benchmarks/performance/replica_memory.py).
AUTO_RAW_VECTOR_MAX_BYTES = 4 * 2**30
SEARCH_TYPES = ("auto", "flat", "hnsw", "ivf", "ivfpq")
HNSW_M = 32
#: Search-time recall knobs, from benchmarks/performance/scale.py --sweep: at 1e5 clustered references efSearch 512
#: reaches recall@20 0.96 in 0.95 ms and nprobe 128 0.97 in 0.54 ms (128 / 16 gave 0.69 / 0.84).
HNSW_EF_SEARCH = 512
IVF_NPROBE = 128
#: Beyond this many references HNSW is built with a larger efSearch: at 1e6, 512 keeps 95.9 % of the exact
#: top-l's similarity in 2 ms, 2048 keeps 99.3 % in 8.9 ms (5 % of a forward). SEARCH_EFFORT overrides both.
HNSW_LARGE_FROM = 300_000
HNSW_EF_SEARCH_LARGE = 2048


def choose_search(n: int, requested: str = "auto", dim: int | None = None) -> str:
    """The FAISS index type for ``n`` references of ``dim`` values (recorded in the manifest).

    Exact search up to ``AUTO_EXACT_MAX``, then HNSW, then IVF-PQ once the raw vectors would outgrow a
    replica's memory (``AUTO_HNSW_MAX`` references or ``AUTO_RAW_VECTOR_MAX_BYTES``).
    """
    if requested not in SEARCH_TYPES:
        raise StoreError(f"search type must be one of {', '.join(SEARCH_TYPES)}, got {requested!r}")
    if requested != "auto":
        return requested
    raw_bytes = n * (dim or 0) * 4
    if raw_bytes > AUTO_RAW_VECTOR_MAX_BYTES or n > AUTO_HNSW_MAX:
        return "ivfpq"
    return "flat" if n <= AUTO_EXACT_MAX else "hnsw"


def search_effort(index: faiss.Index) -> int | None:
    """The query-time recall knob of a FAISS index: HNSW efSearch or IVF nprobe; None for exact search."""
    if hasattr(index, "hnsw"):
        return int(index.hnsw.efSearch)
    ivf = faiss.try_extract_index_ivf(index)
    return None if ivf is None else int(ivf.nprobe)


def set_search_effort(index: faiss.Index, effort: int) -> None:
    """Set HNSW efSearch or IVF nprobe (capped at nlist); exact search has nothing to set."""
    if effort < 1:
        raise StoreError(f"search effort must be at least 1, got {effort}")
    if hasattr(index, "hnsw"):
        index.hnsw.efSearch = effort
    elif (ivf := faiss.try_extract_index_ivf(index)) is not None:
        ivf.nprobe = min(effort, ivf.nlist)


def ivf_lists(n: int) -> int:
    """IVF's number of lists for ``n`` vectors: 4 sqrt(n), and at least 39 training vectors a list (FAISS's
    own minimum)."""
    return max(1, min(int(4 * math.sqrt(n)), n // 39 or 1))


def build_search_index(descriptors: NDArray[np.float32], kind: str) -> faiss.Index:
    """A FAISS inner-product index of ``kind`` over L2-normalised rows."""
    x = np.ascontiguousarray(descriptors, dtype=np.float32)
    n, d = x.shape
    index: Any
    if kind == "flat":
        index = faiss.IndexFlatIP(d)
    elif kind == "hnsw":
        index = faiss.IndexHNSWFlat(d, HNSW_M, faiss.METRIC_INNER_PRODUCT)
        index.hnsw.efSearch = HNSW_EF_SEARCH if n <= HNSW_LARGE_FROM else HNSW_EF_SEARCH_LARGE
    elif kind in ("ivf", "ivfpq"):
        nlist = ivf_lists(n)
        quantizer = faiss.IndexFlatIP(d)
        if kind == "ivf":
            index = faiss.IndexIVFFlat(quantizer, d, nlist, faiss.METRIC_INNER_PRODUCT)
        else:
            m = next(m for m in (64, 32, 16, 8, 4, 2, 1) if d % m == 0)
            index = faiss.IndexIVFPQ(quantizer, d, nlist, m, 8, faiss.METRIC_INNER_PRODUCT)
        index.train(x)
        index.nprobe = min(IVF_NPROBE, nlist)
    else:
        raise StoreError(f"unknown search type {kind!r}")
    index.add(x)
    return index
