"""TABLE.md's held-out cells from run_table.py's summaries: base -> default (change, share of the paper's gain).

    python benchmarks/accuracy/held_out_cells.py --tag sev1-v2 [--prev prior+query-coverage-trigger] [--label prev.]

Each cell: the base network's road IoU -> the default's (its change and, where the paper's method gains,
the share of that gain it keeps); the paper's Prior+Query; the ``--prev`` method (the previous default, or
another method named by ``--label``); the share of frames the default made worse by more than 5 IoU.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent


def cell(res: dict[str, Any], prev: str | None, label: str = "prev.") -> str:
    base, default, paper = (res[m]["road_iou"] for m in ("base", "prior+query", "paper"))
    change = default - base
    gain = paper - base
    share = f", {100 * change / gain:.0f} %" if gain > 0.5 else ""
    out = f"{base:.1f} -> **{default:.1f}** ({change:+.1f}{share}); paper {paper:.1f}"
    if prev and prev in res:
        out += f"; {label} {res[prev]['road_iou']:.1f}"
    return out + f"; {100 * res['prior+query']['frames_worse_by_5']:.0f} %"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tag", required=True, help="run_table.py's --tag (reads summary-<tag>.json beside this script)")
    ap.add_argument("--prev", default="prior+query-coverage-trigger", help="the method shown as '--label'")
    ap.add_argument("--label", default="prev.", help="what the --prev method is called in the cells")
    args = ap.parse_args()
    summary = json.loads((HERE / f"summary-{args.tag}.json").read_text())
    nets = summary["networks"]
    columns = list(next(iter(nets.values())))
    print("| network | " + " | ".join(columns) + " |")
    print("|---|" + "---|" * len(columns))
    for net, res in nets.items():
        print(f"| {net} | " + " | ".join(cell(res[c], args.prev, args.label) for c in columns) + " |")


if __name__ == "__main__":
    main()
