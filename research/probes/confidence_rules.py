"""Exploration: what to do with a query that passes the coverage test but is unusually unsure (NOTES.md section 5).

    python -m research.probes.confidence_rules --work /tmp/simplace-eval --assets ../shared/assets \
        --network espnet-camvid --conditions clean_day,real_dusk,rain,snow,fog,night

For every frame the default's coverage test leaves as it is and whose mean confidence (the product's
``Engine.query_confidence``) falls below the references' 5 % quantile, fuses inside the road union by
log-linear pooling with a per-pixel prior weight ``w``:

- ``1-conf``: one minus the query's max-softmax there;
- ``ent``: the query's normalised entropy there (what the product uses);
- ``Pref``: the share of reference pixels (stored logits) more confident than this pixel;

once for the frames less confident than *every* reference (``min:``, the product's level) and once for
all frames below the 5 % quantile (``a05:``). Then, at the product's level only, weights that lean
further on the prior (the frontier of NOTES.md section 6: how much snow they win and rain they lose):

- ``ent^0.5``, ``ent^0.25``: powers of the normalised entropy (each larger than it, 0 and 1 kept);
- ``1``: the prior alone inside the union.

Prints the pooled road IoU (severity 3, seed 0) of the previous default (``prior+query-coverage``) and of
each rule.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from app.core import fusion as fu
from app.core.calibrated import log_softmax, normalised_entropy
from app.engine import Engine
from research import variants
from research.common import COLUMNS, road_frames

RULES = ("default", "min:1-conf", "min:ent", "min:Pref", "a05:1-conf", "a05:ent", "a05:Pref",
         "min:ent^0.5", "min:ent^0.25", "min:1")  # fmt: skip


def pooled_road(w: np.ndarray, inside: np.ndarray, lq: np.ndarray, ls: np.ndarray, a_q: np.ndarray,
                road: int) -> np.ndarray:  # fmt: skip
    """The road of log-linear pooling with per-pixel prior weight ``w`` inside ``inside``, the query's elsewhere."""
    return np.where(inside, ((1 - w[None]) * lq + w[None] * ls).argmax(0), a_q) == road


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=Path("/tmp/simplace-eval"))
    ap.add_argument("--assets", type=Path, required=True)
    ap.add_argument("--network", default="espnet-camvid")
    ap.add_argument("--conditions", default="clean_day,real_dusk,rain,snow,fog,night")
    args = ap.parse_args()
    eng = Engine.from_index(args.work / f"index-{args.network}-thumbnail", args.assets / "weights", verify=False)
    idx = eng.index
    ref_min, ref_q05 = float(idx.confidence.min()), float(np.quantile(idx.confidence, 0.05))
    pix = np.sort(np.concatenate([np.exp(log_softmax(np.asarray(idx.logits[i], np.float32)).max(0)).ravel()
                                  for i in range(0, len(idx), 4)]))  # fmt: skip
    data = args.work / "data"
    for col, folder, cond in COLUMNS:
        if col not in args.conditions.split(","):
            continue
        inter, union = np.zeros(len(RULES)), np.zeros(len(RULES))
        fired = n = 0
        for a, valid, t_road in road_frames(eng, data, folder, cond):
            n += 1
            r = eng.apply(a, variants.COVERAGE_ONLY)
            answers = [r.road_mask] * len(RULES)
            cq = eng.query_confidence(a)
            if r.extra["prior_weight"] == 0 and cq < ref_q05:
                fired += cq < ref_min
                q, s = a.query_logits, eng.template(a, False).dense()
                lq, ls = log_softmax(q), log_softmax(s)
                conf = np.exp(lq.max(0))
                a_q = fu.argmax_labels(q)
                inside = fu.union_mask(a_q, fu.argmax_labels(s), [eng.road])
                ent = normalised_entropy(q.reshape(q.shape[0], -1)).reshape(conf.shape)

                for j, w in enumerate((1 - conf, ent, 1 - np.searchsorted(pix, conf) / pix.size)):
                    m = pooled_road(w, inside, lq, ls, a_q, eng.road)
                    if cq < ref_min:
                        answers[1 + j] = m
                    answers[4 + j] = m
                if cq < ref_min:
                    for j, w in enumerate((np.sqrt(ent), np.sqrt(np.sqrt(ent)), np.ones_like(ent))):
                        answers[7 + j] = pooled_road(w, inside, lq, ls, a_q, eng.road)
            for j, m in enumerate(answers):
                p = m & valid
                inter[j] += (p & t_road).sum()
                union[j] += (p | t_road).sum()
        iou = 100 * inter / np.maximum(union, 1)
        cells = "  ".join(f"{n}: {v:.2f}" for n, v in zip(RULES, iou, strict=True))
        print(f"{args.network} {col}: below every reference {fired}/{n}  {cells}", flush=True)


if __name__ == "__main__":
    main()
