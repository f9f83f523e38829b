"""Which path of the default each frame took, and what each did, read from the runs' per-frame records.

    python -m research.probes.default_paths --work /tmp/simplace-eval --tag main --tag heldout-0006R0

For every ``<work>/eval-<tag>/<network>/<column>/results.json`` (run with ``prior+query`` and
``prior+query-coverage-trigger`` among the methods) it prints, per frame path of the default (README steps
3 and 6):

- *corrected*: the correction test fired and the prior was used (the least passing eighth): how many,
  how many of them passed the coverage test as they were (they get the first eighth), and their median
  weight;
- *left, coverage flags*: the correction test left a frame whose coverage test fires, the frames the
  previous default (the coverage test as the trigger) fused: their mean base IoU and the previous
  default's on them, and the median p-values of the two tests;
- *step 6*: the confidence test acted on a frame the correction test left. Without step 6 such a frame
  keeps the query's labels, so its IoU would be the base's; "change of the mean" is what step 6 adds to
  the set's *mean per-frame* road IoU (the records hold per-frame IoU, not the counts a pooled IoU needs,
  so it is close to, not the same as, the pooled change TABLE.md reports).
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path
from typing import Any

from app.core.calibrated import DEFAULT_ALPHA

PREVIOUS = "prior+query-coverage-trigger"


def path_of(frame: dict[str, Any], alpha: float = DEFAULT_ALPHA) -> str:
    """``corrected``, ``step 6``, ``left, coverage flags`` or ``left``: what the default did with a frame."""
    ev = frame.get("evidence", {})
    if ev.get("correction_p_value", 1.0) < alpha:
        return "corrected"
    if ev.get("confidence_p_value") is not None and ev.get("prior_weight", 0.0) > 0.0:
        return "step 6"
    return "left, coverage flags" if ev.get("p_value", 1.0) < alpha else "left"


def mean(xs: list[float]) -> float:
    return sum(xs) / len(xs) if xs else float("nan")


def median(xs: list[float]) -> float:
    return statistics.median(xs) if xs else float("nan")


def summary(results: dict[str, Any]) -> dict[str, Any]:
    frames = results["per_frame"]
    by: dict[str, list[dict[str, Any]]] = {}
    for f in frames:
        by.setdefault(path_of(f), []).append(f)
    flagged, six = by.get("left, coverage flags", []), by.get("step 6", [])
    corrected = by.get("corrected", [])
    deltas = [f["prior+query"] - f["base"] for f in six]
    return {
        "n": len(frames),
        "corrected": len(corrected),
        "corrected_passing": sum(f["evidence"]["p_value"] >= DEFAULT_ALPHA for f in corrected),
        "corrected_weight": median([f["evidence"]["prior_weight"] for f in corrected]),
        "flagged": len(flagged),
        "flagged_base": mean([f["base"] for f in flagged]),
        "flagged_previous": mean([f[PREVIOUS] for f in flagged if PREVIOUS in f]),
        "flagged_p": median([f["evidence"]["p_value"] for f in flagged]),
        "flagged_p_corr": median([f["evidence"]["correction_p_value"] for f in flagged]),
        "step6": len(six),
        "step6_on": mean(deltas),
        "step6_change": sum(deltas) / max(len(frames), 1),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=Path("/tmp/simplace-eval"))
    ap.add_argument("--tag", action="append", required=True, help="run_table.py's --tag (repeatable)")
    args = ap.parse_args()
    print("| run | network | column | frames | corrected: n (passing the coverage test), median weight "
          "| left, coverage flags: n, base -> previous default "
          "(median p, p_c) | step 6: n, mean change on them | step 6: change of the mean |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|")
    for tag in args.tag:
        for path in sorted((args.work / f"eval-{tag}").glob("*/*/results.json")):
            s = summary(json.loads(path.read_text()))
            net, col = path.parent.parent.name, path.parent.name.replace("_", " ")
            flagged = f"{s['flagged']}" + (
                f", {s['flagged_base']:.1f} -> {s['flagged_previous']:.1f} ({s['flagged_p']:.3f}, "
                f"{s['flagged_p_corr']:.3f})"
                if s["flagged"]
                else ""
            )
            six = f"{s['step6']}" + (f", {s['step6_on']:+.1f}" if s["step6"] else "")
            corrected = f"{s['corrected']}" + (
                f" ({s['corrected_passing']}), {s['corrected_weight']:.3f}" if s["corrected"] else ""
            )
            print(f"| {tag} | {net} | {col} | {s['n']} | {corrected} | {flagged} | {six} "
                  f"| {s['step6_change']:+.2f} |")  # fmt: skip


if __name__ == "__main__":
    main()
