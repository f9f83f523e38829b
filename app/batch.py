"""``simplace segment``: road masks (255 = road) for images or folders, optionally with the priors."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import IO, Any

import numpy as np

from app import imaging
from app.errors import EXIT_SOME_REFUSED, UserError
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


#: ``segment --index`` writes each frame's answer here, one JSON object a line.
ANSWERS = "answers.jsonl"


def segment_paths(args: argparse.Namespace) -> int:
    """Masks for every image (255 = road); with ``--index`` also each frame's answer as a JSON line, and with
    ``--overlay`` pictures to look at. 0 when every image was written, EXIT_SOME_REFUSED when some were refused."""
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
    answers = (out / ANSWERS).open("w") if engine is not None else None
    try:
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
                if engine is not None and answers is not None:
                    for f, img in images:
                        _answer(engine, f, img, method, k, l, out, args.overlay, answers)
                elif seg is not None and images:
                    for (f, img), lg in zip(images, seg.logits_batch([im for _, im in images]), strict=True):
                        _write_mask(out, f, img, lg.argmax(0) == seg.road_class, args.overlay)
                bar.update(len(chunk))
    finally:
        if answers is not None:
            answers.close()
    written = len(files) - failed
    also = f", their answers to {out / ANSWERS}" if engine is not None else ""
    print(f"wrote {written} masks to {out}{also}" + (f" ({failed} of {len(files)} refused)" if failed else ""))
    if failed:
        print(f"simplace: {failed} of {len(files)} inputs were refused (listed above)", file=sys.stderr)
        return EXIT_SOME_REFUSED
    return 0


def _write_mask(out: Path, f: Path, img: np.ndarray, mask: np.ndarray, overlay: bool) -> None:
    (out / f"{f.stem}.png").write_bytes(imaging.mask_png(mask))
    if overlay:
        (out / f"{f.stem}_overlay.png").write_bytes(imaging.encode_png(imaging.overlay(img, mask)))


def _answer(engine: Any, f: Path, img: np.ndarray, method: str, k: int, l: int, out: Path, overlay: bool,
            answers: IO[str]) -> None:  # fmt: skip
    """One frame through the engine: its mask, its answer's JSON line, and with ``overlay`` the debug view's
    pictures (the fused road over the image, the template's road over it, the prior's weight)."""
    from app.answer import answer_fields

    a = engine.analyse(img, k, l)
    r = engine.apply(a, method)
    _write_mask(out, f, img, r.road_mask, overlay)
    h, w = img.shape[:2]
    line = {"file": str(f), "image": {"width": w, "height": h}, "road_fraction": round(float(r.road_mask.mean()), 6),
            **answer_fields(engine, a, r, method, k)}  # fmt: skip
    answers.write(json.dumps(line) + "\n")
    if not overlay:
        return
    template = r.template_road_mask()
    if template is not None:
        (out / f"{f.stem}_template.png").write_bytes(imaging.encode_png(imaging.overlay(img, template)))
    weight = r.prior_weight_map()
    if weight is not None:
        (out / f"{f.stem}_weight.png").write_bytes(imaging.weight_png(weight))
