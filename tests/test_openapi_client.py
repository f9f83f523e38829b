"""A client generated from the committed openapi.json (openapi-python-client) calls a real server and parses
every answer into its type: the schema is what a fleet's generated client will see."""

from __future__ import annotations

import importlib
import io
import shutil
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from PIL import Image

from index_builder.build import build_index
from tests.conftest import REPO
from tests.helpers import synthetic_scene, synthetic_torchscript, write_scenes
from tests.test_server import KEY, Server

GENERATOR = shutil.which("openapi-python-client") or str(Path(sys.executable).parent / "openapi-python-client")


@pytest.fixture(scope="module")
def generated(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    if not Path(GENERATOR).exists():
        pytest.skip("openapi-python-client (the dev extra) is not installed")
    root = tmp_path_factory.mktemp("client")
    run = subprocess.run(
        [GENERATOR, "generate", "--path", str(REPO / "openapi.json"), "--output-path", str(root / "simplace_client"),
         "--meta", "none"],
        capture_output=True, text=True, timeout=120, cwd=root,
    )  # fmt: skip
    assert (root / "simplace_client" / "client.py").is_file(), run.stdout + run.stderr
    sys.path.insert(0, str(root))
    try:
        yield importlib.import_module("simplace_client")
    finally:
        sys.path.remove(str(root))


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    root = tmp_path_factory.mktemp("client-srv")
    refs = write_scenes(root / "refs", 6, "placeA", 0)
    write_scenes(refs, 6, "placeB", 100)
    srv = Server(build_index(refs, root / "index", str(synthetic_torchscript(root / "net")), progress=False))
    yield srv
    srv.stop()


def _png() -> bytes:
    buf = io.BytesIO()
    Image.fromarray(synthetic_scene(31, 60, 80)).save(buf, format="PNG")
    return buf.getvalue()


def test_a_generated_client_segments_and_reads_every_answer(generated: Any, server: Server) -> None:
    segment = importlib.import_module("simplace_client.api.default.segment_segment_post")
    neighbours = importlib.import_module("simplace_client.api.default.neighbours_neighbours_get")
    version = importlib.import_module("simplace_client.api.default.version_version_get")
    models = importlib.import_module("simplace_client.models")
    types = importlib.import_module("simplace_client.types")
    client = generated.AuthenticatedClient(base_url=server.url, token=KEY)
    # the raw body as application/octet-stream, as such clients send bytes
    body = types.File(payload=io.BytesIO(_png()), file_name="q.png", mime_type="application/octet-stream")
    raw = segment.sync_detailed(client=client, body=body, place="placeA")
    assert raw.status_code == 200, raw.content[:300]
    answer = raw.parsed
    assert isinstance(answer, models.SegmentResponse)
    assert (answer.image.width, answer.image.height) == (80, 60) and answer.k == 3 and answer.l == 6
    # the multipart form, the other body the schema offers
    form = models.SegmentSegmentPostFilesBody(image=types.File(payload=io.BytesIO(_png()), file_name="q.png",
                                                               mime_type="image/png"))  # fmt: skip
    assert segment.sync_detailed(client=client, body=form).status_code == 200
    near = neighbours.sync(client=client, request_id=answer.request_id)
    assert isinstance(near, models.NeighboursResponse) and len(near.neighbours) == 6
    assert isinstance(version.sync(client=client), models.VersionResponse)
    # without the key: a 401 parsed as the API's error
    anonymous = generated.Client(base_url=server.url)
    refused = version.sync_detailed(client=anonymous)
    assert refused.status_code == 401 and isinstance(refused.parsed, models.ErrorResponse)
    assert refused.parsed.error.code == "unauthorized"
