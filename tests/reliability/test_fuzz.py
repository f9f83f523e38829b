"""API fuzzing: schemathesis's own command, with every check it has, against a live `simplace serve`.

The document must describe what the service does: no 5xx, every answer as the schema says, schema-invalid
requests refused, and a schema-valid request refused only by a rule the document states (``x-refusals``:
the fuzzer expects those statuses there, and schemathesis_hooks.py checks the error code is the stated one)."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from index_builder.build import build_index
from tests.conftest import REPO
from tests.helpers import synthetic_scene, synthetic_torchscript, write_scenes
from tests.reliability.report import record
from tests.servers import KEY, Server

#: Examples per operation: small by default, larger in CI's long run (SIMPLACE_FUZZ_EXAMPLES).
EXAMPLES = int(os.environ.get("SIMPLACE_FUZZ_EXAMPLES", "30"))
#: The examples are drawn from a pinned seed, so that a run is repeatable; set SIMPLACE_FUZZ_SEED to explore
#: other draws, and keep a failing draw here as a regression case.
SEED = int(os.environ.get("SIMPLACE_FUZZ_SEED", "20261218"))
SCHEMATHESIS = Path(sys.executable).parent / "schemathesis"
#: What schemathesis expects of a schema-valid request by default (its POSITIVE_DATA_ACCEPTANCE_EXPECTED_STATUSES).
ACCEPTED = ["2xx", "3xx", "401", "403", "404", "409", "429", "5xx"]


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Server, str, str]]:
    root = tmp_path_factory.mktemp("fuzz")
    refs = write_scenes(root / "refs", 5, "placeA", 0)
    write_scenes(refs, 5, "placeB", 100)
    index = build_index(refs, root / "index", str(synthetic_torchscript(root / "net")), progress=False)
    server = Server(
        index,
        SIMPLACE_K="2",
        SIMPLACE_L="4",
        SIMPLACE_MIN_SIDE="16",
        SIMPLACE_MAX_QUEUE="64",
        SIMPLACE_API_KEYS=f"{KEY}:segment+ingest",
        SIMPLACE_INGEST_DIR=str(root / "spool"),
    )
    try:
        import io

        from PIL import Image

        buf = io.BytesIO()
        Image.fromarray(synthetic_scene(7)).save(buf, "PNG")
        answer = httpx.post(f"{server.url}/segment", content=buf.getvalue(), timeout=60,
                            headers={"Authorization": f"Bearer {KEY}", "Content-Type": "image/png"})  # fmt: skip
        assert answer.status_code == 200, answer.text
        proposed = httpx.post(f"{server.url}/references", content=buf.getvalue(), timeout=60,
                              params={"place": "placeZ", "captured_at": "2026-12-24T10:00:00Z"},
                              headers={"Authorization": f"Bearer {KEY}", "Content-Type": "image/png"})  # fmt: skip
        assert proposed.status_code == 202, proposed.text
        yield server, answer.json()["request_id"], proposed.json()["id"]
    finally:
        server.stop()


def _config(request_id: str, proposal_id: str) -> str:
    """schemathesis.toml for the run: per operation, the statuses its x-refusals state join those expected of
    a schema-valid request; a real request id, so the recent-request operations are tested past their 404."""
    doc = json.loads((REPO / "openapi.json").read_text())
    out = []
    for path, ops in doc["paths"].items():
        for method, op in ops.items():
            statuses = sorted({str(r["status"]) for r in op.get("x-refusals", [])})
            lines = [f'[[operations]]\ninclude-path = "{path}"\ninclude-method = "{method.upper()}"']
            if statuses:
                lines.append(f"checks.positive_data_acceptance.expected-statuses = {json.dumps(ACCEPTED + statuses)}")
            if "{request_id}" in path:
                lines.append(f'parameters = {{ request_id = "{request_id}" }}')
            if "{proposal_id}" in path:
                lines.append(f'parameters = {{ proposal_id = "{proposal_id}" }}')
            if len(lines) > 1:
                out.append("\n".join(lines))
    return "\n\n".join(out) + "\n"


def test_schemathesis_with_every_check_finds_no_failure(live: tuple[Server, str, str], tmp_path: Path) -> None:
    server, request_id, proposal_id = live
    config = tmp_path / "schemathesis.toml"
    config.write_text(_config(request_id, proposal_id))
    run = subprocess.run(
        [str(SCHEMATHESIS), "--config-file", str(config), "run", str(REPO / "openapi.json"), "--url", server.url,
         "--checks", "all", "-H", f"Authorization: Bearer {KEY}", "--max-examples", str(EXAMPLES),
         "--seed", str(SEED), "--workers", "1", "--no-color"],
        cwd=tmp_path, capture_output=True, text=True, timeout=900,
        env={**os.environ, "SCHEMATHESIS_HOOKS": "tests.reliability.schemathesis_hooks", "PYTHONPATH": str(REPO)},
    )  # fmt: skip
    assert run.returncode == 0, run.stdout[-6000:] + run.stderr[-2000:]
    generated = re.search(r"(\d+) generated", run.stdout)
    assert generated is not None and int(generated.group(1)) >= 10 * EXAMPLES // 3, run.stdout[-3000:]
    record("fuzzing", {"generated": int(generated.group(1)), "examples per operation": EXAMPLES, "seed": SEED,
                       "checks": "all, and refusals_are_documented"})  # fmt: skip


def test_the_two_refusals_the_fuzzer_found_are_stated_in_the_document() -> None:
    doc = json.loads((REPO / "openapi.json").read_text())
    neighbours = doc["paths"]["/neighbours"]["get"]
    assert {"status": 422, "code": "invalid_parameter"}.items() <= neighbours["x-refusals"][0].items()
    assert "exactly one of" in neighbours["description"]
    segment = doc["paths"]["/segment"]["post"]
    assert any(r["code"] == "too_small" and "MIN_SIDE" in r["rule"] for r in segment["x-refusals"])
    assert "MIN_SIDE (16) pixels" in segment["requestBody"]["description"]
