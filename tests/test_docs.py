"""The documentation's links: every relative link a reader can follow names a file, and a heading, that exist."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from tests.conftest import REPO

_LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")
_DOCS = sorted(
    p
    for pattern in ("README.md", "docs/*.md", "benchmarks/**/*.md", "research/**/*.md", "docker/**/*.md")
    for p in REPO.glob(pattern)
)


def _slug(heading: str) -> str:
    """A heading's anchor as GitHub writes it: lower case, punctuation dropped, spaces as hyphens."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def _anchors(md: Path) -> set[str]:
    out, fenced = set(), False
    for line in md.read_text().splitlines():
        if line.startswith("```"):
            fenced = not fenced
        elif not fenced and line.startswith("#"):
            out.add(_slug(line.lstrip("#")))
    return out


def test_the_slug_is_githubs() -> None:
    assert _slug(" Checking it on your camera's labelled frames") == "checking-it-on-your-cameras-labelled-frames"
    assert _slug("Versions: add, remove, roll back") == "versions-add-remove-roll-back"


@pytest.mark.parametrize("md", _DOCS, ids=lambda p: p.relative_to(REPO).as_posix())
def test_every_relative_link_resolves(md: Path) -> None:
    broken = []
    for target in _LINK.findall(md.read_text()):
        if re.match(r"[a-z]+:", target):  # http:, mailto: ...: not this checkout's to check
            continue
        path, _, anchor = target.partition("#")
        dest = (md.parent / path) if path else md
        if not dest.exists():
            broken.append(f"{target}: no such file")
        elif anchor and dest.suffix == ".md" and anchor not in _anchors(dest):
            broken.append(f"{target}: no such heading")
    assert not broken, broken
