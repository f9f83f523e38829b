"""Requests per second of the service for several layouts of two cores, and several client concurrencies.

    python benchmarks/performance/throughput.py --index INDEX --images DIR [--seconds 15]
        [--runtimes eager,openvino,onnx] [--batching 1,4]

One torch thread per computation. Layouts: one worker computing one request at a time; two uvicorn
workers of one computation each; one worker computing two requests at once (the defaults, and the
Kubernetes manifest's). Each layout is run under each runtime (SIMPLACE_RUNTIME) at 1, 2, 4 and 8 clients,
which keep their connections alive, and with each dynamic batching size (SIMPLACE_BATCH_MAX; 1 = off).
Each cell's requests per second, p50, p95 and p99 latency. Writes throughput.json beside this file.
"""

from __future__ import annotations

import argparse
import asyncio
import io
import json
import os
import sys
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


async def drive(url: str, bodies: list[bytes], concurrency: int, seconds: float, path: str = "/segment",
                params: dict[str, str] | None = None, ok: int = 200) -> dict[str, Any]:  # fmt: skip
    """``concurrency`` clients posting ``bodies`` to ``path`` for ``seconds``: requests/s and latency of the
    answers with status ``ok``."""
    lat: list[float] = []
    codes: dict[int, int] = {}
    stop = time.monotonic() + seconds

    async def worker(i: int, client: httpx.AsyncClient) -> None:
        j = i
        while time.monotonic() < stop:
            t0 = time.perf_counter()
            r = await client.post(
                f"{url}{path}", content=bodies[j % len(bodies)], headers={"Content-Type": "image/png"}, params=params
            )
            codes[r.status_code] = codes.get(r.status_code, 0) + 1
            if r.status_code == ok:
                lat.append(time.perf_counter() - t0)
            j += concurrency

    t0 = time.monotonic()
    async with httpx.AsyncClient(timeout=120) as client:
        await asyncio.gather(*(worker(i, client) for i in range(concurrency)))
    elapsed = time.monotonic() - t0
    return {
        "rps": round(codes.get(ok, 0) / elapsed, 2),
        "p50_ms": round(1e3 * float(np.median(lat)), 1),
        "p95_ms": round(1e3 * float(np.percentile(lat, 95)), 1),
        # the tail a fleet's timeouts are set by; from 100-200 requests a cell, it is the slowest one or two
        "p99_ms": round(1e3 * float(np.percentile(lat, 99)), 1),
        "requests": len(lat),
        "statuses": codes,
    }


def png_bodies(folder: Path, n: int = 20) -> list[bytes]:
    """The first ``n`` images of ``folder`` as PNG bodies."""
    bodies = []
    for f in imaging.list_images(folder)[:n]:
        buf = io.BytesIO()
        Image.fromarray(imaging.decode(f)).save(buf, format="PNG")
        bodies.append(buf.getvalue())
    return bodies


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--index", type=Path, required=True)
    ap.add_argument("--images", type=Path, required=True)
    ap.add_argument("--weights-dir", type=Path, default=None)
    ap.add_argument("--seconds", type=float, default=15.0)
    ap.add_argument("--out", type=Path, default=HERE / "throughput.json")
    ap.add_argument("--runtimes", default="eager,openvino,onnx", help="SIMPLACE_RUNTIME values to compare")
    ap.add_argument("--layouts", default="1x1,2x1,1x2", help="workers x computations per worker")
    ap.add_argument("--clients", default="1,2,4,8", help="client concurrencies")
    ap.add_argument("--batching", default="1", help="SIMPLACE_BATCH_MAX values to compare (1 = no batching)")
    args = ap.parse_args()
    bodies = png_bodies(args.images)
    result: dict[str, Any] = {"cores": os.cpu_count(), "command": " ".join(sys.argv), "runs": {}}
    layouts = [tuple(int(v) for v in lay.split("x")) for lay in args.layouts.split(",")]
    for workers, computations in layouts:
        for rt in args.runtimes.split(","):
            for batch in args.batching.split(","):
                proc, url = local_server.start(args.index, args.weights_dir, workers, computations=computations,
                                               runtime=rt, batch_max=batch)  # fmt: skip
                try:
                    asyncio.run(drive(url, bodies, 2 * workers * computations, 5.0))  # warm-up of every worker
                    for conc in (int(c) for c in args.clients.split(",")):
                        r = asyncio.run(drive(url, bodies, conc, args.seconds))
                        key = f"runtime={rt} batch={batch} workers={workers} computations={computations} clients={conc}"
                        result["runs"][key] = r
                        print(key, r, flush=True)
                finally:
                    local_server.stop(proc)
    args.out.write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
