"""Would a query's similarity to its neighbours tell "another camera" from "a failed segmentation"?

    python -m research.probes.domain_signals --work /tmp/simplace-eval --network espnetv2-s2.0-cityscapes \
        --tags camera-none,camera-wide [--columns "clean day,night,snow"]

The reference-domain rule (NOTES.md section 14) uses the query's geometry. The other candidate the issue
names is the descriptor: how similar the query is to its top neighbour, against how similar each
reference is to its own top neighbour from another place. Here, per cell of the Table I command's runs:
the median top-1 similarity and the share of frames below the references' 5th percentile (the frames a
similarity test at alpha = 0.05 would call "unlike the references"). A signal that flags another camera's
working frames would flag the failed ones too if it fires alike on night and snow.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from app.store.reader import ReferenceIndex
from benchmarks.accuracy import prepare


def reference_top1(index: ReferenceIndex) -> np.ndarray:
    """Each reference's similarity to its most similar reference of another place."""
    out = np.zeros(len(index))
    for i, ref in enumerate(index.references):
        out[i] = index.search(np.asarray(index.descriptors[i]), 1, exclude_place=ref.place)[0].similarity
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=Path("/tmp/simplace-eval"), help="the Table I command's --work")
    ap.add_argument("--network", default="espnetv2-s2.0-cityscapes")
    ap.add_argument("--descriptor", default="thumbnail")
    ap.add_argument("--tags", required=True, help="comma-separated run tags (eval-<tag> under --work)")
    ap.add_argument("--columns", default="clean day,night,snow")
    args = ap.parse_args()
    index = ReferenceIndex(prepare.index_dir(args.work, args.network, args.descriptor), verify=False)
    ref = reference_top1(index)
    level = float(np.quantile(ref, 0.05))
    print(f"references' own top-1 similarity: median {np.median(ref):.4f}, 5th percentile {level:.4f}\n")
    print("| run | column | frames | median top-1 | below the references' 5th percentile |\n|---|---|---|---|---|")
    for tag in args.tags.split(","):
        for col in args.columns.split(","):
            path = args.work / f"eval-{tag}" / args.network / col.replace(" ", "_") / "results.json"
            sims = np.array([f["top1_similarity"] for f in json.loads(path.read_text())["per_frame"]])
            print(f"| {tag} | {col} | {sims.size} | {np.median(sims):.4f} | {100 * np.mean(sims < level):.0f} % |")


if __name__ == "__main__":
    main()
