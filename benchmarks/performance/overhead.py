"""What the priors cost on top of the bare network, per stage, in one run on one machine.

    python benchmarks/performance/overhead.py --index INDEX --images DIR [--n 40] [--condition none]

Measures on the same images: the bare segmenter forward (``Segmenter.run``), the engine's stages
(forward, descriptor, search, template, fusion), and the service end to end through a real uvicorn on
127.0.0.1 (decode and encode included), against the bare forward in this process both frame by frame and
in blocks of 8 frames (``blocked``). Prints the figures and writes overhead.json beside this file.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import platform
import statistics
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
from app.engine import Engine  # noqa: E402
from app.evaluation.conditions import apply_condition  # noqa: E402

sys.path.insert(0, str(HERE))
import local_server  # noqa: E402

#: Frames per block in the service's blocked comparison (bare forwards, then the same frames' requests).
BLOCK = 8


def _p(values: list[float], q: float) -> float:
    return float(np.percentile(values, q))


def measure(index: Path, images: list[Path], weights: Path | None, condition: str, method: str) -> dict[str, Any]:
    eng = Engine.from_index(index, weights, threads=1, verify=False)
    imgs = [apply_condition(imaging.decode(f), condition, 3, 0, f.name) for f in images]
    for im in imgs[:3]:  # warm-up
        eng.segmenter.run([im])
        eng.apply(eng.analyse(im, 5, 20), method)
    bare: list[float] = []
    stages: dict[str, list[float]] = {}
    total = []
    for im in imgs:  # interleaved, image by image: drift on a shared machine hits both sides alike
        t0 = time.perf_counter()
        eng.segmenter.run([im])
        bare.append((time.perf_counter() - t0) * 1e3)
        t0 = time.perf_counter()
        a = eng.analyse(im, 5, 20)
        eng.apply(a, method)
        total.append((time.perf_counter() - t0) * 1e3)
        for k, v in a.timings_ms.items():
            stages.setdefault(k, []).append(v)
    for k in ("template", "fusion"):
        stages.setdefault(k, [0.0])
    med = {k: round(statistics.median(v), 2) for k, v in stages.items()}
    extra = sum(statistics.mean(stages[k]) for k in ("descriptor", "search", "template", "fusion") if k in stages)
    return {
        "bare_forward_ms": {
            "p50": round(_p(bare, 50), 1),
            "p95": round(_p(bare, 95), 1),
            "mean": round(statistics.mean(bare), 1),
        },
        "engine_ms": {"p50": round(_p(total, 50), 1), "p95": round(_p(total, 95), 1)},
        "stage_median_ms": med,
        "stage_mean_ms": {k: round(statistics.mean(v), 2) for k, v in stages.items()},
        "priors_share_of_forward": round(extra / statistics.mean(bare), 4),
        "engine_over_bare_p50": round(_p(total, 50) / _p(bare, 50), 3),
    }


def service(index: Path, images: list[Path], weights: Path | None, condition: str,
            runtime: str | None = None) -> dict[str, Any]:  # fmt: skip
    """The service end to end, each request right after a bare forward of the same frame here (interleaved)."""
    seg = Engine.from_index(index, weights, threads=1, verify=False).segmenter
    proc, url = local_server.start(index, weights, runtime=runtime)
    try:
        bodies = []
        for f in images:
            buf = io.BytesIO()
            Image.fromarray(apply_condition(imaging.decode(f), condition, 3, 0, f.name)).save(buf, format="PNG")
            bodies.append(buf.getvalue())
        lat, bare = [], []
        server: dict[str, list[float]] = {}  # the service's own account of each request's stages
        frames = [imaging.decode(b) for b in bodies]
        with httpx.Client(timeout=60) as c:
            for b in bodies[:3]:
                c.post(f"{url}/segment", content=b, headers={"Content-Type": "image/png"})
            for b, im in zip(bodies, frames, strict=True):
                t0 = time.perf_counter()
                seg.run([im])
                bare.append((time.perf_counter() - t0) * 1e3)
                t0 = time.perf_counter()
                r = c.post(f"{url}/segment", content=b, headers={"Content-Type": "image/png"})
                lat.append((time.perf_counter() - t0) * 1e3)
                assert r.status_code == 200, r.text
                for k, v in r.json()["timings_ms"].items():
                    server.setdefault(k, []).append(v)
            # Blocks of BLOCK frames: the bare forwards, then the requests of the same frames. Frame by frame,
            # each side starts with the caches the other process just filled, which slows the server's
            # forward by several per cent against itself alone; blocks keep that to one switch per block,
            # while drift still hits both sides alike.
            block_bare, block_lat, block_fwd = [], [], []
            for i in range(0, len(bodies), BLOCK):
                for im in frames[i : i + BLOCK]:
                    t0 = time.perf_counter()
                    seg.run([im])
                    block_bare.append((time.perf_counter() - t0) * 1e3)
                for b in bodies[i : i + BLOCK]:
                    t0 = time.perf_counter()
                    r = c.post(f"{url}/segment", content=b, headers={"Content-Type": "image/png"})
                    block_lat.append((time.perf_counter() - t0) * 1e3)
                    assert r.status_code == 200, r.text
                    block_fwd.append(r.json()["timings_ms"]["forward"])
            metrics = c.get(f"{url}/metrics").text
            served_by = c.get(f"{url}/version").json()["segmenter"]["runtime"]
        rss = next((float(line.split()[1]) for line in metrics.splitlines()
                    if line.startswith("process_resident_memory_bytes")), float("nan"))  # fmt: skip
        pictures = {line.split("{")[0]: float(line.split()[1]) for line in metrics.splitlines()
                    if line.startswith("simplace_stage_seconds_") and '{stage="pictures"}' in line}  # fmt: skip
        return {"runtime": served_by, "bare_runtime": seg.runtime_info(),
                "p50_ms": round(_p(lat, 50), 1), "p95_ms": round(_p(lat, 95), 1), "rss_mb": round(rss / 2**20, 1),
                "bare_p50_ms_interleaved": round(_p(bare, 50), 1),
                "over_bare_p50": round(_p(lat, 50) / _p(bare, 50), 3),
                # each request over the bare forward of the same frame just before it: drift cancels
                "paired_ratio_median": round(statistics.median(x / y for x, y in zip(lat, bare, strict=True)), 3),
                "server_stage_median_ms": {k: round(statistics.median(v), 2) for k, v in server.items()},
                # what HTTP adds: the client's latency minus the server's own account of the request
                "http_median_ms": round(statistics.median(x - y for x, y in zip(lat, server["total"], strict=True)), 2),
                # the debug pictures, made in the pool after each answer has gone out
                "pictures_mean_ms": round(1e3 * pictures["simplace_stage_seconds_sum"]
                                          / pictures["simplace_stage_seconds_count"], 2),
                # against the forward inside the same requests (same process): no second process's drift
                "over_server_forward_p50": round(_p(lat, 50) / _p(server["forward"], 50), 3),
                "blocked": {"block": BLOCK, "bare_p50_ms": round(_p(block_bare, 50), 1),
                            "p50_ms": round(_p(block_lat, 50), 1),
                            "server_forward_p50_ms": round(_p(block_fwd, 50), 1),
                            "over_bare_p50": round(_p(block_lat, 50) / _p(block_bare, 50), 3)}}  # fmt: skip
    finally:
        local_server.stop(proc)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--index", type=Path, required=True)
    ap.add_argument("--images", type=Path, required=True)
    ap.add_argument("--weights-dir", type=Path, default=None)
    ap.add_argument("--n", type=int, default=40)
    ap.add_argument("--method", default="prior+query")
    ap.add_argument("--out", type=Path, default=HERE / "overhead.json")
    ap.add_argument("--runtime", default=None, help="the service's SIMPLACE_RUNTIME (default: its own default)")
    args = ap.parse_args()
    images = imaging.list_images(args.images)[: args.n]
    result: dict[str, Any] = {
        "machine": {
            "cpu": platform.processor() or platform.machine(),
            "cores": os.cpu_count(),
            "python": platform.python_version(),
        },
        "command": " ".join(sys.argv),
        "images": len(images),
        "method": args.method,
    }
    for condition in ("none", "night"):
        r = measure(args.index, images, args.weights_dir, condition, args.method)
        r["service"] = service(args.index, images, args.weights_dir, condition, args.runtime)
        r["service_over_bare_p50"] = r["service"]["over_bare_p50"]
        result[condition] = r
        print(condition, json.dumps(r, indent=2), flush=True)
    args.out.write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
