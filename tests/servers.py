"""A real `simplace serve` process on loopback, for the tests that need HTTP between processes."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx

from benchmarks.performance.local_server import Balancer
from tests.conftest import REPO

__all__ = ["KEY", "Balancer", "RedisServer", "Server", "free_port"]

KEY = "server-test-key"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Server:
    def __init__(self, index: Path, **env: str) -> None:
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.log = tempfile.NamedTemporaryFile(prefix="simplace-server-", suffix=".log", delete=False)  # noqa: SIM115
        e = {
            **os.environ,
            "SIMPLACE_API_KEYS": KEY,
            "SIMPLACE_MAX_CONCURRENCY": "1",
            "SIMPLACE_MAX_QUEUE": "16",
            "SIMPLACE_K": "3",
            "SIMPLACE_L": "6",
            **env,
        }
        self.proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "app.cli",
                "serve",
                "--index",
                str(index),
                "--host",
                "127.0.0.1",
                "--port",
                str(self.port),
            ],
            cwd=REPO,
            env=e,
            stdout=self.log,  # a file, never a pipe: an unread pipe fills up and blocks the server's logging
            stderr=subprocess.STDOUT,
            start_new_session=True,  # its own process group: the workers go down with it
        )
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited: {self.stop()}")
            try:
                if httpx.get(f"{self.url}/readyz", timeout=1).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.1)
        raise RuntimeError(f"server did not become ready in 60 s: {self.stop()}")  # its log, now deleted

    def stop(self) -> str:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc.wait(timeout=30)
        self.log.close()
        log = Path(self.log.name)
        if not log.exists():  # stopped before
            return ""
        text = log.read_text(errors="replace")
        log.unlink()  # the log is returned, not left in the temporary folder
        return text


class RedisServer:
    """A real redis-server on loopback, nothing saved to disk, its memory bounded as the deployment's is."""

    def __init__(self, maxmemory: str = "64mb") -> None:
        self.port = free_port()
        self.url = f"redis://127.0.0.1:{self.port}/0"
        self.proc = subprocess.Popen(
            ["redis-server", "--port", str(self.port), "--bind", "127.0.0.1", "--save", "", "--appendonly", "no",
             "--maxmemory", maxmemory, "--maxmemory-policy", "volatile-ttl", "--protected-mode", "yes"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )  # fmt: skip
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", self.port), timeout=0.5) as s:
                s.sendall(b"PING\r\n")
                if s.recv(16).startswith(b"+PONG"):
                    return
            time.sleep(0.05)
        self.stop()
        raise RuntimeError("redis-server did not start")

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(timeout=10)
