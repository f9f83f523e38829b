"""What an add and a remove cost against building the changed set again, and whether they give the same index.

    python benchmarks/performance/index_growth.py --synthetic 10000            # the suite's fast synthetic network
    python benchmarks/performance/index_growth.py --images DIR --segmenter NAME --descriptor encoder-grid \
        --weights-dir W                                                          # a real network on real frames

A share (``--add-share``, 1 %) of the references is held back as B. In one run: a build of A, an add of B to it,
a build of A + B (the rebuild an add replaces), and a remove of B from that build (against a build of A). The
figures are ratios of wall time within the run; the equality columns compare the add with the rebuild and the
remove with the build of A (stored rows by name, set-wide statistics, calibration). Writes index_growth.json
(or ``--out``) beside this file.

``--calibrate-frames DIR`` also calibrates A on a camera's frames (``index calibrate --images``) before the add, and
the build of A + B on the same frames before the remove: the add and the remove then measure each calibration again
from the rows it keeps of the frames, and the run compares what they carry with calibrating the changed set on the
frames (the build of A + B's, and A's), and times the calibration itself.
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
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[1]))

from app import imaging  # noqa: E402
from app.store.format import CAMERA_FRAME_FILES, calibration_window, resolve_index  # noqa: E402
from app.store.reader import ReferenceIndex  # noqa: E402
from index_builder.build import build_index  # noqa: E402
from index_builder.calibrate import calibrate  # noqa: E402
from index_builder.grow import add_references, remove_references  # noqa: E402
from index_builder.statistics import FrameRows, StoredSet, frames_null  # noqa: E402

ROWS = ("logits", "coverage", "descriptors", "confidence")
SET_WIDE = ("calibration", "corrections", "sigma_ref", "mean_logits")


def _synthetic(folder: Path, n: int, per_place: int, size: tuple[int, int]) -> str:
    """``n`` synthetic street scenes (places of ``per_place``) and the suite's synthetic TorchScript network."""
    from PIL import Image

    from tests.helpers import synthetic_scene, synthetic_torchscript

    folder.mkdir(parents=True)
    for i in range(n):
        Image.fromarray(synthetic_scene(i, *size)).save(folder / f"p{i // per_place:05d}_{i:06d}.png", compress_level=1)
    return str(synthetic_torchscript(folder.parent / "net"))


def _split(files: list[Path], share: float, per_place: int | None) -> tuple[list[Path], list[Path]]:
    """B: the last whole places (synthetic), or every k-th frame (real), about ``share`` of the set."""
    n_b = max(1, round(len(files) * share))
    if per_place:
        return files[:-n_b], files[-n_b:]
    step = len(files) // n_b
    b = files[step - 1 :: step][:n_b]
    return [f for f in files if f not in set(b)], b


def _link(files: list[Path], folder: Path) -> Path:
    folder.mkdir(parents=True)
    for f in files:
        os.symlink(f.resolve(), folder / f.name)
    return folder


def _own(x: ReferenceIndex, a: str) -> Any:
    """An index's array ``a``, with the references' own null where a camera calibration stands in for it."""
    return dict(zip(("calibration", "corrections", "confidence"), x.reference_null, strict=True)).get(a, getattr(x, a))


def _compare(x: ReferenceIndex, y: ReferenceIndex) -> dict[str, Any]:
    """Rows by name: identical or not; set-wide arrays: the largest absolute difference."""
    ids_y = {r.name: r.id for r in y.references}
    same_names = sorted(ids_y) == sorted(r.name for r in x.references)
    rows_equal = same_names and all(
        np.array_equal(np.asarray(_own(x, a)[r.id]), np.asarray(_own(y, a)[ids_y[r.name]]))
        for r in x.references
        for a in ROWS
    )
    diffs = {a: _max_difference(_own(x, a), _own(y, a)) for a in SET_WIDE}
    return {"same_references": same_names, "rows_identical": rows_equal, "max_abs_difference": diffs}


def _max_difference(x: Any, y: Any) -> float | None:
    return float(np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64)).max()) if x.shape == y.shape else None


def _compare_camera(carried: ReferenceIndex, again: ReferenceIndex) -> dict[str, Any]:
    """A calibration an add or a remove measured again against the frames calibrated on the changed set anew."""
    cam = carried.manifest["camera_calibration"]
    names = ("calibration", "corrections")
    diffs = {a: _max_difference(getattr(carried, a), getattr(again, a)) for a in names}
    return {
        "carried": cam["measured_against"] == len(carried),
        "frames_tested": cam["tested"],
        "max_abs_difference": diffs,
        "identical": all(np.array_equal(getattr(carried, a), getattr(again, a)) for a in names),
    }


def _remeasure_s(idx: ReferenceIndex) -> float:
    """Seconds to measure a calibration on frames again against ``idx`` from the rows it keeps (an add's share)."""
    rows, cam = idx.camera_frame_rows(), idx.manifest["camera_calibration"]
    assert rows is not None
    return _timed(frames_null, FrameRows(*rows), StoredSet.of_index(idx), calibration_window(cam))[1]


def _timed(fn: Any, *args: Any, **kw: Any) -> tuple[Any, float]:
    t0 = time.perf_counter()
    out = fn(*args, **kw)
    return out, time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--synthetic", type=int, default=0, help="this many synthetic references (instead of --images)")
    ap.add_argument("--images", type=Path, default=None, help="folder of real reference frames")
    ap.add_argument("--segmenter", default="espnetv2-s2.0-cityscapes")
    ap.add_argument("--descriptor", default="thumbnail")
    ap.add_argument("--weights-dir", type=Path, default=None)
    ap.add_argument("--add-share", type=float, default=0.01, help="share of the references added (and removed)")
    ap.add_argument("--per-place", type=int, default=50, help="synthetic frames per place")
    ap.add_argument("--size", default="240x320", help="synthetic frame HxW")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--work", type=Path, default=None, help="keep the indexes in this (new) folder")
    ap.add_argument("--calibrate-frames", type=Path, default=None,
                    help="a camera's frames: carry a calibration on them through the add and the remove")  # fmt: skip
    args = ap.parse_args()
    if bool(args.synthetic) == (args.images is not None):
        ap.error("give --synthetic N or --images DIR")
    with tempfile.TemporaryDirectory(prefix="index-growth-") as tmp:
        t = args.work or Path(tmp)
        if args.synthetic:
            h, w = (int(v) for v in args.size.split("x"))
            segmenter = _synthetic(t / "all", args.synthetic, args.per_place, (h, w))
            files = imaging.list_images(t / "all")
            a_files, b_files = _split(files, args.add_share, args.per_place)
        else:
            segmenter = args.segmenter
            files = imaging.list_images(args.images)
            a_files, b_files = _split(files, args.add_share, None)
        a, b, ab = _link(a_files, t / "A"), _link(b_files, t / "B"), _link(a_files + b_files, t / "AB")
        common = {"weights_dir": args.weights_dir, "progress": False}
        print(f"{len(a_files)} references + {len(b_files)} added; building A ...", file=sys.stderr)
        _, build_a_s = _timed(build_index, a, t / "grown", segmenter, args.descriptor, **common)
        frames, calibrate_s = args.calibrate_frames, 0.0
        if frames is not None:
            print(f"calibrating A on {frames} ...", file=sys.stderr)
            _, calibrate_s = _timed(calibrate, t / "grown", frames, **common)
        print("adding B ...", file=sys.stderr)
        _, add_s = _timed(add_references, t / "grown", b, **common)
        print("building A + B ...", file=sys.stderr)
        _, build_ab_s = _timed(build_index, ab, t / "whole", segmenter, args.descriptor, **common)
        if frames is not None:
            print("calibrating A + B on the same frames ...", file=sys.stderr)
            calibrate(t / "whole", frames, **common)
        print("removing B ...", file=sys.stderr)
        _, remove_s = _timed(remove_references, t / "whole", references=[f.name for f in b_files], progress=False)
        grown, whole = ReferenceIndex(t / "grown"), ReferenceIndex(t / "whole" / "versions" / "1")
        shrunk, built_a = ReferenceIndex(t / "whole"), ReferenceIndex(t / "grown" / "versions" / "1")
        result = {
            "references": len(files),
            "added": len(b_files),
            "segmenter": "synthetic (the suite's colour network)" if args.synthetic else segmenter,
            "descriptor": args.descriptor,
            "frame": args.size if args.synthetic else "as given",
            "cores": os.cpu_count(),
            "seconds": {
                "build A": round(build_a_s, 2),
                "add B": round(add_s, 2),
                "build A + B": round(build_ab_s, 2),
                "remove B": round(remove_s, 2),
            },
            "add_over_rebuild": round(add_s / build_ab_s, 4),
            "remove_over_rebuild": round(remove_s / build_a_s, 4),
            "add_recalibrated": grown.manifest["calibration"].get("recomputed"),
            "remove_recalibrated": shrunk.manifest["calibration"].get("recomputed"),
            "add_vs_rebuild": _compare(grown, whole),
            "remove_vs_build": _compare(shrunk, built_a),
        }
        if frames is not None:
            result["camera_calibration"] = {
                "frames": len(imaging.list_images(frames)),
                "calibrate A (seconds)": round(calibrate_s, 2),
                # what the add spent measuring it again, redone alone on the grown set; and what the rows cost
                "measure again on A + B (seconds)": round(_remeasure_s(grown), 2),
                "frame_rows_bytes": sum((resolve_index(t / "grown") / f).stat().st_size for f in CAMERA_FRAME_FILES),
                "add_carried_vs_calibrating_a_plus_b": _compare_camera(grown, ReferenceIndex(t / "whole/versions/2")),
                "remove_carried_vs_calibrating_a": _compare_camera(shrunk, ReferenceIndex(t / "grown/versions/2")),
            }
        result["command"] = " ".join(sys.argv)
        shutil.rmtree(t / "all", ignore_errors=True)
    print(json.dumps(result, indent=2))
    out = args.out or HERE / ("index_growth_synthetic.json" if args.synthetic else "index_growth.json")
    out.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
