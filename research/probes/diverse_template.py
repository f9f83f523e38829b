"""Would a template averaged over more varied look-alikes be a better prior? (TABLE.md, ablations)

    python -m research.probes.diverse_template --index .cache/default-index --data .cache/data \
        --weights-dir ../shared/assets/weights

(``scripts/serve-default.sh`` builds that index and data folder.) The top-k of a query are usually
consecutive frames of one stretch of a reference drive (the default index answers a Seq05VD frame with
five frames of 0006R0 one second apart), so the template averages one place seen five times rather
than five places. Two ways of choosing k references that differ from each other, walking the top
``--pool`` by similarity:

- ``similarity``: skip a candidate that is more similar to an already chosen reference than to the
  query (it tells more about that reference than about the query; no constant); where fewer than k
  pass in the pool, the best of the rest fill the template up;
- ``stretch``: skip a candidate from the same place as a chosen one whose frame number (the last run of
  digits in its file name) is within ``--gap`` frames of it.

The top-l that the coverage tests read is the chosen k followed by the rest of the usual top-l. Prints,
per query set and condition, the mean cosine similarity between the k references of the template, the
number of queries whose template had to be filled up, and the pooled road IoU (void ignored; severity 3,
seed 0) of the base network, the template's labels (the Similar Place Prior) and the paper's Prior+Query,
with the usual top-k and with each diverse one. The default is not scored: its calibration was made with
the usual top-k, so it would mix two rules.
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from app.engine import Analysis, Engine
from app.store.format import Neighbour
from research.common import PooledRoad, labelled_frames

METHODS = ("base", "prior", "paper")
SETS = (("clean day", "day", "none"), ("real dusk", "dusk", "none"), ("night", "day", "night"), ("snow", "day", "snow"))


def frame_number(name: str) -> int:
    digits = re.findall(r"\d+", Path(name).stem)
    return int(digits[-1]) if digits else -1


def choose(
    rule: str, pool: list[Neighbour], desc: NDArray[np.float32], k: int, gap: int
) -> tuple[list[Neighbour], int]:
    """k references from ``pool`` (best first) that differ from each other by ``rule``, filled up in order
    where too few do; and how many did."""
    chosen: list[Neighbour] = []
    for n in pool:
        if rule == "similarity":
            ok = all(float(desc[n.id] @ desc[c.id]) < n.similarity for c in chosen)
        else:
            ok = all(c.place != n.place or abs(frame_number(c.name) - frame_number(n.name)) > gap for c in chosen)
        if ok:
            chosen.append(n)
            if len(chosen) == k:
                return chosen, k
    return chosen + [n for n in pool if n not in chosen][: k - len(chosen)], len(chosen)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--index", type=Path, required=True)
    ap.add_argument("--data", type=Path, required=True, help="prepare.py's folder (day, dusk and their labels)")
    ap.add_argument("--weights-dir", type=Path, required=True)
    ap.add_argument("--k", type=int, default=5)
    ap.add_argument("--l", type=int, default=20)
    ap.add_argument("--pool", type=int, default=200, help="candidates walked for the diverse top-k")
    ap.add_argument("--gap", type=int, default=300, help="frames between two chosen references of one place")
    ap.add_argument("--limit", type=int, default=None, help="first N frames of each set")
    args = ap.parse_args()
    eng = Engine.from_index(args.index, weights_dir=args.weights_dir, verify=False)
    desc = np.asarray(eng.index.descriptors, dtype=np.float32)
    variants = ("usual", "similarity", "stretch")
    print(f"index {args.index}, k = {args.k}, l = {args.l}, pool {args.pool}, gap {args.gap}")
    for column, folder, condition in SETS:
        scores = {v: PooledRoad(len(METHODS), eng.road) for v in variants}
        spread: dict[str, list[float]] = {v: [] for v in variants}
        short = dict.fromkeys(variants, 0)
        for wide, _, valid, t_road in labelled_frames(eng, args.data, folder, condition, 3, args.pool, args.limit):
            for v in variants:
                top, differ = (
                    (wide.neighbours[: args.k], args.k)
                    if v == "usual"
                    else choose(v, wide.neighbours, desc, args.k, args.gap)
                )
                short[v] += differ < args.k
                rest = [n for n in wide.neighbours[: args.l] if n not in top]
                neighbours = (top + rest)[: args.l]
                a = Analysis(wide.image_size, wide.query_logits, wide.descriptor, neighbours, args.k, args.l)
                ids = [n.id for n in top]
                spread[v].append(float(np.mean([desc[i] @ desc[j] for i in ids for j in ids if i < j])))
                scores[v].add([eng.apply(a, m).labels for m in METHODS], valid, t_road)
        print(f"{column}:")
        for v in variants:
            iou = 100 * scores[v].inter / np.maximum(scores[v].union, 1)
            cells = ", ".join(f"{m} {x:.2f}" for m, x in zip(METHODS, iou, strict=True))
            print(f"  {v:10s} top-k similarity {np.mean(spread[v]):.3f}, filled up {short[v]} times; {cells}")


if __name__ == "__main__":
    main()
