"""TABLE.md's held-out cells from run_table.py's summaries: base -> default (change, share of the paper's gain).

    python -m research.probes.held_out_cells --tag sev1-v2 [--prev prior+query-coverage-trigger] [--label prev.]
        [--work /tmp/simplace-eval] [--against TAG,... --against-label LABEL]

Each cell: the base network's road IoU -> the default's (its change and, where the paper's method gains,
the share of that gain it keeps); the paper's Prior+Query; the ``--prev`` method (the previous default, or
another method named by ``--label``); with ``--against`` (one run per ``--tag``, the same networks and
columns), that run's default and the difference to it; the share of frames the default made worse by more
than 5 IoU.
With ``--work`` (run_table.py's, holding the per-frame records) it also counts, per cell, the frames the
default's correction test fires on and those step 6 acts on.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from app.core.calibrated import DEFAULT_ALPHA
from benchmarks.accuracy.compare_runs import load
from benchmarks.accuracy.prepare import RESULTS


def cell(
    res: dict[str, Any],
    prev: str | None,
    label: str = "prev.",
    other: dict[str, Any] | None = None,
    other_label: str = "",
) -> str:
    base, default, paper = (res[m]["road_iou"] for m in ("base", "prior+query", "paper"))
    change = default - base
    gain = paper - base
    share = f", {100 * change / gain:.0f} %" if gain > 0.5 else ""
    out = f"{base:.1f} -> **{default:.1f}** ({change:+.1f}{share}); paper {paper:.1f}"
    if prev and prev in res:
        out += f"; {label} {res[prev]['road_iou']:.1f}"
    if other is not None:
        theirs = other["prior+query"]["road_iou"]
        out += f"; {other_label} {theirs:.1f} ({default - theirs:+.1f})"
    return out + f"; {100 * res['prior+query']['frames_worse_by_5']:.0f} %"


def acts(work: Path, tag: str, net: str, col: str) -> str:
    """``frames, correction test fires, step 6 acts`` from a cell's per-frame records."""
    from research.common import step6_acts

    frames = json.loads((work / f"eval-{tag}" / net / col.replace(" ", "_") / "results.json").read_text())["per_frame"]
    fired = sum(f["evidence"].get("correction_p_value", 1.0) < DEFAULT_ALPHA for f in frames)
    return f"{len(frames)} | {fired} | {sum(step6_acts(f['evidence']) for f in frames)}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tag", required=True,
                    help="run_table.py's --tag (reads results/<tag>/summary.json beside it); comma-separated: one "
                    "row per run and network")  # fmt: skip
    ap.add_argument("--prev", default="prior+query-coverage-trigger", help="the method shown as '--label'")
    ap.add_argument("--label", default="prev.", help="what the --prev method is called in the cells")
    ap.add_argument(
        "--work", type=Path, default=None, help="run_table.py's --work: also count the frames each test acts on"
    )
    ap.add_argument("--results", type=Path, default=RESULTS, help="run_table.py's --results")
    ap.add_argument("--against", default=None, help="comma-separated runs, one per --tag: show each one's default too")
    ap.add_argument("--against-label", default="against", help="what the --against runs' default is called")
    args = ap.parse_args()
    tags = args.tag.split(",")
    runs = {tag: load(args.results, tag) for tag in tags}
    others = [load(args.results, t) for t in args.against.split(",")] if args.against else None
    against = dict(zip(tags, others, strict=True)) if others is not None else {}
    columns = list(next(iter(next(iter(runs.values())).values())))
    first = "run / network" if len(tags) > 1 else "network"
    print(f"| {first} | " + " | ".join(columns) + " |")
    print("|---|" + "---|" * len(columns))
    for tag, nets in runs.items():
        for net, res in nets.items():
            name = f"{tag} / {net}" if len(tags) > 1 else net
            other = against[tag][net] if tag in against else {}
            cells = (cell(res[c], args.prev, args.label, other.get(c), args.against_label) for c in columns)
            print(f"| {name} | " + " | ".join(cells) + " |")
    if args.work is not None:
        print("\n| run | network | column | frames | correction test fires | step 6 acts |\n|---|---|---|---|---|---|")
        for tag, nets in runs.items():
            for net in nets:
                for c in columns:
                    print(f"| {tag} | {net} | {c} | {acts(args.work, tag, net, c)} |")


if __name__ == "__main__":
    main()
