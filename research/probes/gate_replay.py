"""Replay a finished ingestion protocol run's verdicts with another frame test (TABLE.md, "The sixth gate").

    python -m research.probes.gate_replay --work /tmp/simplace-ingest-gate4 [--out gate-replay.json]

Every verdict the network's tests let through records the proposal's three p-values and its nine frame
statistics. The replay keeps the network's tests and the recorded duplicate verdicts, and takes the frame test
again from the recorded statistics against the judge's null (the seed's reference thumbnails through the band's
window, as the run judged both batches): ``mahalanobis`` (the run's own test: a check that the replay
reproduces the run) and ``max`` (``fit_max_null``: the frame's largest standardised deviation in any one
statistic). Prints and writes, per kind of frame, what each accepts and refuses. A frame the run refused for its
look and the variant passes was never measured for duplicates; it is counted apart (``accepted_unchecked``).
"""

from __future__ import annotations

import argparse
import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from app.core.calibrated import p_value
from app.core.checks import CoreInputError
from app.core.geometry import aspect_window
from app.core.photometry import STATISTICS, PhotometryNull, fit_null, frame_statistics
from app.spool import Spool
from app.store.reader import ReferenceIndex
from benchmarks.accuracy.ingest_protocol import BAND, DRIVES, proposals

VARIANTS = ("mahalanobis", "max")


def max_deviation_scores(stats: NDArray[np.floating]) -> NDArray[np.float64]:
    """(N,) each reference's largest standardised deviation in any one statistic from the other references
    (leave one out: their mean and standard deviation without it)."""
    s = np.asarray(stats, dtype=np.float64)
    n = s.shape[0] if s.ndim == 2 else 0
    if s.ndim != 2 or n < 4:
        raise CoreInputError(f"need (N, d) statistics with N >= 4, got shape {s.shape}")
    total, squares = s.sum(axis=0), (s * s).sum(axis=0)
    mean_i = (total[None] - s) / (n - 1)
    var_i = np.maximum((squares[None] - s * s - (n - 1) * mean_i * mean_i) / (n - 2), 0.0)
    scale = np.sqrt(var_i + 1e-9 * var_i + 1e-18)  # the same numerical guard as ``_guarded_inverse``
    scores: NDArray[np.float64] = (np.abs(s - mean_i) / scale).max(axis=1)
    return scores


@dataclass(frozen=True)
class MaxDeviationNull:
    """The frame test as a test of its largest single deviation: the frame's greatest standardised distance from
    the references in any one statistic, against each reference's own (leave one out). Each statistic is one
    condition's trace, so a condition moves one or two of them a long way; a quadratic distance over all nine
    spreads that over the seven it leaves alone."""

    mean: NDArray[np.float64]
    scale: NDArray[np.float64]
    scores: NDArray[np.float64]  # ``max_deviation_scores``

    def p_value(self, stats: NDArray[np.floating]) -> float:
        x = np.asarray(stats, dtype=np.float64)
        if x.shape != self.mean.shape:
            raise CoreInputError(f"need {self.mean.shape} statistics against the references', got {x.shape}")
        return p_value(float(np.max(np.abs(x - self.mean) / self.scale)), self.scores)


def fit_max_null(reference_stats: NDArray[np.floating]) -> MaxDeviationNull:
    """The largest-deviation frame test's null from (N, d) reference statistics."""
    ref = np.asarray(reference_stats, dtype=np.float64)
    scores = max_deviation_scores(ref)  # checks the shape
    var = ref.var(axis=0, ddof=1)
    return MaxDeviationNull(ref.mean(axis=0), np.sqrt(var + 1e-9 * var + 1e-18), scores)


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
    ref = null_statistics(work / "seed")
    nulls: dict[str, PhotometryNull | MaxDeviationNull] = {"mahalanobis": fit_null(ref), "max": fit_max_null(ref)}
    counts: dict[str, dict[str, dict[str, int]]] = {"run": {}, **{v: {} for v in VARIANTS}}
    mismatched = replayed = 0
    for f in sorted(spool.proposals.glob("*.json")):
        p, v = spool.proposal(f.stem), spool.verdict(f.stem)
        if p is None or v is None:
            continue
        kind = kind_of.get(p.sha256, "unknown")
        recorded = "accepted" if v["status"] == "accepted" else str(v["reason"])
        _count(counts["run"], kind, recorded)
        d = v.get("details", {})
        if "frame" not in d or d.get("tests", "separate") != "separate":  # decided before the tests: unchanged
            for name in VARIANTS:
                _count(counts[name], kind, recorded)
            continue
        stats = np.array([d["frame"][s] for s in STATISTICS])
        replayed += 1
        level = float(d["level"])
        for name in VARIANTS:
            p_frame = nulls[name].p_value(stats)
            if name == "mahalanobis" and (p_frame < level) != (float(d["p_frame"]) < level):
                mismatched += 1
            if min(float(d["p_coverage"]), float(d["p_confidence"])) < level:
                out = "network_fails"
            elif p_frame < level:
                out = "conditions"
            elif recorded in ("accepted", "duplicate"):
                out = recorded
            else:  # the run refused it for its look: its duplicate test never ran
                out = "accepted_unchecked"
            _count(counts[name], kind, out)
    return {"work": str(work), "replayed": replayed, "replay_disagrees_with_run": mismatched, "counts": counts}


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
