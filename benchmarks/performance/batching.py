"""Would server-side micro-batching pay on CPU? Forward throughput against batch size, in one run.

    python benchmarks/performance/batching.py --images DIR [--segmenter NAME] [--weights-dir W] [--threads 1]
    python benchmarks/performance/batching.py --images DIR --padding 16,64,256 --out batching_padding.json

Micro-batching trades latency (waiting for a batch to fill) for throughput; it is worth a setting only
if a batch of B frames runs clearly faster than B single forwards. Measures images/s of
``Segmenter.run`` for batch sizes 1, 2 and 4 on the same frames, interleaved round by round so that
drift on a shared machine hits every size alike. Writes batching.json beside this file.

``--padding``: what batching frames of different sizes by padding would cost instead of one bucket per
size (``app/models/batching.py``). Each frame's network input is padded at the bottom and right by each
amount with zeros (the mean colour after standardising, as the stride's padding is), run eagerly, and the
padding cut off again; the labels are compared with the unpadded forward's, everywhere and on its road,
with the padded forward's time against the unpadded one's.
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

import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402

from app import imaging  # noqa: E402
from app.models.registry import get_segmenter  # noqa: E402
from app.models.segmenter import Segmenter  # noqa: E402

SIZES = (1, 2, 4)


def padding(seg: Segmenter, imgs: list[np.ndarray], pads: list[int]) -> dict[str, object]:
    """Per padding: the share of labels and of road labels that padding changes, and its forward's time."""
    xs = [seg.preprocessing.to_tensor([im]) for im in imgs]
    times: dict[int, list[float]] = {p: [] for p in (0, *pads)}
    changed: dict[int, list[tuple[float, float]]] = {p: [] for p in pads}
    with torch.inference_mode():
        for pad in times:  # warm-up: each input shape once
            seg.forward_fn(F.pad(xs[0], (0, pad, 0, pad)))
        for x in xs:  # frame by frame, every padding in turn: drift hits them alike
            h, w = x.shape[2:]
            labels = {}
            for pad in times:
                t0 = time.perf_counter()
                logits = seg.forward_fn(F.pad(x, (0, pad, 0, pad)))[0]
                times[pad].append(time.perf_counter() - t0)
                labels[pad] = logits[:, :, :h, :w].argmax(1)  # the padding cut off again
            ref = labels[0]
            for pad in pads:
                got = labels[pad]
                road = (ref == seg.road_class) | (got == seg.road_class)
                road_share = float((got != ref)[road].float().mean()) if road.any() else 0.0
                changed[pad].append((float((got != ref).float().mean()), road_share))
    out: dict[str, object] = {"input": "x".join(map(str, xs[0].shape[2:]))}
    for pad in pads:
        out[str(pad)] = {
            "labels_changed": round(statistics.mean(c for c, _ in changed[pad]), 5),
            "labels_changed_max": round(max(c for c, _ in changed[pad]), 5),
            "road_labels_changed": round(statistics.mean(r for _, r in changed[pad]), 5),
            "time_over_unpadded": round(statistics.median(times[pad]) / statistics.median(times[0]), 3),
        }
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--images", type=Path, required=True)
    ap.add_argument("--segmenter", default="espnetv2-s2.0-cityscapes")
    ap.add_argument("--weights-dir", type=Path, default=None)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (the service's default is 1)")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--padding", default=None, help="comma-separated pixels: measure padding instead of batching")
    ap.add_argument("--out", type=Path, default=HERE / "batching.json")
    args = ap.parse_args()
    seg = get_segmenter(args.segmenter, args.weights_dir, args.threads)
    imgs = [imaging.decode(f) for f in imaging.list_images(args.images)[:8]]
    if args.padding:
        res = {"segmenter": args.segmenter, "threads": args.threads, "frames": len(imgs),
               "padding": padding(seg, imgs, [int(p) for p in args.padding.split(",")]),
               "command": " ".join(sys.argv)}  # fmt: skip
        print(json.dumps(res, indent=2))
        args.out.write_text(json.dumps(res, indent=2))
        return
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
