"""The fleet's own frames become references: POST /references keeps a proposal durably (a SIGKILL loses none
acknowledged), under a key with the ingest scope; `simplace index ingest` judges each by the quality gate,
adds the accepted ones as one `index add` (a version equal to a build of its set) under the writer lock, gives
every refusal its reason (on lookup and on /metrics), trims by the retention rule, and finishes a run stopped
part-way."""

from __future__ import annotations

import io
import json
import shutil
import signal
import threading
from pathlib import Path

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient
from PIL import Image

import app.cli
from app.core.calibrated import confidence_p_value, p_value
from app.core.combination import joint_p_value
from app.engine import Engine
from app.main import create_app
from app.settings import Settings
from app.spool import Proposal, Spool
from app.store.format import current_version
from app.store.locks import WriterBusy, writer_lock
from app.store.reader import ReferenceIndex
from index_builder.build import build_index
from index_builder.calibrate import calibrate_geometry
from index_builder.ingest import PREFIX, Gate, IngestError, Retention, can_judge, ingest, not_ready
from index_builder.statistics import null_frame_deviations
from tests.helpers import synthetic_scene, synthetic_torchscript, write_scenes
from tests.servers import Server

SEG, ING, BOTH = "seg-key", "ing-key", "both-key"
KEYS = f"{SEG},{ING}:ingest,{BOTH}:segment+ingest"
ROWS = ("logits", "coverage", "descriptors", "confidence", "thumbnails")
WHEN = "2026-12-24T10:00:00Z"


def png(img: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, "PNG")
    return buf.getvalue()


def night(seed: int, h: int = 48, w: int = 64) -> np.ndarray:
    return (synthetic_scene(seed, h, w).astype(np.float32) * 0.15).astype(np.uint8)


@pytest.fixture(scope="module")
def base(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("ingest")
    net = synthetic_torchscript(root / "net")
    for j, place in enumerate("ABCDEFGHIJK"):  # 88 references: the gate's four tests at 0.05 / 4 need 80
        write_scenes(root / "refs", 8, f"place{place}", 37 * j)
    return {"root": root, "net": net, "refs": root / "refs",
            "index": build_index(root / "refs", root / "index", str(net), progress=False)}  # fmt: skip


def _copy(base: dict[str, Path], tmp_path: Path) -> Path:
    index = tmp_path / "index"
    shutil.copytree(base["index"], index)
    return index


def _post(c: TestClient, body: bytes, key: str = ING, **params: str) -> httpx.Response:
    return c.post("/references", content=body, headers={"Authorization": f"Bearer {key}", "Content-Type": "image/png"},
                  params={"captured_at": WHEN, **params})  # fmt: skip


def test_keys_have_scopes_and_existing_keys_keep_what_they_could_do(base: dict[str, Path], tmp_path: Path) -> None:
    settings = Settings(index=base["index"], api_keys=KEYS, ingest_dir=tmp_path / "spool")
    with TestClient(create_app(settings)) as c:
        frame = png(synthetic_scene(1))
        seg = {"Content-Type": "image/png"}
        assert c.post("/segment", content=frame, headers={**seg, "Authorization": f"Bearer {SEG}"}).status_code == 200
        assert c.post("/segment", content=frame, headers={**seg, "Authorization": f"Bearer {BOTH}"}).status_code == 200
        refused = c.post("/segment", content=frame, headers={**seg, "Authorization": f"Bearer {ING}"})
        assert refused.status_code == 403 and refused.json()["error"]["code"] == "forbidden"
        assert "may ingest, not segment" in refused.json()["error"]["message"]
        assert _post(c, frame, SEG, place="p").status_code == 403
        assert _post(c, frame, BOTH, place="p").status_code == 202
        assert _post(c, frame, "nobody", place="p").status_code == 401


def test_a_proposal_is_acknowledged_durably_and_looked_up_by_its_key(base: dict[str, Path], tmp_path: Path) -> None:
    spool = tmp_path / "spool"
    with TestClient(create_app(Settings(index=base["index"], api_keys=KEYS, ingest_dir=spool))) as c:
        body = png(synthetic_scene(5))
        r = _post(c, body, place="placeZ", camera="front")
        assert r.status_code == 202 and r.json()["status"] == "pending"
        assert r.headers["location"] == r.json()["url"] == f"/references/proposals/{r.json()['id']}"
        p = Spool(spool).proposal(r.json()["id"])
        assert p is not None and Spool(spool).image_path(p).read_bytes() == body  # on disk before the answer
        assert (p.place, p.camera, p.width, p.height) == ("placeZ", "front", 64, 48)
        got = c.get(r.json()["url"], headers={"Authorization": f"Bearer {ING}"})
        assert (
            got.status_code == 200
            and got.json()["status"] == "pending"
            and got.json()["captured_at"] == WHEN[:-1] + "+00:00"
        )
        assert c.get(r.json()["url"], headers={"Authorization": f"Bearer {BOTH}"}).status_code == 404  # not its key
        assert _post(c, body).status_code == 422  # neither place nor GPS
        assert _post(c, body, lat="51.5").status_code == 422  # lat without lon
        assert _post(c, b"not an image", place="p").status_code == 415
        assert _post(c, body, lat="51.5", lon="-0.1").status_code == 202
        no_time = c.post("/references", content=body, params={"place": "p"},
                         headers={"Authorization": f"Bearer {ING}", "Content-Type": "image/png"})  # fmt: skip
        assert no_time.status_code == 422  # the capture time is required
    with TestClient(create_app(Settings(index=base["index"], api_keys=KEYS))) as c:  # no spool configured
        off = _post(c, png(synthetic_scene(5)), place="p")
        assert off.status_code == 503 and off.json()["error"]["code"] == "ingestion_disabled"


def test_an_acknowledged_proposal_survives_a_sigkill_of_the_service(base: dict[str, Path], tmp_path: Path) -> None:
    spool = tmp_path / "spool"
    server = Server(base["index"], SIMPLACE_API_KEYS=KEYS, SIMPLACE_INGEST_DIR=str(spool))
    acknowledged: list[tuple[str, bytes]] = []
    lock = threading.Lock()
    stop = threading.Event()

    def client(i: int) -> None:
        with httpx.Client(timeout=10) as c:
            j = 0
            while not stop.is_set():
                body = png(synthetic_scene(1000 * i + j))
                j += 1
                try:
                    r = c.post(f"{server.url}/references", content=body, params={"place": "p", "captured_at": WHEN},
                               headers={"Authorization": f"Bearer {ING}", "Content-Type": "image/png"})  # fmt: skip
                except httpx.HTTPError:
                    return
                if r.status_code == 202:
                    with lock:
                        acknowledged.append((r.json()["id"], body))

    threads = [threading.Thread(target=client, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    try:
        while len(acknowledged) < 40:
            threading.Event().wait(0.01)
        server.proc.send_signal(signal.SIGKILL)
        stop.set()
        for t in threads:
            t.join(30)
    finally:
        server.stop()
    s = Spool(spool)
    for pid, body in acknowledged:
        p = s.proposal(pid)
        assert p is not None and s.image_path(p).read_bytes() == body, pid
    assert len(list(s.pending())) >= len(acknowledged)


def _propose_batch(base: dict[str, Path], spool: Path) -> dict[str, str]:
    with TestClient(create_app(Settings(index=base["index"], api_keys=KEYS, ingest_dir=spool))) as c:
        ids = {}
        cases = [("clear1", png(synthetic_scene(9001)), "placeZ", "2026-12-24T10:00:00Z"),
                 ("clear2", png(synthetic_scene(9002)), "placeY", "2026-12-24T11:00:00Z"),
                 ("clear3", png(synthetic_scene(9005)), "placeY", "2026-12-24T12:00:00Z"),
                 ("night", png(night(9003)), "placeZ", WHEN),
                 ("wide", png(synthetic_scene(9004, 48, 160)), "placeZ", WHEN),
                 ("same_bytes", (base["refs"] / "placeA_0000.png").read_bytes(), "placeA", WHEN)]  # fmt: skip
        for name, body, place, when in cases:
            r = c.post("/references", content=body, params={"place": place, "captured_at": when},
                       headers={"Authorization": f"Bearer {ING}", "Content-Type": "image/png"})  # fmt: skip
            assert r.status_code == 202, r.text
            ids[name] = r.json()["id"]
        return ids


def test_the_batch_writer_gates_adds_a_version_equal_to_a_build_and_says_why(
    base: dict[str, Path], tmp_path: Path
) -> None:
    index, spool = _copy(base, tmp_path), tmp_path / "spool"
    ids = _propose_batch(base, spool)
    report = ingest(index, spool, progress=False)
    assert report["accepted"] == 3 and report["refused"] == {"network_fails": 1, "geometry": 1, "duplicate": 1}
    assert report["version"] == current_version(index) == 2
    assert report["not_ready"] is None  # 88 references of several places: the default can answer with it
    s = Spool(spool)
    verdicts = {name: s.verdict(pid) for name, pid in ids.items()}
    assert all(
        verdicts[n]["status"] == "accepted" and verdicts[n]["version"] == 2 for n in ("clear1", "clear2", "clear3")
    )
    assert verdicts["night"]["reason"] == "network_fails" and verdicts["night"]["details"]["p_confidence"] < 0.025
    assert verdicts["wide"]["reason"] == "geometry" and verdicts["same_bytes"]["reason"] == "duplicate"
    # the version equals a build of its set: the references and the accepted frames under their names
    whole = tmp_path / "whole"
    shutil.copytree(base["refs"], whole)
    (whole / "ingest").mkdir()
    for n in ("clear1", "clear2", "clear3"):
        p = s.proposal(ids[n])
        assert p is not None
        shutil.copy(s.image_path(p), whole / "ingest" / p.image)
    built = build_index(whole, tmp_path / "built", str(base["net"]), progress=False)
    x, y = ReferenceIndex(index), ReferenceIndex(built)
    rows_x = {r.name: r.id for r in x.references}
    rows_y = {r.name: r.id for r in y.references}
    assert sorted(rows_x) == sorted(rows_y)
    for name in rows_x:
        for a in ROWS:
            assert np.array_equal(getattr(x, a)[rows_x[name]], getattr(y, a)[rows_y[name]]), (name, a)
    assert {r.place for r in x.references if r.name.startswith(PREFIX)} == {"placeY", "placeZ"}
    np.testing.assert_allclose(x.calibration, y.calibration, atol=1e-6)
    # the counts the service's /metrics shows, and nothing left to do on a second run
    with TestClient(create_app(Settings(index=index, api_keys=KEYS, ingest_dir=spool))) as c:
        metrics = c.get("/metrics").text
        looked = c.get(f"/references/proposals/{ids['night']}", headers={"Authorization": f"Bearer {ING}"}).json()
    assert 'simplace_ingest_verdicts_total{outcome="accepted",reason=""} 3.0' in metrics
    assert 'simplace_ingest_verdicts_total{outcome="refused",reason="network_fails"} 1.0' in metrics
    assert looked["status"] == "refused" and looked["reason"] == "network_fails"
    assert ingest(index, spool, progress=False)["pending"] == 0 and current_version(index) == 2
    # a bad batch is undone by a rollback
    assert app.cli.main(["index", "rollback", "--index", str(index), "--to", "1"]) == 0
    assert not any(r.name.startswith(PREFIX) for r in ReferenceIndex(index).references)


def test_retention_keeps_the_newest_per_place(base: dict[str, Path], tmp_path: Path) -> None:
    index, spool = _copy(base, tmp_path), tmp_path / "spool"
    _propose_batch(base, spool)
    report = ingest(index, spool, retention=Retention(per_place=1), progress=False)
    assert report["accepted"] == 3 and report["removed"] == 1 and current_version(index) == 3
    ingested = {r.place: r.name for r in ReferenceIndex(index).references if r.name.startswith(PREFIX)}
    newest = Spool(spool)
    kept = newest.proposal(Path(ingested["placeY"].removeprefix(PREFIX)).stem)
    assert set(ingested) == {"placeY", "placeZ"} and kept is not None and kept.captured_at.startswith("2026-12-24T12")


def test_ingest_works_under_the_writer_lock_and_finishes_a_run_stopped_after_its_add(
    base: dict[str, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    index, spool = _copy(base, tmp_path), tmp_path / "spool"
    ids = _propose_batch(base, spool)
    with writer_lock(index, "add"), pytest.raises(WriterBusy):
        # another thread's writer: this thread holds it, so take it from a fresh thread's point of view
        t_errors: list[BaseException] = []

        def other() -> None:
            try:
                ingest(index, spool, progress=False)
            except BaseException as e:
                t_errors.append(e)

        t = threading.Thread(target=other)
        t.start()
        t.join()
        raise t_errors[0]
    # stopped once its version is current, before its verdicts: the next run finds the frames in the index
    from app.store.failpoints import FAILPOINT_ENV, FailpointError

    monkeypatch.setenv(FAILPOINT_ENV, "current:raise")
    with pytest.raises(FailpointError):
        ingest(index, spool, progress=False)
    monkeypatch.delenv(FAILPOINT_ENV)
    assert current_version(index) == 2 and len(list(Spool(spool).pending())) == 6
    report = ingest(index, spool, progress=False)
    assert current_version(index) == 2 and report["accepted"] == 3  # not added twice
    assert Spool(spool).verdict(ids["clear1"])["details"] == {"found_in_index": True}
    assert json.loads((spool / "counts.json").read_text())["accepted"] == 3


def test_a_camera_the_index_does_not_have_starts_its_own_index_from_its_traffic(
    base: dict[str, Path], tmp_path: Path
) -> None:
    """--seed: an index calibrated for the camera judges its frames, and the first accepted batch builds that
    camera's own index (the seed's network and descriptor); frames of the seed's own geometry are refused."""
    from index_builder.calibrate import calibrate

    def band(img: np.ndarray) -> np.ndarray:  # the wide camera: the middle band of a 4:3 frame, 3.4:1
        h, w = img.shape[:2]
        rows, cols = h * 14 // 48, w * 48 // 64
        top, left = (h - rows) // 2, (w - cols) // 2
        return img[top : top + rows, left : left + cols]

    seed = _copy(base, tmp_path)
    frames = tmp_path / "camera-frames"  # ordinary frames of that camera calibrate the seed for it
    frames.mkdir()
    for i in range(84):
        Image.fromarray(band(synthetic_scene(5000 + i, 96, 128))).save(frames / f"drive{i % 3}_{i:04d}.png")
    calibrate(seed, frames, name="wide", progress=False)
    # its frame test compares proposals with these frames, not with the references (another pixel scale)
    assert ReferenceIndex(seed).camera_thumbnails() is not None

    spool = tmp_path / "spool"
    with TestClient(create_app(Settings(index=base["index"], api_keys=KEYS, ingest_dir=spool, min_side=8))) as c:
        ordinary = []
        for i in range(12):  # 28x96: 1 px is as small a share of a frame as the camera's noise should be
            frame = band(synthetic_scene(7000 + i, 96, 128))
            r = _post(c, png(frame), place=f"road{i % 3}")
            assert r.status_code == 202
            ordinary.append(r.json()["id"])
        four_three = _post(c, png(synthetic_scene(7100)), place="road0").json()["id"]  # the seed's own geometry
        dark = _post(c, png(band(night(7200, 96, 128))), place="road1").json()["id"]
    wide = tmp_path / "wide-index"
    report = ingest(wide, spool, seed=seed, progress=False)
    assert report["judged_by"] == str(seed), report
    s = Spool(spool)
    assert s.verdict(four_three)["reason"] == "geometry" and s.verdict(dark)["reason"] == "network_fails"
    assert report["accepted"] >= 9, report  # of the 12 ordinary frames
    assert "cannot reach 0.05" in report["not_ready"]  # too few to serve yet: the seed answers meanwhile
    taken = [v for v in map(s.verdict, ordinary) if v is not None and v["status"] == "accepted"]
    assert {v["details"]["frame_null"] for v in taken} == {"camera frames"}  # the camera's own, not the references'
    assert {v["details"]["tests"] for v in taken} == {"separate"}  # the default: each at alpha / 4
    found = null_frame_deviations(ReferenceIndex(seed))  # a joint test would pair each calibration frame's three
    assert found is not None and found[1] == "camera frames" and found[0].size == 84
    assert Gate(Engine.from_index(seed), tests="joint").joint_null((28, 96)) is not None
    assert current_version(wide) == 1
    built = ReferenceIndex(wide)
    assert abs(built.reference_aspect - 48 / 14) < 1e-9 and all(r.name.startswith(PREFIX) for r in built.references)
    assert built.manifest["build_settings"]["segmenter"] == ReferenceIndex(seed).manifest["build_settings"]["segmenter"]
    with pytest.raises(Exception, match="not an index"):
        ingest(tmp_path / "nowhere", spool, progress=False)


def test_a_keys_scopes_are_read_from_its_entry_and_a_colon_in_a_key_is_kept() -> None:
    from app.api.access import parse_key

    assert parse_key("abc") == ("abc", frozenset({"segment"}))
    assert parse_key("abc:ingest") == ("abc", frozenset({"ingest"}))
    assert parse_key("abc:segment+ingest") == ("abc", frozenset({"segment", "ingest"}))
    assert parse_key("a:b:c") == ("a:b:c", frozenset({"segment"}))  # not scopes: the whole entry is the key
    assert parse_key("x:y:ingest") == ("x:y", frozenset({"ingest"}))


def test_a_frame_unlike_the_references_fails_the_frame_test_and_a_next_exposure_is_a_duplicate(
    base: dict[str, Path], tmp_path: Path
) -> None:
    """The frame's own test: a hazy frame is refused (this network already fails on it; on ESPNetv2 fog passes
    the network's tests, TABLE.md) and the frame test alone refuses it too, while ordinary frames pass it; the
    same scene taken again a pixel over is a duplicate of the frame accepted before it, while another scene of
    that place is not."""
    index, spool = _copy(base, tmp_path), tmp_path / "spool"
    clear = synthetic_scene(9100)
    again = np.concatenate([clear[:, :1], clear[:, :-1]], axis=1)  # the camera moved by a pixel
    hazy = (0.7 * synthetic_scene(9101) + 0.3 * 210).astype(np.uint8)  # airlight over another scene
    with TestClient(create_app(Settings(index=index, api_keys=KEYS, ingest_dir=spool))) as c:
        ids = {name: _post(c, png(img), place="placeW").json()["id"]
               for name, img in (("clear", clear), ("again", again), ("hazy", hazy),
                                 ("other", synthetic_scene(9102)))}  # fmt: skip
    report = ingest(index, spool, progress=False)
    s = Spool(spool)
    v = {name: s.verdict(pid) for name, pid in ids.items()}
    assert v["clear"]["status"] == "accepted" and v["other"]["status"] == "accepted", report
    assert v["hazy"]["status"] == "refused"
    gate = Gate(Engine.from_index(index))
    assert gate.frame_test(hazy)[1] < gate.level
    assert all(gate.frame_test(synthetic_scene(9200 + i))[1] >= gate.level for i in range(10))
    assert v["clear"]["details"]["p_frame"] >= gate.level
    assert v["again"]["reason"] == "duplicate", v["again"]
    d = v["again"]["details"]
    assert d["duplicate_within"] == pytest.approx(2**0.5 * d["recapture_difference"], abs=2e-6)  # two exposures
    assert d["nearest_same_place_difference"] <= d["duplicate_within"]
    assert v["other"]["details"]["nearest_same_place_difference"] > v["other"]["details"]["duplicate_within"]


def test_an_index_of_one_place_is_not_ready_to_serve_however_many_frames_it_holds(
    base: dict[str, Path], tmp_path: Path
) -> None:
    """Each reference's null is measured against other places': an index of one drive is refused as not ready
    (the protocol's one-drive index took the default 12-14 below the seed at night), two places are enough."""
    from index_builder.ingest import not_ready

    one = build_index(write_scenes(tmp_path / "drive", 24, "driveA"), tmp_path / "one", str(base["net"]),
                      progress=False)  # fmt: skip
    idx = ReferenceIndex(one)
    assert idx.calibration.size == 24 and "one place" in (not_ready(idx) or "")
    assert "cannot reach" in (not_ready(idx, alpha=0.01) or "")  # 24 values cannot reach 0.01
    assert not_ready(ReferenceIndex(base["index"])) is None


def test_the_gate_takes_its_three_tests_as_one_measured_on_the_references_own(
    base: dict[str, Path], tmp_path: Path
) -> None:
    """`--tests joint` ranks a proposal's Fisher score among the references' own (each reference's three
    p-values against the others); taken apart, each test is at alpha / 3 (one frame test). Both report what they did."""
    index = _copy(base, tmp_path)
    eng = Engine.from_index(index)
    idx = eng.index
    joint, separate = (Gate(eng, tests="joint", frame_tests="quadratic"), Gate(eng, frame_tests="quadratic"))
    size = (48, 64)
    null = joint.joint_null(size)
    assert null is not None and null.shape == (len(idx), 3)
    # one reference per row: its coverage deviation (the store keeps them sorted) and confidence, each against
    # the other references' as a query's would be
    found = null_frame_deviations(idx)
    assert found is not None and found[1] == "references"
    dev = found[0]
    rows = idx.statistics_rows()
    assert rows is not None and np.array_equal(dev, rows["calibration_rows"][:, 0])
    assert np.allclose(np.sort(dev), idx.calibration)
    for i in (0, 5, 40):
        assert null[i, 0] == pytest.approx(p_value(float(dev[i]), np.delete(dev, i)))
        assert null[i, 1] == pytest.approx(confidence_p_value(float(idx.confidence[i]), np.delete(idx.confidence, i)))
    assert separate.joint_null(size) is None
    p = Proposal("x", WHEN, "k", WHEN, "x.png", "0" * 64, 48, 64, place="placeZ")
    clear, dark = png(synthetic_scene(9300)), png(night(9301))
    v = joint.judge(p, clear)
    d = v["details"]
    assert v["status"] == "accepted" and d["tests"] == "joint" and d["level"] == 0.05
    want = joint_p_value([d["p_coverage"], d["p_confidence"], d["p_frame"]], null)
    assert d["p_joint"] == pytest.approx(want, abs=1e-6) and d["p_joint"] >= 0.05
    s = separate.judge(p, clear)
    assert s["status"] == "accepted" and s["details"]["tests"] == "separate" and "p_joint" not in s["details"]
    assert s["details"]["level"] == pytest.approx(0.05 / 3, abs=1e-6)
    for g in (joint, separate):  # the night frame fails, for the network's reason
        r = g.judge(p, dark)
        assert r["status"] == "refused" and r["reason"] == "network_fails", r
    with pytest.raises(IngestError, match="tests must be one of separate, joint"):
        Gate(eng, tests="both")
    # through a geometry calibration the references are measured through the band's window, still one per row
    calibrate_geometry(index, (24, 64), progress=False)
    banded = Engine.from_index(index)
    found = null_frame_deviations(banded.index)
    assert found is not None and found[1] == "references"
    assert np.allclose(np.sort(found[0]), banded.index.calibration) and not np.allclose(found[0], dev)
    assert Gate(banded, tests="joint").joint_null((24, 64)) is not None


def test_a_grown_index_judges_its_own_proposals_only_once_it_could_serve(base: dict[str, Path], tmp_path: Path) -> None:
    """An index of one place judges nothing while a seed can: its references' nulls are measured against their
    own drive, however many frames it holds (88 here, enough values for the gate's level)."""
    refs = tmp_path / "one-place"
    write_scenes(refs, 88, "placeA", 500)
    one = build_index(refs, tmp_path / "one", str(base["net"]), progress=False)
    assert not_ready(ReferenceIndex(one)) is not None and can_judge(ReferenceIndex(one))
    spool = tmp_path / "spool"
    with TestClient(create_app(Settings(index=one, api_keys=KEYS, ingest_dir=spool))) as c:
        assert _post(c, png(synthetic_scene(9400)), place="placeB").status_code == 202
    report = ingest(one, spool, seed=base["index"], progress=False)
    assert report["judged_by"] == str(base["index"]), report
    assert report["pending"] == 1 and report["accepted"] + sum(report["refused"].values()) == 1
    assert ReferenceIndex(one).places.tolist().count("placeB") == report["accepted"]


def test_the_gate_takes_the_frames_look_as_two_tests(
    base: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """`--frame-tests both` (the default): the quadratic frame test and the frame's largest single deviation,
    four tests at alpha / 4 (`quadratic`: three at alpha / 3); each verdict says which and keeps both p-values.
    An index with enough values for three tests only is told so, and judges with one frame test."""
    from app.core.photometry import STATISTICS, fit_max_null, frame_statistics
    from app.imaging import thumbnail

    few = tmp_path / "few"  # 72 references: enough for three tests only
    few.mkdir()
    for f in sorted(base["refs"].glob("place[A-I]_*.png")):
        shutil.copy(f, few / f.name)
    small = Engine.from_index(build_index(few, tmp_path / "small", str(base["net"]), progress=False))
    with pytest.raises(
        IngestError, match=r"the gate tests at 0\.0125 and needs at least 80.*--frame-tests quadratic: 60"
    ):
        Gate(small)
    assert Gate(small, frame_tests="quadratic").level == pytest.approx(0.05 / 3)
    Spool(tmp_path / "s0").ensure().propose(
        png(synthetic_scene(9299)), "PNG", (48, 64), "k", WHEN, "placeZ", None, None
    )
    capsys.readouterr()
    assert app.cli.main(["index", "ingest", "--index", str(small.index.root), "--spool", str(tmp_path / "s0")]) == 2
    assert "--frame-tests quadratic: 60" in capsys.readouterr().err
    index, spool = _copy(base, tmp_path), tmp_path / "spool"
    eng = Engine.from_index(index)
    both, one = Gate(eng), Gate(eng, frame_tests="quadratic")
    assert both.level == pytest.approx(0.05 / 4) and one.level == pytest.approx(0.05 / 3)
    p = Proposal("x", WHEN, "k", WHEN, "x.png", "0" * 64, 48, 64, place="placeZ")
    img = synthetic_scene(9300)
    v = both.judge(p, png(img))
    d = v["details"]
    assert v["status"] == "accepted" and d["frame_tests"] == "both" and d["level"] == pytest.approx(0.0125)
    thumbs = np.asarray(eng.index.thumbnails)
    largest = fit_max_null(np.stack([frame_statistics(t) for t in thumbs]))
    stats = frame_statistics(thumbnail(img, (int(thumbs.shape[1]), int(thumbs.shape[2]))))
    assert d["p_frame_largest"] == pytest.approx(largest.p_value(stats), abs=1e-6)
    assert [d["frame"][s] for s in STATISTICS] == pytest.approx(stats.tolist(), abs=1e-4)
    assert "p_frame_largest" not in one.judge(p, png(img))["details"]
    assert Gate(eng, tests="joint", frame_tests="both").joint_null((48, 64)).shape == (len(eng.index), 4)
    with pytest.raises(IngestError, match="frame tests must be one of quadratic, both"):
        Gate(eng, frame_tests="largest")
    # through the batch writer's command
    with TestClient(create_app(Settings(index=index, api_keys=KEYS, ingest_dir=spool))) as c:
        pid = _post(c, png(synthetic_scene(9301)), place="placeW").json()["id"]
    assert app.cli.main(["index", "ingest", "--index", str(index), "--spool", str(spool)]) == 0
    verdict = Spool(spool).verdict(pid)
    assert verdict is not None and verdict["details"]["frame_tests"] == "both", verdict


def test_a_frame_taken_after_sunset_is_refused_by_its_gps_position_and_capture_time(
    base: dict[str, Path], tmp_path: Path
) -> None:
    """References are daytime frames: a proposal with a GPS position is refused (``sun_down``) where the sun was
    below the horizon when it was taken, before the network runs; the same scene at noon passes. Untested (and
    said so) without a GPS position or a UTC offset; ``--min-sun-elevation off`` takes no such test."""
    from index_builder.daylight import sun_elevation

    cambridge = (52.2053, 0.1218)
    # the winter solstice's noon sun stands 90 - latitude - 23.44 degrees high; before sunrise it is below
    assert sun_elevation(*cambridge, "2026-12-21T12:00:00+00:00") == pytest.approx(90 - 52.2053 - 23.44, abs=0.3)
    assert sun_elevation(*cambridge, "2026-12-24T07:30:00+00:00") < -5  # sunrise 08:08 UTC
    assert sun_elevation(*cambridge, "2026-12-24T08:30:00+01:00") < -5  # the same instant, another offset
    assert sun_elevation(*cambridge, "2026-12-24T12:00:00") is None  # local to where? no offset
    index, spool = _copy(base, tmp_path), tmp_path / "spool"
    gps = {"lat": str(cambridge[0]), "lon": str(cambridge[1])}
    with TestClient(create_app(Settings(index=index, api_keys=KEYS, ingest_dir=spool))) as c:
        ids = {
            "dark": _post(c, png(synthetic_scene(9400)), **gps, captured_at="2026-12-24T16:40:00Z").json()["id"],
            "noon": _post(c, png(synthetic_scene(9401)), **gps, captured_at="2026-12-24T12:00:00Z").json()["id"],
            "naive": _post(c, png(synthetic_scene(9402)), **gps, captured_at="2026-12-24T16:40:00").json()["id"],
            "place": _post(c, png(synthetic_scene(9403)), place="placeQ", captured_at="2026-12-24T16:40:00Z").json()[
                "id"
            ],
        }
    report = ingest(index, spool, progress=False)
    s = Spool(spool)
    v = {name: s.verdict(pid) for name, pid in ids.items()}
    assert report["refused"].get("sun_down") == 1 and v["dark"]["reason"] == "sun_down", v["dark"]
    assert v["dark"]["details"]["sun_elevation_deg"] < -0.833 and "p_coverage" not in v["dark"]["details"]
    assert v["dark"]["details"]["min_sun_elevation_deg"] == -0.833
    assert v["noon"]["status"] == "accepted" and v["noon"]["details"]["sun_elevation_deg"] > 14
    assert v["naive"]["status"] == "accepted" and "no UTC offset" in v["naive"]["details"]["daylight"]
    assert v["place"]["status"] == "accepted" and "no GPS position" in v["place"]["details"]["daylight"]
    with TestClient(create_app(Settings(index=index, api_keys=KEYS, ingest_dir=spool))) as c:
        assert 'simplace_ingest_verdicts_total{outcome="refused",reason="sun_down"} 1.0' in c.get("/metrics").text
        looked = c.get(f"/references/proposals/{ids['dark']}", headers={"Authorization": f"Bearer {ING}"}).json()
    assert looked["reason"] == "sun_down" and looked["details"]["sun_elevation_deg"] < 0
    # the test can be set, or left out
    eng = Engine.from_index(index)
    p = Proposal("y", WHEN, "k", "2026-12-24T08:30:00Z", "y.png", "0" * 64, 48, 64, lat=cambridge[0], lon=cambridge[1])
    at_sunrise = png(synthetic_scene(9404))  # 22 minutes after sunrise: the sun 1.7 degrees up
    assert Gate(eng).judge(p, at_sunrise)["status"] == "accepted"
    assert Gate(eng, min_sun_elevation=6.0).judge(p, at_sunrise)["reason"] == "sun_down"
    off = Gate(eng, min_sun_elevation=None).judge(p, at_sunrise)["details"]
    assert "sun_elevation_deg" not in off and "daylight" not in off
    with TestClient(create_app(Settings(index=index, api_keys=KEYS, ingest_dir=spool))) as c:
        late = _post(c, png(synthetic_scene(9405)), **gps, captured_at="2026-12-24T17:00:00Z").json()["id"]
    assert app.cli.main(["index", "ingest", "--index", str(index), "--spool", str(spool),
                         "--min-sun-elevation", "off"]) == 0  # fmt: skip
    assert s.verdict(late)["reason"] != "sun_down"
    with pytest.raises(SystemExit) as bad:
        app.cli.main(["index", "ingest", "--index", str(index), "--spool", str(spool), "--min-sun-elevation", "low"])
    assert bad.value.code == 2


def _check_frames(root: Path, n: int = 6) -> tuple[Path, Path]:
    """Labelled frames of a place no reference is of (the check's frames, never proposed)."""
    from tests.helpers import scene_and_truth

    q, lab = root / "check" / "queries", root / "check" / "labels"
    q.mkdir(parents=True)
    lab.mkdir(parents=True)
    for i in range(n):
        img, truth = scene_and_truth(7700 + i)
        Image.fromarray(img).save(q / f"checkQ_{i:04d}.png")
        Image.fromarray(truth).save(lab / f"checkQ_{i:04d}.png")
    return q, lab


def test_a_batch_is_published_only_where_the_check_finds_the_default_no_worse(
    base: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The publish check stages the batch, measures the default on the check's frames with the version serving
    now and with the staged one, and points CURRENT at the staged one only where no condition falls by more than
    the tolerance; a batch that harms is held (its references refused as ``batch_harms``, the version kept for a
    rollback), and a rollback serves it anyway."""
    from app.core.methods import DEFAULT_METHOD
    from app.evaluation.check import CheckError, PublishCheck
    from app.evaluation.evaluate import evaluate
    from app.store.format import version_dir

    queries, labels = _check_frames(tmp_path)
    conditions = ("none", "night")
    # a strict check: the batch must gain 100 road IoU under each condition, so it harms and is held
    index, spool = _copy(base, tmp_path), tmp_path / "spool"
    ids = _propose_batch(base, spool)
    strict = PublishCheck(queries, labels, "synthetic", conditions, tolerance=-100.0, rounds=2)
    report = ingest(index, spool, progress=False, check=strict)
    held = report["check"]["held"]
    assert report["check"]["published"] is None and current_version(index) == 1 and held >= 2
    assert report["accepted"] == 0 and report["refused"]["batch_harms"] == 3
    s = Spool(spool)
    clear = [s.verdict(ids[n]) for n in ("clear1", "clear2", "clear3")]
    assert all(v is not None and v["reason"] == "batch_harms" for v in clear), clear
    # the figures are `evaluate`'s, with each version
    first = report["check"]["rounds"][0]
    for version, side in ((1, "before"), (first["version"], "after")):
        eng = Engine.from_index(version_dir(index, version))
        for c in conditions:
            r = evaluate(eng, queries, labels, tmp_path / f"eval-{version}-{c}", methods=[DEFAULT_METHOD],
                         condition=c, label_map="synthetic", figures=False, progress=False)  # fmt: skip
            assert first[side][c] == r["methods"][DEFAULT_METHOD]["road_iou"], (side, c)
    assert first["harmed"] == sorted(conditions) and first["references"] == 3
    blamed = [v for v in clear if "check" in v["details"]]  # retrieved by the check's frames
    for v in blamed:
        assert v["details"]["check"]["mean_change"] < 100.0 and v["details"]["check"]["retrieved_by"] >= 1
    assert all("held_version" in v["details"] for v in clear if v not in blamed)
    assert app.cli.main(["index", "rollback", "--index", str(index), "--to", str(held)]) == 0
    assert current_version(index) == held
    # a loose one publishes the batch
    index, spool = tmp_path / "index2", tmp_path / "spool2"
    shutil.copytree(base["index"], index)
    _propose_batch(base, spool)
    loose = PublishCheck(queries, labels, "synthetic", conditions, tolerance=100.0)
    report = ingest(index, spool, progress=False, check=loose)
    assert report["check"]["published"] == current_version(index) == 2 and report["accepted"] == 3
    assert report["check"]["rounds"][0]["before"] == first["before"]  # the serving version's, as measured before
    # the command line: a check that could not run is refused before anything is staged
    spool3 = tmp_path / "spool3"
    for i in range(2):  # frames no version holds yet
        Spool(spool3).ensure().propose(png(synthetic_scene(9310 + i)), "PNG", (48, 64), "k", WHEN, "placeV", None, None)
    PublishCheck(queries, labels).validate()  # the default conditions, fog and snow among them, can be rendered
    with pytest.raises(CheckError, match=r"unknown condition 'dusk'"):
        ingest(index, spool3, progress=False, check=PublishCheck(queries, labels, conditions=("dusk",)))
    assert len(list(Spool(spool3).pending())) == 2 and current_version(index) == 2
    capsys.readouterr()
    argv = ["index", "ingest", "--index", str(index), "--spool", str(spool3), "--check-queries", str(queries)]
    assert app.cli.main(argv) == 2 and "needs both --check-queries and --check-labels" in capsys.readouterr().err
    argv += ["--check-labels", str(labels), "--check-label-map", "synthetic", "--check-conditions", "none,night",
             "--check-tolerance", "-100", "--check-rounds", "1"]  # fmt: skip
    assert app.cli.main(argv) == 0
    out = capsys.readouterr().out
    assert "harms the publish check and is held as version" in out and current_version(index) == 2, out


def test_the_check_blames_the_references_its_worse_off_frames_retrieved() -> None:
    """A batch reference is refused where the frames that retrieved it lost on average more than the tolerance
    under a harmed condition; one retrieved by frames that gained, or by none, is kept."""
    from app.evaluation.check import Figures, blamed, harmed

    before = Figures({"night": 50.0, "none": 80.0}, {"night": {"q1": 50.0, "q2": 60.0, "q3": 40.0},
                                                      "none": {"q1": 80.0, "q2": 80.0, "q3": 80.0}})  # fmt: skip
    after = Figures({"night": 45.0, "none": 80.2},
                    {"night": {"q1": 40.0, "q2": 61.0, "q3": 39.0}, "none": {"q1": 80.0, "q2": 80.5, "q3": 80.0}},
                    {"night": {"q1": ["ingest/a", "ingest/b", "old"], "q2": ["ingest/b", "ingest/c"],
                               "q3": ["ingest/d"]},
                     "none": {"q1": ["ingest/c"], "q2": [], "q3": []}})  # fmt: skip
    assert harmed(before, after, 0.5) == {"night": {"before": 50.0, "after": 45.0}}
    assert harmed(before, after, 5.0) == {}
    found = blamed(before, after, ["night"], {"ingest/a", "ingest/b", "ingest/c", "ingest/d"}, 0.5)
    # a: q1 alone (-10); b: q1 and q2 (-10, +1: -4.5); c: q2 (+1); d: q3 (-1)
    assert found == {"ingest/a": {"condition": "night", "mean_change": -10.0, "retrieved_by": 1},
                     "ingest/b": {"condition": "night", "mean_change": -4.5, "retrieved_by": 2},
                     "ingest/d": {"condition": "night", "mean_change": -1.0, "retrieved_by": 1}}  # fmt: skip
    assert set(blamed(before, after, ["night"], {"ingest/a", "ingest/b", "ingest/d"}, 2.0)) == {"ingest/a", "ingest/b"}
    assert "old" not in blamed(before, after, ["night"], {"ingest/a"}, 0.5)  # only the batch's references
