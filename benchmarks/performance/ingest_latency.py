"""Latency of POST /references (a proposal kept durably: two files written, flushed and fsynced) at several
client concurrencies, against the target p99 <= 50 ms at 4 clients.

    python benchmarks/performance/ingest_latency.py --index INDEX --images DIR [--seconds 20] [--clients 1,4,8]

The service runs as deployed (one worker, the default computations); the spool lies on this machine's disk.
Writes ingest_latency.json beside this file.
"""

from __future__ import annotations

import argparse
import asyncio
import io
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
sys.path.insert(0, str(REPO))

import httpx  # noqa: E402
import numpy as np  # noqa: E402
from PIL import Image  # noqa: E402

from app import imaging  # noqa: E402

sys.path.insert(0, str(HERE))
import local_server  # noqa: E402


async def drive(url: str, bodies: list[bytes], clients: int, seconds: float) -> dict[str, Any]:
    lat: list[float] = []
    codes: dict[int, int] = {}
    stop = time.monotonic() + seconds

    async def worker(i: int, c: httpx.AsyncClient) -> None:
        j = i
        while time.monotonic() < stop:
            t0 = time.perf_counter()
            r = await c.post(f"{url}/references", content=bodies[j % len(bodies)],
                             params={"place": f"drive{i}", "captured_at": "2026-12-24T10:00:00Z"},
                             headers={"Content-Type": "image/png"})  # fmt: skip
            codes[r.status_code] = codes.get(r.status_code, 0) + 1
            if r.status_code == 202:
                lat.append(time.perf_counter() - t0)
            j += clients

    async with httpx.AsyncClient(timeout=60) as c:
        await asyncio.gather(*(worker(i, c) for i in range(clients)))
    return {"requests": len(lat), "rps": round(len(lat) / seconds, 1), "p50_ms": round(1e3 * float(np.median(lat)), 1),
            "p99_ms": round(1e3 * float(np.percentile(lat, 99)), 1), "statuses": codes}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--index", type=Path, required=True)
    ap.add_argument("--images", type=Path, required=True)
    ap.add_argument("--weights-dir", type=Path, default=None)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--clients", default="1,4,8")
    ap.add_argument("--out", type=Path, default=HERE / "ingest_latency.json")
    args = ap.parse_args()
    bodies = []
    for f in imaging.list_images(args.images)[:20]:
        buf = io.BytesIO()
        Image.fromarray(imaging.decode(f)).save(buf, format="PNG")
        bodies.append(buf.getvalue())
    result: dict[str, Any] = {"command": " ".join(sys.argv), "body_kb": round(np.mean([len(b) for b in bodies]) / 1e3),
                              "cells": {}}  # fmt: skip
    with tempfile.TemporaryDirectory(dir=REPO / ".cache") as spool:
        proc, url = local_server.start(args.index, args.weights_dir, env={"SIMPLACE_INGEST_DIR": spool})
        try:
            asyncio.run(drive(url, bodies, 2, 3.0))  # warm-up
            for n in (int(c) for c in args.clients.split(",")):
                result["cells"][str(n)] = cell = asyncio.run(drive(url, bodies, n, args.seconds))
                print(f"{n} clients: {cell}", flush=True)
        finally:
            local_server.stop(proc)
    args.out.write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
