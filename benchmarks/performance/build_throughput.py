"""Index build throughput against the bare segmenter forward on the same images, in one run.

    python benchmarks/performance/build_throughput.py --images DIR --segmenter NAME [--weights-dir W] [--n 40] \
        [--ray-workers 2]

With ``--ray-workers N`` also builds with ``--engine ray`` (N actors of one torch thread each, on a local Ray
instance started before the clock: its start-up is reported apart). Writes build_throughput.json beside this file.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[1]))

from app import imaging  # noqa: E402
from app.models.descriptors import get_descriptor  # noqa: E402
from app.models.registry import get_segmenter  # noqa: E402
from index_builder.build import build_index  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--images", type=Path, required=True)
    ap.add_argument("--segmenter", default="espnetv2-s2.0-cityscapes")
    ap.add_argument("--descriptor", default="thumbnail")
    ap.add_argument("--weights-dir", type=Path, default=None)
    ap.add_argument("--n", type=int, default=40)
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--ray-workers", type=int, default=0, help="also time --engine ray with this many actors")
    ap.add_argument("--out", type=Path, default=HERE / "build_throughput.json")
    args = ap.parse_args()
    files = imaging.list_images(args.images)[: args.n]
    seg = get_segmenter(args.segmenter, args.weights_dir)
    desc = get_descriptor(args.descriptor, seg)
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "refs"
        folder.mkdir()
        for f in files:
            shutil.copy(f, folder / f.name)
        imgs = [imaging.decode(f) for f in files]
        seg.run(imgs[:2])  # warm-up
        t0 = time.perf_counter()
        for i in range(0, len(imgs), args.batch_size):
            seg.run(imgs[i : i + args.batch_size])
        bare = time.perf_counter() - t0
        t0 = time.perf_counter()
        build_index(folder, Path(tmp) / "index", args.segmenter, args.descriptor, batch_size=args.batch_size,
                    progress=False, seg=seg, desc=desc)  # fmt: skip
        build = time.perf_counter() - t0
        ray_fig: dict[str, float] = {}
        if args.ray_workers:
            import ray

            t0 = time.perf_counter()
            ray.init(num_cpus=args.ray_workers, include_dashboard=False, log_to_driver=False)
            ray_fig["ray_start_s"] = round(time.perf_counter() - t0, 1)
            t0 = time.perf_counter()
            build_index(folder, Path(tmp) / "index-ray", args.segmenter, args.descriptor, batch_size=args.batch_size,
                        progress=False, weights_dir=args.weights_dir, threads=1, engine="ray",
                        workers=args.ray_workers)  # fmt: skip
            ray_s = time.perf_counter() - t0
            ray.shutdown()
            ray_fig.update(ray_workers=args.ray_workers, ray_build_img_s=round(len(files) / ray_s, 2),
                           ray_build_over_forward=round(bare / ray_s, 3))  # fmt: skip
    result = {"images": len(files), "segmenter": args.segmenter, "descriptor": args.descriptor,
              "batch_size": args.batch_size, "cores": os.cpu_count(),
              "bare_forward_img_s": round(len(files) / bare, 2), "build_img_s": round(len(files) / build, 2),
              "build_over_forward": round(bare / build, 3), **ray_fig, "command": " ".join(sys.argv)}  # fmt: skip
    print(json.dumps(result, indent=2))
    args.out.write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
