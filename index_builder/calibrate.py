"""Calibrate an index on a deployment's own camera: the default's null statistics from the fleet's frames.

    simplace index calibrate --index DIR --images FLEET_FRAMES [--meta CSV] [--name NAME]
    simplace index calibrate --index DIR --clear

The default's tests ask how unusual a query is against frames where the network is known to work: the
coverage deviation from the top-l neighbours, the prior's correction of it, and the mean confidence.
A build measures them on the references themselves, so they describe the references' camera. Ordinary,
unlabelled frames from the fleet's camera (daylight, the network working) measure them for that camera
instead: each frame is segmented, described and searched against the index like a query, and its three
statistics are computed exactly as the build computes a reference's (at the stored resolution, on the
part of the grid its aspect sees, ``app.core.geometry``). Run on the references themselves it reproduces
the build's statistics, so the answers do not change. The index then carries the calibration (manifest
``camera_calibration``, ``/version``), queries of that camera's geometry are tested against it, and
``--clear`` returns to the references' own.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import hashlib
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from app import imaging
from app.core import geometry
from app.core.calibrated import CONFIDENCE_STRIDE, coverage_deviation, mean_confidence, prior_correction
from app.core.fusion import argmax_labels, coverage, template_mean, union_mask
from app.engine import Engine
from app.errors import UserError
from app.progress import Progress
from app.store.index import StoreError, write_camera_calibration
from index_builder.build import CALIBRATION_K, CALIBRATION_L, CALIBRATION_SAMPLE, scan_sources
from index_builder.rows import downsample_logits

#: Fewer frames than this cannot reach the default's alpha = 0.05 (p-values start at 1 / (n + 1)).
MIN_FRAMES = 20


class CalibrationError(UserError):
    code = "calibration_error"


def frame_statistics(eng: Engine, image: NDArray[np.uint8], place: str | None) -> tuple[float, float, float]:
    """(coverage deviation, prior correction, mean confidence) of one frame, as the build measures a reference's."""
    idx = eng.index
    out = eng.segmenter.run([image])
    logits = out.logits[0]
    desc = eng.descriptor.describe_batch([image], out.features if eng.descriptor.needs_features else None)[0]
    n_classes = logits.shape[0]
    own = coverage(argmax_labels(logits), n_classes).astype(np.float32).astype(np.float64)  # as stored
    confidence = float(np.float32(mean_confidence(logits, CONFIDENCE_STRIDE)))
    l = min(CALIBRATION_L, len(idx) - 1)
    others = len(idx) - int(np.count_nonzero(idx.places == place)) if place is not None else len(idx)
    try:  # the frame's own place is left out where enough others remain, as the build leaves a reference's
        ns = idx.search(desc, l, exclude_place=place if others >= l else None)
    except StoreError as e:
        raise CalibrationError(str(e)) from e
    keep = np.asarray([n.id for n in ns], dtype=np.int64)
    grid = tuple(idx.manifest["store_resolution"])
    rows, cols = geometry.aspect_window((int(grid[0]), int(grid[1])), idx.reference_aspect, image.shape[:2])
    if (rows.stop - rows.start, cols.stop - cols.start) == grid:  # the references' aspect: as the build does
        cl = np.asarray(idx.coverage[keep], dtype=np.float64).mean(0)
    else:  # another aspect: the neighbours' proportions inside the frame's window, as a query's are read
        cl = geometry.window_coverages(idx.stored_logits(keep.tolist()), (rows, cols), n_classes).mean(0)
    small = downsample_logits(logits[None], (rows.stop - rows.start, cols.stop - cols.start))[0]
    a_i = argmax_labels(np.asarray(small, dtype=np.float32))
    tmpl = template_mean(idx.stored_logits(sorted(keep[:CALIBRATION_K].tolist()), float32=True))
    a_s = argmax_labels(np.ascontiguousarray(tmpl[:, rows, cols]))
    union = union_mask(a_i, a_s, idx.fusion_classes)
    return coverage_deviation(own, cl), prior_correction(a_i, a_s, union, cl, n_classes), confidence


def calibrate(index: Path, images: Path, meta: Path | None = None, place_pattern: str | None = None,
              name: str | None = None, weights_dir: Path | None = None, threads: int | None = None,
              progress: bool = True) -> dict[str, Any]:  # fmt: skip
    """Measure the null statistics on ``images`` and store them in ``index``; returns the manifest's entry."""
    eng = Engine.from_index(index, weights_dir, threads)
    sources, skipped = scan_sources(images, None, meta, place_pattern, None)
    if len(sources) < MIN_FRAMES:
        raise CalibrationError(
            f"{images} has {len(sources)} usable frames; a calibration needs at least {MIN_FRAMES} (the tests' "
            "p-values start at 1 / (n + 1), so fewer can never reach alpha = 0.05): add ordinary frames"
        )
    sizes = {s.size for s in sources}
    if len(sizes) > 1:
        raise CalibrationError(f"the frames come in {len(sizes)} sizes ({sorted(sizes)[:3]}...): calibrate one "
                               "camera at a time, with its frames at one size")  # fmt: skip
    picked = np.unique(np.linspace(0, len(sources) - 1, min(len(sources), CALIBRATION_SAMPLE)).astype(np.int64))
    dev, corr = np.zeros(len(picked)), np.zeros(len(picked))
    conf = np.zeros(len(sources), dtype=np.float32)
    digest = hashlib.sha256()
    bar = Progress(len(sources), "calibrating", unit="img", enabled=progress)
    j = 0
    for i, src in enumerate(sources):
        img = imaging.decode(src.path)
        digest.update(src.name.encode() + hashlib.sha256(img.tobytes()).digest())
        d, c, conf[i] = frame_statistics(eng, img, src.place)
        if j < len(picked) and picked[j] == i:
            dev[j], corr[j] = d, c
            j += 1
        bar.update(1)
    bar.close()
    info = {
        "name": name or images.name,
        "images": len(sources),
        "tested": len(picked),
        "image_size": list(sources[0].size),
        "frames_sha256": digest.hexdigest(),
        "skipped": len(skipped),
        "l": CALIBRATION_L,
        "k": CALIBRATION_K,
        "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
    }
    write_camera_calibration(index, [np.sort(dev), np.sort(corr), conf], info)
    return info


def main(args: argparse.Namespace) -> int:
    if args.clear:
        write_camera_calibration(args.index, None, {})
        print(f"{args.index}: camera calibration removed; the tests use the references' own statistics")
        return 0
    if args.images is None:
        raise CalibrationError("give --images (the fleet camera's ordinary frames), or --clear")
    info = calibrate(args.index, args.images, args.meta, args.place_pattern, args.name, args.weights_dir,
                     args.threads)  # fmt: skip
    print(f"{args.index}: calibrated on {info['images']} frames of {info['image_size'][1]}x{info['image_size'][0]} "
          f"({info['name']}); reload the service (SIGHUP) to use it")  # fmt: skip
    return 0
