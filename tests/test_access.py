"""The gatekeeping rules on their own: API keys, admission to the pool, the body budget (app/api/access.py)."""

from __future__ import annotations

import hashlib

import pytest

from app.api.access import Admission, Keys
from app.api.errors import ApiError


def test_a_configured_key_gets_its_short_hash_as_id() -> None:
    keys = Keys(["alpha", "beta"])
    assert keys.key_id("alpha") == hashlib.sha256(b"alpha").hexdigest()[:16]
    assert keys.key_id("beta") == hashlib.sha256(b"beta").hexdigest()[:16]  # every key counts, not only the last
    assert keys.key_id("alpha") != keys.key_id("beta")


@pytest.mark.parametrize(
    ("token", "message", "challenge"),
    [
        (None, "send `Authorization: Bearer <API key>`", 'Bearer realm="simplace"'),
        ("", "send `Authorization: Bearer <API key>`", 'Bearer realm="simplace"'),
        ("gamma", "the API key is not valid", 'Bearer realm="simplace", error="invalid_token"'),
        ("alph", "the API key is not valid", 'Bearer realm="simplace", error="invalid_token"'),
    ],
)
def test_a_missing_or_unknown_key_is_a_401_with_a_challenge(token: str | None, message: str, challenge: str) -> None:
    with pytest.raises(ApiError) as e:
        Keys(["alpha", "beta"]).key_id(token)
    assert (e.value.status, e.value.code, str(e.value)) == (401, "unauthorized", message)
    assert e.value.headers == {"WWW-Authenticate": challenge}


def test_no_keys_configured_refuses_everyone_unless_auth_is_off() -> None:
    with pytest.raises(ApiError):
        Keys([]).key_id("anything")
    assert Keys([], required=False).key_id(None) == "anonymous"
    assert Keys(["alpha"], required=False).key_id("wrong") == "anonymous"


def test_admission_takes_slots_up_to_the_cap_then_429() -> None:
    seen: list[str] = []
    adm = Admission(slots=2, body_budget=100, retry_after_s=3, refused=seen.append)
    adm.check()
    adm.admit()
    adm.admit()
    assert adm.pending == 2
    for refuse in (adm.check, adm.admit):
        with pytest.raises(ApiError) as e:
            refuse()
        assert (e.value.status, e.value.code) == (429, "overloaded")
        assert str(e.value) == "2 requests are already in progress; retry after 3 s"
        assert e.value.headers == {"Retry-After": "3"}
    assert adm.pending == 2 and seen == ["overloaded", "overloaded"]  # a refusal takes nothing
    adm.release()
    assert adm.pending == 1
    adm.check()  # checking takes nothing either
    adm.admit()
    assert adm.pending == 2


def test_draining_refuses_with_503_before_counting_slots() -> None:
    seen: list[str] = []
    adm = Admission(slots=5, body_budget=100, retry_after_s=1, refused=seen.append)
    adm.draining = True
    for refuse in (adm.check, adm.admit):
        with pytest.raises(ApiError) as e:
            refuse()
        assert (e.value.status, e.value.code) == (503, "draining")
        assert str(e.value) == "the server is shutting down; retry on another replica"
        assert e.value.headers == {"Retry-After": "1"}
    assert adm.pending == 0 and seen == ["draining", "draining"]


def test_the_body_budget_holds_what_arrived_and_gives_it_back_once() -> None:
    seen: list[str] = []
    adm = Admission(slots=1, body_budget=100, retry_after_s=2, refused=seen.append)
    a, b = adm.hold_body(), adm.hold_body()
    assert adm.body_bytes == 0  # a hold starts empty: a stalled upload holds only what it sent
    a.grow(60)
    a.grow(40)  # the size received so far, not an increment: a smaller one changes nothing
    assert (a.bytes, adm.body_bytes) == (60, 60)
    b.grow(40)  # exactly the budget
    assert adm.body_bytes == 100
    with pytest.raises(ApiError) as e:
        b.grow(41)
    assert (e.value.status, e.value.code) == (429, "overloaded")
    assert str(e.value) == "the bodies being held already take 100 of 100 bytes; retry after 2 s"
    assert e.value.headers == {"Retry-After": "2"} and seen == ["buffered_bytes"]
    assert (b.bytes, adm.body_bytes) == (40, 100)
    a.close()
    a.close()  # twice gives back once
    assert adm.body_bytes == 40
    a.grow(10)  # a closed hold takes no more
    assert adm.body_bytes == 40
    b.grow(100)
    assert adm.body_bytes == 100
    b.close()
    assert adm.body_bytes == 0
