"""``simplace segment``: road masks (255 = road) for images or folders, optionally with the priors."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from app import imaging
from app.errors import UserError
from app.models.runtime import Execution
from app.progress import Progress


def _inputs(items: list[str]) -> list[Path]:
    out: list[Path] = []
    for it in items:
        p = Path(it)
        if p.is_dir():
            out.extend(imaging.list_images(p))
        elif p.is_file():
            out.append(p)
        else:
            raise UserError(f"{p} is neither an image file nor a folder")
    if not out:
        raise UserError("no images found in the given inputs")
    return out


def segment_paths(args: argparse.Namespace) -> int:
    files = _inputs(args.inputs)
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    engine = None
    seg = None
    if args.index is not None:
        from app.engine import DEFAULT_K, DEFAULT_L, DEFAULT_METHOD, Engine

        engine = Engine.from_index(args.index, args.weights_dir, args.threads, execution=Execution.of(args))
        engine.prepare()
        method = args.method or DEFAULT_METHOD
        k, l = args.k or DEFAULT_K, args.l or DEFAULT_L
    else:
        from app.models.registry import get_segmenter

        if args.segmenter is None:
            raise UserError("give --segmenter NAME (see `simplace models`) or --index DIR")
        seg = get_segmenter(args.segmenter, args.weights_dir, args.threads, execution=Execution.of(args))
    failed = 0
    bs = max(1, args.batch_size)
    with Progress(len(files), "segmenting") as bar:
        for start in range(0, len(files), bs):
            chunk = files[start : start + bs]
            images = []
            for f in chunk:
                try:
                    images.append((f, imaging.decode(f)))
                except imaging.ImageError as e:
                    print(f"skipped {f}: {e}", file=sys.stderr)
                    failed += 1
            masks: list[np.ndarray] = []
            if engine is not None:
                for _, img in images:
                    _, res = engine.query(img, method=method, k=k, l=l)
                    masks.append(res.road_mask)
            elif seg is not None and images:
                for lg in seg.logits_batch([im for _, im in images]):
                    masks.append(lg.argmax(0) == seg.road_class)
            for (f, img), mask in zip(images, masks, strict=True):
                (out / f"{f.stem}.png").write_bytes(imaging.mask_png(mask))
                if args.overlay:
                    (out / f"{f.stem}_overlay.png").write_bytes(imaging.encode_png(imaging.overlay(img, mask)))
            bar.update(len(chunk))
    print(f"wrote {len(files) - failed} masks to {out}" + (f" ({failed} skipped)" if failed else ""))
    return 1 if failed == len(files) else 0
