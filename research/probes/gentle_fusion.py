"""Exploration: a gentle per-pixel fusion for the frames the product leaves as they are (NOTES.md section 6).

    python -m research.probes.gentle_fusion --work /tmp/simplace-eval --assets ../shared/assets \
        --network espnetv2-s2.0-cityscapes --conditions real_dusk,clean_day

Measured against the coverage-only rule (``prior+query-coverage``, the default when NOTES.md section 6
recorded it). Frames where that rule fuses (the coverage test fails) keep its answer. Every other frame is
fused with a per-pixel weight ``w = b (1 - conf_q)`` inside the road union, ``conf_q`` the query's own
max-softmax there: log-linear pooling ``(1 - w) log softmax(Q) + w log softmax(S)``, so that the prior
settles the pixels the network is unsure of and leaves the sure ones. Prints the pooled road IoU
(severity 3, seed 0) of that rule and of this one for each ``b``. Not the product's method: it builds
the template for every frame.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from app.core import fusion as fu
from app.core.calibrated import log_softmax
from app.engine import Engine
from research import variants
from research.common import COLUMNS, road_frames


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=Path("/tmp/simplace-eval"))
    ap.add_argument("--assets", type=Path, required=True)
    ap.add_argument("--network", default="espnetv2-s2.0-cityscapes")
    ap.add_argument("--conditions", default="real_dusk,clean_day,fog,snow,rain")
    ap.add_argument("--b", default="0,0.1,0.2,0.3,0.5", help="comma-separated scales of the per-pixel weight")
    args = ap.parse_args()
    scales = [float(v) for v in args.b.split(",")]
    eng = Engine.from_index(args.work / f"index-{args.network}-thumbnail", args.assets / "weights", verify=False)
    data = args.work / "data"
    for col, folder, cond in COLUMNS:
        if col not in args.conditions.split(","):
            continue
        inter, union = np.zeros(len(scales) + 1), np.zeros(len(scales) + 1)  # [0]: the default
        left = n = 0
        for a, valid, t_road in road_frames(eng, data, folder, cond):
            n += 1
            r = eng.apply(a, variants.COVERAGE_ONLY)
            answers = [r.road_mask] * (len(scales) + 1)
            if r.extra["prior_weight"] == 0:  # left as it is by the default: the gentle rule applies
                left += 1
                lq, ls = log_softmax(a.query_logits), log_softmax(eng.template(a, False).dense())
                unsure = 1.0 - np.exp(lq.max(0))
                a_q = fu.argmax_labels(a.query_logits)
                inside = fu.union_mask(a_q, eng.template_labels(a, False), [eng.road])
                for j, b in enumerate(scales, 1):
                    w = (b * unsure)[None]
                    answers[j] = np.where(inside, ((1 - w) * lq + w * ls).argmax(0), a_q) == eng.road
            for j, m in enumerate(answers):
                p = m & valid
                inter[j] += (p & t_road).sum()
                union[j] += (p | t_road).sum()
        iou = 100 * inter / np.maximum(union, 1)
        rule = "  ".join(f"b={b:g}: {v:.2f}" for b, v in zip(scales, iou[1:], strict=True))
        print(f"{args.network} {col}: default {iou[0]:.2f}  {rule}  (left as they are: {left}/{n})",
              flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
