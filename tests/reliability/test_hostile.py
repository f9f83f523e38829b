"""Hostile and flaky clients against a real server on 127.0.0.1: stalls, huge heads, bombs, hang-ups, floods.

Every loop is bounded in count and time. The server runs with short deadlines (a 3 s body, a 2 s head) so
that the suite is quick; the defaults (30 s and 10 s) close a stalled connection within 60 s the same way.
"""

from __future__ import annotations

import contextlib
import io
import re
import signal
import socket
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
from PIL import Image

from index_builder.build import build_index
from tests.helpers import synthetic_scene, synthetic_torchscript, write_scenes
from tests.reliability.report import RESULTS, record
from tests.test_server import KEY, Server

BODY_TIMEOUT_S = 3.0
HEADER_TIMEOUT_S = 2.0
AUTH = {"Authorization": f"Bearer {KEY}"}
PNG_HEADERS = {**AUTH, "Content-Type": "image/png"}
#: The largest image's peak memory per PNG mode, for the replica's budget.
PEAKS: dict[str, float] = {}
#: Every status the suite saw, so that one assertion covers "no 5xx anywhere".
STATUSES: dict[str, int] = {}


def note(case: str, outcome: str) -> None:
    cases = RESULTS.setdefault("hostile clients", {})
    cases[case] = outcome
    record("hostile clients", cases)


def seen(status: int) -> int:
    STATUSES[str(status)] = STATUSES.get(str(status), 0) + 1
    record("hostile clients: statuses seen", dict(STATUSES))
    return status


@pytest.fixture(scope="module")
def index(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("hostile")
    refs = write_scenes(root / "refs", 10, "placeA", 0, 120, 160)
    write_scenes(refs, 10, "placeB", 50, 120, 160)
    return build_index(refs, root / "index", str(synthetic_torchscript(root / "net")), "thumbnail", progress=False)


def start(index: Path, **env: str) -> Server:
    base = {
        "SIMPLACE_BODY_TIMEOUT_S": str(BODY_TIMEOUT_S),
        "SIMPLACE_HEADER_TIMEOUT_S": str(HEADER_TIMEOUT_S),
        "SIMPLACE_MAX_CONCURRENCY": "2",
        "SIMPLACE_MAX_QUEUE": "4",
    }
    return Server(index, **(base | env))


@pytest.fixture(scope="module")
def server(index: Path) -> Iterator[Server]:
    srv = start(index)
    yield srv
    log = srv.stop()
    # a hang-up, a stall or a flood is the client's doing: nothing of it is logged as the server's failure
    assert "Traceback" not in log and '"status": 500' not in log, log[-3000:]


def png(h: int = 240, w: int = 320, seed: int = 3) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(synthetic_scene(seed, h, w)).save(buf, format="PNG")
    return buf.getvalue()


def connect(srv: Server) -> socket.socket:
    s = socket.create_connection(("127.0.0.1", srv.port), timeout=10)
    return s


def stalled_upload(srv: Server, declared: int = 200_000, sent: int = 100) -> socket.socket:
    s = connect(srv)
    head = (
        f"POST /segment HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {KEY}\r\nContent-Type: image/png\r\n"
        f"Content-Length: {declared}\r\n\r\n"
    )
    s.sendall(head.encode() + b"\0" * sent)
    return s


def half_head(srv: Server) -> socket.socket:
    s = connect(srv)
    s.sendall(b"POST /segment HTTP/1.1\r\nHost: x\r\nContent-Type: image/png\r\n")
    return s


def answer(s: socket.socket, timeout: float) -> tuple[bytes, float]:
    """What the server sent until it closed the connection, and how long that took (inf if it did not)."""
    s.settimeout(timeout)
    t0 = time.monotonic()
    out = b""
    try:
        while True:
            chunk = s.recv(65536)
            if not chunk:
                return out, time.monotonic() - t0
            out += chunk
    except (TimeoutError, ConnectionResetError):
        return out, float("inf") if not out else time.monotonic() - t0


def status_of(raw: bytes) -> int | None:
    m = re.match(rb"HTTP/1\.1 (\d{3})", raw)
    return int(m.group(1)) if m else None


def segment_latency(srv: Server, data: bytes, n: int = 5) -> list[float]:
    out = []
    with httpx.Client(timeout=30) as c:
        for _ in range(n):
            t0 = time.perf_counter()
            r = c.post(f"{srv.url}/segment", content=data, headers=PNG_HEADERS)
            assert seen(r.status_code) == 200, r.text
            out.append(time.perf_counter() - t0)
    return out


def vm_hwm_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def test_stalled_uploads_and_half_open_heads_do_not_block_others(server: Server) -> None:
    data = png()
    normal = segment_latency(server, data)
    t_open = time.monotonic()
    uploads = [stalled_upload(server) for _ in range(10)]
    heads = [half_head(server) for _ in range(300)]
    try:
        time.sleep(0.3)  # every connection is open and has sent what it will
        during = segment_latency(server, data)
        # the target: another client's answer within its normal latency plus 1 s
        assert max(during) <= float(np.median(normal)) + 1.0, (normal, during)

        def closed(socks: list[socket.socket], limit: float) -> list[tuple[bytes, float]]:
            # (what came, an upper bound on when the server closed it, from the connections' opening)
            out = []
            for s in socks:
                raw, dt = answer(s, limit)
                out.append((raw, time.monotonic() - t_open if dt != float("inf") else dt))
            return out

        t_heads = closed(heads, HEADER_TIMEOUT_S + 5)
        t_uploads = closed(uploads, BODY_TIMEOUT_S + 5)
    finally:
        for s in uploads + heads:
            s.close()
    head_s = max(dt for _, dt in t_heads)
    upload_s = max(dt for _, dt in t_uploads)
    # a head that came in part gets a 408 at the head deadline; a body that stalls, at the body deadline
    assert all(status_of(raw) == 408 and b"header_timeout" in raw for raw, _ in t_heads)
    assert head_s <= HEADER_TIMEOUT_S + 2.0, head_s
    assert all(status_of(raw) == 408 and b"body_timeout" in raw for raw, _ in t_uploads)
    assert upload_s <= BODY_TIMEOUT_S + 2.0, upload_s
    for raw, _ in t_heads + t_uploads:
        seen(status_of(raw) or 0)
    note(
        "10 stalled uploads + 300 half-open heads held open",
        f"another client's /segment {max(during) * 1e3:.0f} ms at worst (normal median "
        f"{np.median(normal) * 1e3:.0f} ms); heads closed with 408 by {head_s:.1f} s "
        f"(HEADER_TIMEOUT_S {HEADER_TIMEOUT_S:g}), uploads with 408 by {upload_s:.1f} s "
        f"(BODY_TIMEOUT_S {BODY_TIMEOUT_S:g})",
    )
    assert segment_latency(server, data, 2)  # and the replica keeps serving


def test_oversized_heads_are_431_and_cost_no_memory(server: Server) -> None:
    big_value = "a" * (8 * 1024 * 1024)
    cases = {
        "one 8 MB header": f"X-Big: {big_value}\r\n",
        "20,000 headers": "".join(f"X-{i}: v\r\n" for i in range(20000)),
        "a 2 MB bearer token": f"Authorization: Bearer {'b' * (2 * 1024 * 1024)}\r\n",
    }
    for case, headers in cases.items():
        s = connect(server)
        with contextlib.suppress(OSError):  # the server may close before all of it is sent
            s.sendall(f"GET /version HTTP/1.1\r\nHost: x\r\n{headers}\r\n".encode())
        raw, _ = answer(s, 10)
        s.close()
        assert status_of(raw) == 431 and b"headers_too_large" in raw, (case, raw[:200])
        seen(431)
        note(case, "431 headers_too_large, connection closed")
    # twenty unfinished 8 MB heads without a key: h11 stops buffering at MAX_HEADER_BYTES (16 KiB)
    before = vm_hwm_mb(server.proc.pid)
    socks = []
    for _ in range(20):
        s = connect(server)
        with contextlib.suppress(OSError):
            s.sendall(f"GET /version HTTP/1.1\r\nHost: x\r\nX-Big: {big_value}".encode())
        socks.append(s)
    for s in socks:
        raw, _ = answer(s, 10)
        assert status_of(raw) == 431
        s.close()
    grown = vm_hwm_mb(server.proc.pid) - before
    assert grown < 20, grown  # 20 x 8 MB would be 160 MB
    note("20 unfinished 8 MB heads", f"431 each; peak memory +{grown:.0f} MB")


def test_a_refused_upload_is_not_buffered(index: Path) -> None:
    # two uploads stalled at 19 MB hold nearly the whole body budget (40 MB), so ten 19 MB uploads stalled
    # at 18 MB are refused with 429 once they outgrow the rest: read and dropped, not kept
    hold_s = 8.0
    srv = start(
        index,
        SIMPLACE_MAX_BODY_BYTES="20000000",
        SIMPLACE_MAX_BUFFERED_BYTES="40000000",
        SIMPLACE_BODY_TIMEOUT_S=str(hold_s),
    )
    try:
        t0 = time.monotonic()
        holders = [stalled_upload(srv, declared=19_500_000, sent=19_000_000) for _ in range(2)]
        time.sleep(0.3)
        before = vm_hwm_mb(srv.proc.pid)
        chunk = b"\0" * (1 << 20)
        refused = []
        for _ in range(10):
            s = stalled_upload(srv, declared=19_000_000, sent=0)
            with contextlib.suppress(OSError):
                for _ in range(18):
                    s.sendall(chunk)
            refused.append(s)
        assert time.monotonic() - t0 < hold_s, "the uploads took longer than the holders hold their slots"
        results = [answer(s, hold_s + 5) for s in refused]
        grown = vm_hwm_mb(srv.proc.pid) - before
        for s in holders + refused:
            s.close()
        assert all(status_of(raw) == 429 and b"Retry-After" in raw.replace(b"retry-after", b"Retry-After")
                   for raw, _ in results), [r[:120] for r, _ in results]  # fmt: skip
        for _ in results:
            seen(429)
        assert grown < 40, grown  # ten 18 MB bodies kept would be 180 MB
        note("10 uploads of 19 MB refused (429), stalled at 18 MB", f"429 each; peak memory +{grown:.0f} MB")
    finally:
        log = srv.stop()
    assert "Traceback" not in log


def test_a_client_that_hangs_up_is_its_own_499(server: Server) -> None:
    for _ in range(3):
        s = stalled_upload(server, declared=500_000, sent=1000)
        time.sleep(0.2)
        s.close()
    deadline = time.monotonic() + 5
    text = ""
    while time.monotonic() < deadline:
        text = httpx.get(f"{server.url}/metrics").text
        if 'simplace_requests_total{endpoint="/segment",status="499"} 3.0' in text:
            break
        time.sleep(0.1)
    assert 'simplace_requests_total{endpoint="/segment",status="499"} 3.0' in text
    assert 'status="500"' not in text
    note("a client hangs up mid-upload (3 times)", "counted as 499 client_closed; no traceback, no 500")


def test_l_beyond_the_index_is_clamped_alike_and_reported(server: Server) -> None:
    with httpx.Client(timeout=30) as c:
        r = c.get(f"{server.url}/neighbours", params={"reference_id": 0, "l": 10, "k": 3}, headers=AUTH)
        assert seen(r.status_code) == 200, r.text
        assert r.json()["l"] == 10 and len(r.json()["neighbours"]) == 10  # the 10 of the other place
        r = c.get(f"{server.url}/neighbours", params={"reference_id": 0, "l": 200}, headers=AUTH)
        # l is clamped to the index's 20 references, and only 10 remain outside the reference's own place
        assert seen(r.status_code) == 422 and "only 10 references remain" in r.json()["error"]["message"]
        r = c.post(f"{server.url}/segment", content=png(), params={"l": 200, "place": "placeA"}, headers=PNG_HEADERS)
        assert seen(r.status_code) == 422 and "only 10 references remain" in r.json()["error"]["message"]
        r = c.post(f"{server.url}/segment", content=png(), params={"l": 200}, headers=PNG_HEADERS)
        assert seen(r.status_code) == 200 and r.json()["l"] == 20
        r = c.post(f"{server.url}/segment", content=png(), params={"l": 200, "k": 30}, headers=PNG_HEADERS)
        assert seen(r.status_code) == 422 and "at most the 20 references" in r.json()["error"]["message"]
    note(
        "l=200 on a 20-reference index",
        "/segment and /neighbours clamp l to 20 and report it; k >= l, or fewer references left after the "
        "place's exclusion, is a 422 saying so",
    )


def test_links_never_echo_the_host_header(server: Server, index: Path) -> None:
    with httpx.Client(timeout=30) as c:
        r = c.post(f"{server.url}/segment", content=png(), headers={**PNG_HEADERS, "Host": "evil.example"})
        body = r.json()
        assert seen(r.status_code) == 200
        assert body["debug_url"] == f"/debug/{body['request_id']}"
        n0, version = body["neighbours"][0], body["index"]["version"]
        assert n0["thumbnail"] == f"/references/{n0['id']}/thumbnail?version={version}" and version == 1
        assert "evil.example" not in r.text
        v = c.get(f"{server.url}/version", headers=AUTH)
        assert seen(v.status_code) == 200 and "path" not in v.json()["index"]
        assert str(index) not in v.text and str(index.parent) not in v.text
    srv = start(index, SIMPLACE_PUBLIC_URL="https://simplace.example.com/", SIMPLACE_DOCS="false")
    try:
        r = httpx.post(f"{srv.url}/segment", content=png(), headers={**PNG_HEADERS, "Host": "evil.example"})
        assert r.json()["debug_url"].startswith("https://simplace.example.com/debug/")
        assert httpx.get(f"{srv.url}/docs").status_code == 404
        assert httpx.get(f"{srv.url}/redoc").status_code == 404
    finally:
        srv.stop()
    note("Host: evil.example", "links are relative paths (or SIMPLACE_PUBLIC_URL's); /version names no path")
    note("/docs and /redoc", "off with SIMPLACE_DOCS=false (404)")


def test_the_debug_pages_carry_security_headers(server: Server) -> None:
    for path in ("/debug", "/debug/abc"):
        r = httpx.get(f"{server.url}{path}")
        assert seen(r.status_code) == 200
        csp = r.headers["content-security-policy"]
        assert "frame-ancestors 'none'" in csp and "default-src 'none'" in csp
        assert r.headers["x-content-type-options"] == "nosniff" and r.headers["x-frame-options"] == "DENY"
    assert httpx.get(f"{server.url}/healthz").headers["x-content-type-options"] == "nosniff"
    note("debug pages", "CSP (default-src 'none', frame-ancestors 'none'), nosniff, X-Frame-Options DENY")


def test_concurrent_reloads_are_serialised(index: Path, tmp_path: Path) -> None:
    link = tmp_path / "current"
    link.symlink_to(index)
    srv = start(link)
    try:
        for _ in range(5):
            srv.proc.send_signal(signal.SIGHUP)

        def counts() -> tuple[int, int]:
            text = httpx.get(f"{srv.url}/metrics").text
            found = [
                re.search(rf'simplace_index_reloads_total\{{outcome="{o}"\}} (\d+)', text)
                for o in ("swapped", "coalesced")
            ]
            return tuple(int(m.group(1)) if m else 0 for m in found)  # type: ignore[return-value]

        # settled: a load done and nothing changing for 3 s (longer than a load of this index). The kernel
        # itself merges a signal that arrives while the same one is pending, so fewer than 5 may be seen.
        deadline = time.monotonic() + 60
        last, since = counts(), time.monotonic()
        while time.monotonic() < deadline:
            time.sleep(0.2)
            now = counts()
            if now != last:
                last, since = now, time.monotonic()
            elif now[0] >= 1 and time.monotonic() - since >= 3.0:
                break
        n_swapped, n_coalesced = last
        text = f"swapped {n_swapped}, coalesced {n_coalesced}"
        assert 1 <= n_swapped <= 2, text
        assert httpx.post(f"{srv.url}/segment", content=png(), headers=PNG_HEADERS).status_code == 200
    finally:
        log = srv.stop()
    # five signals, at most two loads (the first, and one for all that came during it), never at once
    loads = log.count("index swapped")
    assert n_swapped <= loads <= 2, (loads, text)
    note(
        "five SIGHUPs at once",
        f"{loads} load(s), one after the other; {n_swapped + n_coalesced} reloads reached the service (the kernel "
        f"merges a pending signal), {n_coalesced} coalesced; five reloads at once in-process: 2 loads "
        "(test_reloads_asked_for_during_a_load_coalesce_into_one)",
    )


def test_connections_beyond_the_cap_get_503(index: Path) -> None:
    srv = start(index, SIMPLACE_MAX_CONNECTIONS="8", SIMPLACE_HEADER_TIMEOUT_S="30")
    socks: list[socket.socket] = []
    try:
        socks = [connect(srv) for _ in range(8)]
        time.sleep(0.2)
        extra = connect(srv)
        raw, _ = answer(extra, 5)
        extra.close()
        assert status_of(raw) == 503 and b"too_many_connections" in raw  # the cap's own answer, by design
        for s in socks:
            s.close()
        socks = []
        time.sleep(0.3)
        assert httpx.get(f"{srv.url}/healthz").status_code == 200
    finally:
        for s in socks:
            s.close()
        srv.stop()
    note("connection 9 of MAX_CONNECTIONS=8", "503 too_many_connections, closed; served again once others closed")


@pytest.mark.parametrize("mode", ["1", "L", "RGB", "I;16"])
def test_any_image_the_limits_accept_costs_bounded_memory(index: Path, mode: str) -> None:
    # the largest image the default limits accept (MAX_PIXELS), flat so that its file is small
    from app.settings import Settings

    limits = Settings(auth="off")
    side = int(limits.max_pixels**0.5)
    fill = {"1": 1, "L": 90, "RGB": (90, 90, 90), "I;16": 30000}[mode]
    buf = io.BytesIO()
    Image.new(mode, (side, side), fill).save(buf, format="PNG")
    data = buf.getvalue()
    srv = start(index, SIMPLACE_MAX_CONCURRENCY="1")
    try:
        base = vm_hwm_mb(srv.proc.pid)
        r = httpx.post(f"{srv.url}/segment", content=data, headers=PNG_HEADERS, timeout=120)
        peak = vm_hwm_mb(srv.proc.pid) - base
        assert seen(r.status_code) == 200 and r.json()["image"] == {"width": side, "height": side}
    finally:
        srv.stop()
    mpx = side * side / 1e6
    assert peak <= 1024, peak  # the target: at most 1 GB for any image the limits accept
    RESULTS.setdefault("memory per request (peak, server process)", {})[f"{mpx:.0f} Mpx PNG, mode {mode}"] = (
        f"+{peak:.0f} MB ({peak / mpx:.1f} MB/Mpx), {len(data) // 1024} KB upload"
    )
    record("memory per request (peak, server process)", RESULTS["memory per request (peak, server process)"])
    # what a replica must hold at the defaults: MAX_CONCURRENCY requests at their peak, MAX_QUEUE received
    # bodies waiting, the body budget, and the ~650 MB of a loaded replica (RESULTS.md, replica memory)
    PEAKS[mode] = peak
    worst = max(PEAKS.values())
    need = 650 + limits.max_concurrency * worst + (limits.max_queue * limits.max_body_bytes
                                                   + limits.max_buffered_bytes) / 1e6  # fmt: skip
    record(
        "memory budget of a replica at the default limits",
        {
            "worst peak per request (MB)": round(worst),
            "MAX_CONCURRENCY x peak + MAX_QUEUE x MAX_BODY_BYTES + MAX_BUFFERED_BYTES + 650 MB loaded (MB)": round(
                need
            ),
            "the Kubernetes manifest's limit (MB)": 2048,
        },
    )


def test_no_5xx_anywhere_in_the_suite() -> None:
    # runs last in this module: every status the hostile clients saw (none when run on its own)
    if not STATUSES:
        pytest.skip("collects the statuses of the module's other tests: run it with them")
    bad = {s: n for s, n in STATUSES.items() if s.startswith("5")}
    assert not bad, STATUSES
