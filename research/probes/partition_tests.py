"""Would the default's tests see a confident collapse if they compared the road's share, not every class's?

    python -m research.probes.partition_tests --work /tmp/simplace-eval --assets ../shared/assets \
        --network espnet-cityscapes --index index-espnet-cityscapes-thumbnail-geometry-145x480 --camera wide \
        --cells day:none,day:night,day:snow

The coverage and correction tests (``app/core/calibrated.py``, steps 1 and 7) measure a query's deviation
from its neighbours as the total-variation distance over *all* classes. A network that scatters its
daylight proportions over many classes has a wide null, and a collapse of the road (a small share of a
wide band) hides in it (NOTES.md 14.2-14.3: ESPNet Cityscapes at night on the wide camera, 0.0 road IoU).
The candidate here is the same two tests on the partition {the fusion's classes, the rest}: the road's
share alone. Per cell, for both statistics and both tests, the frames whose p-value falls below alpha,
each test's null measured on the index's references exactly as the query sees them (through its window),
and, over the frames the correction test fires on, the pooled road IoU of the network and of the prior
alone (does it fire where the prior would help?); under the table, each null's median and 95th percentile,
and per cell the mean share of the fusion's classes in the query and in its neighbours, and the query's
largest classes. Nothing here changes the product; ``dusk:none`` on the
references' own geometry shows what the candidate would fire on where the network is right.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from app.core import geometry
from app.core.calibrated import DEFAULT_ALPHA, corrected_coverages, coverage_deviation, p_value
from app.core.fusion import argmax_labels, template_mean, union_mask
from app.core.methods import DEFAULT_K, DEFAULT_L
from app.engine import Engine
from app.evaluation.cameras import CAMERAS, query_frame
from app.evaluation.evaluate import labelled_queries, place_of
from benchmarks.accuracy import prepare

STATISTICS = ("all classes", "fusion classes")


def deviation(a: NDArray[np.floating], b: NDArray[np.floating], targets: Sequence[int], statistic: str) -> float:
    """Total-variation distance of two coverages over every class, or over {the fusion's classes, the rest}."""
    if statistic == "fusion classes":
        return float(abs(np.asarray(a)[list(targets)].sum() - np.asarray(b)[list(targets)].sum()))
    return coverage_deviation(a, b)


def reference_null(eng: Engine, window: tuple[slice, slice] | None) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per statistic, the references' (deviations, corrections), each against the neighbours it was calibrated
    against, everything read through ``window`` (None: the whole grid)."""
    index = eng.index
    logits, targets, n_classes = index.logits, index.fusion_classes, len(index.class_names)
    stats = index.statistics_rows()
    if stats is None:
        raise SystemExit(f"{index.path} keeps no per-reference statistics (an older build): rebuild it")
    neighbours = stats["calibration_neighbours"]
    rows, cols = window or (slice(None), slice(None))
    seen = geometry.window_coverages(logits, (rows, cols), n_classes)
    out: dict[str, tuple[list[float], list[float]]] = {s: ([], []) for s in STATISTICS}
    for i in range(len(seen)):
        keep = neighbours[i][neighbours[i] >= 0]
        if not keep.size:
            continue
        cl = seen[keep].mean(0)
        a_i = argmax_labels(np.ascontiguousarray(logits[i][:, rows, cols], dtype=np.float32))
        tmpl = template_mean(np.asarray(logits[np.sort(keep[:DEFAULT_K])], dtype=np.float32))[:, rows, cols]
        a_s = argmax_labels(np.ascontiguousarray(tmpl))
        before, after = corrected_coverages(a_i, a_s, union_mask(a_i, a_s, targets), n_classes)
        for s in STATISTICS:
            out[s][0].append(deviation(seen[i], cl, targets, s))
            out[s][1].append(deviation(before, cl, targets, s) - deviation(after, cl, targets, s))
    return {s: (np.asarray(d), np.asarray(c)) for s, (d, c) in out.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=Path("/tmp/simplace-eval"), help="the Table I command's --work")
    ap.add_argument("--assets", type=Path, required=True)
    ap.add_argument("--network", default="espnet-cityscapes")
    ap.add_argument("--index", default=None, help="an index folder under --work (default: the network's thumbnail)")
    ap.add_argument("--camera", default="none", choices=sorted(CAMERAS))
    ap.add_argument("--cells", default="day:none,day:night,day:snow", help="comma-separated folder:condition")
    ap.add_argument("--severity", type=int, default=3)
    ap.add_argument("--limit", type=int, default=None, help="the first n frames of each folder")
    args = ap.parse_args()
    index = args.work / args.index if args.index else prepare.index_dir(args.work, args.network, "thumbnail")
    eng = Engine.from_index(index, args.assets / "weights", verify=False)
    seg, targets = eng.segmenter, eng.index.fusion_classes
    table = np.asarray(seg.label_maps["camvid"], dtype=np.int64)
    void = int(table[seg.void_class]) if seg.void_class is not None else -1
    road = int(table[seg.road_class])
    data, nulls = prepare.data_dir(args.work), {}
    print(f"{index.name}, camera {args.camera}, alpha {DEFAULT_ALPHA}\n")
    print("| cell | frames | statistic | coverage test fires | correction test fires | road IoU where the correction "
          "test fires: network -> prior alone |\n|---|---|---|---|---|---|")  # fmt: skip
    shares = []
    for cell in args.cells.split(","):
        folder, cond = cell.split(":")
        cover = np.zeros((2, len(eng.index.class_names)))  # the query's and its top-l's mean coverage
        fires = {s: [0, 0] for s in STATISTICS}
        iou = {s: np.zeros(4) for s in STATISTICS}  # (network, prior) x (intersection, union)
        n = 0
        for f, lab in labelled_queries(data / folder, data / f"{folder}_labels", args.limit):
            name = f.relative_to(data / folder).as_posix()
            img, truth = query_frame(f, lab, name, args.camera, cond, args.severity)
            a = eng.analyse(img, DEFAULT_K, DEFAULT_L, place=place_of(eng, name))
            window = eng.reference_window(a)
            key = None if window is None else tuple((s.start, s.stop) for s in window)
            if key not in nulls:
                nulls[key] = reference_null(eng, window)
            cq, (_, cl) = eng.query_coverage(a), eng.neighbour_coverages(a)
            aq, at = eng.query_labels(a), eng.template_labels(a)
            before, after = corrected_coverages(aq, at, union_mask(aq, at, targets), len(cq))
            valid, true_road = truth != void, truth == road
            cover += (cq, cl)
            n += 1
            for s in STATISTICS:
                dev, corr = nulls[key][s]
                fires[s][0] += p_value(deviation(cq, cl, targets, s), dev) < DEFAULT_ALPHA
                c = deviation(before, cl, targets, s) - deviation(after, cl, targets, s)
                if p_value(c, corr) < DEFAULT_ALPHA:
                    fires[s][1] += 1
                    for j, labels in enumerate((aq, at)):
                        pred = (labels == seg.road_class) & valid
                        iou[s][2 * j : 2 * j + 2] += ((pred & true_road).sum(), (pred | (true_road & valid)).sum())
        for s in STATISTICS:
            net, prior = (100 * iou[s][j] / max(iou[s][j + 1], 1) for j in (0, 2))
            where = f"{net:.1f} -> {prior:.1f}" if fires[s][1] else "-"
            print(f"| {cell} | {n} | {s} | {fires[s][0]} | {fires[s][1]} | {where} |")
        cover /= max(n, 1)
        top = ", ".join(f"{eng.index.class_names[c]} {cover[0, c]:.2f}" for c in np.argsort(-cover[0])[:2])
        shares.append(f"{cell}: fusion classes' share {cover[0, list(targets)].sum():.2f}, neighbours' "
                      f"{cover[1, list(targets)].sum():.2f}; the query's largest classes {top}")  # fmt: skip
    print()
    for key, null in nulls.items():
        for s, (dev, corr) in null.items():
            print(f"null ({'whole grid' if key is None else f'window {key}'}), {s}: deviations median "
                  f"{np.median(dev):.3f}, 95th percentile {np.quantile(dev, 0.95):.3f}; corrections 95th "
                  f"percentile {np.quantile(corr, 0.95):.3f}")  # fmt: skip
    print("\n".join(shares))


if __name__ == "__main__":
    main()
