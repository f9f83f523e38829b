"""Would server-side micro-batching pay on CPU? Forward throughput against batch size, in one run.

    python benchmarks/performance/batching.py --images DIR [--segmenter NAME] [--weights-dir W] [--threads 1]

Micro-batching trades latency (waiting for a batch to fill) for throughput; it is worth a setting only
if a batch of B frames runs clearly faster than B single forwards. Measures images/s of
``Segmenter.run`` for batch sizes 1, 2 and 4 on the same frames, interleaved round by round so that
drift on a shared machine hits every size alike. Writes batching.json beside this file.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[1]))

from app import imaging  # noqa: E402
from app.models.registry import get_segmenter  # noqa: E402

SIZES = (1, 2, 4)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--images", type=Path, required=True)
    ap.add_argument("--segmenter", default="espnetv2-s2.0-cityscapes")
    ap.add_argument("--weights-dir", type=Path, default=None)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (the service's default is 1)")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--out", type=Path, default=HERE / "batching.json")
    args = ap.parse_args()
    seg = get_segmenter(args.segmenter, args.weights_dir, args.threads)
    imgs = [imaging.decode(f) for f in imaging.list_images(args.images)[:8]]
    seg.run(imgs[:4])  # warm-up
    per_size: dict[int, list[float]] = {b: [] for b in SIZES}
    for _ in range(args.rounds):
        for b in SIZES:
            t0 = time.perf_counter()
            for i in range(0, len(imgs), b):
                seg.run(imgs[i : i + b])
            per_size[b].append(len(imgs) / (time.perf_counter() - t0))
    med = {b: statistics.median(v) for b, v in per_size.items()}
    result = {
        "segmenter": args.segmenter,
        "threads": args.threads,
        "cores": os.cpu_count(),
        "images_per_round": len(imgs),
        "rounds": args.rounds,
        "img_s_median": {str(b): round(v, 2) for b, v in med.items()},
        "speedup_over_batch_1": {str(b): round(v / med[1], 3) for b, v in med.items()},
        "command": " ".join(sys.argv),
    }
    print(json.dumps(result, indent=2))
    args.out.write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
