"""The partial-failure protocol's cells (NOTES.md section 17) from run_table.py's runs: each cell's base, the
paper, the default and a candidate, with the two ceilings the default is measured against.

    python -m research.probes.partial_failure --tags pf-s2-sev1,pf-s2-sev2 [--work /tmp/simplace-pf]
        [--candidate prior+query-typical]

Per cell (pooled road IoU): base, paper, the default (its change, the share of the paper's gain it keeps),
the candidate (the same), the ground-truth prior's answer (``gt-prior+query``); and, from the per-frame
records in ``--work``, the per-frame better of base and paper (mean frame IoU) beside the default's and the
candidate's mean frame IoU. Every cell of every run is printed, none dropped.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from app.core.methods import DEFAULT_METHOD
from benchmarks.accuracy.compare_runs import load
from benchmarks.accuracy.prepare import RESULTS


def share(method: float, base: float, paper: float) -> str:
    gain = paper - base
    return f"{method - base:+.1f}, {100 * (method - base) / gain:.0f} %" if gain > 0.5 else f"{method - base:+.1f}"


def frame_means(work: Path, tag: str, net: str, col: str, candidate: str) -> dict[str, float] | None:
    """Mean frame road IoU of the default, the candidate and the per-frame better of base and paper."""
    path = work / f"eval-{tag}" / net / col.replace(" ", "_") / "results.json"
    if not path.is_file():
        return None
    frames = json.loads(path.read_text())["per_frame"]

    def mean(values: list[float | None]) -> float:
        vals = [v for v in values if v is not None]
        return float(np.mean(vals)) if vals else float("nan")

    better = [None if f.get("base") is None or f.get("paper") is None else max(f["base"], f["paper"]) for f in frames]
    return {"better": mean(better), "default": mean([f.get(DEFAULT_METHOD) for f in frames]),
            "candidate": mean([f.get(candidate) for f in frames])}  # fmt: skip


def rows(tag: str, results: Path, work: Path | None, candidate: str) -> list[str]:
    out = []
    for net, cols in load(results, tag).items():
        for col, res in cols.items():
            if col.startswith("_") or "base" not in res:
                continue
            base, paper = res["base"]["road_iou"], res["paper"]["road_iou"]
            default = res[DEFAULT_METHOD]["road_iou"]
            cand = res.get(candidate, {}).get("road_iou")
            gt = res.get("gt-prior+query", {}).get("road_iou")
            means = frame_means(work, tag, net, col, candidate) if work is not None else None
            cell: list[Any] = [f"{tag} / {net}", col, f"{base:.1f}", f"{paper:.1f}",
                               f"**{default:.1f}** ({share(default, base, paper)})",
                               "-" if cand is None else f"{cand:.1f} ({share(cand, base, paper)})",
                               "-" if gt is None else f"{gt:.1f}"]  # fmt: skip
            if means is not None:
                cell.append(" / ".join(f"{means[m]:.1f}" if np.isfinite(means[m]) else "-"
                                       for m in ("better", "default", "candidate")))  # fmt: skip
            out.append("| " + " | ".join(str(c) for c in cell) + " |")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tags", required=True, help="run_table.py's --tag of each run, comma-separated")
    ap.add_argument("--work", type=Path, default=None, help="run_table.py's --work, for the per-frame ceilings")
    ap.add_argument("--results", type=Path, default=RESULTS)
    ap.add_argument("--candidate", default="prior+query-typical")
    args = ap.parse_args()
    print("| run / network | cell | base | paper | default (change, share of the paper's gain) | candidate | "
          "gt prior | mean frame IoU: better of base and paper / default / candidate |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|")
    for tag in args.tags.split(","):
        print("\n".join(rows(tag, args.results, args.work, args.candidate)))


if __name__ == "__main__":
    main()
