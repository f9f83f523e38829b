from __future__ import annotations

from collections.abc import Iterator

import pytest

from tests.reliability import report


@pytest.fixture(scope="session", autouse=True)
def _write_report() -> Iterator[None]:
    yield
    report.write()
