"""Would a weight of its own mend the sky? A sky stage after the road's, scored offline (TABLE.md, road + sky).

    python -m research.probes.sky_stage --work /tmp/simplace-eval --assets ../shared/assets \
        --network espnetv2-s2.0-cityscapes

With ``--fusion-classes road,sky`` the default finds one weight for the union of both classes, so it
restores a lost sky only where the road's weight is large (TABLE.md, road + sky). This scores the
per-class alternative on the road-alone index: the road is the default's answer, untouched; then the
sky gets the default's rules with statistics of its own, inside the sky union less every road pixel
(``U = (L == sky or S == sky) and L != road and S != road``, ``L`` the road stage's labels), and a fused
label of road is left as it was:

- the sky's coverage deviation ``|C_sky - C_l,sky|`` and its correction (how far the template's labels
  in ``U`` bring it towards the neighbours'), each calibrated, like the index's, on every reference
  against its own top-l (and top-k template) from other places;
- ``stage``: where the sky's correction test fires, the least eighth whose answer passes the sky's
  coverage test (the evidence weight where none does);
- ``stage, coverage trigger``: the same where the sky's coverage test fires instead;
- ``stage, closest``: where the sky's correction test fires, the eighth whose sky share comes closest to
  the neighbours' (the least such eighth at a tie), not the least that passes.

Prints the pooled sky IoU (void ignored; severity 3, seed 0) of the base network, the default (road
alone: the sky changes only where the road's fusion moves it), and the three stages; and the share of the
true sky that lies inside the road's union (where the road alone can move it).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from app import imaging
from app.core import fusion as fu
from app.core.calibrated import DEFAULT_ALPHA, WEIGHT_GRID, p_value, prior_weight
from app.engine import Engine
from app.evaluation.conditions import apply_condition
from app.evaluation.evaluate import labelled_queries, place_of
from research.common import COLUMNS

METHODS = ("base", "default", "stage", "stage, coverage trigger", "stage, closest")


def sky_statistics(
    labels: NDArray[np.int64], template: NDArray[np.int64], cl: NDArray[np.float64], sky: int, road: int
) -> tuple[float, float, NDArray[np.bool_]]:
    """The sky's coverage deviation, its correction by the template's labels, and the sky's union."""
    n = labels.size
    union = ((labels == sky) | (template == sky)) & (labels != road) & (template != road)
    dev = abs(float((labels == sky).sum()) / n - cl[sky])
    moved = (labels == sky).sum() - (labels[union] == sky).sum() + (template[union] == sky).sum()
    return dev, dev - abs(float(moved) / n - cl[sky]), union


def reference_nulls(eng: Engine, sky: int, k: int, l: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Every reference's sky deviation and correction against its own top-l / top-k from other places."""
    idx = eng.index
    cov = np.asarray(idx.coverage, dtype=np.float64)
    devs, corrs = [], []
    for i in range(len(idx)):
        keep = np.array([n.id for n in idx.search(np.asarray(idx.descriptors[i]), l, exclude_place=str(idx.places[i]))])
        own = fu.argmax_labels(np.asarray(idx.logits[i], dtype=np.float32))
        tmpl = fu.argmax_labels(fu.template_mean(np.asarray(idx.logits[np.sort(keep[:k])], dtype=np.float32)))
        dev, corr, _ = sky_statistics(own, tmpl, cov[keep].mean(0), sky, eng.road)
        devs.append(dev)
        corrs.append(corr)
    return np.sort(devs), np.sort(corrs)


def least_sky_weight(
    labels: NDArray[np.int64], ix: NDArray[np.intp], qh: NDArray[np.float32], step: NDArray[np.float32],
    cl_sky: float, devs: NDArray[np.float64], sky: int, road: int, alpha: float,
) -> tuple[NDArray[np.int64], float]:  # fmt: skip
    """The least eighth (at ``ix``: query columns ``qh``, ``S - Q`` = ``step``) whose sky passes its coverage
    test, the evidence weight where none does; a fused label of road keeps the road stage's."""
    out = labels.copy()
    if ix.size == 0:
        return out, 0.0
    old = labels.reshape(-1)[ix]
    rest = int((labels == sky).sum() - (old == sky).sum())

    def trial(beta: float) -> tuple[NDArray[np.int64], float]:
        new = fu.argmax_labels(qh + np.float32(beta) * step)
        new = np.where(new == road, old, new)
        return new, p_value(abs((rest + (new == sky).sum()) / labels.size - cl_sky), devs)

    beta, (new, p) = 0.0, (old, 1.0)
    for j in range(1, WEIGHT_GRID + 1):
        beta = j / WEIGHT_GRID
        new, p = trial(beta)
        if p >= alpha:
            break
    else:
        beta = prior_weight(p, devs.size, alpha)
        new, _ = trial(beta)
    out.reshape(-1)[ix] = new
    return out, beta


def closest_sky_weight(
    labels: NDArray[np.int64], ix: NDArray[np.intp], qh: NDArray[np.float32], step: NDArray[np.float32],
    cl_sky: float, sky: int, road: int,
) -> NDArray[np.int64]:  # fmt: skip
    """The answer at the eighth whose sky share is closest to ``cl_sky`` (road kept as in ``least_sky_weight``)."""
    out = labels.copy()
    if ix.size == 0:
        return out
    old = labels.reshape(-1)[ix]
    rest = int((labels == sky).sum() - (old == sky).sum())
    best, best_gap = old, abs(float((labels == sky).sum()) / labels.size - cl_sky)
    for j in range(1, WEIGHT_GRID + 1):
        new = fu.argmax_labels(qh + np.float32(j / WEIGHT_GRID) * step)
        new = np.where(new == road, old, new)
        gap = abs((rest + float((new == sky).sum())) / labels.size - cl_sky)
        if gap < best_gap:
            best, best_gap = new, gap
    out.reshape(-1)[ix] = best
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=Path("/tmp/simplace-eval"))
    ap.add_argument("--assets", type=Path, required=True)
    ap.add_argument("--network", default="espnetv2-s2.0-cityscapes")
    args = ap.parse_args()
    eng = Engine.from_index(args.work / f"index-{args.network}-thumbnail", args.assets / "weights", verify=False)
    seg, road, alpha = eng.segmenter, eng.road, DEFAULT_ALPHA
    sky = list(eng.index.class_names).index("sky")
    table = np.asarray(seg.label_maps["camvid"], dtype=np.int64)
    void = int(table[seg.void_class]) if seg.void_class is not None else -1
    devs, corrs = reference_nulls(eng, sky, 5, 20)
    print(f"{args.network}: sky deviation null median {np.median(devs):.3f} (95 % {np.quantile(devs, 0.95):.3f}), "
          f"correction null median {np.median(corrs):.3f} (95 % {np.quantile(corrs, 0.95):.3f})")  # fmt: skip
    print("| column | " + " | ".join(f"sky IoU: {m}" for m in METHODS)
          + " | stage fires on | its mean weight | true sky in the road's union |")  # fmt: skip
    print("|---" * (len(METHODS) + 4) + "|")
    data = args.work / "data"
    for col, folder, cond in COLUMNS:
        inter, union = np.zeros(len(METHODS)), np.zeros(len(METHODS))
        fired, weights, sky_in_road, sky_total = 0, [], 0, 0
        for f, lab in labelled_queries(data / folder, data / f"{folder}_labels", None):
            name = f.relative_to(data / folder).as_posix()
            a = eng.analyse(apply_condition(imaging.decode(f), cond, 3, 0, name), 5, 20, place=place_of(eng, name))
            labels = eng.apply(a, "prior+query").labels
            _, cl = eng.neighbour_coverages(a, False)
            s, a_s, q = eng.template(a, False), eng.template_labels(a, False), a.query_logits
            dev, corr, u = sky_statistics(labels, a_s, cl, sky, road)
            ix = np.flatnonzero(u)
            qh = np.take(q.reshape(q.shape[0], -1), ix, axis=1)
            step = fu.logit_columns(s, ix) - qh
            fires = prior_weight(p_value(corr, corrs), corrs.size, alpha) > 0
            stage = (labels, ix, qh, step, cl[sky], devs, sky, road, alpha)
            by_corr, beta = least_sky_weight(*stage) if fires else (labels, 0.0)
            by_cov, _ = least_sky_weight(*stage) if p_value(dev, devs) < alpha else (labels, 0.0)
            closest = closest_sky_weight(labels, ix, qh, step, cl[sky], sky, road) if fires else labels
            fired += fires
            weights.append(beta)
            truth = imaging.load_label(lab)
            valid = truth != void
            t_sky = (truth == table[sky]) & valid
            base = eng.query_labels(a)
            sky_in_road += int((t_sky & fu.union_mask(base, a_s, [road])).sum())
            sky_total += int(t_sky.sum())
            for j, answer in enumerate((base, labels, by_corr, by_cov, closest)):
                p_sky = (answer == sky) & valid
                inter[j] += (p_sky & t_sky).sum()
                union[j] += (p_sky | t_sky).sum()
        iou = 100 * inter / np.maximum(union, 1)
        print(f"| {col.replace('_', ' ')} | " + " | ".join(f"{v:.1f}" for v in iou)
              + f" | {fired} of {len(weights)} | {np.mean(weights):.2f} | {sky_in_road / max(sky_total, 1):.2f} |",
              flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
