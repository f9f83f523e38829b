"""A command's exit status and output are the truth: every command ends cleanly on a frame size it has never
run (no abort at exit while an export for that size is still running), says nothing but progress and its own
messages, refuses bad inputs with the documented status, and `segment --index` writes the service's answer."""

from __future__ import annotations

import io
import json
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient
from PIL import Image

import app.cli
from app.errors import EXIT_SOME_REFUSED
from app.main import create_app
from app.settings import Settings
from index_builder.build import build_index
from tests.conftest import REPO, needs_assets
from tests.helpers import synthetic_scene, synthetic_torchscript, write_scenes
from tests.servers import KEY, Server

#: What a command may print on stderr: its progress lines, and its own messages.
PROGRESS = re.compile(r"^[\w ,.()'-]+: \d+/\d+ \w+ \(\d+\.\d %\)")
OWN = ("simplace: ", "warning: ", "skipped ", "took over the writer lock", "pruned versions",
       "the geometry calibration", "version ", "waiting up to")  # fmt: skip


def foreign_lines(stderr: str) -> list[str]:
    """The stderr lines that are neither progress nor the product's own messages."""
    lines = [seg.strip() for line in stderr.splitlines() for seg in line.split("\r")]
    return [ln for ln in lines if ln and not PROGRESS.match(ln) and not ln.startswith(OWN)]


def run(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "app.cli", *args], cwd=REPO, capture_output=True, text=True,
                          env={**os.environ, **(env or {})}, timeout=600)  # fmt: skip


def resized(frames: list[Path], out: Path, size: tuple[int, int], labels: Path | None = None) -> Path:
    """The frames at ``size`` (W, H), a size no command has run before (labels resized alike, nearest)."""
    out.mkdir(parents=True, exist_ok=True)
    for f in frames:
        Image.open(f).convert("RGB").resize(size, Image.Resampling.BILINEAR).save(out / f.name)
        if labels is not None:
            (labels / f.name).parent.mkdir(parents=True, exist_ok=True)
            lab = Image.open(f.parent.with_name(f.parent.name + "annot") / f.name)
            lab.resize(size, Image.Resampling.NEAREST).save(labels / f.name)
    return out


@pytest.fixture(scope="module")
def wide(camvid: Path, weights_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Frames of a size the commands never ran, and one export cache for the module's runs."""
    root = tmp_path_factory.mktemp("exit")
    refs = resized(sorted((camvid / "train").glob("0006R0_*.png"))[:6], root / "refs", (1100, 332))
    resized(sorted((camvid / "train").glob("0016E5_*.png"))[:6], refs, (1100, 332))
    return {"root": root, "refs": refs, "exports": root / "exports", "weights": weights_dir}


def _env(wide: dict[str, Path]) -> dict[str, str]:
    return {"SIMPLACE_EXPORT_DIR": str(wide["exports"]), "SIMPLACE_WEIGHTS_DIR": str(wide["weights"])}


# the service first: its start exports the references' input shape, which the commands then find cached
@needs_assets
def test_serve_stopped_by_sigterm_during_an_export_exits_0(wide: dict[str, Path], camvid: Path) -> None:
    index = build_index(wide["refs"], wide["root"] / "served", "espnetv2-s0.5-cityscapes", weights_dir=wide["weights"],
                        progress=False)  # fmt: skip
    before = len(list(wide["exports"].glob("*.onnx"))) if wide["exports"].is_dir() else 0
    server = Server(index, **_env(wide))
    try:
        buf = io.BytesIO()
        Image.open(sorted((camvid / "test").glob("Seq05VD_*.png"))[0]).resize((960, 540)).save(buf, "PNG")
        for _ in range(3):  # the third of a new size starts its export in the background
            r = httpx.post(f"{server.url}/segment", content=buf.getvalue(), timeout=120,
                           headers={"Authorization": f"Bearer {KEY}", "Content-Type": "image/png"})  # fmt: skip
            assert r.status_code == 200, r.text
        server.proc.send_signal(signal.SIGTERM)
        assert server.proc.wait(timeout=180) == 0
    finally:
        log = server.stop()
    assert re.search(r"finishing the runtime's export for input \d+x\d+", log), log[-3000:]
    assert "terminate called" not in log and "Traceback" not in log
    assert len(list(wide["exports"].glob("*.onnx"))) > before  # finished and kept for the next start


@needs_assets
def test_every_command_ends_cleanly_on_frame_sizes_it_never_ran(wide: dict[str, Path], camvid: Path) -> None:
    root, env = wide["root"], _env(wide)
    index = root / "index"
    done = run("index", "build", "--images", str(wide["refs"]), "--segmenter", "espnetv2-s0.5-cityscapes", "--out",
               str(index), env=env)  # fmt: skip
    assert done.returncode == 0 and foreign_lines(done.stderr) == [], done.stderr
    new = resized(sorted((camvid / "val").glob("0016E5_*.png"))[:3], root / "new", (1100, 332))
    done = run("index", "add", "--index", str(index), "--images", str(new), "--prefix", "val/", env=env)
    assert done.returncode == 0 and foreign_lines(done.stderr) == [], done.stderr
    frames = resized(sorted((camvid / "test").glob("Seq05VD_*.png"))[:20], root / "cam", (1180, 356))
    done = run("index", "calibrate", "--index", str(index), "--images", str(frames), env=env)
    assert done.returncode == 0 and foreign_lines(done.stderr) == [], done.stderr
    queries = resized(sorted((camvid / "train").glob("0001TP_*.png"))[:3], root / "q", (1000, 302),
                      labels=root / "qlabels")  # fmt: skip
    done = run("evaluate", "--index", str(index), "--queries", str(queries), "--labels", str(root / "qlabels"),
               "--methods", "base,prior+query", "--k", "3", "--l", "6", "--no-figures", "--out", str(root / "eval"),
               env=env)  # fmt: skip
    assert done.returncode == 0 and foreign_lines(done.stderr) == [], done.stderr
    # segment exports the network for a new input shape in the background once it has run it three times: the
    # command must wait for that export, not abort under it (status 134), and the exporter must be quiet
    frames = resized(sorted((camvid / "test").glob("Seq05VD_*.png"))[:4], root / "s1600", (1600, 400))
    done = run("segment", str(frames), "--index", str(index), "-o", str(root / "out"), "--k", "3", "--l", "6", env=env)
    assert done.returncode == 0, done.stderr
    assert foreign_lines(done.stderr) == [], done.stderr
    assert re.search(r"finishing the runtime's export for input \d+x\d+", done.stderr), done.stderr
    assert len((root / "out" / "answers.jsonl").read_text().splitlines()) == 4
    assert any("352x1408" in p.name for p in wide["exports"].glob("*.onnx"))  # the new input shape's, kept


def test_refused_inputs_give_the_documented_status_and_the_rest_is_written(tmp_path: Path) -> None:
    net = synthetic_torchscript(tmp_path / "net")
    imgs = write_scenes(tmp_path / "in", 3, "placeA", 0)
    (imgs / "broken.png").write_bytes(b"\x89PNG\r\n\x1a\n broken")
    (imgs / "notes.png").write_text("not an image")
    done = run("segment", str(imgs), "--segmenter", str(net), "-o", str(tmp_path / "out"))
    assert done.returncode == EXIT_SOME_REFUSED == 3, done.stderr
    assert "2 of 5 inputs were refused" in done.stderr and len(list((tmp_path / "out").glob("placeA_*.png"))) == 3
    write_scenes(imgs, 3, "placeB", 50)
    done = run("index", "build", "--images", str(imgs), "--segmenter", str(net), "--out", str(tmp_path / "idx"))
    assert done.returncode == 3 and "2 of 8 images were refused" in done.stderr, done.stderr
    more = write_scenes(tmp_path / "more", 2, "placeC", 90)
    (more / "cut.png").write_bytes((more / "placeC_0000.png").read_bytes()[:100])
    done = run("index", "add", "--index", str(tmp_path / "idx"), "--images", str(more))
    assert done.returncode == 3 and "1 of 3 new images were refused" in done.stderr, done.stderr
    assert foreign_lines(done.stderr) == []
    done = run(
        "index", "add", "--index", str(tmp_path / "idx"), "--images", str(write_scenes(tmp_path / "ok", 2, "pD"))
    )
    assert done.returncode == 0, done.stderr


def test_the_answers_json_lines_are_the_services_answers(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    net = synthetic_torchscript(tmp_path / "net")
    refs = write_scenes(tmp_path / "refs", 12, "placeA", 0)
    write_scenes(refs, 12, "placeB", 100)
    index = build_index(refs, tmp_path / "index", str(net), progress=False)
    queries = tmp_path / "q"
    queries.mkdir()
    for seed in (500, 501):
        img = synthetic_scene(seed).copy()
        img[: img.shape[0] // 2] //= 4  # darker: the default may fuse
        Image.fromarray(img).save(queries / f"q{seed}.png")
    assert app.cli.main(["segment", str(queries), "--index", str(index), "-o", str(tmp_path / "out"), "--overlay"]) == 0
    lines = [json.loads(x) for x in (tmp_path / "out" / "answers.jsonl").read_text().splitlines()]
    client = TestClient(create_app(Settings(index=index, auth="off")))
    with client:
        for line in lines:
            body = Path(line["file"]).read_bytes()
            served = client.post("/segment", content=body, headers={"Content-Type": "image/png"}).json()
            for gone in ("request_id", "mask", "debug_url", "timings_ms"):
                served.pop(gone)
            assert served["method"] == "prior+query"
            assert {k: v for k, v in line.items() if k not in ("file", "road_fraction")} == served
            mask = np.asarray(Image.open(tmp_path / "out" / f"{Path(line['file']).stem}.png")) == 255
            assert round(float(mask.mean()), 6) == line["road_fraction"]
    assert (tmp_path / "out" / "q500_overlay.png").is_file()
    assert all(set(line) >= {"omega", "gain", "evidence", "neighbours", "reference_domain", "index"} for line in lines)
