"""A corpus of bad and odd images, generated here: each gets its documented outcome, memory stays bounded,
and the next normal request succeeds."""

from __future__ import annotations

import io
import struct
import zlib
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient
from PIL import Image

from app.api import rle
from app.main import create_app
from app.settings import Settings
from index_builder.build import build_index
from tests.helpers import synthetic_scene, synthetic_torchscript, write_scenes
from tests.reliability.report import RESULTS, record

KEY = "bad-images"
AUTH = {"Authorization": f"Bearer {KEY}"}


def rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def encode(img: Image.Image, fmt: str, **kw: object) -> bytes:
    buf = io.BytesIO()
    img.save(buf, format=fmt, **kw)
    return buf.getvalue()


def png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def bomb_png(w: int = 60000, h: int = 60000) -> bytes:
    """A valid PNG header declaring w x h pixels, with a tiny (incomplete) data stream."""
    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + png_chunk(b"IHDR", ihdr)
        + png_chunk(b"IDAT", zlib.compress(b"\x00" * 64))
        + png_chunk(b"IEND", b"")
    )


def exif_rotated_jpeg() -> bytes:
    img = Image.fromarray(synthetic_scene(5, 60, 80))  # 80 wide, 60 high
    exif = Image.Exif()
    exif[0x0112] = 6  # orientation: rotate 90 degrees clockwise to display -> 60 wide, 80 high
    return encode(img, "JPEG", exif=exif.tobytes())


SCENE = Image.fromarray(synthetic_scene(9, 60, 80))
# name -> (body, content type, expected status, expected (H, W) of the mask for a 200)
CORPUS: dict[str, Callable[[], tuple[bytes, str, int, tuple[int, int] | None]]] = {
    "truncated JPEG": lambda: (encode(SCENE, "JPEG")[:300], "image/jpeg", 400, None),
    "truncated PNG": lambda: (encode(SCENE, "PNG")[:200], "image/png", 400, None),
    "zero bytes": lambda: (b"", "image/png", 400, None),
    "text sent as PNG": lambda: (b"hello, not an image", "image/png", 415, None),
    "wrong content type": lambda: (encode(SCENE, "PNG"), "text/plain", 415, None),
    "60000x60000 PNG (bomb)": lambda: (bomb_png(), "image/png", 413, None),
    "16-bit grayscale PNG": lambda: (
        encode(Image.fromarray((np.arange(4800).reshape(60, 80) * 13).astype(np.uint16)), "PNG"),
        "image/png",
        200,
        (60, 80),
    ),
    "palette PNG": lambda: (encode(SCENE.convert("P"), "PNG"), "image/png", 200, (60, 80)),
    "grayscale PNG": lambda: (encode(SCENE.convert("L"), "PNG"), "image/png", 200, (60, 80)),
    "RGBA PNG": lambda: (encode(SCENE.convert("RGBA"), "PNG"), "image/png", 200, (60, 80)),
    "CMYK JPEG": lambda: (encode(SCENE.convert("CMYK"), "JPEG"), "image/jpeg", 200, (60, 80)),
    "animated GIF": lambda: (
        encode(SCENE, "GIF", save_all=True, append_images=[SCENE.rotate(10)]),
        "image/png",
        415,
        None,
    ),
    "EXIF-rotated JPEG": lambda: (exif_rotated_jpeg(), "image/jpeg", 200, (80, 60)),
    "1x1 PNG": lambda: (encode(Image.new("RGB", (1, 1)), "PNG"), "image/png", 422, None),
    "16x4000 PNG (extreme aspect)": lambda: (
        encode(Image.new("RGB", (16, 4000), (90, 90, 90)), "PNG"),
        "image/png",
        200,
        (4000, 16),
    ),
    "4000x16 PNG (extreme aspect)": lambda: (
        encode(Image.new("RGB", (4000, 16), (90, 90, 90)), "PNG"),
        "image/png",
        200,
        (16, 4000),
    ),
    "4000x3000 JPEG (huge but legal)": lambda: (
        encode(Image.fromarray(synthetic_scene(3, 3000, 4000)), "JPEG"),
        "image/jpeg",
        200,
        (3000, 4000),
    ),
}


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    root = tmp_path_factory.mktemp("bad")
    refs = write_scenes(root / "refs", 5, "placeA", 0)
    write_scenes(refs, 5, "placeB", 100)
    index = build_index(refs, root / "index", str(synthetic_torchscript(root / "net")), "thumbnail", progress=False)
    with TestClient(create_app(Settings(index=index, api_keys=KEY, k=2, l=4))) as c:
        yield c


@pytest.mark.parametrize("name", list(CORPUS))
def test_bad_image_outcomes(name: str, client: TestClient) -> None:
    body, ctype, status, shape = CORPUS[name]()
    before = rss_mb()
    r = client.post("/segment", content=body, headers={**AUTH, "Content-Type": ctype})
    assert r.status_code == status, (name, r.status_code, r.text[:300])
    if status == 200:
        assert rle.decode(r.json()["mask"]).shape == shape
    else:
        err = r.json()["error"]
        assert err["code"] and err["message"] and err["request_id"]
    growth = rss_mb() - before
    # the largest case, a 12 Mpx JPEG, is decoded at 1/2 scale and analysed at WORK_PIXELS: +189 MB measured
    assert growth < 300, f"{name}: resident memory grew by {growth:.0f} MB"
    ok = client.post("/segment", content=encode(SCENE, "PNG"), headers={**AUTH, "Content-Type": "image/png"})
    assert ok.status_code == 200  # the next normal request succeeds
    outcomes = RESULTS.setdefault("bad images", {})
    outcomes[name] = f"{r.status_code} {r.json()['error']['code'] if status != 200 else 'ok'}; RSS +{growth:.0f} MB"
    record("bad images", outcomes)
