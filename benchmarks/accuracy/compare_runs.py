"""Two or more run_table.py runs side by side: each cell's road IoU (and mIoU) per run, and its change
against the first run.

    python -m benchmarks.accuracy.compare_runs --tags runtime-eager,runtime-openvino [--methods base,prior+query]
        [--work /tmp/simplace-eval]

Made for the runs that change how the network runs (runtime, precision) and nothing else: the same
networks, columns and methods, so every cell has a counterpart. A cell one run lacks is shown as "-".
Prints a markdown table and the largest change of road IoU against the first run. With ``--work``
(run_table.py's, holding the per-frame records) it also says, per cell of the default, on how many frames
each later run decided otherwise than the first (used the prior where it did not, or another eighth of
weight: a step of the default's decision crossed) and
on how many the default's road IoU moved by more than 1.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from app.core.calibrated import WEIGHT_GRID
from app.core.methods import DEFAULT_METHOD
from benchmarks.accuracy.prepare import RESULTS


def load(results: Path, tag: str) -> dict[str, Any]:
    path = results / tag / "summary.json"
    if not path.is_file():
        raise SystemExit(f"error: {path} not found: run run_table.py --tag {tag} first")
    networks: dict[str, Any] = json.loads(path.read_text())["networks"]
    return networks


def stepped(a: float | None, b: float | None) -> bool:
    """Whether the default's decision differs: used against not, or another eighth of weight (step 6's
    weight is a mean entropy, which any change of the logits moves a little: that is no step)."""
    a, b = a or 0.0, b or 0.0
    return (a == 0) != (b == 0) or abs(a - b) > 0.5 / WEIGHT_GRID


def frame_changes(work: Path, tags: list[str], net: str, col: str) -> str:
    """``tag: w N, >1 M`` for each later run: frames with another prior weight, frames moved by > 1 IoU."""

    def frames(tag: str) -> dict[str, Any] | None:
        path = work / f"eval-{tag}" / net / col.replace(" ", "_") / "results.json"
        if not path.is_file():
            return None
        return {f["name"]: f for f in json.loads(path.read_text())["per_frame"]}

    first, out = frames(tags[0]), []
    for tag in tags[1:]:
        other = frames(tag)
        if first is None or other is None:  # say whose per-frame records are missing (--work is per machine)
            missing = [t for t, got in ((tags[0], first), (tag, other)) if got is None]
            out.append(f"{tag}: no records of {' and '.join(missing)} in --work")
            continue
        pairs = [(first[n], other[n]) for n in first if n in other]
        weight = sum(stepped(a["evidence"].get("prior_weight"), b["evidence"].get("prior_weight")) for a, b in pairs)
        moved = sum(abs(a[DEFAULT_METHOD] - b[DEFAULT_METHOD]) > 1 for a, b in pairs)
        out.append(f"{tag}: decided otherwise {weight}, moved > 1 IoU {moved} of {len(pairs)}")
    return "; ".join(out)


def compare(runs: list[dict[str, Any]], tags: list[str], methods: list[str] | None = None,
            work: Path | None = None) -> tuple[str, float]:  # fmt: skip
    """The markdown table and the largest absolute change of road IoU against the first run."""
    head = "| network | column | method | " + " | ".join(tags) + " | largest change |" + (" frames |" if work else "")
    lines = [head, "|" + "---|" * (len(tags) + 4 + bool(work))]
    worst = 0.0
    first = runs[0]
    for net, cols in first.items():
        for col, cells in cols.items():
            for method, res in cells.items():
                if method.startswith("_") or (methods and method not in methods):
                    continue
                base = float(res["road_iou"])
                values, change = [], 0.0
                for run in runs:
                    other = run.get(net, {}).get(col, {}).get(method)
                    if other is None:
                        values.append("-")
                        continue
                    v = float(other["road_iou"])
                    values.append(f"{v:.2f} (mIoU {float(other['miou']):.2f})")
                    change = max(change, abs(v - base))
                worst = max(worst, change)
                row = f"| {net} | {col} | {method} | " + " | ".join(values) + f" | {change:.2f} |"
                if work:
                    row += f" {frame_changes(work, tags, net, col) if method == DEFAULT_METHOD else ''} |"
                lines.append(row)
    return "\n".join(lines) + "\n", worst


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tags", required=True, help="comma-separated run tags; the first is the reference")
    ap.add_argument("--methods", default=None, help="only these methods (comma-separated)")
    ap.add_argument("--results", type=Path, default=RESULTS, help="where results/<tag>/ is")
    ap.add_argument("--work", type=Path, default=None, help="run_table.py's --work: count the frames that changed")
    args = ap.parse_args()
    tags = args.tags.split(",")
    if len(tags) < 2:
        raise SystemExit("error: --tags needs two runs or more, the first the reference")
    methods = args.methods.split(",") if args.methods else None
    md, worst = compare([load(args.results, t) for t in tags], tags, methods, args.work)
    print(md)
    print(f"largest change of road IoU against {tags[0]}: {worst:.2f}")


if __name__ == "__main__":
    main()
