"""Latency of POST /references (a proposal kept durably: two files written, flushed and fsynced) at several
client concurrencies, against the target p99 <= 50 ms at 4 clients.

    python benchmarks/performance/ingest_latency.py --index INDEX --images DIR [--seconds 20] [--clients 1,4,8]

The service runs as deployed (one worker, the default computations); the spool lies on this machine's disk.
Writes ingest_latency.json beside this file.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import tempfile
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402

sys.path.insert(0, str(HERE))
import local_server  # noqa: E402
from throughput import drive, png_bodies  # noqa: E402

PATH = "/references"
PARAMS = {"place": "drive", "captured_at": "2026-12-24T10:00:00Z"}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--index", type=Path, required=True)
    ap.add_argument("--images", type=Path, required=True)
    ap.add_argument("--weights-dir", type=Path, default=None)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--clients", default="1,4,8")
    ap.add_argument("--out", type=Path, default=HERE / "ingest_latency.json")
    args = ap.parse_args()
    bodies = png_bodies(args.images)
    result: dict[str, Any] = {"command": " ".join(sys.argv), "body_kb": round(np.mean([len(b) for b in bodies]) / 1e3),
                              "cells": {}}  # fmt: skip
    with tempfile.TemporaryDirectory(dir=REPO / ".cache") as spool:
        proc, url = local_server.start(args.index, args.weights_dir, env={"SIMPLACE_INGEST_DIR": spool})
        try:
            asyncio.run(drive(url, bodies, 2, 3.0, PATH, PARAMS, 202))  # warm-up
            for n in (int(c) for c in args.clients.split(",")):
                result["cells"][str(n)] = cell = asyncio.run(drive(url, bodies, n, args.seconds, PATH, PARAMS, 202))
                print(f"{n} clients: {cell}", flush=True)
        finally:
            local_server.stop(proc)
    args.out.write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
