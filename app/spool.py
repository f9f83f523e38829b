"""The ingestion spool: frames a fleet proposes as references, kept durably until the batch writer decides.

A folder (SIMPLACE_INGEST_DIR) that every replica writing proposals and the one writer reading them share::

    proposals/<id>.json   what was proposed: id, received, key id, place or GPS, capture time, camera, the
                          image's file name, sha256, size
    proposals/<id>.<ext>  the image's bytes as they were sent
    verdicts/<id>.json    the gate's decision: accepted (then the index version it went into) or refused (the
                          reason, one of REASONS, and what was measured)
    counts.json           every verdict so far by outcome and reason (the service's /metrics reads it)

A proposal is acknowledged only once its image and its record are on disk (each written under a temporary
name, flushed and fsynced, renamed, and the folder fsynced): a crash loses nothing that was acknowledged. The
record is written last, so a proposal is never listed without its image. This module knows nothing of HTTP or
of the network that judges a proposal.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import os
import secrets
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from app.errors import UserError

PROPOSALS = "proposals"
VERDICTS = "verdicts"
COUNTS = "counts.json"
#: Why the gate refuses a proposal (counted by reason; docs/INDEXES.md, "From the fleet's traffic").
REASONS = ("unreadable", "geometry", "sun_down", "network_fails", "conditions", "duplicate", "batch_harms")
EXTENSIONS = {"PNG": "png", "JPEG": "jpg"}


class SpoolError(UserError):
    code = "spool_error"


@dataclass(frozen=True)
class Proposal:
    id: str
    received: str
    key_id: str
    captured_at: str
    image: str
    sha256: str
    height: int
    width: int
    place: str | None = None
    lat: float | None = None
    lon: float | None = None
    camera: str | None = None


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_durably(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
    with tmp.open("wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    tmp.replace(path)


class Spool:
    def __init__(self, root: Path | str) -> None:
        self.root = Path(root)
        self.proposals = self.root / PROPOSALS
        self.verdicts = self.root / VERDICTS

    def ensure(self) -> Spool:
        for d in (self.proposals, self.verdicts):
            d.mkdir(parents=True, exist_ok=True)
        return self

    # -- proposing (the service)
    def propose(self, data: bytes, image_format: str, size: tuple[int, int], key_id: str, captured_at: str,
                place: str | None, gps: tuple[float, float] | None, camera: str | None) -> Proposal:  # fmt: skip
        """Keep one proposal durably; returns it once it is on disk."""
        pid = secrets.token_urlsafe(12)
        image = f"{pid}.{EXTENSIONS.get(image_format, 'img')}"
        p = Proposal(
            id=pid,
            received=_dt.datetime.now(_dt.UTC).isoformat(timespec="milliseconds"),
            key_id=key_id,
            captured_at=captured_at,
            image=image,
            sha256=hashlib.sha256(data).hexdigest(),
            height=size[0],
            width=size[1],
            place=place,
            lat=None if gps is None else gps[0],
            lon=None if gps is None else gps[1],
            camera=camera,
        )
        _write_durably(self.proposals / image, data)
        _write_durably(self.proposals / f"{pid}.json", json.dumps(asdict(p)).encode())  # last: now it is listed
        _fsync_dir(self.proposals)
        return p

    # -- reading
    def proposal(self, pid: str) -> Proposal | None:
        if not _safe(pid):
            return None
        try:
            return Proposal(**json.loads((self.proposals / f"{pid}.json").read_text()))
        except (OSError, json.JSONDecodeError, TypeError):
            return None

    def verdict(self, pid: str) -> dict[str, Any] | None:
        if not _safe(pid):
            return None
        try:
            return dict(json.loads((self.verdicts / f"{pid}.json").read_text()))
        except (OSError, json.JSONDecodeError):
            return None

    def image_path(self, p: Proposal) -> Path:
        return self.proposals / p.image

    def pending(self) -> Iterator[Proposal]:
        """Proposals without a verdict, oldest first (by the time they were received)."""
        if not self.proposals.is_dir():
            return
        decided = {f.stem for f in self.verdicts.glob("*.json")} if self.verdicts.is_dir() else set()
        found = []
        for f in self.proposals.glob("*.json"):
            if f.stem in decided or f.name.startswith("."):
                continue
            p = self.proposal(f.stem)
            if p is not None:
                found.append(p)
        yield from sorted(found, key=lambda p: (p.received, p.id))

    def counts(self) -> dict[str, Any]:
        try:
            return dict(json.loads((self.root / COUNTS).read_text()))
        except (OSError, json.JSONDecodeError):
            return {"accepted": 0, "refused": {}}

    # -- deciding (the batch writer, under the index's writer lock)
    def decide(self, verdicts: dict[str, dict[str, Any]]) -> None:
        """Record a batch's verdicts, then their counts (a crash between the two is recounted from the verdicts:
        ``recount``)."""
        self.ensure()
        for pid, v in verdicts.items():
            _write_durably(self.verdicts / f"{pid}.json", json.dumps(v).encode())
        _fsync_dir(self.verdicts)
        self.recount()

    def recount(self) -> dict[str, Any]:
        counts: dict[str, Any] = {"accepted": 0, "refused": {r: 0 for r in REASONS}}
        for f in self.verdicts.glob("*.json"):
            try:
                v = json.loads(f.read_text())
            except (OSError, json.JSONDecodeError):
                continue
            if v.get("status") == "accepted":
                counts["accepted"] += 1
            else:
                reason = str(v.get("reason"))
                counts["refused"][reason] = counts["refused"].get(reason, 0) + 1
        _write_durably(self.root / COUNTS, json.dumps(counts).encode())
        return counts


def _safe(pid: str) -> bool:
    """A proposal id as ``propose`` makes them (URL-safe base64): never a path."""
    return 0 < len(pid) <= 64 and all(c.isalnum() or c in "-_" for c in pid)
