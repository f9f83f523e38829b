"""API fuzzing: schemathesis over the committed openapi.json against the app (ASGI).

No 5xx, and every answer matches the schema."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import schemathesis
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, seed, settings
from schemathesis.specs.openapi.checks import positive_data_acceptance

from app.main import create_app
from app.settings import Settings
from index_builder.build import build_index
from tests.conftest import REPO
from tests.helpers import synthetic_torchscript, write_scenes
from tests.reliability.report import record

KEY = "fuzz-key"
#: Examples per operation: small by default, larger in CI's long run (SIMPLACE_FUZZ_EXAMPLES).
EXAMPLES = int(os.environ.get("SIMPLACE_FUZZ_EXAMPLES", "30"))
#: The examples are drawn from a pinned seed, so that a run is repeatable (one unexplained failure in about
#: 20 runs was reported and not reproduced in 16 more, 4 of them at CI's 100 examples); set
#: SIMPLACE_FUZZ_SEED to explore other draws, and keep a failing draw here as a regression case.
SEED = int(os.environ.get("SIMPLACE_FUZZ_SEED", "20261218"))

_scratch = tempfile.TemporaryDirectory(prefix="simplace-fuzz-")  # removed when the process exits
_root = Path(_scratch.name)
_refs = write_scenes(_root / "refs", 5, "placeA", 0)
write_scenes(_refs, 5, "placeB", 100)
_index = build_index(_refs, _root / "index", str(synthetic_torchscript(_root / "net")), "thumbnail", progress=False)
APP = create_app(Settings(index=_index, api_keys=KEY, k=2, l=4, min_side=4, max_queue=64))
_client = TestClient(APP).__enter__()  # runs the lifespan once: the engine is loaded for every call

schema = schemathesis.openapi.from_dict(json.loads((REPO / "openapi.json").read_text()))
schema.app = APP
seen: dict[str, int] = {}


@schema.parametrize()
@seed(SEED)
@settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=list(HealthCheck))
def test_api_never_fails_and_matches_its_schema(case: schemathesis.Case) -> None:
    # Schema-valid requests may still be refused on purpose (k >= l, a 1x1 image, random bytes as a PNG):
    # those answer 4xx with the error shape, which the other checks verify; so that check is off.
    response = case.call_and_validate(
        headers={"Authorization": f"Bearer {KEY}"}, app=APP, excluded_checks=[positive_data_acceptance]
    )
    key = f"{case.method} {case.path} -> {response.status_code}"
    seen[key] = seen.get(key, 0) + 1
    assert response.status_code < 500
    record("fuzzing", seen)
