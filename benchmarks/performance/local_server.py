"""A `simplace serve` on 127.0.0.1 for the benchmarks (auth off, one torch thread per computation), and HAProxy
in front of several (``Balancer``, also the multi-replica tests')."""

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
    env: dict[str, str] | None = None,
) -> tuple[subprocess.Popen[bytes], str]:
    """Start the server in its own process group and wait for /readyz; returns (process, base URL).

    ``workers`` uvicorn processes, each computing ``computations`` requests at once on one torch thread;
    ``runtime``: SIMPLACE_RUNTIME, ``batch_max``: SIMPLACE_BATCH_MAX (None: the service's defaults).
    """
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    extra = env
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
    env.update(extra or {})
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


class Balancer:
    """HAProxy on loopback in front of some servers: round robin, an HTTP health check on /readyz every
    ``inter_ms`` (a server is out after ``fall`` failed checks), and its stats on a socket."""

    def __init__(self, folder: Path, ports: list[int], inter_ms: int = 500, fall: int = 2) -> None:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            self.port = int(s.getsockname()[1])
        self.url = f"http://127.0.0.1:{self.port}"
        self.socket = folder / "haproxy.sock"
        self.inter_ms, self.fall = inter_ms, fall
        servers = "\n".join(
            f"    server r{i} 127.0.0.1:{p} check inter {inter_ms}ms fall {fall} rise 2" for i, p in enumerate(ports)
        )
        cfg = folder / "haproxy.cfg"
        cfg.write_text(
            f"""global
    stats socket {self.socket} mode 600 level admin
    maxconn 256
defaults
    mode http
    timeout connect 2s
    timeout client 60s
    timeout server 60s
    retries 2
    option redispatch
frontend simplace
    bind 127.0.0.1:{self.port}
    default_backend replicas
backend replicas
    balance roundrobin
    option httpchk GET /readyz
    http-check expect status 200
{servers}
"""
        )
        self.proc = subprocess.Popen(["haproxy", "-f", str(cfg), "-db"], stdout=subprocess.DEVNULL,
                                     stderr=subprocess.DEVNULL)  # fmt: skip
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"haproxy exited with {self.proc.returncode}")
            if all(state == "UP" for state in self.states().values()) and self.states():
                return
            time.sleep(0.1)
        self.stop()
        raise RuntimeError("haproxy never saw every server up")

    def states(self) -> dict[str, str]:
        """Each server's state as HAProxy sees it (UP, DOWN, ...), from its stats socket."""
        try:
            with socket.socket(socket.AF_UNIX) as s:
                s.connect(str(self.socket))
                s.sendall(b"show stat\n")
                data = b""
                while chunk := s.recv(65536):
                    data += chunk
        except OSError:
            return {}
        rows = [line.split(",") for line in data.decode().splitlines() if line and not line.startswith("#")]
        return {r[1]: r[17].split(" ")[0] for r in rows if r[0] == "replicas" and r[1].startswith("r")}

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
        self.proc.wait(timeout=10)
