"""Step 6 on a triggered query too, with step 5's weight as its floor (NOTES.md section 15).

    python -m research.probes.confidence_floor --work /tmp/simplace-eval-full --assets ../shared/assets \
        --network espnetv2-s2.0-cityscapes --cells dusk:none,day:none,day:night,day:fog,day:snow,day:rain
    python -m research.probes.confidence_floor --work /tmp/simplace-eval-own --assets ../shared/assets \
        --network espnetv2-s2.0-cityscapes --index index-espnetv2-s2.0-cityscapes-thumbnail-refs-wide \
        --camera wide --cells day:none,day:night,day:snow

The default (``prior+query``) runs the confidence test (step 6) only on a query its trigger leaves; a
query the correction test fires on gets step 5's one weight ``beta`` over the road union. The candidate
runs the confidence test on that query as well and, where it fails (less confident than every
reference), gives each union pixel ``w = max(beta, H_q)``. A query that passes the confidence test, or
that the trigger leaves, is answered as the default answers it. Per cell: the frames, how many the
trigger fires on, how many of those fail the confidence test (where the candidate acts), the pooled road
IoU of the base, the default and the candidate, and the frames each makes worse than the base by more
than 5 road IoU. Nothing here changes the product.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from app.core.calibrated import DEFAULT_ALPHA, confidence_fails, confidence_p_value, normalised_entropy
from app.engine import Analysis, Engine
from app.evaluation.cameras import CAMERAS
from benchmarks.accuracy import prepare
from research.common import PooledRoad, labelled_frames, pooled_labels, union_columns


def candidate(eng: Engine, a: Analysis) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool, bool]:
    """(base labels, the default's, the candidate's, whether the trigger fired, whether the candidate acted)."""
    r, base = eng.apply(a, "prior+query"), eng.query_labels(a)
    beta = float(r.extra.get("prior_weight", 0.0))
    if not (r.extra.get("correction_p_value", 1.0) < DEFAULT_ALPHA and beta > 0):  # as it was, or step 6 already
        return base, r.labels, r.labels, False, False
    conf = eng.index.confidence
    if not confidence_fails(confidence_p_value(eng.query_confidence(a), conf), conf.size):
        return base, r.labels, r.labels, True, False
    idx, qm, sm = union_columns(eng, a, base)
    floored = pooled_labels(base, idx, qm, sm, np.maximum(np.float32(beta), normalised_entropy(qm)))
    return base, r.labels, floored, True, True


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, required=True, help="the Table I command's --work")
    ap.add_argument("--assets", type=Path, required=True)
    ap.add_argument("--network", default="espnetv2-s2.0-cityscapes")
    ap.add_argument("--index", default=None, help="an index folder under --work (default: the network's thumbnail)")
    ap.add_argument("--protocol", default="main", choices=sorted(prepare.PROTOCOLS))
    ap.add_argument("--camera", default="none", choices=sorted(CAMERAS))
    ap.add_argument("--cells", default="day:none,day:night,day:snow", help="comma-separated folder:condition")
    ap.add_argument("--severity", type=int, default=3)
    args = ap.parse_args()
    index = (args.work / args.index if args.index
             else prepare.index_dir(args.work, args.network, "thumbnail", args.protocol))  # fmt: skip
    eng = Engine.from_index(index, args.assets / "weights", verify=False, threads=1)  # two probes side by side
    data = prepare.data_dir(args.work, args.protocol)
    print(f"{index.name}, protocol {args.protocol}, camera {args.camera}\n")
    print("| cell | frames | trigger fires | of them, less confident than every reference | base | default "
          "| candidate | worse than base by > 5: default / candidate |\n|---|---|---|---|---|---|---|---|")  # fmt: skip
    for cell in args.cells.split(","):
        folder, cond = cell.split(":")
        score = PooledRoad(3, eng.road)
        n = fired = acted = worse_default = worse_candidate = 0
        for a, _, valid, t_road in labelled_frames(eng, data, folder, cond, args.severity, camera=args.camera):
            base, default, cand, on, act = candidate(eng, a)
            iou = score.add((base, default, cand), valid, t_road)
            n, fired, acted = n + 1, fired + on, acted + act
            worse_default += iou[1] < iou[0] - 5
            worse_candidate += iou[2] < iou[0] - 5
        print(
            f"| {cell} | {n} | {fired} | {acted} | {score.cells()} | {worse_default} / {worse_candidate} |", flush=True
        )


if __name__ == "__main__":
    main()
