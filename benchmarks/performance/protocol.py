"""What the HTTP protocol costs per upload: uvicorn's httptools against the guarded h11 protocol the service runs.

    python benchmarks/performance/protocol.py [--requests 60] [--size 480x640]

Builds a small synthetic index (no assets), serves it each way on 127.0.0.1 and posts the same PNG
sequentially; the cost is the client's latency minus the server's own account of the request
(``timings_ms.total``), median over the requests, so the network's forward cancels out. Prints a table
and writes protocol.json beside this file.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
sys.path.insert(0, str(REPO))

import httpx  # noqa: E402
import numpy as np  # noqa: E402
from PIL import Image  # noqa: E402

from index_builder.build import build_index  # noqa: E402
from tests.helpers import synthetic_scene, synthetic_torchscript, write_scenes  # noqa: E402

LAUNCH = """
import sys, uvicorn
from app.api.protocol import PROTOCOL
http = PROTOCOL if sys.argv[2] == "guarded" else sys.argv[2]
uvicorn.run("app.main:create_app", factory=True, host="127.0.0.1", port=int(sys.argv[1]), http=http,
            h11_max_incomplete_event_size=16384, log_level="warning", access_log=False)
"""


def serve(index: Path, protocol: str) -> tuple[subprocess.Popen[bytes], str]:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = {**os.environ, "SIMPLACE_INDEX": str(index), "SIMPLACE_AUTH": "off", "SIMPLACE_LOG_LEVEL": "warning",
           "SIMPLACE_VERIFY_INDEX": "false", "SIMPLACE_K": "3", "SIMPLACE_L": "6"}  # fmt: skip
    proc = subprocess.Popen([sys.executable, "-c", LAUNCH, str(port), protocol], cwd=REPO, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)  # fmt: skip
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        try:
            if httpx.get(f"{url}/readyz", timeout=1).status_code == 200:
                return proc, url
        except httpx.HTTPError:
            time.sleep(0.1)
    proc.kill()
    raise RuntimeError(f"{protocol} server not ready")


def measure(url: str, body: bytes, n: int) -> dict[str, float]:
    overhead, latency = [], []
    with httpx.Client(timeout=60) as c:
        for i in range(n + 5):
            t0 = time.perf_counter()
            r = c.post(f"{url}/segment", content=body, headers={"Content-Type": "image/png"},
                       params={"method": "base", "include": "mask"})  # fmt: skip
            dt = (time.perf_counter() - t0) * 1e3
            r.raise_for_status()
            if i >= 5:  # warm-up
                latency.append(dt)
                overhead.append(dt - r.json()["timings_ms"]["total"])
    return {"latency_ms_p50": float(np.median(latency)), "overhead_ms_p50": float(np.median(overhead))}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--requests", type=int, default=60, help="timed requests per protocol and round")
    ap.add_argument("--rounds", type=int, default=3, help="alternating rounds (the machine's noise shows)")
    ap.add_argument("--size", default="480x640", help="HxW of the uploaded PNG (default 480x640)")
    a = ap.parse_args()
    h, w = (int(v) for v in a.size.split("x"))
    scratch = tempfile.TemporaryDirectory(prefix="simplace-protocol-")  # removed when the script exits
    root = Path(scratch.name)
    refs = write_scenes(root / "refs", 6, "placeA", 0, 240, 320)
    write_scenes(refs, 6, "placeB", 50, 240, 320)
    index = build_index(refs, root / "index", str(synthetic_torchscript(root / "net")), progress=False)
    buf = io.BytesIO()
    Image.fromarray(synthetic_scene(7, h, w)).save(buf, format="PNG")
    body = buf.getvalue()
    rows: dict[str, list[dict[str, float]]] = {"httptools": [], "guarded": []}
    for _ in range(a.rounds):
        for protocol in rows:
            proc, url = serve(index, protocol)
            try:
                rows[protocol].append(measure(url, body, a.requests))
            finally:
                proc.kill()
                proc.wait()
    print(f"{len(body) // 1024} KB PNG ({h}x{w}), {a.requests} sequential requests per round, medians")
    print("| protocol | overhead per request (ms), each round | latency p50 (ms), each round |")
    print("|---|---|---|")
    for protocol, runs in rows.items():
        over = ", ".join(f"{r['overhead_ms_p50']:.2f}" for r in runs)
        lat = ", ".join(f"{r['latency_ms_p50']:.1f}" for r in runs)
        print(f"| {protocol} | {over} | {lat} |")
    (HERE / "protocol.json").write_text(json.dumps({"body_bytes": len(body), "size": [h, w], **rows}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
