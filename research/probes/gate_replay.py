"""Replay a finished ingestion protocol run's verdicts with another frame test (TABLE.md, "The sixth gate").

    python -m research.probes.gate_replay --work /tmp/simplace-ingest-gate4 [--out gate-replay.json]

Every verdict that reached the network's tests records their p-values, and those its frame test reached the
nine frame statistics. The replay keeps the recorded duplicate verdicts and decides again: the network's tests
at the variant's level, and the frame tests from the statistics (computed again from the spool's copy of a frame
the run refused before its frame test) against the judge's null (the seed's reference thumbnails through the
band's window, as the run judged both batches). Variants: ``mahalanobis`` (the run's own three tests: a check
that the replay reproduces the run), ``max`` (the frame test by ``photometry.fit_max_null``, the largest
standardised deviation in any one statistic) and ``both`` (the two frame tests and the network's two, each at
alpha / 4). Prints and writes, per kind of frame, what each accepts. A frame the run refused before its
duplicate test ran and a variant passes is counted apart (``accepted_unchecked``).
"""

from __future__ import annotations

import argparse
import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np

from app import imaging
from app.core.geometry import aspect_window
from app.core.photometry import STATISTICS, MaxDeviationNull, PhotometryNull, fit_max_null, fit_null, frame_statistics
from app.imaging import thumbnail
from app.spool import Spool
from app.store.reader import ReferenceIndex
from benchmarks.accuracy.ingest_protocol import BAND, DRIVES, proposals

#: Each variant's frame tests; the gate takes the network's two and these at alpha / (2 + their number).
VARIANTS: dict[str, tuple[str, ...]] = {
    "mahalanobis": ("mahalanobis",),
    "max": ("max",),
    "both": ("mahalanobis", "max"),
}


def null_statistics(seed: Path) -> np.ndarray:
    """The seed's reference thumbnails' statistics through the band's window (the run's frame-test null)."""
    idx = ReferenceIndex(seed, verify=False)
    thumbs = idx.thumbnails
    if thumbs is None or idx.camera_thumbnails() is not None:
        raise SystemExit(f"{seed}: the replay needs a seed judging by its references' thumbnails")
    rows, cols = aspect_window((int(thumbs.shape[1]), int(thumbs.shape[2])), idx.reference_aspect, BAND)
    return np.stack([frame_statistics(np.asarray(t[rows, cols])) for t in thumbs])


def kinds(work: Path) -> dict[str, str]:
    """A proposal's sha256 -> its kind (clear, or its condition), by rendering the protocol's proposals again;
    kept in <work>/proposal-kinds.json (the rendering takes minutes)."""
    cache = work / "proposal-kinds.json"
    if cache.is_file():
        return dict(json.loads(cache.read_text()))
    found = {hashlib.sha256(body).hexdigest(): kind for d in DRIVES for kind, _, body in proposals(work / "data", d)}
    cache.write_text(json.dumps(found))
    return found


def replay(work: Path) -> dict[str, Any]:
    spool = Spool(work / "spool")
    kind_of = kinds(work)
    seed = ReferenceIndex(work / "seed", verify=False)
    ref = null_statistics(work / "seed")
    nulls: dict[str, PhotometryNull | MaxDeviationNull] = {"mahalanobis": fit_null(ref), "max": fit_max_null(ref)}
    assert seed.thumbnails is not None
    window = aspect_window((int(seed.thumbnails.shape[1]), int(seed.thumbnails.shape[2])), seed.reference_aspect, BAND)
    shape = (window[0].stop - window[0].start, window[1].stop - window[1].start)
    counts: dict[str, dict[str, dict[str, int]]] = {"run": {}, **{v: {} for v in VARIANTS}}
    mismatched = replayed = measured = 0
    for f in sorted(spool.proposals.glob("*.json")):
        p, v = spool.proposal(f.stem), spool.verdict(f.stem)
        if p is None or v is None:
            continue
        kind = kind_of.get(p.sha256, "unknown")
        recorded = "accepted" if v["status"] == "accepted" else str(v["reason"])
        _count(counts["run"], kind, recorded)
        d = v.get("details", {})
        if "p_coverage" not in d or d.get("tests", "separate") != "separate":  # decided before the tests: unchanged
            for name in VARIANTS:
                _count(counts[name], kind, recorded)
            continue
        replayed += 1
        alpha = float(d["level"]) * 3  # the run's three tests at alpha / 3
        p_net = min(float(d["p_coverage"]), float(d["p_confidence"]))
        stats: np.ndarray | None = np.array([d["frame"][s] for s in STATISTICS]) if "frame" in d else None
        for name, frame_tests in VARIANTS.items():
            level = alpha / (2 + len(frame_tests))
            if p_net < level:
                _count(counts[name], kind, "network_fails")
                continue
            if stats is None:  # refused by the network's tests before its frame test ran: measure it now
                img = imaging.decode(spool.image_path(p).read_bytes())
                stats, measured = frame_statistics(thumbnail(img, shape)), measured + 1
            p_frames = [nulls[t].p_value(stats) for t in frame_tests]
            if name == "mahalanobis" and "p_frame" in d and (p_frames[0] < level) != (float(d["p_frame"]) < level):
                mismatched += 1
            if min(p_frames) < level:
                out = "conditions"
            elif recorded in ("accepted", "duplicate"):
                out = recorded
            else:  # the run refused it before its duplicate test ran
                out = "accepted_unchecked"
            _count(counts[name], kind, out)
    return {"work": str(work), "replayed": replayed, "measured_again": measured,
            "replay_disagrees_with_run": mismatched, "counts": counts}  # fmt: skip


def _count(table: dict[str, dict[str, int]], kind: str, outcome: str) -> None:
    row = table.setdefault(kind, {})
    row[outcome] = row.get(outcome, 0) + 1


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, required=True, help="a finished ingest_protocol run's folder")
    ap.add_argument("--out", default="gate-replay.json", help="the results file's name, in --work")
    args = ap.parse_args()
    found = replay(args.work)
    (args.work / args.out).write_text(json.dumps(found, indent=2))
    print(
        f"{found['replayed']} verdicts replayed; the fourth gate's own frame test, replayed, disagrees with the run "
        f"on {found['replay_disagrees_with_run']}"
    )
    run = found["counts"]["run"]
    print(f"{'kind':<22} {'proposed':>8} " + " ".join(f"{n + ' accepted':>22}" for n in ("run", *VARIANTS)))
    for kind in sorted(run, key=lambda k: (k != "clear", k)):
        total = sum(run[kind].values())
        cells = []
        for name in ("run", *VARIANTS):
            row = found["counts"][name].get(kind, {})
            took = row.get("accepted", 0)
            extra = row.get("accepted_unchecked", 0)
            cells.append(f"{took} (+{extra} unchecked)" if extra else f"{took}")
        print(f"{kind:<22} {total:>8} " + " ".join(f"{c:>22}" for c in cells))


if __name__ == "__main__":
    main()
