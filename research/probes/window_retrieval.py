"""Does a wide band, described through its window, look like the frame it was cut from? (NOTES.md section 16)

    python -m research.probes.window_retrieval --work /tmp/simplace-eval --assets ../shared/assets \
        --network espnetv2-s2.0-cityscapes [--descriptor thumbnail|encoder-grid] [--camera wide] [--limit N]

Each indexed reference is taken as ``--camera`` would take it and compared with its own stored
descriptor: as a whole frame (``retrieval_fit`` frame) and on the layout cells its window holds
(``window``). Printed: the cosine of each against the reference's own stored values (median and range), and
how often the reference itself is the top match of the whole index (no exclusion), each way. A band that
does not find its own frame compares unlike parts of the scene.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from app.core import geometry
from app.engine import Engine
from app.evaluation.cameras import CAMERAS, apply_camera
from app.imaging import decode
from benchmarks.accuracy import prepare


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=Path("/tmp/simplace-eval"), help="the Table I command's --work")
    ap.add_argument("--assets", type=Path, required=True)
    ap.add_argument("--network", default="espnetv2-s2.0-cityscapes")
    ap.add_argument("--descriptor", default="thumbnail")
    ap.add_argument("--camera", default="wide", choices=sorted(CAMERAS))
    ap.add_argument("--limit", type=int, default=None, help="the first N references only")
    args = ap.parse_args()
    eng = Engine.from_index(prepare.index_dir(args.work, args.network, args.descriptor), args.assets / "weights",
                            verify=False, retrieval_fit="window")  # fmt: skip
    refs, idx = prepare.data_dir(args.work) / "refs", eng.index
    grid = idx.manifest["store_resolution"]
    cos: dict[str, list[float]] = {"frame": [], "window": []}
    own_top = {"frame": 0, "window": 0}
    for i, ref in enumerate(idx.references[: args.limit]):
        img = decode(refs / ref.name)
        band, _ = apply_camera(img, np.zeros(img.shape[:2], np.int64), args.camera)
        window = eng.window_for(band.shape[:2])
        if window is None:
            raise SystemExit(f"camera {args.camera!r} keeps the references' geometry: there is no window to compare")
        features = eng.segmenter.run([band]).features if eng.descriptor.needs_features else None
        stored = np.asarray(idx.descriptors[i], dtype=np.float32)
        whole = eng.descriptor.describe_batch([band], features)[0]
        part = eng.descriptor.describe_window(band, geometry.window_fractions(window, (int(grid[0]), int(grid[1]))),
                                              features)  # fmt: skip
        if part is None:
            raise SystemExit(f"{args.descriptor} has no layout cell wholly inside the window")
        values, mask = part
        cos["frame"].append(float(whole @ stored))
        cos["window"].append(float(values[mask] @ stored[mask] / np.linalg.norm(stored[mask])))
        own_top["frame"] += idx.search(whole, 1)[0].id == i
        own_top["window"] += idx.search(values, 1, dims=mask)[0].id == i
    n = len(cos["frame"])
    print(f"{args.network}, {args.descriptor}, {args.camera} camera: {n} references against their own stored rows")
    print("| retrieval | cosine to its own frame: median (min..max) | its own frame is the top match |")
    print("|---|---|---|")
    for fit, c in cos.items():
        print(f"| {fit} | {np.median(c):.2f} ({min(c):.2f}..{max(c):.2f}) | {own_top[fit]} of {n} |")


if __name__ == "__main__":
    main()
