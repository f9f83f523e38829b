"""How often a road-only coverage test would fire (NOTES.md section 6).

    python -m research.probes.road_coverage --work /tmp/simplace-eval --assets ../shared/assets \
        --network espnet-camvid

The statistic is the query's road coverage minus its top-l neighbours' mean (the product's test uses
the total variation over all classes); the references are calibrated against their own top-l from other
places, as the product's test is. Prints per condition (severity 3, seed 0) the median deviation and the
share of frames with p < 0.05, two-sided and for too little road.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from app import imaging
from app.core import fusion as fu
from app.core.calibrated import DEFAULT_ALPHA
from app.engine import Engine
from app.evaluation.conditions import apply_condition
from app.evaluation.evaluate import labelled_queries, place_of
from research.common import COLUMNS, p_high, p_low

L = 20


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=Path("/tmp/simplace-eval"))
    ap.add_argument("--assets", type=Path, required=True)
    ap.add_argument("--network", default="espnet-camvid")
    ap.add_argument("--conditions", default="real_dusk,clean_day,night,fog,snow,rain")
    args = ap.parse_args()
    eng = Engine.from_index(args.work / f"index-{args.network}-thumbnail", args.assets / "weights", verify=False)
    idx, road = eng.index, eng.road
    ref = np.zeros(len(idx))
    for i in range(len(idx)):
        nb = idx.search(np.asarray(idx.descriptors[i]), L, exclude_place=str(idx.places[i]))
        ref[i] = idx.coverage[i][road] - idx.coverage[[m.id for m in nb]].mean(0)[road]
    data = args.work / "data"
    print(f"{'condition':<10} {'median deviation':>16} {'fires (two-sided)':>18} {'fires (too little)':>19}")
    for col, folder, cond in COLUMNS:
        if col not in args.conditions.split(","):
            continue
        dev = []
        for f, _ in labelled_queries(data / folder, data / f"{folder}_labels", None):
            name = f.relative_to(data / folder).as_posix()
            a = eng.analyse(apply_condition(imaging.decode(f), cond, 3, 0, name), 5, L, place=place_of(eng, name))
            cq = fu.coverage(fu.argmax_labels(a.query_logits), eng.n_classes)
            dev.append(cq[road] - eng.neighbour_coverages(a, False)[1][road])
        d = np.asarray(dev)
        two = float(np.mean(p_high(np.abs(d), np.abs(ref)) < DEFAULT_ALPHA))
        low = float(np.mean(p_low(d, ref) < DEFAULT_ALPHA))
        print(f"{col:<10} {np.median(d):>+16.3f} {two:>17.0%} {low:>18.0%}", flush=True)


if __name__ == "__main__":
    main()
