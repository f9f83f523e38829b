"""Two or more run_table.py runs side by side: each cell's road IoU (and mIoU) per run, and its change
against the first run.

    python -m benchmarks.accuracy.compare_runs --tags runtime-eager,runtime-openvino [--methods base,prior+query]

Made for the runs that change how the network runs (runtime, precision) and nothing else: the same
networks, columns and methods, so every cell has a counterpart. A cell one run lacks is shown as "-".
Prints a markdown table and the largest change of road IoU against the first run.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from benchmarks.accuracy.prepare import RESULTS


def load(results: Path, tag: str) -> dict[str, Any]:
    path = results / tag / "summary.json"
    if not path.is_file():
        raise SystemExit(f"error: {path} not found: run run_table.py --tag {tag} first")
    networks: dict[str, Any] = json.loads(path.read_text())["networks"]
    return networks


def compare(runs: list[dict[str, Any]], tags: list[str], methods: list[str] | None = None) -> tuple[str, float]:
    """The markdown table and the largest absolute change of road IoU against the first run."""
    head = "| network | column | method | " + " | ".join(tags) + " | largest change |"
    lines = [head, "|" + "---|" * (len(tags) + 4)]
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
                lines.append(f"| {net} | {col} | {method} | " + " | ".join(values) + f" | {change:.2f} |")
    return "\n".join(lines) + "\n", worst


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tags", required=True, help="comma-separated run tags; the first is the reference")
    ap.add_argument("--methods", default=None, help="only these methods (comma-separated)")
    ap.add_argument("--results", type=Path, default=RESULTS, help="where results/<tag>/ is")
    args = ap.parse_args()
    tags = args.tags.split(",")
    if len(tags) < 2:
        raise SystemExit("error: --tags needs two runs or more, the first the reference")
    md, worst = compare([load(args.results, t) for t in tags], tags, args.methods.split(",") if args.methods else None)
    print(md)
    print(f"largest change of road IoU against {tags[0]}: {worst:.2f}")


if __name__ == "__main__":
    main()
