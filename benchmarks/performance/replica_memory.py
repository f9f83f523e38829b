"""Resident memory of one serving replica's index against the number of references.

    python benchmarks/performance/replica_memory.py [--sizes 1000,10000,50000] [--dim 3072] [--search flat]

Writes real index folders through the store (synthetic rows; logits at a tiny store resolution, since
they stay memory-mapped and never count towards resident memory, see scale.py), then opens each in a
fresh process as the service does (``ReferenceIndex``, no verification) and reports the growth of its
resident set over the bare imports, per index and per reference: anonymous memory (what the replica holds)
apart from file-backed pages (memory-mapped arrays it has read: the node's page cache, shared, reclaimable).
The default dimension is the thumbnail descriptor's (48 x 64). Writes replica_memory.json beside this file.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402

from app.store.format import Reference  # noqa: E402
from app.store.writer import BuildPlan, IndexWriter  # noqa: E402

CLASSES = 20
PROBE = """
import json, sys
from pathlib import Path
def rss():
    out = {}
    for line in Path("/proc/self/status").read_text().splitlines():
        name = line.split(":")[0]
        if name in ("VmRSS", "RssAnon", "RssFile"):
            out[name] = int(line.split()[1]) / 1024
    return out
import numpy, faiss
from app.store.reader import ReferenceIndex
before = rss()
idx = ReferenceIndex(sys.argv[1], verify=False)
idx.search(idx.descriptors[0], 20)
print(json.dumps({"before": before, "open": rss()}))
"""


def write_index(out: Path, n: int, dim: int, search: str) -> None:
    rng = np.random.default_rng(0)
    plan = BuildPlan(
        references=[Reference(i, f"place{i // 50:06d}_{i:07d}.png", f"place{i // 50:06d}") for i in range(n)],
        class_names=[f"c{i}" for i in range(CLASSES)],
        road_class=0,
        void_class=None,
        store_resolution=(2, 2),
        descriptor_dim=dim,
        gt_priors=False,
        thumbnail_size=None,
        settings={"synthetic": True},
    )
    w = IndexWriter(out, plan)
    w.open()
    step = 10_000
    for s in range(0, n, step):
        k = min(step, n - s)
        d = rng.normal(size=(k, dim)).astype(np.float32)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        cov = rng.dirichlet(np.ones(CLASSES), size=k).astype(np.float32)
        w.write(s, {"logits": np.zeros((k, CLASSES, 2, 2), np.float16), "coverage": cov, "descriptors": d})
    w.checkpoint(n, {})
    # every array the reader expects (the store lists them), with synthetic values
    extra: dict[str, np.ndarray] = {"sigma_ref": np.ones(CLASSES), "mean_logits": np.zeros((CLASSES, 2, 2), np.float32),
                                    "calibration": np.linspace(0.1, 0.4, 99), "corrections": np.linspace(-0.1, 0.2, 99),
                                    "confidence": np.full(n, 0.9, np.float32)}  # fmt: skip
    w.finish(extra, {"segmenter": {"name": "synthetic"}, "descriptor": {"name": "synthetic", "dim": dim}}, search, [])


def project(rows: dict[str, Any], dim: int, n: int, sample: int = 20_000) -> dict[str, Any]:
    """A replica's resident growth at ``n`` references with an IVF-PQ search: what every reference costs beside
    its raw descriptor (measured at the largest size run), plus IVF-PQ's code and id per vector and its
    centroids at that size, from an index built on ``sample`` vectors (training IVF-PQ on 10^6 vectors of
    thousands of values is beyond a 2-core machine; the code size does not depend on it)."""

    from app.store.search import build_search_index, ivf_lists

    largest = max(rows, key=int)
    per_ref_other = rows[largest]["bytes_per_reference"] - dim * 4
    x = np.random.default_rng(1).normal(size=(sample, dim)).astype(np.float32)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    index = build_search_index(x, "ivfpq")
    per_vector = int(index.code_size) + 8  # PQ code and the list's 64-bit id
    centroids = ivf_lists(n) * dim * 4 + 256 * dim * 4  # the coarse quantizer, and PQ's 256 codes per subspace
    total = n * (per_ref_other + per_vector) + centroids
    return {"references": n, "search": "ivfpq", "anonymous_bytes_per_reference_besides_descriptors": per_ref_other,
            "ivfpq_bytes_per_vector": per_vector, "ivfpq_centroid_mb": round(centroids / 2**20, 1),
            "anonymous_growth_mb": round(total / 2**20, 1),
            "measured_from": f"{largest} references (flat); IVF-PQ's code size on {sample} vectors"}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="1000,10000,50000")
    ap.add_argument("--dim", type=int, default=3072)
    ap.add_argument("--search", default="flat")
    ap.add_argument("--out", type=Path, default=HERE / "replica_memory.json")
    ap.add_argument("--project", type=int, default=0,
                    help="also project a replica's memory at this many references, where the search is IVF-PQ "
                    "(AUTO_RAW_VECTOR_MAX_BYTES): the largest size's measured cost per reference beside the "
                    "descriptors, plus IVF-PQ's bytes per vector measured on a sample")  # fmt: skip
    args = ap.parse_args()
    rows: dict[str, Any] = {}
    for n in (int(s) for s in args.sizes.split(",")):
        with tempfile.TemporaryDirectory() as tmp:
            idx = Path(tmp) / "index"
            write_index(idx, n, args.dim, args.search)
            disk = sum(f.stat().st_size for f in idx.iterdir())
            out = subprocess.run([sys.executable, "-c", PROBE, str(idx)], cwd=REPO, capture_output=True, text=True,
                                 check=True, env={**os.environ, "OMP_NUM_THREADS": "1"})  # fmt: skip
            r = json.loads(out.stdout)
        grow = {k: r["open"][k] - r["before"][k] for k in r["open"]}
        # anonymous memory is what a replica holds; file-backed pages (the memory-mapped arrays read so far) are
        # the page cache, shared by the replicas of a node and given back under memory pressure
        rows[str(n)] = {"index_on_disk_mb": round(disk / 1e6, 1), "rss_growth_mb": round(grow["VmRSS"], 1),
                        "anonymous_growth_mb": round(grow["RssAnon"], 1),
                        "file_backed_growth_mb": round(grow["RssFile"], 1),
                        "bytes_per_reference": round(grow["RssAnon"] * 2**20 / n),
                        "descriptor_bytes": args.dim * 4}  # fmt: skip
        print(n, json.dumps(rows[str(n)]), flush=True)
    result: dict[str, Any] = {"dim": args.dim, "search": args.search, "sizes": rows, "command": " ".join(sys.argv)}
    if args.project:
        result["projected"] = project(rows, args.dim, args.project)
        print("projected", json.dumps(result["projected"]), flush=True)
    args.out.write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
