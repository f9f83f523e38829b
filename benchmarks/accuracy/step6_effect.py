"""What the default's confidence test (README step 6) does, read from the runs' per-frame records.

    python benchmarks/accuracy/step6_effect.py --work /tmp/simplace-eval --tag main --tag heldout-0006R0

For every ``<work>/eval-<tag>/<network>/<column>/results.json`` it prints the frames the confidence test
acted on (the correction test left them, the confidence test fired, the prior got a weight) and what that
did: without step 6 such a frame keeps the query's labels, so its IoU would be the base's. The change is
in the *mean per-frame* road IoU over the whole set (the records hold per-frame IoU, not the counts a
pooled IoU needs), so it is close to, but not the same as, the pooled change TABLE.md reports.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[1]))

from app.core.calibrated import DEFAULT_ALPHA  # noqa: E402


def acted(frame: dict[str, Any], alpha: float = DEFAULT_ALPHA) -> bool:
    """Whether step 6 decided this frame's answer (its evidence says so)."""
    ev = frame.get("evidence", {})
    left_by_trigger = ev.get("correction_p_value", 1.0) >= alpha
    return left_by_trigger and ev.get("confidence_p_value") is not None and ev.get("prior_weight", 0.0) > 0.0


def effect(results: dict[str, Any]) -> tuple[int, int, float, float]:
    """(frames acted on, frames, mean per-frame change on those, change of the set's mean per-frame IoU)."""
    frames = results["per_frame"]
    deltas = [f["prior+query"] - f["base"] for f in frames if acted(f)]
    mean_on = sum(deltas) / len(deltas) if deltas else 0.0
    return len(deltas), len(frames), mean_on, sum(deltas) / len(frames)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=Path("/tmp/simplace-eval"))
    ap.add_argument("--tag", action="append", required=True, help="run_table.py's --tag (repeatable)")
    args = ap.parse_args()
    print("| run | network | column | frames step 6 acted on | mean change on them | change of the mean |")
    print("|---|---|---|---|---|---|")
    for tag in args.tag:
        for path in sorted((args.work / f"eval-{tag}").glob("*/*/results.json")):
            n_on, n, mean_on, change = effect(json.loads(path.read_text()))
            net, col = path.parent.parent.name, path.parent.name.replace("_", " ")
            print(f"| {tag} | {net} | {col} | {n_on} / {n} | {mean_on:+.1f} | {change:+.2f} |")


if __name__ == "__main__":
    main()
