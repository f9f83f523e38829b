"""A `simplace serve` on 127.0.0.1 for the benchmarks: auth off, one torch thread per computation."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx

REPO = Path(__file__).resolve().parents[2]


def start(
    index: Path,
    weights: Path | None,
    workers: int = 1,
    ready_s: float = 180.0,
    computations: int = 1,
    runtime: str | None = None,
    batch_max: str | None = None,
) -> tuple[subprocess.Popen[bytes], str]:
    """Start the server in its own process group and wait for /readyz; returns (process, base URL).

    ``workers`` uvicorn processes, each computing ``computations`` requests at once on one torch thread;
    ``runtime``: SIMPLACE_RUNTIME, ``batch_max``: SIMPLACE_BATCH_MAX (None: the service's defaults).
    """
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = {**os.environ, "SIMPLACE_AUTH": "off", "SIMPLACE_TORCH_THREADS": "1",
           "SIMPLACE_MAX_CONCURRENCY": str(computations), "SIMPLACE_MAX_QUEUE": "64",
           "SIMPLACE_VERIFY_INDEX": "false", "SIMPLACE_LOG_LEVEL": "warning",
           "SIMPLACE_WORKERS": str(workers)}  # fmt: skip
    if weights:
        env["SIMPLACE_WEIGHTS_DIR"] = str(weights)
    if runtime:
        env["SIMPLACE_RUNTIME"] = runtime
    if batch_max:
        env["SIMPLACE_BATCH_MAX"] = batch_max
    proc = subprocess.Popen([sys.executable, "-m", "app.cli", "serve", "--index", str(index), "--port", str(port)],
                            cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)  # fmt: skip
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + ready_s
    while time.monotonic() < deadline:
        try:
            if httpx.get(f"{url}/readyz", timeout=1).status_code == 200:
                return proc, url
        except httpx.HTTPError:
            pass
        time.sleep(0.1)
    stop(proc)
    raise RuntimeError(f"the server on {url} was not ready in {ready_s} s")


def stop(proc: subprocess.Popen[bytes]) -> None:
    os.killpg(proc.pid, 9)
    proc.wait()
