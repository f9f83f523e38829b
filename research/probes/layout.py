"""How often a layout-aware coverage test would fire (NOTES.md section 4): coverage per cell of a 3 x 4 grid.

    python -m research.probes.layout --work /tmp/simplace-eval --assets ../shared/assets \
        --network espnet-camvid --conditions snow,day,dusk

The statistic is the mean over cells of the total-variation distance between a frame's cell coverage and
its top-l neighbours' mean, computed at the store resolution; the references are calibrated against their
own top-l from other places, as the product's global test is. Prints the share of frames with p < 0.05.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from app import imaging
from app.core.calibrated import DEFAULT_ALPHA, p_value
from app.engine import Engine
from app.evaluation.conditions import apply_condition
from app.evaluation.evaluate import labelled_queries, place_of
from index_builder.rows import downsample_logits

GRID = (3, 4)
L = 20


def cell_coverage(labels: NDArray[np.integer], n_classes: int) -> NDArray[np.float64]:
    """(cells, C) class shares per grid cell."""
    h, w = labels.shape
    rows = []
    for i in range(GRID[0]):
        for j in range(GRID[1]):
            cell = labels[i * h // GRID[0] : (i + 1) * h // GRID[0], j * w // GRID[1] : (j + 1) * w // GRID[1]]
            rows.append(np.bincount(cell.ravel(), minlength=n_classes)[:n_classes] / cell.size)
    return np.array(rows)


def deviation(a: NDArray[np.floating], b: NDArray[np.floating]) -> float:
    return float(0.5 * np.abs(a - b).sum(-1).mean())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=Path("/tmp/simplace-eval"))
    ap.add_argument("--assets", type=Path, required=True)
    ap.add_argument("--network", default="espnet-camvid")
    ap.add_argument("--conditions", default="snow,day,dusk", help="day, dusk, or a synthetic condition on day")
    args = ap.parse_args()
    eng = Engine.from_index(args.work / f"index-{args.network}-thumbnail", args.assets / "weights", verify=False)
    idx, n_classes = eng.index, eng.n_classes
    ref_cells = np.stack([cell_coverage(np.asarray(idx.logits[i], np.float32).argmax(0), n_classes)
                          for i in range(len(idx))])  # fmt: skip
    ref_dev = np.sort([
        deviation(ref_cells[i], ref_cells[[m.id for m in idx.search(np.asarray(idx.descriptors[i]), L,
                                                                       exclude_place=str(idx.places[i]))]].mean(0))
        for i in range(len(idx))
    ])  # fmt: skip
    store_hw = tuple(idx.manifest["store_resolution"])
    data = args.work / "data"
    for cond in args.conditions.split(","):
        folder = "dusk" if cond == "dusk" else "day"
        fired = []
        for f, _ in labelled_queries(data / folder, data / f"{folder}_labels", None):
            name = f.relative_to(data / folder).as_posix()
            img = apply_condition(imaging.decode(f), "none" if cond in ("day", "dusk") else cond, 3, 0, name)
            a = eng.analyse(img, 5, L, place=place_of(eng, name))
            lab = downsample_logits(a.query_logits[None], store_hw)[0].astype(np.float32).argmax(0)
            d = deviation(cell_coverage(lab, n_classes), ref_cells[[m.id for m in a.neighbours]].mean(0))
            fired.append(p_value(d, ref_dev) < DEFAULT_ALPHA)
        print(f"{args.network} {cond}: the layout test fires on {100 * np.mean(fired):.0f} % of frames", flush=True)


if __name__ == "__main__":
    main()
