"""Calibrate an index on a deployment's own camera: the default's null statistics from the fleet's frames.

    simplace index calibrate --index DIR --images FLEET_FRAMES [--meta CSV] [--name NAME]
    simplace index calibrate --index DIR --geometry HxW [--name NAME]
    simplace index calibrate --index DIR --clear

The default's tests ask how unusual a query is against frames where the network is known to work: the
coverage deviation from the top-l neighbours, the prior's correction of it, and the mean confidence.
A build measures them on the references themselves, so they describe the references' camera. Ordinary,
unlabelled frames from the fleet's camera (daylight, the network working) measure them for that camera
instead: each frame is segmented, described and searched against the index like a query, and its three
statistics are computed exactly as the build computes a reference's (at the stored resolution, on the
part of the grid its aspect sees, ``Engine.reference_window``). Run on the references themselves it reproduces
the build's statistics, so the answers do not change. The index then carries the calibration (manifest
``camera_calibration``, ``/version``), queries of that camera's geometry are tested against it, and
``--clear`` returns to the references' own. It keeps each tested frame's rows (``FrameRows``: descriptor,
coverage, labels at the stored resolution, place), so that ``index add|remove`` measures it again against
the changed references without the network or the frames (``statistics.frames_null``, also what a
calibration computes).

Before a fleet has frames, ``--geometry HxW`` gives the null for its frame size from the index's stored rows
alone (no forward): each reference is measured as a query of that size sees the references, through the
window of its aspect (``statistics.null_through_window``), against the neighbours the build found for it.
At the references' own geometry that is the build's null itself.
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
from app.core.fusion import argmax_labels
from app.engine import Engine
from app.errors import UserError
from app.progress import Progress
from app.store.failpoints import failpoint
from app.store.format import window_entry
from app.store.locks import writer_lock
from app.store.reader import ReferenceIndex
from app.store.writer import write_camera_calibration
from index_builder.build import refused, scan_sources, thumbnail_size
from index_builder.rows import downsample_logits
from index_builder.statistics import (
    CALIBRATION_K,
    CALIBRATION_L,
    CALIBRATION_SAMPLE,
    Calibration,
    FrameRows,
    StoredSet,
    frame_labels_dtype,
    frames_null,
    geometry_null,
)

#: Fewer frames than this cannot reach the default's alpha = 0.05 (p-values start at 1 / (n + 1)).
MIN_FRAMES = 20


class CalibrationError(UserError):
    code = "calibration_error"


def frame_row(eng: Engine, image: NDArray[np.uint8], window: tuple[slice, slice] | None
              ) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.integer], float]:  # fmt: skip
    """One frame's rows (descriptor, class coverage, labels at the stored resolution over ``window``, None: the
    whole grid) and mean confidence, as the build keeps a reference's: nothing of it depends on the references."""
    a = eng.analyse(image, 1, 2)  # the forward and the descriptor; the frame's neighbours are found later
    n_classes = a.query_logits.shape[0]
    h, w = eng.index.manifest["store_resolution"]
    rows, cols = window or (slice(0, int(h)), slice(0, int(w)))
    small = downsample_logits(a.query_logits[None], (rows.stop - rows.start, cols.stop - cols.start))[0]
    labels = argmax_labels(np.asarray(small, dtype=np.float32)).astype(frame_labels_dtype(n_classes))
    coverage = eng.query_coverage(a).astype(np.float32)  # as the build stores it
    return np.asarray(a.descriptor, np.float32), coverage, labels, float(np.float32(eng.query_confidence(a)))


def calibrate(index: Path, images: Path, meta: Path | None = None, place_pattern: str | None = None,
              name: str | None = None, weights_dir: Path | None = None, threads: int | None = None,
              progress: bool = True, wait_s: float = 0.0) -> dict[str, Any]:  # fmt: skip
    """Measure the null statistics on ``images`` and store them in ``index`` (a new version, under the index's
    writer lock, waiting up to ``wait_s`` for another writer); returns the manifest's entry."""
    with writer_lock(index, "calibrate", wait_s):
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
        window = eng.window_for(sources[0].size)  # one size, so one window
        picked = set(np.linspace(0, len(sources) - 1, min(len(sources), CALIBRATION_SAMPLE)).astype(np.int64).tolist())
        conf = np.zeros(len(sources), dtype=np.float32)
        kept: list[tuple[NDArray[Any], ...]] = []
        places: list[str] = []
        thumb_size = thumbnail_size(sources[0].size)  # as a build keeps references'
        thumbs: list[NDArray[np.uint8]] = []
        digest = hashlib.sha256()
        bar = Progress(len(sources), "segmenting", unit="img", enabled=progress)
        for i, src in enumerate(sources):
            img = imaging.decode(src.path)
            digest.update(src.name.encode() + hashlib.sha256(img.tobytes()).digest())
            d, cov, lab, conf[i] = frame_row(eng, img, window)
            if i in picked:
                kept.append((d, cov, lab))
                places.append(src.place)
                thumbs.append(imaging.thumbnail(img, thumb_size))
            bar.update(1)
        bar.close()
        descs, covs, labs = (np.stack([r[i] for r in kept]) for i in range(3))
        frames = FrameRows(descs, covs, labs, np.asarray(places, dtype=np.str_))
        dev, corr = frames_null(frames, StoredSet.of_index(eng.index), window, progress)
        failpoint("calibration")
        info = {
            "name": name or images.name,
            "images": len(sources),
            "tested": len(kept),
            "measured_against": len(eng.index),
            "image_size": list(sources[0].size),
            "window": window_entry(window),
            "thumbnail_size": list(thumb_size),
            "frames_sha256": digest.hexdigest(),
            "skipped": len(skipped),
            "l": CALIBRATION_L,
            "k": CALIBRATION_K,
            "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        }
        write_camera_calibration(index, [np.sort(dev), np.sort(corr), conf, *frames.arrays(), np.stack(thumbs)], info)
        return info


def parse_size(text: str) -> tuple[int, int]:
    """``HxW`` (e.g. ``375x1242``) -> (H, W), or a CalibrationError saying what to give."""
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise CalibrationError(
            f"--geometry takes a frame size as HxW, height first (e.g. 375x1242), got {text!r}"
        ) from None
    if min(h, w) < 1:
        raise CalibrationError(f"--geometry needs a positive height and width, got {text!r}")
    return h, w


def calibrate_geometry(index: Path, size: tuple[int, int], name: str | None = None,
                       progress: bool = True, wait_s: float = 0.0) -> dict[str, Any]:  # fmt: skip
    """The null for queries of ``size`` (H, W) from the stored references (no frames); returns the manifest's entry."""
    with writer_lock(index, "calibrate --geometry", wait_s):
        idx = ReferenceIndex(index)
        rows = idx.statistics_rows()
        if rows is None:
            raise CalibrationError(f"{index} keeps no per-reference statistics (an older build): rebuild it, or "
                                   "calibrate on the camera's frames with --images")  # fmt: skip
        grid = (int(idx.manifest["store_resolution"][0]), int(idx.manifest["store_resolution"][1]))
        cal = Calibration(rows["calibration_rows"], rows["calibration_neighbours"], rows["calibration_coverages"])
        arrays, info = geometry_null(idx.logits, idx.reference_null[2], cal, idx.fusion_classes, grid,
                                     idx.reference_aspect, size, name, progress)  # fmt: skip
        failpoint("calibration")
        write_camera_calibration(index, arrays, info)
        return info


def main(args: argparse.Namespace) -> int:
    if args.clear:
        with writer_lock(args.index, "calibrate --clear", args.wait):
            write_camera_calibration(args.index, None, {})
        print(f"{args.index}: camera calibration removed; the tests use the references' own statistics")
        return 0
    if getattr(args, "geometry", None) is not None:
        if args.images is not None:
            raise CalibrationError("give --images (the camera's frames) or --geometry (its frame size), not both")
        info = calibrate_geometry(args.index, parse_size(args.geometry), args.name, wait_s=args.wait)
        print(f"{args.index}: calibrated for {info['image_size'][1]}x{info['image_size'][0]} frames from "
              f"{info['tested']} references ({info['name']}); reload the service (SIGHUP) to use it")  # fmt: skip
        return 0
    if args.images is None:
        raise CalibrationError("give --images (the fleet camera's ordinary frames), --geometry HxW, or --clear")
    info = calibrate(args.index, args.images, args.meta, args.place_pattern, args.name, args.weights_dir,
                     args.threads, wait_s=args.wait)  # fmt: skip
    print(f"{args.index}: calibrated on {info['images']} frames of {info['image_size'][1]}x{info['image_size'][0]} "
          f"({info['name']}); reload the service (SIGHUP) to use it")  # fmt: skip
    return refused(int(info["skipped"]), int(info["skipped"]) + int(info["images"]), "frames")
