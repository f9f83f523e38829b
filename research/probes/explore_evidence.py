"""Per-frame evidence statistics and road IoU as a function of the prior weight, for designing the default.

    python -m research.probes.explore_evidence --work /tmp/simplace-eval --assets ../shared/assets \
        --out /tmp/simplace-eval/explore

Uses the indexes and query folders ``run_table.py`` made. For every network, condition and query frame it
records the statistics the evidence could use, each with its reference-calibrated counterpart:

- ``cov_dev``: coverage total variation against the top-l (the current default's statistic);
- ``conf``: mean max-softmax of the logits at the store resolution;
- ``agree``: share of store-resolution pixels whose argmax equals the top-k template's;

and, for log-linear pooling with beta in 0, 0.1, ..., 1 (full resolution, inside the road union), the
road intersection and union counts and the fused labels' coverage deviation and confidence, so that
any rule mapping statistics to beta is scored offline (``npz`` per network and condition). The
references' statistics come from their own top-k / top-l neighbours from other places, as the
calibration does.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from app import imaging
from app.core import fusion as fu
from app.core.calibrated import coverage_deviation, log_softmax
from app.engine import Engine
from app.evaluation.conditions import apply_condition
from app.evaluation.evaluate import labelled_queries, place_of
from benchmarks.accuracy import prepare
from index_builder.rows import downsample_logits
from research.common import COLUMNS

BETAS = np.round(np.linspace(0.0, 1.0, 11), 2)


def softmax_conf(x: np.ndarray) -> float:
    return float(np.exp(log_softmax(x).max(0)).mean())


def reference_stats(eng: Engine, k: int, l: int) -> dict[str, np.ndarray]:
    idx = eng.index
    n = len(idx)
    conf, agree, dev = np.zeros(n), np.zeros(n), np.zeros(n)
    for i in range(n):
        nb = idx.search(np.asarray(idx.descriptors[i]), l, exclude_place=str(idx.places[i]))
        own = np.asarray(idx.logits[i], dtype=np.float32)
        tmpl = idx.stored_logits([m.id for m in nb[:k]]).astype(np.float32).mean(0)
        conf[i] = softmax_conf(own)
        agree[i] = float((own.argmax(0) == tmpl.argmax(0)).mean())
        dev[i] = coverage_deviation(idx.coverage[i], idx.coverage[[m.id for m in nb]].mean(0))
    return {"conf": conf, "agree": agree, "cov_dev": dev}


def run(eng: Engine, data: Path, out: Path, k: int, l: int, severity: int) -> None:
    seg = eng.segmenter
    table = np.asarray(seg.label_maps["camvid"], dtype=np.int64)
    void = int(table[seg.void_class]) if seg.void_class is not None else -1
    road_lab = int(table[seg.road_class])
    store_hw = tuple(eng.index.manifest["store_resolution"])
    arrays: dict[str, Any] = {**reference_stats(eng, k, l), "calibration": eng.index.calibration}
    np.savez(out / "references.npz", **arrays)
    for col, folder, cond in COLUMNS:
        pairs = labelled_queries(data / folder, data / f"{folder}_labels", None)
        rows: dict[str, list] = {
            s: [] for s in ("cov_dev", "conf", "agree", "inter", "union", "top1", "cov_dev_beta", "conf_beta")
        }
        for f, lab in tqdm(pairs, desc=f"{seg.name} {col}", file=sys.stderr):
            name = f.relative_to(data / folder).as_posix()
            img = apply_condition(imaging.decode(f), cond, severity, 0, name)
            truth = imaging.load_label(lab)
            valid = truth != void
            t_road = (truth == road_lab) & valid
            a = eng.analyse(img, k, l, place=place_of(eng, name))
            q = a.query_logits
            _, cl = eng.neighbour_coverages(a, False)
            a_q = fu.argmax_labels(q)
            q_small = downsample_logits(q[None], store_hw)[0].astype(np.float32)
            t_small = eng.index.stored_logits([m.id for m in a.top_k]).astype(np.float32).mean(0)
            rows["cov_dev"].append(coverage_deviation(fu.coverage(a_q, eng.n_classes), cl))
            rows["conf"].append(softmax_conf(q_small))
            rows["agree"].append(float((q_small.argmax(0) == t_small.argmax(0)).mean()))
            rows["top1"].append(a.neighbours[0].similarity)
            s = eng.template(a, False).dense()
            union = fu.union_mask(a_q, fu.argmax_labels(s), [eng.road])
            lq, ls = log_softmax(q), log_softmax(s)
            lq_small, ls_small = log_softmax(q_small), log_softmax(t_small)
            inter, uni, dev_b, conf_b = [], [], [], []
            for b in BETAS:
                lab_b = a_q.copy()
                if b > 0:
                    lab_b[union] = ((1 - b) * lq[:, union] + b * ls[:, union]).argmax(0)
                p_road = (lab_b == eng.road) & valid
                inter.append(int((p_road & t_road).sum()))
                uni.append(int((p_road | t_road).sum()))
                dev_b.append(coverage_deviation(fu.coverage(lab_b, eng.n_classes), cl))
                conf_b.append(softmax_conf((1 - b) * lq_small + b * ls_small))  # everywhere, at the store size
            rows["inter"].append(inter)
            rows["union"].append(uni)
            rows["cov_dev_beta"].append(dev_b)
            rows["conf_beta"].append(conf_b)
        columns: dict[str, Any] = {key: np.asarray(v) for key, v in rows.items()}
        np.savez(out / f"{col}.npz", betas=BETAS, **columns)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=Path("/tmp/simplace-eval"))
    ap.add_argument("--assets", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--networks", default="espnetv2-s2.0-cityscapes,espnet-cityscapes,espnet-camvid")
    ap.add_argument("--descriptor", default="thumbnail")
    ap.add_argument("--k", type=int, default=5)
    ap.add_argument("--l", type=int, default=20)
    ap.add_argument("--severity", type=int, default=3)
    ap.add_argument("--protocol", default="main", help="run_table.py's protocol whose folders and indexes to use")
    args = ap.parse_args()
    for net in args.networks.split(","):
        idx = prepare.index_dir(args.work, net, args.descriptor, args.protocol)
        eng = Engine.from_index(idx, args.assets / "weights", verify=False)
        out = args.out / net
        out.mkdir(parents=True, exist_ok=True)
        run(eng, prepare.data_dir(args.work, args.protocol), out, args.k, args.l, args.severity)
        (out / "settings.json").write_text(json.dumps(vars(args), default=str))


if __name__ == "__main__":
    main()
