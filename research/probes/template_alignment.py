"""Exploration: does shifting each reference onto the query before averaging make a better template?

    python -m research.probes.template_alignment --work /tmp/simplace-eval --assets ../shared/assets

The references are look-alikes, not revisits: their road sits a little left, right, higher or lower than
the query's. Before the top-k are averaged, each is shifted (at the store resolution, edges repeated) by
the offset within ``--radius`` store pixels at which its labels agree best with the query's own labels,
each query pixel counted by the query's confidence there (max-softmax), so the pixels the network is sure
of steer the shift. The template, the default and the prior alone are then scored with the shifted
template; the references' stored calibration is left as it is (it was made with unshifted templates).

Prints, per network and column, the pooled road IoU of the base, the prior alone (the template's labels)
unshifted and shifted, and the default unshifted and shifted.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from app.core import fusion as fu
from app.core.calibrated import log_softmax
from app.engine import Analysis
from index_builder.rows import downsample_logits
from research.common import CELL_SOURCES, PooledRoad, engine_for, road_frames

CELLS = [("espnet-camvid", c) for c in ("clean_day", "real_dusk", "snow", "rain", "fog")]
CELLS += [("espnetv2-s2.0-cityscapes", c) for c in ("clean_day", "real_dusk", "snow", "night")]


def shifted(x: NDArray[np.float32], dy: int, dx: int) -> NDArray[np.float32]:
    """(C, h, w) moved by (dy, dx) pixels, the edges repeated."""
    _, h, w = x.shape
    yi = np.clip(np.arange(h) - dy, 0, h - 1)
    xi = np.clip(np.arange(w) - dx, 0, w - 1)
    return x[:, yi][:, :, xi]


def aligned_template(rows: NDArray[np.float32], query_small: NDArray[np.float32], radius: int) -> NDArray[np.float32]:
    """The mean of ``rows`` (k, C, h, w), each shifted to agree best with the query's confident labels."""
    lq = log_softmax(query_small)
    a_q, conf = lq.argmax(0), np.exp(lq.max(0))
    offsets = [(dy, dx) for dy in range(-radius, radius + 1, 2) for dx in range(-radius, radius + 1, 2)]
    out = []
    for r in rows:
        a_r = r.argmax(0)
        scores = [float((conf * (shifted(a_r[None], dy, dx)[0] == a_q)).sum()) for dy, dx in offsets]
        out.append(shifted(r, *offsets[int(np.argmax(scores))]))
    return np.mean(out, axis=0).astype(np.float32)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=Path("/tmp/simplace-eval"))
    ap.add_argument("--assets", type=Path, required=True)
    ap.add_argument("--radius", type=int, default=8, help="largest shift, in store pixels (steps of 2)")
    ap.add_argument("--cells", default=None, help="NETWORK/COLUMN,... (default: the cells NOTES cites)")
    args = ap.parse_args()
    cells = [tuple(c.split("/")) for c in args.cells.split(",")] if args.cells else CELLS
    print("| network | column | base | prior | prior, shifted | default | default, shifted |")
    print("|---|---|---|---|---|---|---|")
    for net, col in cells:
        eng, data = engine_for(args.work, args.assets, net, "main")
        hw = tuple(eng.index.manifest["store_resolution"])
        folder, cond = CELL_SOURCES[col]
        score = PooledRoad(5, eng.road)
        for a, valid, t_road in road_frames(eng, data, folder, cond):
            base, prior = eng.query_labels(a), eng.template_labels(a, False)
            default = eng.apply(a, "prior+query").labels
            small = downsample_logits(a.query_logits[None], hw)[0].astype(np.float32)
            rows = eng.index.stored_logits([n.id for n in a.top_k], float32=True)
            b = Analysis(a.image_size, a.query_logits, a.descriptor, a.neighbours, a.k, a.l)  # fresh caches
            b.use_template(fu.ResizedLogits(aligned_template(rows, small, args.radius), b.image_size))
            score.add((base, prior, eng.template_labels(b, False), default, eng.apply(b, "prior+query").labels),
                      valid, t_road)  # fmt: skip
        print(f"| {net} | {col} | " + score.cells() + " |", flush=True)


if __name__ == "__main__":
    main()
