"""Many replicas, one service: request records in a shared Redis, three `simplace serve` processes behind a
real HAProxy with health checks. Every link an answer carries works whichever replica is asked; an `index add`
rolls out to every replica under load without a failed request; a replica killed under load costs only what
it had in flight, and the balancer stops sending to it within its health check's interval."""

from __future__ import annotations

import io
import json
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from fastapi.testclient import TestClient
from PIL import Image

from app.main import create_app
from app.settings import Settings
from index_builder.build import build_index
from tests.conftest import REPO
from tests.helpers import synthetic_scene, synthetic_torchscript, write_scenes
from tests.reliability.report import record
from tests.servers import KEY, Balancer, RedisServer, Server

needs_servers = pytest.mark.skipif(
    shutil.which("redis-server") is None or shutil.which("haproxy") is None,
    reason="needs redis-server and haproxy (apt-get install redis-server haproxy; CI installs them)",
)
AUTH = {"Authorization": f"Bearer {KEY}"}
PNG = {**AUTH, "Content-Type": "image/png"}


def _png(seed: int, h: int = 120, w: int = 160) -> bytes:
    img = synthetic_scene(seed, h, w).copy()
    img[: h // 2] //= 3  # darker above: the default may take the prior, so the answer has every picture
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, "PNG")
    return buf.getvalue()


@pytest.fixture(scope="module")
def refs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("replicas")
    net = synthetic_torchscript(root / "net")
    a = root / "A"
    for j, place in enumerate("ABCD"):
        write_scenes(a, 6, f"place{place}", 40 * j, 120, 160)
    b = write_scenes(root / "B", 6, "placeX", 900, 120, 160)
    return {"root": root, "net": net, "A": a, "B": b}


def _links(answer: dict[str, object]) -> list[str]:
    """Every link an answer carries, as a client follows them (relative to the service)."""
    rid = answer["request_id"]
    out = [f"/requests/{rid}", f"/neighbours?request_id={rid}", str(answer["debug_url"])]
    out += [f"/requests/{rid}/images/{name}" for name in ("query.jpg", "fused.png", "base.png")]
    out += [str(n["thumbnail"]) for n in answer["neighbours"] or [] if n["thumbnail"]]  # type: ignore[attr-defined]
    return out


@needs_servers
def test_records_in_redis_are_read_by_another_service_and_a_store_that_is_down_fails_no_answer(
    refs: dict[str, Path], tmp_path: Path
) -> None:
    index = build_index(refs["A"], tmp_path / "index", str(refs["net"]), progress=False)
    redis = RedisServer()
    try:
        settings = {"index": index, "api_keys": f"{KEY},other-key", "records": redis.url, "record_ttl_s": 2.0}
        with TestClient(create_app(Settings(**settings))) as a, TestClient(create_app(Settings(**settings))) as b:
            assert b.get("/version", headers=AUTH).json()["records"]["store"] == "redis"
            answer = a.post("/segment", content=_png(1), headers=PNG).json()
            for link in _links(answer):
                got = b.get(link, headers=AUTH)
                assert got.status_code == 200, (link, got.text)
            assert b.get(f"/requests/{answer['request_id']}", headers=AUTH).json() == a.get(
                f"/requests/{answer['request_id']}", headers=AUTH).json()  # fmt: skip
            query = b.get(f"/requests/{answer['request_id']}/images/query.jpg", headers=AUTH)
            assert query.headers["content-type"] == "image/jpeg" and query.content[:2] == b"\xff\xd8"
            other = b.get(f"/requests/{answer['request_id']}", headers={"Authorization": "Bearer other-key"})
            assert other.status_code == 404  # keyed by API key, as in one process
            time.sleep(2.5)  # the time to live
            assert b.get(f"/requests/{answer['request_id']}", headers=AUTH).status_code == 404
            redis.stop()
            down = a.post("/segment", content=_png(2), headers=PNG)
            assert down.status_code == 200  # the answer goes out
            lost = b.get(f"/requests/{down.json()['request_id']}", headers=AUTH)
            assert lost.status_code == 503 and lost.json()["error"]["code"] == "record_store_unavailable"
            metrics = a.get("/metrics").text
            assert 'simplace_record_store_errors_total{op="write"} 1.0' in metrics
    finally:
        redis.stop()


@pytest.fixture()
def deployment(refs: dict[str, Path], tmp_path: Path) -> Iterator[dict[str, object]]:
    """Three replicas of one versioned index, the shared store and the balancer."""
    index = build_index(refs["A"], tmp_path / "index", str(refs["net"]), progress=False)
    redis = RedisServer()
    replicas: list[Server] = []
    lb = None
    try:
        for _ in range(3):
            replicas.append(Server(index, SIMPLACE_RECORDS=redis.url, SIMPLACE_INDEX_WATCH_S="0.5",
                                   SIMPLACE_MAX_CONCURRENCY="1", SIMPLACE_DRAIN_TIMEOUT_S="5"))  # fmt: skip
        lb = Balancer(tmp_path, [r.port for r in replicas])
        yield {"index": index, "redis": redis, "replicas": replicas, "lb": lb}
    finally:
        for r in replicas:
            r.stop()
        if lb is not None:
            lb.stop()
        redis.stop()


class Load:
    """Clients sending /segment through the balancer until stopped: each answer's status, time and version."""

    def __init__(self, url: str, clients: int = 2) -> None:
        self.url, self.stop_at = url, threading.Event()
        self.results: list[tuple[float, int, int | None]] = []
        self.threads = [threading.Thread(target=self._run, args=(i,)) for i in range(clients)]
        for t in self.threads:
            t.start()

    def _run(self, i: int) -> None:
        body = _png(100 + i)
        with httpx.Client(timeout=30) as c:
            while not self.stop_at.is_set():
                try:
                    r = c.post(f"{self.url}/segment", content=body, headers=PNG)
                    version = r.json()["index"]["version"] if r.status_code == 200 else None
                    self.results.append((time.monotonic(), r.status_code, version))
                except httpx.HTTPError:
                    self.results.append((time.monotonic(), 0, None))

    def stop(self) -> list[tuple[float, int, int | None]]:
        self.stop_at.set()
        for t in self.threads:
            t.join(60)
        return self.results


@needs_servers
def test_three_replicas_behind_a_balancer(deployment: dict[str, object], refs: dict[str, Path]) -> None:
    lb: Balancer = deployment["lb"]  # type: ignore[assignment]
    replicas: list[Server] = deployment["replicas"]  # type: ignore[assignment]
    index: Path = deployment["index"]  # type: ignore[assignment]
    # (a) every link in an answer works whichever replica the balancer picks, and on each replica directly
    answers = [httpx.post(f"{lb.url}/segment", content=_png(seed), headers=PNG, timeout=30) for seed in range(6)]
    assert all(a.status_code == 200 for a in answers)
    followed = 0
    for a in answers:
        for link in _links(a.json()):
            for base in [lb.url, lb.url, lb.url] + [r.url for r in replicas]:
                got = httpx.get(base + link, headers=AUTH, timeout=30)
                assert got.status_code == 200, (base, link, got.text)
                followed += 1
    old_thumb = httpx.get(f"{lb.url}/references/0/thumbnail?version=1", headers=AUTH, timeout=30).content
    # (b) an index add rolls out to every replica under steady load, and no request fails
    load = Load(lb.url)
    time.sleep(1.0)
    add = subprocess.run([sys.executable, "-m", "app.cli", "index", "add", "--index", str(index), "--images",
                          str(refs["B"])], cwd=REPO, capture_output=True, text=True, timeout=300)  # fmt: skip
    assert add.returncode == 0, add.stderr
    published = time.monotonic()
    deadline = published + 60
    while time.monotonic() < deadline:
        versions = {
            httpx.get(f"{r.url}/version", headers=AUTH, timeout=10).json()["index"]["version"] for r in replicas
        }
        if versions == {2}:
            break
        time.sleep(0.2)
    rolled_out = time.monotonic() - published
    time.sleep(1.0)
    results = load.stop()
    assert versions == {2}, versions
    assert results and all(status == 200 for _, status, _ in results), [r for r in results if r[1] != 200][:5]
    seen = [v for _, _, v in results]
    assert set(seen) == {1, 2} and seen[-1] == 2
    # a link pinned to version 1 still shows version 1's picture on replicas now serving version 2
    for r in replicas:
        pinned = httpx.get(f"{r.url}/references/0/thumbnail?version=1", headers=AUTH, timeout=30)
        assert pinned.status_code == 200 and pinned.content == old_thumb
    # (c) one replica killed under load: only what it had in flight fails, and the balancer stops sending to
    # it within its health check's interval (fall x inter, and one more check)
    load = Load(lb.url)
    time.sleep(1.0)
    killed_at = time.monotonic()
    replicas[2].proc.send_signal(signal.SIGKILL)
    bound = lb.fall * lb.inter_ms / 1000 + lb.inter_ms / 1000
    while lb.states().get("r2") != "DOWN" and time.monotonic() < killed_at + 10:
        time.sleep(0.05)
    marked_down = time.monotonic() - killed_at
    time.sleep(bound + 1.0)
    results = load.stop()
    failed = [(t - killed_at, s) for t, s, _ in results if s != 200]
    assert lb.states()["r2"] == "DOWN" and marked_down <= bound + 0.5, (marked_down, lb.states())
    assert len(failed) <= 2, failed  # 2 clients, one replica of max concurrency 1: at most what was in flight
    assert all(t < marked_down + 0.5 for t, _ in failed), failed  # none once the balancer knew
    assert sum(1 for t, s, _ in results if t > killed_at + bound and s == 200) > 5
    record("replicas", {"links followed": followed, "rollout s": round(rolled_out, 2),
                        "requests during rollout": len(seen), "failed when a replica was killed": len(failed),
                        "marked down after s": round(marked_down, 2)})  # fmt: skip
    print(json.dumps({"rollout_s": round(rolled_out, 2), "marked_down_s": round(marked_down, 2),
                      "failed_on_kill": len(failed)}))  # fmt: skip
