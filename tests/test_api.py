"""The service through HTTP: success paths with real content, every error status from a real bad request."""

from __future__ import annotations

import contextlib
import io
import json
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from PIL import Image

from app import imaging
from app.api import rle
from app.core.methods import PRODUCT
from app.main import create_app
from app.settings import Settings
from index_builder.build import build_index
from tests.conftest import REPO
from tests.helpers import synthetic_scene, synthetic_torchscript, write_scenes

KEY = "test-key-1"
OTHER = "test-key-2"
AUTH = {"Authorization": f"Bearer {KEY}"}


@pytest.fixture(scope="module")
def syn_index(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("api")
    refs = root / "refs"
    write_scenes(refs, 8, "placeA", 0)
    write_scenes(refs, 8, "placeB", 100)
    write_scenes(refs, 8, "placeC", 200)
    net = synthetic_torchscript(root / "net")
    return build_index(refs, root / "index", str(net), "thumbnail", batch_size=4, progress=False)


def make_client(index: Path, **overrides: Any) -> TestClient:
    base: dict[str, Any] = {"index": index, "api_keys": f"{KEY},{OTHER}", "k": 3, "l": 6, "min_side": 8}
    base.update(overrides)
    return TestClient(create_app(Settings(**base)))


@pytest.fixture(scope="module")
def client(syn_index: Path) -> Iterator[TestClient]:
    with make_client(syn_index) as c:
        yield c


def png(img: np.ndarray, fmt: str = "PNG", **kw: Any) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format=fmt, **kw)
    return buf.getvalue()


QUERY = synthetic_scene(999, 60, 80)


def post(
    client: TestClient, body: bytes, ctype: str = "image/png", headers: dict[str, str] | None = None, **params: Any
) -> Any:
    return client.post(
        "/segment",
        content=body,
        params=params,
        headers={"Content-Type": ctype, **(AUTH if headers is None else headers)},
    )


def test_segment_returns_a_mask_of_the_image_size(client: TestClient) -> None:
    r = post(client, png(QUERY), place="placeA")
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["image"] == {"width": 80, "height": 60}
    mask = rle.decode(body["mask"])
    assert mask.shape == (60, 80)
    assert body["mask"]["road_fraction"] == pytest.approx(mask.mean(), abs=1e-6)
    assert 0.05 < mask.mean() < 0.8  # the grey trapezoid is found
    assert set(body["omega"]) == {"road", "building", "sky", "void"}
    assert all(np.isfinite(v) for v in body["omega"].values())
    assert all(0 <= v <= 1 for v in body["gain"].values())
    sims = [n["similarity"] for n in body["neighbours"]]
    assert len(sims) == 6 and sims == sorted(sims, reverse=True)
    assert all(n["place"] != "placeA" for n in body["neighbours"])
    assert [n["in_template"] for n in body["neighbours"]] == [True] * 3 + [False] * 3
    # the correction test needs the template; the answer says how each test came out
    assert {"decode", "forward", "descriptor", "search", "fusion", "encode", "total"} <= set(body["timings_ms"])
    assert "template" in body["timings_ms"]
    # the tests' p-values are reported: the coverage test's, the correction test's, and the confidence
    # test's where it ran (on a query the correction test leaves)
    ev = body["evidence"]
    assert 0 < ev["p_value"] <= 1 and 0 < ev["correction_p_value"] <= 1
    assert (ev["correction_p_value"] < 0.05) != ("confidence_p_value" in ev)
    paper = post(client, png(QUERY), place="placeA", method="paper").json()
    assert "template" in paper["timings_ms"] and paper["evidence"] is None
    assert body["model"]["segmenter"] == "colournet" and body["index"]["references"] == 24
    assert r.headers["X-Request-Id"] == body["request_id"]
    # the references' 4:3 geometry (80 x 60 against 64 x 48): their statistics speak for this query
    dom = body["reference_domain"]
    assert (dom["same"], dom["evidence"], dom["calibration"], dom["retrieval"], dom["reasons"]) == (
        True, "references and network", "references", "frame", []
    )  # fmt: skip
    assert dom["query_aspect"] == dom["reference_aspect"] == 1.3333


def test_a_wide_query_is_answered_on_the_networks_evidence_and_says_so(client: TestClient) -> None:
    wide = np.ascontiguousarray(synthetic_scene(999, 96, 128)[36:60])  # a 5.3:1 band of a scene
    body = post(client, png(wide), place="placeA").json()
    dom = body["reference_domain"]
    assert dom["same"] is False and dom["evidence"] == "network only" and dom["retrieval"] == "frame"
    assert (
        dom["query_aspect"] == pytest.approx(128 / 24, abs=1e-4)
        and "calibrated on (references: 1.33)" in dom["reasons"][0]
    )
    assert "correction_p_value" not in body["evidence"]  # the coverage tests do not decide for it
    assert rle.decode(body["mask"]).shape == (24, 128)


def test_png_format_and_multipart_upload(client: TestClient) -> None:
    r = post(client, png(QUERY), format="png", method="paper")
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    m = np.asarray(Image.open(io.BytesIO(r.content)))
    assert m.shape == (60, 80) and set(np.unique(m)) <= {0, 255}
    assert float(r.headers["X-Gain-Road"]) >= 0 and "X-Omega-Road" in r.headers
    r2 = client.post(
        "/segment", files={"image": ("q.png", png(QUERY), "image/png")}, headers=AUTH, params={"method": "paper"}
    )
    assert r2.status_code == 200
    assert np.array_equal(rle.decode(r2.json()["mask"]), m == 255)


def test_the_pictures_of_a_request_are_its_masks(client: TestClient) -> None:
    # encoded after the answer has gone out; asked for at once, they are waited for, not missing
    body = post(client, png(QUERY), place="placeA", method="paper").json()
    rid = body["request_id"]

    def picture(name: str) -> Any:
        return client.get(f"/requests/{rid}/images/{name}", headers=AUTH)

    fused = picture("fused.png")
    assert fused.status_code == 200 and fused.headers["content-type"] == "image/png"
    np.testing.assert_array_equal(np.asarray(Image.open(io.BytesIO(fused.content))) == 255, rle.decode(body["mask"]))
    base = post(client, png(QUERY), place="placeA", method="base").json()
    got = client.get(f"/requests/{rid}/images/base.png", headers=AUTH)
    np.testing.assert_array_equal(np.asarray(Image.open(io.BytesIO(got.content))) == 255, rle.decode(base["mask"]))
    tmpl = np.asarray(Image.open(io.BytesIO(picture("template.png").content)))
    assert tmpl.shape == (60, 80) and set(np.unique(tmpl)) <= {0, 255}
    query = Image.open(io.BytesIO(picture("query.jpg").content))
    assert query.format == "JPEG" and query.size == (80, 60)
    none = client.get(f"/requests/{base['request_id']}/images/template.png", headers=AUTH)
    assert none.status_code == 404 and "no template.png" in none.json()["error"]["message"]
    # the prior's weight per pixel, for the prior+query methods: a query left as it is is black
    assert picture("weight.png").status_code == 404  # the paper's method weighs no prior
    kept = post(client, png(QUERY), place="placeA").json()
    assert kept["evidence"]["prior_weight"] == 0.0
    w = client.get(f"/requests/{kept['request_id']}/images/weight.png", headers=AUTH)
    grey = np.asarray(Image.open(io.BytesIO(w.content)))
    assert w.status_code == 200 and grey.shape == (60, 80) and grey.dtype == np.uint8 and not grey.any()
    other = client.get(f"/requests/{rid}/images/fused.png", headers={"Authorization": f"Bearer {OTHER}"})
    assert other.status_code == 404  # another key's request is not found


def test_every_method_answers(client: TestClient) -> None:
    for method in (m.name for m in PRODUCT if not m.uses_gt):
        r = post(client, png(QUERY), method=method)
        assert r.status_code == 200, (method, r.text)
        assert r.json()["method"] == method
    r = post(client, png(QUERY), method="gt-prior")
    assert r.status_code == 422  # this index has no GT priors
    assert "gt-priors" in r.json()["error"]["message"]


def test_research_variants_are_offered_only_where_a_setting_names_them(syn_index: Path) -> None:
    import research.variants  # registered with the engine: still not the API's unless asked for

    with make_client(syn_index) as c:
        r = post(c, png(QUERY), method="prior+query-coverage")
        assert r.status_code == 422 and "prior+query-coverage" in r.json()["error"]["message"]
    with make_client(syn_index, method_modules="research.variants") as c:
        for m in research.variants.METHODS:
            r = post(c, png(QUERY), method=m.name)
            assert r.status_code == 200 and r.json()["method"] == m.name, r.text
    with pytest.raises(ValueError, match="could not be loaded"):
        Settings(index=syn_index, api_keys=KEY, method_modules="research.nothing_here")


def test_include_trims_the_answer(client: TestClient) -> None:
    body = post(client, png(QUERY), include="mask").json()
    assert body["mask"] is not None and body["omega"] is None and body["neighbours"] is None


def test_neighbours_of_a_request_and_of_a_reference(client: TestClient) -> None:
    rid = post(client, png(QUERY), place="placeB").json()["request_id"]
    r = client.get("/neighbours", params={"request_id": rid}, headers=AUTH)
    assert r.status_code == 200
    assert all(n["place"] != "placeB" for n in r.json()["neighbours"])
    # another client's key cannot read it: indistinguishable from an unknown id
    r = client.get("/neighbours", params={"request_id": rid}, headers={"Authorization": f"Bearer {OTHER}"})
    assert r.status_code == 404 and r.json()["error"]["code"] == "not_found"
    r = client.get("/neighbours", params={"reference_id": 2}, headers=AUTH)
    body = r.json()
    assert r.status_code == 200 and len(body["neighbours"]) == 6
    assert all(n["place"] != "placeA" for n in body["neighbours"])  # reference 2 is a placeA frame
    thumb = client.get(body["neighbours"][0]["thumbnail"].replace("http://testserver", ""), headers=AUTH)
    assert thumb.status_code == 200 and thumb.headers["content-type"] == "image/jpeg"
    assert Image.open(io.BytesIO(thumb.content)).size[0] > 0
    # the link names the version its id belongs to: a version the index does not keep is not shown
    link = body["neighbours"][0]["thumbnail"].replace("http://testserver", "")
    assert link.endswith(f"/thumbnail?version={body['index_version']}") and body["index_version"] == 1
    stale = client.get(link.replace("?version=1", "?version=2"), headers=AUTH)
    assert stale.status_code == 404 and stale.json()["error"]["code"] == "not_found"
    assert "version 2 of the index is no longer kept" in stale.json()["error"]["message"]


@pytest.mark.parametrize(
    ("params", "status", "code"),
    [
        ({"k": 0}, 422, "invalid_parameter"),
        ({"k": 51}, 422, "invalid_parameter"),
        ({"k": 6, "l": 6}, 422, "invalid_parameter"),
        ({"l": 500}, 422, "invalid_parameter"),
        ({"method": "magic"}, 422, "invalid_parameter"),
        ({"lat": 10.0}, 422, "invalid_parameter"),
        ({"include": "mask,secrets"}, 422, "invalid_parameter"),
        ({"format": "gif"}, 422, "invalid_parameter"),
    ],
)
def test_bad_parameters_are_422_with_the_allowed_range(
    client: TestClient, params: dict[str, Any], status: int, code: str
) -> None:
    r = post(client, png(QUERY), **params)
    assert r.status_code == status, r.text
    err = r.json()["error"]
    assert err["code"] == code and err["message"] and err["request_id"]


def test_k_range_is_in_the_message(client: TestClient) -> None:
    assert "k may be at most 50, l at most 200" in post(client, png(QUERY), k=51).json()["error"]["message"]
    r = client.get("/neighbours", params={"reference_id": 0, "l": 201}, headers=AUTH)
    assert r.status_code == 422 and "got k=3, l=201" in r.json()["error"]["message"]
    assert "k in 1..50" in post(client, png(QUERY), k=6, l=6).json()["error"]["message"]
    r = client.get("/neighbours", params={"reference_id": 0, "k": 6, "l": 6}, headers=AUTH)
    assert r.status_code == 422 and "need k < l, got k=6, l=6 (k in 1..50" in r.json()["error"]["message"]


def test_auth_errors_never_reach_the_model(client: TestClient) -> None:
    before = client.app.state.service.metrics.stage.labels("forward")._sum.get()  # type: ignore[attr-defined]
    r = post(client, png(QUERY), headers={})
    assert r.status_code == 401 and r.headers["WWW-Authenticate"].startswith("Bearer")
    r = post(client, png(QUERY), headers={"Authorization": "Bearer nope"})
    assert r.status_code == 401 and "not valid" in r.json()["error"]["message"]
    r = post(client, png(QUERY), headers={"Authorization": f"Basic {KEY}"})
    assert r.status_code == 401
    after = client.app.state.service.metrics.stage.labels("forward")._sum.get()  # type: ignore[attr-defined]
    assert after == before
    assert client.get("/version").status_code == 401


def test_bad_bodies(client: TestClient) -> None:
    r = post(client, b"hello", ctype="text/plain")
    assert r.status_code == 415 and "image/png" in r.json()["error"]["message"]
    r = post(client, png(QUERY)[:60])
    assert r.status_code in (400, 415), r.text
    r = post(client, b"")
    assert r.status_code == 400 and r.json()["error"]["code"] == "corrupt"
    r = post(client, png(QUERY, "GIF"))
    assert r.status_code == 415 and "GIF" in r.json()["error"]["message"]
    r = post(client, png(np.zeros((4, 4, 3), np.uint8)))
    assert r.status_code == 422 and r.json()["error"]["code"] == "too_small"
    r = client.post("/segment", files={"other": ("q.png", png(QUERY), "image/png")}, headers=AUTH)
    assert r.status_code == 422 and "'image'" in r.json()["error"]["message"]


def test_size_limits(syn_index: Path) -> None:
    with make_client(syn_index, max_body_bytes=4096, max_pixels=5000) as c:
        big = png(np.random.default_rng(0).integers(0, 255, (100, 100, 3), dtype=np.uint8))
        r = post(c, big)
        assert r.status_code == 413 and r.json()["error"]["code"] == "body_too_large"
        r = post(c, png(np.full((80, 80, 3), 90, np.uint8)))  # 6400 pixels > 5000, small on the wire
        assert r.status_code == 413 and r.json()["error"]["code"] == "too_many_pixels"
        assert post(c, png(np.full((60, 80, 3), 90, np.uint8))).status_code == 200  # the next request works


def test_auth_off_needs_no_key(syn_index: Path) -> None:
    with make_client(syn_index, auth="off", api_keys="") as c:
        assert post(c, png(QUERY), headers={}).status_code == 200


def test_auth_on_without_keys_is_refused_at_start_up(syn_index: Path) -> None:
    with pytest.raises(ValueError, match="no API key is configured"):
        Settings(index=syn_index, api_keys="")


def test_probes_metrics_version(client: TestClient) -> None:
    assert client.get("/healthz").json() == {"status": "ok", "detail": None}
    assert client.get("/readyz").status_code == 200
    post(client, png(QUERY))
    text = client.get("/metrics").text
    assert 'simplace_requests_total{endpoint="/segment",status="200"}' in text
    assert 'simplace_stage_seconds_bucket{le="0.001",stage="forward"}' in text
    rss = next(float(x.split()[1]) for x in text.splitlines() if x.startswith("process_resident_memory_bytes"))
    # this worker's resident memory (for the replica sizing in RESULTS.md): the kernel's figure, to 10 %
    status = Path("/proc/self/status").read_text()
    actual = next(int(ln.split()[1]) * 1024 for ln in status.splitlines() if ln.startswith("VmRSS:"))
    assert rss == pytest.approx(actual, rel=0.10)
    v = client.get("/version", headers=AUTH).json()
    assert v["product"] == "simplace" and v["index"]["references"] == 24
    assert v["fusion"] == {"alpha": 0.05, "confidence_test": True, "classes": ["road"], "reference_fit": "crop",
                           "retrieval_fit": "frame",
                           "calibration_values": {"coverage": 24, "correction": 24, "confidence": 24},
                           "tests_can_fire": True, "priors_backend": "numpy"}  # fmt: skip
    assert v["index"]["manifest"]["format_version"] == 4 and v["index"]["calibration"] == "references"


def test_neighbours_needs_exactly_one_id(client: TestClient) -> None:
    for params in ({}, {"request_id": "x" * 22, "reference_id": 0}):
        r = client.get("/neighbours", params=params, headers=AUTH)
        err = r.json()["error"]
        assert r.status_code == 422 and err["code"] == "invalid_parameter"
        assert "request_id" in err["message"] and "reference_id (an indexed reference, 0..23)" in err["message"]


def test_unknown_ids_are_404(client: TestClient) -> None:
    assert client.get("/neighbours", params={"request_id": "x" * 22}, headers=AUTH).status_code == 404
    assert client.get("/neighbours", params={"reference_id": 9999}, headers=AUTH).status_code == 404
    assert client.get("/references/9999/thumbnail", headers=AUTH).status_code == 404
    assert client.get("/nothing-here").status_code == 404


def test_not_ready_without_index() -> None:
    with TestClient(create_app(Settings(auth="off"))) as c:
        r = c.get("/readyz")
        assert r.status_code == 503 and "no index" in r.json()["detail"]
        assert post(c, png(QUERY), headers={}).status_code == 503
        # a request that names no id is wrong whatever the index: 422, not "come back later"
        r = c.get("/neighbours")
        assert r.status_code == 422 and "give exactly one of request_id" in r.json()["error"]["message"]
        assert c.get("/neighbours", params={"reference_id": 0}).status_code == 503


def wait_until(cond: Callable[[], bool], timeout_s: float = 10.0) -> bool:
    """Poll ``cond`` until it holds or ``timeout_s`` passes (a test fails instead of hanging)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.01)
    return cond()


def test_concurrency_cap_gives_429(syn_index: Path) -> None:
    with make_client(syn_index, max_concurrency=1, max_queue=0) as c:
        with only_slot_taken(c):
            results: list[int] = []
            threads = [
                threading.Thread(target=lambda: results.append(post(c, png(QUERY)).status_code)) for _ in range(3)
            ]
            for t in threads:
                t.start()
            for t in threads:
                t.join(20)
            r429 = post(c, png(QUERY))
        assert results == [429, 429, 429], results  # refused while the only slot is taken, not queued
        assert r429.status_code == 429 and r429.headers["Retry-After"] == "1"
        assert r429.json()["error"]["code"] == "overloaded"
        assert post(c, png(QUERY)).status_code == 200  # and served once it is free


def test_openapi_json_is_current() -> None:
    committed = json.loads((REPO / "openapi.json").read_text())
    live = create_app(Settings(auth="off")).openapi()
    assert committed == live, "openapi.json is stale: run `python -m app.openapi > openapi.json`"


def test_search_effort_setting_reaches_the_index(tmp_path: Path) -> None:
    refs = tmp_path / "refs"
    write_scenes(refs, 6, "placeA", 0)
    write_scenes(refs, 6, "placeB", 100)
    net = synthetic_torchscript(tmp_path / "net")
    index = build_index(refs, tmp_path / "index", str(net), "thumbnail", search="hnsw", progress=False)
    with make_client(index, search_effort=300) as c:
        v = c.get("/version", headers=AUTH).json()
        assert v["index"]["search"] == "hnsw" and v["index"]["search_effort"] == 300
        assert post(c, png(QUERY)).status_code == 200
    with pytest.raises(ValueError, match="search_effort"):
        Settings(index=index, api_keys=KEY, search_effort=-1)


def test_work_left_for_later_after_shutdown_is_a_clear_503(syn_index: Path) -> None:
    from app.api.errors import ApiError
    from app.api.service import Service

    service = Service(Settings(index=syn_index, api_keys=KEY), lambda: None)  # type: ignore[arg-type,return-value]
    assert service.later(lambda: {"a.png": b"x"}).result(timeout=10) == {"a.png": b"x"}
    service.shutdown()
    with pytest.raises(ApiError) as e:
        service.later(lambda: {}).result(timeout=10)
    assert e.value.status == 503 and e.value.code == "shutting_down"


def test_weight_picture_grey_levels() -> None:
    # weight 0 -> black, 1 -> white, in between in proportion; out-of-range weights are clipped
    w = np.array([[0.0, 0.5, 1.0, 1.7, -0.2]], np.float32)
    grey = np.asarray(Image.open(io.BytesIO(imaging.weight_png(w))))
    assert grey.tolist() == [[0, 128, 255, 255, 0]]


def _ids(client: TestClient) -> tuple[str, str]:
    body = post(client, png(QUERY), place="placeA").json()
    return body["request_id"], f"/requests/{body['request_id']}"


@pytest.mark.parametrize(
    "path",
    [
        "/neighbours?reference_id=0",
        "/neighbours?request_id={rid}",
        "/references/0/thumbnail",
        "/requests/{rid}",
        "/requests/{rid}/images/query.jpg",
        "/requests/{rid}/images/fused.png",
        "/version",
    ],
)
def test_every_endpoint_with_data_needs_a_valid_key(client: TestClient, path: str) -> None:
    rid, _ = _ids(client)
    url = path.format(rid=rid)
    assert client.get(url, headers=AUTH).status_code == 200  # the path is right: a 401 below is the key's
    for headers in ({}, {"Authorization": "Bearer not-a-key"}, {"Authorization": f"Basic {KEY}"}):
        r = client.get(url, headers=headers)
        assert r.status_code == 401 and r.json()["error"]["code"] == "unauthorized", (url, headers)
        assert r.headers["WWW-Authenticate"].startswith("Bearer")


@contextlib.contextmanager
def only_slot_taken(c: TestClient) -> Iterator[None]:
    """A /segment request held inside the engine for the block, so that it takes the pool's only slot."""
    service = c.app.state.service  # type: ignore[attr-defined]
    release = threading.Event()
    real = service.engine.analyse

    def slow(*a: Any, **kw: Any) -> Any:
        release.wait(10)
        return real(*a, **kw)

    service.engine.analyse = slow
    t = threading.Thread(target=lambda: post(c, png(QUERY)))
    t.start()
    try:
        assert wait_until(lambda: service.pending >= 1), "the slow request was never admitted"
        yield
    finally:
        release.set()
        t.join(20)
        service.engine.analyse = real


def test_neighbours_of_a_reference_are_admitted_like_segment(syn_index: Path) -> None:
    # /neighbours computes (a search), so it takes a compute slot: with the only one held it is a 429
    with make_client(syn_index, max_concurrency=1, max_queue=0) as c:
        with only_slot_taken(c):
            r = c.get("/neighbours", params={"reference_id": 0}, headers=AUTH)
            assert r.status_code == 429 and r.json()["error"]["code"] == "overloaded"
            assert r.headers["Retry-After"] == "1"
        assert c.get("/neighbours", params={"reference_id": 0}, headers=AUTH).status_code == 200


def test_a_large_image_is_analysed_shrunk_and_answered_at_its_size(syn_index: Path) -> None:
    big = synthetic_scene(999, 300, 400)  # 120,000 pixels, over a WORK_PIXELS of 30,000
    with make_client(syn_index, work_pixels=30_000) as c:
        r = post(c, png(big), place="placeA", method="base")
        body = r.json()
        assert r.status_code == 200 and body["image"] == {"width": 400, "height": 300}
        mask = rle.decode(body["mask"])
        assert mask.shape == (300, 400) and body["mask"]["road_fraction"] == pytest.approx(mask.mean(), abs=1e-6)
        # the mask is the shrunk image's (150 x 200), each of its pixels a 2 x 2 block
        work, size = imaging.decode_within(png(big), 30_000)
        assert work.shape == (150, 200, 3) and size == (300, 400)
        engine = c.app.state.service.engine  # type: ignore[attr-defined]
        small = engine.query(work, method="base", k=3, l=6, place="placeA")[1].road_mask
        np.testing.assert_array_equal(mask, np.repeat(np.repeat(small, 2, 0), 2, 1))
        # the pictures are the analysis' size
        images = c.get(f"/requests/{body['request_id']}/images/base.png", headers=AUTH)
        assert Image.open(io.BytesIO(images.content)).size == (200, 150)
    with make_client(syn_index) as c:  # under the default WORK_PIXELS the same image is worked at its size
        full = rle.decode(post(c, png(big), place="placeA", method="base").json()["mask"])
        assert full.shape == (300, 400) and 0.9 < (full == mask).mean() < 1.0


def test_only_the_accepted_formats_are_decoded() -> None:
    scene = synthetic_scene(5, 40, 40)
    for fmt in ("BMP", "TIFF", "GIF", "WEBP"):
        data = png(scene, fmt)
        with pytest.raises(imaging.ImageError, match=f"format {fmt} is not accepted") as e:
            imaging.decode(data, formats=("PNG", "JPEG"))
        assert e.value.code == "unsupported_format"
        assert imaging.decode(data).shape == (40, 40, 3)  # a decoder exists: it was not offered the data
    with pytest.raises(imaging.ImageError, match="truncated or corrupt") as e:
        imaging.decode(png(scene)[:60], formats=("PNG", "JPEG"))
    assert e.value.code == "corrupt"


def test_reloads_asked_for_during_a_load_coalesce_into_one(syn_index: Path) -> None:
    # five reloads at once: the first loads, the four that arrive meanwhile cost one more load, not four
    from app.api.service import Service
    from app.engine import Engine

    loads: list[float] = []

    def slow_factory(path: Path) -> Engine:
        loads.append(time.monotonic())
        time.sleep(0.5)
        return Engine.from_index(path)

    service = Service(Settings(index=syn_index, api_keys=KEY, k=3, l=6), slow_factory)
    results: list[bool] = []
    threads = [threading.Thread(target=lambda: results.append(service.reload())) for _ in range(5)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    assert len(loads) == 2 and loads[1] - loads[0] >= 0.5  # one after the other, never two engines at once
    assert sorted(results) == [False, False, False, False, True]
    assert service.metrics.reloads.labels("coalesced")._value.get() == 4
    assert service.metrics.reloads.labels("swapped")._value.get() == 2
    service.shutdown()


def test_the_schema_declares_the_bearer_key_and_a_raw_body_generated_clients_send(client: TestClient) -> None:
    doc = json.loads((REPO / "openapi.json").read_text())
    assert doc["components"]["securitySchemes"]["HTTPBearer"] == {
        "type": "http",
        "scheme": "bearer",
        "description": "an API key: `Authorization: Bearer <key>`",
    }
    assert doc["paths"]["/segment"]["post"]["security"] == [{"HTTPBearer": []}]
    assert "application/octet-stream" in doc["paths"]["/segment"]["post"]["requestBody"]["content"]
    # what such a client sends: raw bytes as application/octet-stream, the key as a bearer token
    r = post(client, png(QUERY), ctype="application/octet-stream")
    assert r.status_code == 200 and r.json()["image"] == {"width": 80, "height": 60}


def test_the_priors_backend_setting_reaches_the_engine_and_the_answers_agree(
    client: TestClient, syn_index: Path
) -> None:
    # SIMPLACE_PRIORS_BACKEND=torch: the query's per-pixel passes in torch (here on the CPU's device), the
    # same answers as the default's, byte for byte in the mask, by day and dimmed (where the fusion runs)
    dim = (QUERY.astype(np.float32) * 0.5).astype(np.uint8)
    with make_client(syn_index, priors_backend="torch") as dev:
        assert dev.get("/version", headers=AUTH).json()["fusion"]["priors_backend"] == "torch"
        fused = 0
        for img in (QUERY, dim, synthetic_scene(4005, 60, 80)):
            a = post(client, png(img), place="placeA").json()
            b = post(dev, png(img), place="placeA").json()
            for key in ("mask", "omega", "gain", "evidence", "neighbours", "reference_domain"):
                assert b[key] == a[key], key
            fused += a["evidence"]["prior_weight"] > 0
        assert fused >= 1
