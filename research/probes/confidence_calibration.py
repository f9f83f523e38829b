"""Would a confidence test work if calibrated on references the network never trained on? (NOTES.md section 6)

    python -m research.probes.confidence_calibration --explore /tmp/simplace-eval/explore \
        --index /tmp/simplace-eval/index-espnet-camvid-thumbnail --assets ../shared/assets

Reads ``explore_evidence.py``'s records: each frame's mean max-softmax (``conf``) and each reference's.
The confidence test fires where a query is less confident than all but a share alpha of the calibration
references. Prints, per network and condition, the spread of the frames' confidence (10 % and 90 %
quantiles, and the share below every reference), and how often the test fires when calibrated on all
references and on the CamVid *val* references only (0016E5, frames the CamVid network was not trained on: it was trained
on the train split, assets README), next to the two sets' median confidence.
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import numpy as np

from app.core.calibrated import DEFAULT_ALPHA
from app.store.reader import ReferenceIndex
from research.common import CONDITIONS, p_low


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--explore", type=Path, required=True, help="explore_evidence.py's --out folder")
    ap.add_argument("--index", type=Path, required=True, help="any index of the 406 references (for their names)")
    ap.add_argument("--assets", type=Path, required=True)
    args = ap.parse_args()
    split = {Path(r["image"]).name: r["split"] for r in csv.DictReader((args.assets / "camvid/index.csv").open())}
    names = [r.name for r in ReferenceIndex(args.index, verify=False).references]
    val = np.array([split.get(Path(n).name) == "val" for n in names])
    for net in sorted(d for d in args.explore.iterdir() if d.is_dir()):
        conf = np.load(net / "references.npz")["conf"]
        print(f"\n== {net.name}: reference confidence, median: all {np.median(conf):.3f}, "
              f"val only {np.median(conf[val]):.3f} ({int(val.sum())} of {val.size})")  # fmt: skip
        print(f"{'condition':<10} {'median conf':>11} {'10-90 %':>13} {'below every ref':>16} "
              f"{'fires (all refs)':>17} {'fires (val refs)':>17}")  # fmt: skip
        for c in CONDITIONS:
            f = net / f"{c}.npz"
            if not f.is_file():
                continue
            q = np.load(f)["conf"]
            fire_all = float(np.mean(p_low(q, conf) < DEFAULT_ALPHA))
            fire_val = float(np.mean(p_low(q, conf[val]) < DEFAULT_ALPHA))
            lo, hi = np.quantile(q, [0.1, 0.9])
            below = float(np.mean(q < conf.min()))
            print(f"{c:<10} {np.median(q):>11.3f} {lo:>6.3f}-{hi:.3f} {below:>15.0%} "
                  f"{fire_all:>16.0%} {fire_val:>16.0%}")  # fmt: skip


if __name__ == "__main__":
    main()
