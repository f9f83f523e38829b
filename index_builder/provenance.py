"""``simplace index verify --deep``: recompute a sample of rows from their images and compare them.

A checksum proves that a file is what the manifest says; it cannot prove that a row is what its image gives
(a version published from rows another writer had put there passes it). Every reference records the sha256
of its image and where it was read (``Reference.sha256``, ``Reference.source``): this runs the index's own
network and descriptor on a sample of those images again, as the build did, and reports each row that does
not match its image, and whose image it does match where that is another sampled reference's.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from app import imaging
from app.models.descriptors import get_descriptor
from app.models.registry import get_segmenter
from app.progress import Progress
from app.store.format import Reference, verify_files
from app.store.reader import ReferenceIndex
from index_builder.grow import check_networks, plan_like
from index_builder.rows import process_batch

#: References recomputed by default (each runs the network once); 0 recomputes every one.
DEFAULT_SAMPLE = 64
#: The most a recomputed row may differ from the stored one and still be its image's, per array. The rows
#: are stored in float16 (logits) and recomputed one image at a time where the build ran batches: on
#: ESPNetv2 s0.5 and ESPNet CamVid the largest difference was 0.016 on logits (float16's step), under 1e-5 on
#: descriptors and coverage (``index verify --deep --json``: ``largest_difference``); tests/test_provenance.py
#: holds them under a tenth of these and a swap of two neighbouring frames over ten times them. Thumbnails
#: are computed without a network: exactly equal.
TOLERANCE = {"logits": 0.25, "descriptors": 2e-3, "coverage": 5e-3, "confidence": 2e-3, "thumbnails": 0.0}
ROW_ARRAYS = tuple(TOLERANCE)


@dataclass
class DeepReport:
    """What a deep verification found, by reference."""

    sampled: int = 0
    matched: int = 0
    #: rows that differ from their own image beyond the tolerance: name -> {array: largest difference}
    mismatched: dict[str, dict[str, float]] = field(default_factory=dict)
    #: for a mismatched row, the sampled reference whose image it does match
    holds_row_of: dict[str, str] = field(default_factory=dict)
    #: images whose bytes are no longer those indexed (their sha256 differs from the recorded one)
    changed: list[str] = field(default_factory=list)
    #: images not found where they were read (nor under --images)
    unreachable: list[str] = field(default_factory=list)
    #: references with no recorded sha256 (an index written before provenance): recomputed all the same
    unrecorded: int = 0
    #: the largest difference of each array over the rows that matched (how far inside the tolerance)
    largest: dict[str, float] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return not self.mismatched and not self.changed and self.matched > 0

    def problems(self) -> list[str]:
        out = []
        for name, diff in self.mismatched.items():
            worst = ", ".join(f"{a} by up to {v:.3g}" for a, v in diff.items())
            other = f"; it is the row of {self.holds_row_of[name]}" if name in self.holds_row_of else ""
            out.append(f"{name}: its row does not match its image ({worst}){other}")
        out += [f"{name}: the image is not the one indexed (its sha256 differs)" for name in self.changed]
        if self.matched == 0 and not self.mismatched:
            out.append(f"no sampled row could be recomputed ({len(self.unreachable)} images not reachable)")
        return out

    def summary(self) -> dict[str, Any]:
        return {
            "sampled": self.sampled,
            "matched": self.matched,
            "mismatched": self.mismatched,
            "holds_row_of": self.holds_row_of,
            "changed": self.changed,
            "unreachable": self.unreachable,
            "unrecorded": self.unrecorded,
            "largest_difference": self.largest,
            "tolerance": TOLERANCE,
        }


def _locate(ref: Reference, images: Path | None) -> Path | None:
    candidates = [images / ref.name, images / Path(ref.name).name] if images is not None else []
    if ref.source:
        candidates.append(Path(ref.source))
    return next((p for p in candidates if p.is_file()), None)


def deep_verify(
    index: Path,
    sample: int = DEFAULT_SAMPLE,
    seed: int = 0,
    images: Path | None = None,
    weights_dir: Path | None = None,
    threads: int | None = None,
    batch_size: int = 8,
    progress: bool = True,
) -> DeepReport:
    """Recompute ``sample`` rows (0: all) of ``index``'s current version from their images and compare them.

    ``images``: a folder to look for the images in (by their names in the index) before where they were read.
    """
    idx = ReferenceIndex(index)  # the checksums first: a damaged file is reported by them
    settings = idx.manifest["build_settings"]
    seg = get_segmenter(str(settings["segmenter"]), weights_dir, threads, settings.get("input_short_side"))
    desc = get_descriptor(str(settings["descriptor"]), seg)
    check_networks(idx, seg, desc)
    plan = plan_like(idx, list(idx.references), None)
    n = len(idx)
    k = n if sample <= 0 else min(sample, n)
    ids = np.sort(np.random.default_rng(seed).choice(n, size=k, replace=False))
    report = DeepReport(sampled=k)
    found: list[tuple[Reference, NDArray[np.uint8]]] = []
    for i in ids:
        ref = idx.references[int(i)]
        path = _locate(ref, images)
        if path is None:
            report.unreachable.append(ref.name)
            continue
        data = path.read_bytes()
        if ref.sha256 is None:
            report.unrecorded += 1
        elif hashlib.sha256(data).hexdigest() != ref.sha256:
            report.changed.append(ref.name)
            continue
        found.append((ref, imaging.decode(data)))
    stored = {a: _rows(idx, a) for a in ROW_ARRAYS}
    fresh: dict[str, dict[str, NDArray[Any]]] = {}
    bar = Progress(len(found), "recomputing rows", unit="img", enabled=progress)
    for start in range(0, len(found), batch_size):
        batch = found[start : start + batch_size]
        rows = process_batch([img for _, img in batch], seg, desc, plan)
        for j, (ref, _) in enumerate(batch):
            fresh[ref.name] = {a: rows[a][j] for a in ROW_ARRAYS if a in rows}
        bar.update(len(batch))
    bar.close()
    by_name = {r.name: r.id for r in idx.references}
    for name, row in fresh.items():
        here = _stored(stored, by_name[name])
        diff = _differences(row, here)
        if not diff:
            for a, v in _differences(row, here, every=True).items():
                report.largest[a] = max(report.largest.get(a, 0.0), v)
            report.matched += 1
            continue
        report.mismatched[name] = diff
        owner = next((o for o, other in fresh.items() if o != name and not _differences(other, here)), None)
        if owner is not None:
            report.holds_row_of[name] = owner
    return report


def _rows(idx: ReferenceIndex, name: str) -> NDArray[Any] | None:
    if name == "confidence":
        return idx.reference_null[2]  # the references' own (a camera calibration's are the frames')
    return getattr(idx, name)  # None: thumbnails of an index built without them


def _stored(stored: dict[str, NDArray[Any] | None], i: int) -> dict[str, NDArray[Any]]:
    return {a: s[i] for a, s in stored.items() if s is not None}


def _differences(
    fresh: dict[str, NDArray[Any]], stored: dict[str, NDArray[Any]], every: bool = False
) -> dict[str, float]:
    """{array: largest absolute difference} for each array beyond its tolerance (empty: the row matches);
    ``every``: for each array, beyond its tolerance or not."""
    out = {}
    for a, want in stored.items():
        if a not in fresh:
            continue
        got = np.asarray(fresh[a], dtype=np.float64)
        diff = float(np.max(np.abs(got - np.asarray(want, dtype=np.float64)))) if got.size else 0.0
        if every or diff > TOLERANCE[a]:
            out[a] = round(diff, 6)
    return out


# ----------------------------------------------------------------------------- CLI


def main(args: argparse.Namespace) -> int:
    """``simplace index verify``: the checksums and shapes, then with ``--deep`` the rows from their images."""
    problems = verify_files(args.index)
    if problems:
        for p in problems:
            print(f"FAIL {args.index}/{p}", file=sys.stderr)
        return 1
    print(f"OK {args.index}: every checksum and shape matches the manifest")
    return _verify_deep(args) if args.deep else 0


def _verify_deep(args: argparse.Namespace) -> int:
    """``verify --deep``: 0 where every sampled row that could be recomputed is its image's, else 1."""
    report = deep_verify(args.index, args.sample, args.seed, args.images, args.weights_dir, args.threads)
    if args.json:
        print(json.dumps({"ok": report.ok, **report.summary()}, indent=2))
    for problem in report.problems():
        print(f"FAIL {args.index}: {problem}", file=sys.stderr)
    if report.unreachable:
        print(f"{len(report.unreachable)} of {report.sampled} sampled images were not reachable (first: "
              f"{report.unreachable[0]}): give --images FOLDER where they are", file=sys.stderr)  # fmt: skip
    if report.unrecorded:
        print(f"{report.unrecorded} references record no sha256 (indexed before provenance was kept): their rows "
              "were checked against the images found, whose bytes cannot be confirmed", file=sys.stderr)  # fmt: skip
    if not report.ok:
        return 1
    if not args.json:
        print(f"OK {args.index}: {report.matched} of {report.sampled} sampled rows recomputed from their images match")
    return 0
