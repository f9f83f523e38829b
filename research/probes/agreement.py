"""How often a test on the query's agreement with its template would fire (NOTES.md section 6).

    python -m research.probes.agreement --explore /tmp/simplace-eval/explore

Reads ``explore_evidence.py``'s records: each frame's share of stored-resolution pixels whose label
equals its template's (``agree``), and each reference's against its own top-k template from other
places. The test fires where a query agrees less than all but a share alpha of the references (a
spatial check, where the product's test compares class proportions only). Prints, per network and
condition, the median agreement and how often the test fires.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from app.core.calibrated import DEFAULT_ALPHA
from research.common import CONDITIONS, p_low


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--explore", type=Path, required=True, help="explore_evidence.py's --out folder")
    args = ap.parse_args()
    for net in sorted(d for d in args.explore.iterdir() if d.is_dir()):
        ref = np.load(net / "references.npz")["agree"]
        print(f"\n== {net.name}: reference agreement with their templates, median {np.median(ref):.3f}")
        print(f"{'condition':<10} {'median':>7} {'fires':>6}")
        for c in CONDITIONS:
            f = net / f"{c}.npz"
            if f.is_file():
                q = np.load(f)["agree"]
                print(f"{c:<10} {np.median(q):>7.3f} {np.mean(p_low(q, ref) < DEFAULT_ALPHA):>6.0%}")


if __name__ == "__main__":
    main()
