"""A real uvicorn server on 127.0.0.1: SIGTERM drains without losing requests; SIGHUP swaps the index under load."""

from __future__ import annotations

import io
import shutil
import signal
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from PIL import Image

from index_builder.build import build_index
from tests.helpers import synthetic_scene, synthetic_torchscript, write_scenes
from tests.reliability.report import record
from tests.servers import KEY, Server


@pytest.fixture(scope="module")
def indexes(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("srv")
    net = synthetic_torchscript(root / "net")
    refs = root / "refs"
    write_scenes(refs, 6, "placeA", 0, 240, 320)
    write_scenes(refs, 6, "placeB", 50, 240, 320)
    a = build_index(refs, root / "index_a", str(net), "thumbnail", progress=False)
    write_scenes(refs, 6, "placeC", 90, 240, 320)
    b = build_index(refs, root / "index_b", str(net), "thumbnail", progress=False)
    return a, b


@pytest.fixture()
def server(indexes: tuple[Path, Path], tmp_path: Path) -> Iterator[tuple[Server, Path]]:
    link = tmp_path / "current"
    link.symlink_to(indexes[0])
    srv = Server(link)
    yield srv, link
    srv.stop()


def body() -> bytes:
    buf = io.BytesIO()
    Image.fromarray(synthetic_scene(7, 480, 640)).save(buf, format="PNG")
    return buf.getvalue()


def fire(url: str, n: int, out: list[int], data: bytes) -> list[threading.Thread]:
    def one() -> None:
        try:
            r = httpx.post(
                f"{url}/segment",
                content=data,
                timeout=60,
                headers={"Content-Type": "image/png", "Authorization": f"Bearer {KEY}"},
            )
            out.append(r.status_code)
        except httpx.HTTPError as e:
            out.append(-1)
            print("request failed:", e)

    threads = [threading.Thread(target=one) for _ in range(n)]
    for t in threads:
        t.start()
    return threads


def wait_admitted(url: str, n: int, answered: list[int], timeout_s: float = 30.0) -> None:
    """Until the server has admitted ``n`` requests: those in flight (its gauge) and those answered."""
    deadline = time.monotonic() + timeout_s
    seen = 0.0
    while time.monotonic() < deadline:
        done = len(answered)  # read before the gauge: a request answered in between is counted by neither
        text = httpx.get(f"{url}/metrics", headers={"Authorization": f"Bearer {KEY}"}, timeout=5).text
        seen = next(float(line.split()[1]) for line in text.splitlines() if line.startswith("simplace_in_flight "))
        if done + seen >= n:
            return
        time.sleep(0.02)
    raise AssertionError(f"only {seen:.0f} in flight and {len(answered)} answered of {n} after {timeout_s} s")


def test_sigterm_drains_in_flight_requests(server: tuple[Server, Path]) -> None:
    srv, _ = server
    data = body()
    results: list[int] = []
    threads = fire(srv.url, 8, results, data)
    wait_admitted(srv.url, 8, results)  # each is computing or queued: a request sent after SIGTERM gets 503
    srv.proc.send_signal(signal.SIGTERM)
    for t in threads:
        t.join(60)
    assert srv.proc.wait(60) in (0, -signal.SIGTERM)  # uvicorn re-raises the signal once drained
    log = srv.stop()
    assert results and all(code == 200 for code in results), (results, log[-2000:])
    assert "SIGTERM: draining" in log
    record(
        "faults: SIGTERM during requests",
        {
            "requests in flight or queued": len(results),
            "answered 200": results.count(200),
            "exit": "drained, then stopped",
        },
    )


def test_sighup_swaps_the_index_without_failing_a_request(
    server: tuple[Server, Path], indexes: tuple[Path, Path]
) -> None:
    srv, link = server
    hdr = {"Authorization": f"Bearer {KEY}"}
    assert httpx.get(f"{srv.url}/version", headers=hdr).json()["index"]["references"] == 12
    data = body()
    results: list[int] = []
    threads = fire(srv.url, 10, results, data)
    link.unlink()
    link.symlink_to(indexes[1])
    srv.proc.send_signal(signal.SIGHUP)
    for t in threads:
        t.join(60)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        if httpx.get(f"{srv.url}/version", headers=hdr).json()["index"]["references"] == 18:
            break
        time.sleep(0.2)
    assert httpx.get(f"{srv.url}/version", headers=hdr).json()["index"]["references"] == 18
    assert all(code == 200 for code in results), results
    # a corrupt index is refused and the current one keeps serving
    bad = link.parent / "bad"
    shutil.copytree(indexes[1], bad)
    f = bad / "versions" / "1" / "descriptors.npy"
    raw = bytearray(f.read_bytes())
    raw[-5] ^= 0xFF
    f.write_bytes(bytes(raw))
    link.unlink()
    link.symlink_to(bad)
    srv.proc.send_signal(signal.SIGHUP)
    time.sleep(2.0)
    r = httpx.post(f"{srv.url}/segment", content=data, headers={**hdr, "Content-Type": "image/png"}, timeout=60)
    assert r.status_code == 200 and r.json()["index"]["references"] == 18
    assert httpx.get(f"{srv.url}/readyz").status_code == 200
    srv.proc.send_signal(signal.SIGTERM)
    srv.proc.wait(60)
    assert "new index refused" in srv.stop()
    record(
        "faults: index swapped under load (SIGHUP)",
        {
            "requests during the swap": len(results),
            "answered 200": results.count(200),
            "corrupt index": "refused; the old one kept serving",
        },
    )


def test_keys_never_appear_in_logs(server: tuple[Server, Path]) -> None:
    srv, _ = server
    data = body()
    httpx.post(
        f"{srv.url}/segment", content=data, headers={"Content-Type": "image/png", "Authorization": f"Bearer {KEY}"}
    )
    httpx.post(
        f"{srv.url}/segment",
        content=data,
        headers={"Content-Type": "image/png", "Authorization": "Bearer wrong-secret-123"},
    )
    srv.proc.send_signal(signal.SIGTERM)
    srv.proc.wait(60)
    log = srv.stop()
    assert '"status": 200' in log and '"status": 401' in log
    assert KEY not in log and "wrong-secret-123" not in log


def test_a_served_index_switches_versions_under_load_without_failing_a_request(tmp_path: Path) -> None:
    """``index add`` and ``index rollback`` while requests run: the watch picks each version up, none fails."""
    from index_builder.grow import add_references, rollback

    net = synthetic_torchscript(tmp_path / "net")
    refs = write_scenes(tmp_path / "refs", 6, "placeA", 0, 240, 320)
    write_scenes(refs, 6, "placeB", 50, 240, 320)
    new = write_scenes(tmp_path / "new", 6, "placeC", 90, 240, 320)
    root = build_index(refs, tmp_path / "index", str(net), "thumbnail", progress=False)
    srv = Server(root, SIMPLACE_INDEX_WATCH_S="0.2")
    hdr = {"Authorization": f"Bearer {KEY}"}
    try:
        data = body()
        seen: list[tuple[int, str | None]] = []

        def load(until: threading.Event) -> None:
            while not until.is_set():
                try:
                    r = httpx.post(f"{srv.url}/segment", content=data, timeout=60,
                                   headers={**hdr, "Content-Type": "image/png"})  # fmt: skip
                    seen.append((r.status_code, r.headers.get("X-Simplace-Index-Version")))
                    assert r.status_code != 200 or str(r.json()["index"]["version"]) == seen[-1][1]
                except httpx.HTTPError:
                    seen.append((-1, None))

        def wait_for(version: int) -> None:
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline:
                if httpx.get(f"{srv.url}/version", headers=hdr).json()["index"]["version"] == version:
                    return
                time.sleep(0.1)
            raise AssertionError(f"version {version} not served in 30 s")

        stop = threading.Event()
        clients = [threading.Thread(target=load, args=(stop,)) for _ in range(3)]
        for t in clients:
            t.start()
        time.sleep(0.5)
        add_references(root, new, weights_dir=None, progress=False)  # version 2, written beside the served one
        wait_for(2)
        time.sleep(0.5)
        rollback(root, 1)
        wait_for(1)
        time.sleep(0.5)
        stop.set()
        for t in clients:
            t.join(60)
        assert httpx.get(f"{srv.url}/version", headers=hdr).json()["index"]["references"] == 12
        # the server holds a lease on the version it serves (what pruning never removes), moved with each swap
        from app.store.locks import served_versions

        assert served_versions(root) == {1: 1}
    finally:
        log = srv.stop()
    codes = [c for c, _ in seen]
    assert codes and all(c == 200 for c in codes), (codes, log[-2000:])
    versions = [v for _, v in seen]
    assert "1" in versions and "2" in versions, versions
    assert versions[0] == "1" and versions[-1] == "1"
    record(
        "faults: index version switched under load (index add, then rollback)",
        {"requests": len(codes), "answered 200": codes.count(200), "by version": {v: versions.count(v) for v in "12"}},
    )
