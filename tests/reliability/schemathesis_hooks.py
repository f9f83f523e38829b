"""Schemathesis hooks for the live fuzzing run (tests/reliability/test_fuzz.py; SCHEMATHESIS_HOOKS names this).

One check of this project's own beside schemathesis's: a schema-valid request the service refuses must be
refused by a rule the document states (the operation's ``x-refusals``: status and error code), so that a
refusal nobody wrote down fails the run even where the status is one a fuzzer expects."""

from __future__ import annotations

import json
from typing import Any

import schemathesis

#: Answers to a well-formed request that say nothing against it: an unknown id, no key, a full queue, not ready.
NOT_THE_REQUESTS_FAULT = {401, 403, 404, 409, 429, 503}


def documented(operation: dict[str, Any]) -> set[tuple[int, str]]:
    return {(int(r["status"]), str(r["code"])) for r in operation.get("x-refusals", [])}


@schemathesis.check
def refusals_are_documented(ctx: Any, response: Any, case: Any) -> bool | None:
    meta = case.meta
    if meta is None or not meta.generation.mode.is_positive or not 400 <= response.status_code < 500:
        return None
    if response.status_code in NOT_THE_REQUESTS_FAULT:
        return None
    try:
        code = json.loads(response.content)["error"]["code"]
    except (ValueError, KeyError, TypeError):
        raise AssertionError(f"a {response.status_code} without the error shape: {response.content[:200]!r}") from None
    allowed = documented(case.operation.definition.raw)
    if (response.status_code, code) not in allowed:
        raise AssertionError(
            f"a schema-valid request was refused with {response.status_code} {code}, a refusal this operation's "
            f"x-refusals do not state (they state {sorted(allowed) or 'none'})"
        )
    return None
