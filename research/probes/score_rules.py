"""Score prior-weight rules offline from ``explore_evidence.py``'s per-frame records (NOTES.md section 4).

    python -m research.probes.score_rules --explore /tmp/simplace-eval/explore

Prints, per network and condition, the pooled road IoU at a constant weight for every frame (0, 0.1, ...,
1: a diagnosis, not a rule), then the IoU of each rule on the same grid of tenths:

- ``previous``: beta from the query's p-value (``prior+query-evidence``);
- ``least@a``: 0 where the query passes at alpha = 0.05, else the first tenth whose answer reaches p >= a;
- ``least+conf@0.05``: the same where the coverage *and* the confidence test must pass (either failing
  at the query counts as failing);
- ``least+conf@min``: the same with the confidence test failing only below every reference (NOTES.md
  section 5: one weight for the whole frame, rejected for the per-pixel weight).

Then the share of frames less confident than every reference, and the best *fitted* frame rule on the
confidence (a threshold and one weight for every frame below it, searched over these very frames so that
clean day, fog and rain lose at most 0.5 and real dusk nothing): a bound on what the records allow, not
a rule.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from app.core.calibrated import DEFAULT_ALPHA, prior_weight
from research.common import CONDITIONS, p_high, p_low, pooled


def first_passing(ok: NDArray[np.bool_]) -> NDArray[np.int64]:
    """Per frame, the first grid index that passes; the last (beta = 1) where none does."""
    return np.where(ok.any(1), ok.argmax(1), ok.shape[1] - 1)


def rules(z: dict[str, NDArray], ref: dict[str, NDArray]) -> dict[str, NDArray[np.int64]]:
    cal = ref["calibration"]
    p = p_high(z["cov_dev_beta"], cal)  # (frames, 11): the answer's p-value at each tenth
    pc = p_low(z["conf_beta"], ref["conf"])
    fails = p[:, 0] < DEFAULT_ALPHA
    betas = np.array([prior_weight(float(x), cal.size) for x in p[:, 0]])
    out = {"previous": np.rint(betas * 10).astype(np.int64)}
    for a in (0.05, 0.25):
        out[f"least@{a}"] = np.where(fails, first_passing(p >= a), 0)
    either = fails | (pc[:, 0] < DEFAULT_ALPHA)
    out["least+conf@0.05"] = np.where(either, first_passing((p >= DEFAULT_ALPHA) & (pc >= DEFAULT_ALPHA)), 0)
    lowest = 1.5 / (ref["conf"].size + 1)  # below every reference
    either = fails | (pc[:, 0] < lowest)
    out["least+conf@min"] = np.where(either, first_passing((p >= DEFAULT_ALPHA) & (pc >= lowest)), 0)
    return out


def fitted_confidence_rule(data: dict[str, dict[str, NDArray]]) -> tuple[float, float, dict[str, float]] | None:
    """(threshold, weight, change per condition) of the best snow gain under the harm limits, or None."""
    if "snow" not in data:
        return None
    base = {c: 100 * z["inter"][:, 0].sum() / z["union"][:, 0].sum() for c, z in data.items()}
    limits = {"clean_day": -0.5, "fog": -0.5, "rain": -0.5, "real_dusk": 0.0}
    every = np.concatenate([z["conf"] for z in data.values()])
    best: tuple[float, float, dict[str, float]] | None = None
    for t in np.quantile(every, np.linspace(0, 1, 201)):
        for j in range(1, 11):
            change = {c: pooled(z, np.where(z["conf"] < t, j, 0))[0] - base[c] for c, z in data.items()}
            ok = all(change[c] >= lim for c, lim in limits.items() if c in change)
            if ok and (best is None or change["snow"] > best[2]["snow"]):
                best = (float(t), j / 10, change)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--explore", type=Path, required=True, help="explore_evidence.py's --out folder")
    args = ap.parse_args()
    for net in sorted(d for d in args.explore.iterdir() if d.is_dir()):
        ref = dict(np.load(net / "references.npz"))
        cols = [c for c in CONDITIONS if (net / f"{c}.npz").is_file()]
        data = {c: dict(np.load(net / f"{c}.npz")) for c in cols}
        print(f"\n== {net.name}: pooled road IoU at a constant weight 0, 0.1, ..., 1")
        for c, z in data.items():
            print(f"{c:10s} " + " ".join(f"{v:5.1f}" for v in 100 * z["inter"].sum(0) / z["union"].sum(0)))
        print(f"== {net.name}: rules (IoU, % of frames worse by > 5)")
        scored = {c: {k: pooled(z, i) for k, i in rules(z, ref).items()} for c, z in data.items()}
        for name in scored[cols[0]]:
            cells = (f"{c}: {scored[c][name][0]:5.1f} ({scored[c][name][1]:.0f}%)" for c in cols)
            print(f"{name:16s} " + " ".join(cells))
        below = (f"{c}: {100 * float(np.mean(z['conf'] < ref['conf'].min())):.0f}%" for c, z in data.items())
        print(f"== {net.name}: frames less confident than every reference: " + " ".join(below))
        fit = fitted_confidence_rule(data)
        if fit is not None:
            t, b, change = fit
            changes = " ".join(f"{c}: {v:+.1f}" for c, v in change.items())
            print(f"== {net.name}: fitted on these frames: confidence < {t:.3f} -> weight {b:.1f}: {changes}")


if __name__ == "__main__":
    main()
