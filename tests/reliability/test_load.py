"""Load, soak and faults on a real server on 127.0.0.1; every loop is bounded in count and time."""

from __future__ import annotations

import asyncio
import io
import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient
from PIL import Image

from app.main import create_app
from app.settings import Settings
from app.store.reader import ReferenceIndex
from index_builder.build import build_index
from tests.conftest import REPO
from tests.helpers import synthetic_scene, synthetic_torchscript, write_scenes
from tests.reliability.report import record
from tests.reliability.test_bad_images import rss_mb
from tests.test_server import KEY, Server

#: Admitted requests' p95 under twice the capacity may be at most this many times the unloaded p95:
#: one in the pool and MAX_QUEUE=2 waiting is about 3x; the event loop also parses the uploads of up to
#: CLIENT_IN_FLIGHT connections and answers the 429s, on the same 2 cores as the load generator
#: (measured 6x with another job running on the machine).
P95_FACTOR = 10.0
LOAD_SECONDS = 8.0
#: The load test's frames: large enough that a request's computation outweighs what the event loop and
#: the load generator spend per request (parsing, 429s), as with a real network. At 240x320 the synthetic
#: network and the compiled fusion answer in about 6 ms, and at twice that rate (330 requests/s) the test
#: measured the event loop and the load generator sharing 2 cores more than the admission control (the
#: admitted p95 was 32x the unloaded one in one run); at 480x640 capacity is about 47 requests/s.
LOAD_SIZE = (480, 640)
SOAK_REQUESTS = 2000
SOAK_GROWTH_MB = 60.0
#: The load generator keeps at most this many requests open (a fleet's clients are many, but each waits).
CLIENT_IN_FLIGHT = 32


@pytest.fixture(scope="module")
def index(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("load")
    refs = write_scenes(root / "refs", 8, "placeA", 0, 240, 320)
    write_scenes(refs, 8, "placeB", 50, 240, 320)
    return build_index(refs, root / "index", str(synthetic_torchscript(root / "net")), "thumbnail", progress=False)


def png_bytes(h: int = 480, w: int = 640) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(synthetic_scene(11, h, w)).save(buf, format="PNG")
    return buf.getvalue()


HEADERS = {"Content-Type": "image/png", "Authorization": f"Bearer {KEY}"}


def pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


def test_load_at_twice_capacity(index: Path) -> None:
    srv = Server(index, SIMPLACE_MAX_CONCURRENCY="1", SIMPLACE_MAX_QUEUE="2")
    try:
        data = png_bytes(LOAD_SIZE[0], LOAD_SIZE[1])
        with httpx.Client(timeout=30) as c:
            for _ in range(5):
                c.post(f"{srv.url}/segment", content=data, headers=HEADERS)  # warm-up
            lat = []
            t_end = time.monotonic() + 4.0
            while time.monotonic() < t_end and len(lat) < 200:
                t0 = time.perf_counter()
                assert c.post(f"{srv.url}/segment", content=data, headers=HEADERS).status_code == 200
                lat.append(time.perf_counter() - t0)
        capacity = 1.0 / float(np.mean(lat))
        rate = 2.0 * capacity
        statuses: dict[int, int] = {}
        admitted: list[float] = []

        errors: list[str] = []

        gate = asyncio.Semaphore(CLIENT_IN_FLIGHT)

        async def one(client: httpx.AsyncClient) -> None:
            t0 = time.perf_counter()
            try:
                async with gate:
                    t0 = time.perf_counter()  # the server's latency, not the client's own waiting
                    r = await client.post(f"{srv.url}/segment", content=data, headers=HEADERS)
                code = r.status_code
            except httpx.HTTPError as e:
                code = -1
                errors.append(f"{type(e).__name__}: {e}")
            statuses[code] = statuses.get(code, 0) + 1
            if code == 200:
                admitted.append(time.perf_counter() - t0)

        async def drive() -> None:
            limits = httpx.Limits(max_connections=64, max_keepalive_connections=64)
            async with httpx.AsyncClient(timeout=60, limits=limits) as client:
                tasks = []
                start = time.monotonic()
                n = int(rate * LOAD_SECONDS)
                for i in range(n):  # open loop: arrivals at a fixed rate, whatever the answers
                    delay = start + i / rate - time.monotonic()
                    if delay > 0:
                        await asyncio.sleep(delay)
                    tasks.append(asyncio.create_task(one(client)))
                await asyncio.gather(*tasks)

        asyncio.run(drive())
        p95_unloaded, p95_loaded = pct(lat, 95), pct(admitted, 95)
        result = {
            "capacity_rps": round(capacity, 1),
            "offered_rps": round(rate, 1),
            "seconds": LOAD_SECONDS,
            "statuses": statuses,
            "unloaded_p50_ms": round(1e3 * pct(lat, 50), 1),
            "unloaded_p95_ms": round(1e3 * p95_unloaded, 1),
            "admitted_p95_ms": round(1e3 * p95_loaded, 1),
            "p95_factor": round(p95_loaded / p95_unloaded, 2),
            "allowed_factor": P95_FACTOR,
            "served_rps": round(statuses.get(200, 0) / LOAD_SECONDS, 1),
        }
        record("load", result)
        assert set(statuses) <= {200, 429}, result
        assert statuses.get(429, 0) > 0 and statuses.get(200, 0) > 0, result
        assert p95_loaded <= P95_FACTOR * p95_unloaded, result
        assert httpx.get(f"{srv.url}/readyz").status_code == 200  # nothing crashed
    finally:
        srv.stop()


def test_soak_memory_is_bounded(index: Path) -> None:
    data = png_bytes(120, 160)
    with TestClient(create_app(Settings(index=index, api_keys=KEY, k=3, l=6, request_cache=64))) as c:
        for _ in range(200):
            assert c.post("/segment", content=data, headers=HEADERS).status_code == 200
        warm = rss_mb()
        t0 = time.monotonic()
        for i in range(SOAK_REQUESTS):
            assert c.post("/segment", content=data, headers=HEADERS).status_code == 200, i
            if time.monotonic() - t0 > 240:
                break
        end = rss_mb()
        n = i + 1
    growth = end - warm
    record(
        "soak",
        {
            "requests after warm-up": n,
            "rss_after_warmup_mb": round(warm, 1),
            "rss_end_mb": round(end, 1),
            "growth_mb": round(growth, 1),
            "bound_mb": SOAK_GROWTH_MB,
            "seconds": round(time.monotonic() - t0, 1),
        },
    )
    assert n >= 1000 and growth < SOAK_GROWTH_MB


def _children(pid: int) -> list[int]:
    out = subprocess.run(["ps", "-o", "pid=", "--ppid", str(pid)], capture_output=True, text=True).stdout
    return [int(x) for x in out.split()]


def test_sigkill_of_a_worker_is_survived(index: Path) -> None:
    srv = Server(index, SIMPLACE_WORKERS="2")
    try:
        data = png_bytes(120, 160)
        deadline = time.monotonic() + 30
        workers: list[int] = []
        while time.monotonic() < deadline:
            workers = [p for p in _children(srv.proc.pid) if b"spawn_main" in Path(f"/proc/{p}/cmdline").read_bytes()]
            if len(workers) >= 2:
                break
            time.sleep(0.2)
        assert len(workers) >= 2, workers
        os.kill(workers[0], signal.SIGKILL)
        codes = []
        with httpx.Client(timeout=30) as c:
            for _ in range(30):
                try:
                    codes.append(c.post(f"{srv.url}/segment", content=data, headers=HEADERS).status_code)
                except httpx.HTTPError:
                    codes.append(-1)
        record(
            "faults: SIGKILL of one of two workers",
            {"requests after the kill": len(codes), "answered 200": codes.count(200)},
        )
        assert codes.count(200) == len(codes), codes
    finally:
        srv.stop()


def test_builder_killed_at_random_points_resumes_identically(tmp_path: Path) -> None:
    refs = write_scenes(tmp_path / "refs", 30, "placeA", 0, 480, 640)
    write_scenes(refs, 30, "placeB", 300, 480, 640)
    net = synthetic_torchscript(tmp_path / "net")

    def cmd(out: Path) -> list[str]:
        return [
            sys.executable,
            "-m",
            "app.cli",
            "index",
            "build",
            "--images",
            str(refs),
            "--segmenter",
            str(net),
            "--out",
            str(out),
            "--batch-size",
            "2",
            "--checkpoint-every",
            "2",
        ]

    whole = tmp_path / "whole"
    t0 = time.monotonic()
    assert subprocess.run(cmd(whole), cwd=REPO, capture_output=True).returncode == 0
    duration = time.monotonic() - t0
    ref = ReferenceIndex(whole)
    rng = random.Random(7)
    outcomes = []
    for trial in range(3):
        out = tmp_path / f"killed{trial}"
        kills = 0
        while True:
            proc = subprocess.Popen(cmd(out), cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            try:
                proc.wait(timeout=rng.uniform(0.6, max(1.0, duration)))
            except subprocess.TimeoutExpired:
                proc.send_signal(signal.SIGKILL)
                proc.wait()
                kills += 1
            if (out / "CURRENT").is_file() or kills > 12:
                break
        if not (out / "CURRENT").is_file():
            assert subprocess.run(cmd(out), cwd=REPO, capture_output=True).returncode == 0
        got = ReferenceIndex(out)
        np.testing.assert_array_equal(got.logits, ref.logits)
        np.testing.assert_array_equal(got.descriptors, ref.descriptors)
        np.testing.assert_array_equal(got.coverage, ref.coverage)
        np.testing.assert_array_equal(got.calibration, ref.calibration)
        assert [r.name for r in got.references] == [r.name for r in ref.references]
        outcomes.append(kills)
    record(
        "faults: index builder killed at random points",
        {"trials": len(outcomes), "SIGKILLs per trial": json.dumps(outcomes), "identical to uninterrupted": "yes"},
    )
    assert sum(outcomes) >= 3  # the build really was interrupted
