"""Does a network's disagreement with itself under a horizontal flip tell a failure from a success?

    python -m research.probes.flip --work /tmp/simplace-eval --assets ../shared/assets \
        --network espnet-camvid

NOTES.md section 6: ESPNet CamVid fails in snow (road IoU 68.8) and works in rain (87.5), and neither its
class coverage, its confidence nor its agreement with the template tells the two apart. A second forward
on the mirrored image measures a different thing: how much the answer depends on the view. For every
reference (``data/refs``) and every query of Table I's columns (severity 3, seed 0) this runs the network
on the image and on its mirror (flipped back) and records

- ``conf``: the mean max-softmax;
- ``dis``: the share of pixels whose label differs between the two answers;
- ``road_dis``: the same among the pixels either answer calls road;
- ``energy``: the mean logsumexp of the logits, and ``margin``: the mean gap between the two largest
  logits (the logits' scale, a standard training-free out-of-distribution score; one forward);

and prints each column's median, the share of frames above every reference (the strictest level, as the
confidence test uses; below every reference for ``conf``, ``energy`` and ``margin``) and, for ``dis``,
above the references' 95 % quantile, next to the pooled road IoU of the network's answer and of the two
answers' mean softmax (flip averaging). The test would need a second
forward per query: it is worth it only if it separates the columns the other statistics do not.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from app import imaging
from app.core.calibrated import log_softmax
from app.evaluation.conditions import apply_condition
from app.evaluation.evaluate import labelled_queries
from app.models.registry import build_builtin

COLUMNS = (("clean_day", "day", "none"), ("real_dusk", "dusk", "none"), ("night", "day", "night"),
           ("fog", "day", "fog"), ("snow", "day", "snow"), ("rain", "day", "rain"))  # fmt: skip
STATS = ("conf", "dis", "road_dis", "energy", "margin")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=Path("/tmp/simplace-eval"))
    ap.add_argument("--assets", type=Path, required=True)
    ap.add_argument("--network", default="espnet-camvid")
    ap.add_argument("--limit", type=int, default=None, help="the first n references and queries of each folder")
    args = ap.parse_args()
    seg = build_builtin(args.network, weights_dir=args.assets / "weights")
    road = seg.road_class
    table = np.asarray(seg.label_maps["camvid"], dtype=np.int64)
    void = int(table[seg.void_class]) if seg.void_class is not None else -1

    def both(img: np.ndarray) -> tuple[dict[str, float], np.ndarray, np.ndarray]:
        """The statistics, the network's labels and the flip-averaged labels."""
        x = seg.logits(img)
        a = log_softmax(x)
        b = log_softmax(seg.logits(np.ascontiguousarray(img[:, ::-1]))[:, :, ::-1])
        la, lb = a.argmax(0), b.argmax(0)
        either = (la == road) | (lb == road)
        top2 = np.sort(x, axis=0)[-2:]
        stats = {"conf": float(np.exp(a.max(0)).mean()), "dis": float((la != lb).mean()),
                 "road_dis": float(((la == road) != (lb == road)).sum() / max(int(either.sum()), 1)),
                 "energy": float((x - a).mean()),  # log softmax = x - logsumexp(x), the same for every class
                 "margin": float((top2[1] - top2[0]).mean())}  # fmt: skip
        return stats, la, (np.exp(a) + np.exp(b)).argmax(0)

    data = args.work / "data"
    ref_rows = [both(imaging.decode(f))[0] for f in imaging.list_images(data / "refs")[: args.limit]]
    refs = {s: np.array([r[s] for r in ref_rows]) for s in STATS}
    print(f"{args.network}: {refs['dis'].size} references; median conf {np.median(refs['conf']):.3f}, "
          f"dis {np.median(refs['dis']):.4f} (max {refs['dis'].max():.4f}), road_dis {np.median(refs['road_dis']):.4f} "
          f"(max {refs['road_dis'].max():.4f}), energy {np.median(refs['energy']):.3f}, margin "
          f"{np.median(refs['margin']):.3f}")  # fmt: skip
    print("| column | road IoU: base | flip-averaged | median conf | below every ref | median dis | above every ref "
          "| above the 95 % quantile | median road_dis | above every ref | energy below every ref "
          "| margin below every ref |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for col, folder, cond in COLUMNS:
        rows: dict[str, list[float]] = {s: [] for s in STATS}
        inter, union = np.zeros(2), np.zeros(2)
        for f, lab in labelled_queries(data / folder, data / f"{folder}_labels", args.limit):
            img = apply_condition(imaging.decode(f), cond, 3, 0, f.relative_to(data / folder).as_posix())
            truth = imaging.load_label(lab)
            valid = truth != void
            t_road = (table[road] == truth) & valid
            stats, la, lm = both(img)
            for s in STATS:
                rows[s].append(stats[s])
            for j, labels in enumerate((la, lm)):
                p = (labels == road) & valid
                inter[j] += (p & t_road).sum()
                union[j] += (p | t_road).sum()
        iou = 100 * inter / np.maximum(union, 1)
        c, d, rd, en, mg = (np.array(rows[s]) for s in STATS)
        print(f"| {col} | {iou[0]:.1f} | {iou[1]:.1f} | {np.median(c):.3f} | {np.mean(c < refs['conf'].min()):.0%} "
              f"| {np.median(d):.4f} | {np.mean(d > refs['dis'].max()):.0%} "
              f"| {np.mean(d > np.quantile(refs['dis'], 0.95)):.0%} | {np.median(rd):.4f} "
              f"| {np.mean(rd > refs['road_dis'].max()):.0%} | {np.mean(en < refs['energy'].min()):.0%} "
              f"| {np.mean(mg < refs['margin'].min()):.0%} |", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
