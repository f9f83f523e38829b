"""Requests per second of one and of two replicas behind HAProxy, each replica one computation on one thread.

    python benchmarks/performance/replicas.py --index INDEX --images DIR [--weights-dir DIR]
        [--replicas 1,2] [--clients 4] [--seconds 20] [--rounds 2]

A replica here is what the Kubernetes manifest sizes per core: `simplace serve` computing one request at a
time on one torch thread (the service's default runtime). The balancer is the deployment's (round robin,
health-checked; ``local_server.Balancer``); the clients keep their connections alive. Each round runs every
replica count in turn (so drift on a shared machine falls on both); per count, the requests per second, p50
and p99, and each replica's resident memory from its /metrics. Writes replicas.json beside this file.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import re
import statistics
import sys
import tempfile
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
sys.path.insert(0, str(REPO))

import httpx  # noqa: E402

sys.path.insert(0, str(HERE))
import local_server  # noqa: E402
from throughput import drive, png_bodies  # noqa: E402


def resident_mb(url: str) -> float:
    text = httpx.get(f"{url}/metrics", timeout=10).text
    m = re.search(r"^process_resident_memory_bytes ([0-9.e+]+)$", text, re.M)
    return round(float(m.group(1)) / 2**20, 1) if m else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--index", type=Path, required=True)
    ap.add_argument("--images", type=Path, required=True)
    ap.add_argument("--weights-dir", type=Path, default=None)
    ap.add_argument("--replicas", default="1,2")
    ap.add_argument("--clients", type=int, default=4)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--out", type=Path, default=HERE / "replicas.json")
    args = ap.parse_args()
    bodies = png_bodies(args.images)
    counts = [int(n) for n in args.replicas.split(",")]
    result: dict[str, Any] = {"cores": os.cpu_count(), "command": " ".join(sys.argv), "rounds": []}
    for r in range(args.rounds):
        cells: dict[str, Any] = {}
        for n in counts:
            servers = [local_server.start(args.index, args.weights_dir) for _ in range(n)]
            with tempfile.TemporaryDirectory() as tmp:
                lb = local_server.Balancer(Path(tmp), [int(url.rsplit(":", 1)[1]) for _, url in servers])
                try:
                    asyncio.run(drive(lb.url, bodies, 2 * n, 5.0))  # every replica warmed up
                    cell = asyncio.run(drive(lb.url, bodies, args.clients, args.seconds))
                    cell["resident_mb"] = [resident_mb(url) for _, url in servers]
                finally:
                    lb.stop()
                    for proc, _ in servers:
                        local_server.stop(proc)
            cells[str(n)] = cell
            print(f"round {r + 1}, {n} replica(s): {cell}", flush=True)
        if "1" in cells and "2" in cells:
            cells["ratio_2_to_1"] = round(cells["2"]["rps"] / cells["1"]["rps"], 3)
        result["rounds"].append(cells)
    ratios = [c["ratio_2_to_1"] for c in result["rounds"] if "ratio_2_to_1" in c]
    if ratios:
        result["ratio_2_to_1"] = {"each_round": ratios, "median": round(statistics.median(ratios), 3)}
    args.out.write_text(json.dumps(result, indent=2))
    print(json.dumps(result.get("ratio_2_to_1")))


if __name__ == "__main__":
    main()
