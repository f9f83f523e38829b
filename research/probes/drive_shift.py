"""Why the coverage test fires on a competent network in a new drive, and what frame rules would do.

    python -m research.probes.explore_evidence --work /tmp/simplace-eval --assets ../shared/assets \
        --out /tmp/simplace-eval/explore-queries-0006R0 --protocol queries-0006R0
    python -m research.probes.drive_shift --work /tmp/simplace-eval --assets ../shared/assets \
        --explore main=/tmp/simplace-eval/explore --explore queries-0006R0=/tmp/simplace-eval/explore-queries-0006R0

For each protocol (run_table.py's indexes, explore_evidence.py's records of the same queries) it prints
the coverage test's null (the references' deviations against their neighbours from other drives) beside
the queries' deviations, and the pooled road IoU of frame rules on the grid of tenths (NOTES.md section 8),
each with the share of frames it fuses:

- ``coverage``: the default's coverage path (the least tenth whose answer passes, else the evidence weight);
- ``no fallback``: the same, leaving a frame alone where no tenth passes;
- ``correction``: the coverage path only where the prior's correction ``t(0) - t(1)`` (how far the prior
  alone brings the answer's coverage towards the neighbours') is larger than all but ``alpha`` of the
  references' own, each against its own template from other drives (the index's ``corrections``; the
  offline records' ``t(1)`` is the answer's deviation at beta = 1);
- ``unsure``: the coverage path only where the query is also less confident than all but ``alpha`` of the
  references;
- ``correction alone``: the correction test in place of the coverage test: where it fires, the least
  tenth whose answer passes the coverage test (the first tenth where the query passes it already).

The step 6 confidence test is left out of every rule (it acts on the frames that pass the coverage test).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from app.core.calibrated import DEFAULT_ALPHA, prior_weight
from app.engine import Engine
from benchmarks.accuracy import prepare
from research.common import CONDITIONS, p_high, p_low, pooled

NETWORKS = ("espnetv2-s2.0-cityscapes", "espnet-cityscapes", "espnet-camvid")


def choose(z: dict[str, NDArray], cal: NDArray[np.floating], fire: NDArray[np.bool_], fallback: bool) -> NDArray:
    """Grid index per frame: 0 where not fired, else the first passing tenth (else the evidence weight)."""
    p = p_high(z["cov_dev_beta"], cal)
    passing = p[:, 1:] >= DEFAULT_ALPHA
    first = np.where(passing.any(1), passing.argmax(1) + 1, -1)
    beta_p = np.array([prior_weight(float(x), cal.size) for x in p[:, 0]])
    last = np.rint(beta_p * 10).astype(np.int64) if fallback else np.zeros(len(first), np.int64)
    return np.where(fire, np.where(first > 0, first, last), 0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=Path("/tmp/simplace-eval"))
    ap.add_argument("--assets", type=Path, required=True)
    ap.add_argument("--explore", action="append", required=True, help="PROTOCOL=explore_evidence.py's --out")
    ap.add_argument("--networks", default=",".join(NETWORKS))
    args = ap.parse_args()
    q = lambda a: "/".join(f"{x:.2f}" for x in np.quantile(a, [0.1, 0.5, 0.9]))  # noqa: E731
    for spec in args.explore:
        protocol, folder = spec.split("=", 1)
        for net in args.networks.split(","):
            idx = prepare.index_dir(args.work, net, "thumbnail", protocol)
            eng = Engine.from_index(idx, args.assets / "weights", verify=False)
            ref = dict(np.load(Path(folder) / net / "references.npz"))
            cal, corr = ref["calibration"], eng.index.corrections  # the build's (index format 3)
            print(f"\n## {protocol}, {net}: null deviation 10/50/90 % {q(cal)}, 95 % {np.quantile(cal, 0.95):.2f}")
            print("| condition | deviation 10/50/90 % | base | coverage | no fallback | correction | unsure "
                  "| correction alone |")  # fmt: skip
            print("|---|---|---|---|---|---|---|---|")
            for cond in CONDITIONS:
                path = Path(folder) / net / f"{cond}.npz"
                if not path.is_file():
                    continue
                z = dict(np.load(path))
                dev = z["cov_dev_beta"]
                fire = p_high(dev[:, 0], cal) < DEFAULT_ALPHA
                big = p_high(dev[:, 0] - dev[:, -1], corr) < DEFAULT_ALPHA
                unsure = p_low(z["conf"], ref["conf"]) < DEFAULT_ALPHA
                cells = [f"{pooled(z, np.zeros(len(dev), np.int64))[0]:.1f}"]
                for m, fb in ((fire, True), (fire, False), (fire & big, True), (fire & unsure, True), (big, True)):
                    cells.append(f"{pooled(z, choose(z, cal, m, fb))[0]:.1f} ({100 * m.mean():.0f} %)")
                print(f"| {cond.replace('_', ' ')} | {q(dev[:, 0])} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
