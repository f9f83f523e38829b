"""Candidate 19's screen (NOTES.md section 19): how often the picture's structure test flags each cell's frames.

    python -m research.probes.look_screen --work /tmp/simplace-pf \
        --index /tmp/simplace-pf/index-espnetv2-s2.0-cityscapes-thumbnail --severities 1,2

No network runs. Each cell's query frames (the protocol's ``data/day`` or ``data/dusk`` under the column's
condition, seed 0) are reduced to the index's thumbnail size, and their four MSCN statistics
(``app.core.photometry``) tested against the same four of the index's reference thumbnails (the gate's
conformal Mahalanobis test) at ``--alpha``. Prints and writes (<work>/look-screen.json) the share flagged per
cell, and the screen's verdict by the rule declared in NOTES.md section 19.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from app.core.calibrated import DEFAULT_ALPHA
from app.core.photometry import STATISTICS, STRUCTURE, fit_null, frame_statistics
from app.evaluation.cameras import query_frame
from app.imaging import thumbnail
from app.store.reader import ReferenceIndex
from benchmarks.accuracy.run_table import COLUMNS, HELD_OUT_COLUMNS

STRUCTURE_AT = [STATISTICS.index(s) for s in STRUCTURE]
#: Where the networks work and a milder confidence level cost (NOTES.md section 5): flagged at most ``QUIET``.
WORKING = ("clean day", "real dusk", "rain")
QUIET = 0.10
#: The degradations the default misses on some network at severities 1-2 (TABLE.md, stages 1-2).
MISSED = ("frost", "speckle noise", "jpeg", "motion blur", "defocus blur", "zoom blur", "gaussian blur",
          "glass blur", "fog", "low contrast", "noise", "shot noise")  # fmt: skip


def screen(work: Path, index: Path, severities: list[int], alpha: float,
           columns: list[str] | None = None) -> dict[str, Any]:  # fmt: skip
    idx = ReferenceIndex(index, verify=False)
    if idx.thumbnails is None:
        raise SystemExit(f"{index} keeps no thumbnails")
    thumbs = np.asarray(idx.thumbnails)
    shape = (int(thumbs.shape[1]), int(thumbs.shape[2]))
    null = fit_null(np.stack([frame_statistics(t)[STRUCTURE_AT] for t in thumbs]))
    cells: dict[str, dict[str, float]] = {}
    for severity in severities:
        for name, group, condition in (*COLUMNS, *HELD_OUT_COLUMNS):
            if columns is not None and name not in columns:
                continue
            if condition == "none" and severity != severities[0]:
                continue  # clean day and real dusk have no severity
            frames = sorted((work / "data" / group).iterdir())
            p = []
            for f in frames:
                img = query_frame(
                    f, work / "data" / f"{group}_labels" / f.name, f.name, "none", condition, severity, 0
                )[0]
                p.append(null.p_value(frame_statistics(thumbnail(img, shape))[STRUCTURE_AT]))
            key = name if condition == "none" else f"{name} @{severity}"
            cells[key] = {"frames": len(frames), "flagged": round(float(np.mean(np.asarray(p) < alpha)), 3)}
            print(f"{key:<22} {len(frames):>4} frames  flagged {cells[key]['flagged']:.1%}", flush=True)
    quiet = all(v["flagged"] <= QUIET for k, v in cells.items() if k.split(" @")[0] in WORKING)
    seen = sum(v["flagged"] >= 0.5 for k, v in cells.items() if k.split(" @")[0] in MISSED)
    need = len(MISSED) * len(severities) // 2
    return {"index": str(index), "alpha": alpha, "cells": cells, "quiet_where_the_network_works": quiet,
            "missed_cells_flagged_half": seen, "needed": need, "passes": quiet and seen >= need}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, required=True, help="a run_table --work (its data/ folder)")
    ap.add_argument("--index", type=Path, required=True, help="an index of the queries' geometry, with thumbnails")
    ap.add_argument("--severities", default="1,2")
    ap.add_argument("--alpha", type=float, default=DEFAULT_ALPHA)
    ap.add_argument("--columns", default=None, help="only these columns (comma-separated; default: all)")
    ap.add_argument("--out", default="look-screen.json", help="the results file's name, in --work")
    args = ap.parse_args()
    columns = None if args.columns is None else [c.strip() for c in args.columns.split(",")]
    found = screen(args.work, args.index, [int(s) for s in args.severities.split(",")], args.alpha, columns)
    (args.work / args.out).write_text(json.dumps(found, indent=2))
    print(
        f"quiet where the network works: {found['quiet_where_the_network_works']}; missed cells flagged at half "
        f"or more: {found['missed_cells_flagged_half']} (needs {found['needed']}); passes: {found['passes']}"
    )


if __name__ == "__main__":
    main()
