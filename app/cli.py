"""The ``simplace`` command. Subcommands import their heavy modules lazily, so ``--help`` is instant."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any

from app.defaults import (
    DEFAULT_CHECK_CONDITIONS,
    DEFAULT_CHECK_ROUNDS,
    DEFAULT_CHECK_SEVERITY,
    DEFAULT_CHECK_TOLERANCE,
    DEFAULT_DESCRIPTOR,
    DEFAULT_GATE_FRAME_TESTS,
    DEFAULT_GATE_TESTS,
    DEFAULT_MIN_SUN_ELEVATION_DEG,
    DEFAULT_SEGMENTER,
    GATE_FRAME_TESTS,
    GATE_TESTS,
    SHEET_COLUMNS,
    SHEET_MAX_FRAMES,
)
from app.execution import DEFAULT_PRECISION, DEFAULT_PRIORS, PRECISIONS, PRIORS_BACKENDS, RUNTIMES


def _size(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected HxW such as 88x120, got {text!r}") from None
    if h < 1 or w < 1:
        raise argparse.ArgumentTypeError(f"sizes must be positive, got {text!r}")
    return h, w


def _cmd_models(args: argparse.Namespace) -> int:
    from app.models import registry
    from app.models.descriptors import DESCRIPTOR_NAMES

    if args.json:
        print(
            json.dumps(
                {"segmenters": [e.summary() for e in registry.ENTRIES.values()], "descriptors": list(DESCRIPTOR_NAMES)},
                indent=2,
            )
        )
        return 0
    for e in registry.ENTRIES.values():
        s = e.summary()
        acc = ", ".join(f"{k} {v}" for k, v in e.reference_accuracy.items()) or "not measured here"
        p = e.preprocessing
        print(f"{e.name}")
        print(f"  classes ({len(e.class_names)}): {', '.join(e.class_names)}; road = {s['road_class']}")
        print(f"  input: {s['input_size']}, {p.channel_order}, mean {p.mean}, std {p.std}")
        print(f"  weights: {e.weights.filename} sha256 {e.weights.sha256 or 'not pinned'}")
        print(f"  label maps (--label-map): {', '.join(e.label_maps)}")
        print(f"  reference accuracy (CamVid): {acc}")
        if e.notes:
            print(f"  {e.notes}")
    print("descriptors: " + ", ".join(DESCRIPTOR_NAMES) + " (or a TorchScript feature extractor file)")
    return 0


def _cmd_segment(args: argparse.Namespace) -> int:
    from app.batch import segment_paths

    return segment_paths(args)


def _cmd_index(args: argparse.Namespace) -> int:
    from index_builder import build

    return build.main(args)


def _cmd_ingest(args: argparse.Namespace) -> int:
    from app.evaluation.check import check_of
    from index_builder import ingest

    args.check = check_of(args)  # measured by the evaluation, staged and published by the builder

    return ingest.main(args)


def _cmd_sheet(args: argparse.Namespace) -> int:
    from index_builder import sheet

    return sheet.main(args)


def _cmd_verify(args: argparse.Namespace) -> int:
    from index_builder import provenance

    return provenance.main(args)


def _cmd_versions(args: argparse.Namespace) -> int:
    from index_builder import grow

    return grow.main(args)


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from index_builder import calibrate

    return calibrate.main(args)


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from app.evaluation import evaluate

    return evaluate.main(args)


def _cmd_serve(args: argparse.Namespace) -> int:
    from app.main import serve

    return serve(args)


LABEL_MAP_HELP = (
    "camvid: CamVid's ids, 11 = void; cityscapes: Cityscapes labelIds, as in gtFine *_labelIds.png and KITTI's "
    "semantic labels; cityscapes-trainids: 255 = ignore; a label value no class maps to counts as void. "
    "A network of your own has its sidecar's maps; `simplace models` lists them"
)
WEIGHTS_HELP = (
    "local folder of weight files, checked before the cache and any download (default: $SIMPLACE_WEIGHTS_DIR; "
    "a file found there once is found again without it)"
)


def _execution(parser: argparse.ArgumentParser, runtime: str, priors: bool = True) -> None:
    """--device, --runtime, --precision (and --priors, where queries are answered): where and how a built-in
    network runs (app/models/runtime.py)."""
    parser.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N (default auto: a GPU if present)")
    parser.add_argument("--runtime", default=runtime, choices=RUNTIMES,
                        help=f"what runs a built-in network: eager PyTorch, OpenVINO or ONNX Runtime (CPU), "
                        f"torch.compile, or auto (OpenVINO on the CPU, eager on a GPU); default {runtime}")  # fmt: skip
    parser.add_argument("--precision", default=DEFAULT_PRECISION, choices=PRECISIONS,
                        help="fp16: eager PyTorch in half precision (for a GPU; several times slower on the CPU, "
                        "a way to measure its effect)")  # fmt: skip
    if not priors:
        return
    parser.add_argument("--priors", default=DEFAULT_PRIORS, choices=PRIORS_BACKENDS,
                        help="where the priors' passes over every pixel run: numpy (host), torch (the network's "
                        "device), or auto (torch on a GPU, NumPy on the CPU); the answers agree")  # fmt: skip


def _sun_elevation(text: str) -> float | None:
    """Degrees of sun elevation in [-90, 90], or ``off`` (no daylight test)."""
    if text.strip().lower() == "off":
        return None
    try:
        deg = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected degrees such as -0.833 or 6, or off; got {text!r}") from None
    if not -90.0 <= deg <= 90.0:
        raise argparse.ArgumentTypeError(f"a sun elevation lies in [-90, 90] degrees, got {deg:g}")
    return deg


def _wait(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--wait", type=float, default=0.0, metavar="SECONDS",
                        help="where another command is changing the index, wait this long for it (default 0: refuse at "
                        "once, exit status 75, naming what holds the index's writer lock)")  # fmt: skip


def _keep_versions(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--keep-versions", type=int, default=None,
                        help="versions kept once this one is written, newest first; 0 keeps all (default: "
                        "$SIMPLACE_INDEX_KEEP_VERSIONS, else 5)")  # fmt: skip


class _Help(argparse.HelpFormatter):
    """Adds an option's default to its help where it has one the help does not already name."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if "default" in text or action.default in (None, False, argparse.SUPPRESS) or not action.option_strings:
            return text
        return text + " (default: %(default)s)"


class _Parser(argparse.ArgumentParser):
    """Subcommand parsers that show each option's default in --help."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", _Help)
        super().__init__(*args, **kwargs)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="simplace", description="Road segmentation with similar place priors.")
    # every option says what it does and, through the formatter, its default
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    m = sub.add_parser("models", help="list the built-in segmenters and descriptors")
    m.add_argument("--json", action="store_true", help="machine-readable output")
    m.set_defaults(func=_cmd_models)

    s = sub.add_parser("segment", help="segment images and write road masks (255 = road)")
    s.add_argument("inputs", nargs="+", help="image files or folders")
    s.add_argument("--segmenter", default=None, help="registry name or TorchScript/ONNX file (default: the index's)")
    s.add_argument("-o", "--out", required=True, type=Path, help="output folder")
    s.add_argument("--overlay", action="store_true",
                   help="also write the road over each image (NAME_overlay.png); with --index also the template's "
                   "road over it (NAME_template.png) and the prior's weight, white = the prior alone "
                   "(NAME_weight.png)")  # fmt: skip
    s.add_argument("--index", type=Path,
                   help="apply similar place priors from this index, and write each frame's answer (the service's, "
                   "without the mask) to OUT/answers.jsonl")  # fmt: skip
    s.add_argument("--method", default=None, help="fusion method with --index (default: the product's)")
    s.add_argument("--k", type=int, default=None, help="references averaged into the template (default: 5)")
    s.add_argument("--l", type=int, default=None, help="references retrieved for the statistics (default: 20)")
    s.add_argument("--batch-size", type=int, default=4, help="images per forward pass")
    s.add_argument("--weights-dir", type=Path, default=None, help=WEIGHTS_HELP)
    s.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's own)")
    _execution(s, "auto")  # segmenting is serving work: the service's runtime
    s.set_defaults(func=_cmd_segment)

    i = sub.add_parser("index", help="build, inspect and verify a reference index")
    isub = i.add_subparsers(dest="index_command", required=True, parser_class=_Parser)
    b = isub.add_parser("build", help="precompute reference logits, coverage and descriptors")
    b.add_argument("--images", required=True, type=Path, help="folder of daytime reference images")
    b.add_argument("--labels", type=Path, help="folder of label PNGs with the same names (for --gt-priors)")
    b.add_argument("--meta", type=Path, help="CSV with image,place[,lat,lon] per reference")
    b.add_argument(
        "--place-pattern",
        default=None,
        help="regex whose first group gives a place id from the file name (default: CamVid's prefix)",
    )
    b.add_argument("--segmenter", default=DEFAULT_SEGMENTER,
                   help=f"registry name or TorchScript/ONNX file (default: {DEFAULT_SEGMENTER})")  # fmt: skip
    b.add_argument("--descriptor", default=DEFAULT_DESCRIPTOR,
                   help=f"thumbnail, encoder-grid or a TorchScript file (default: {DEFAULT_DESCRIPTOR})")  # fmt: skip
    b.add_argument(
        "--out",
        required=True,
        type=Path,
        help="versioned index folder: a new one (version 1) or an existing one (its next version)",
    )
    b.add_argument("--batch-size", type=int, default=8, help="images per forward pass")
    b.add_argument("--store-resolution", type=_size, default=None, help="HxW of stored logits (default 1/4)")
    b.add_argument("--gt-priors", action="store_true", help="also store ground-truth pseudo-logits (needs --labels)")
    b.add_argument("--fusion-classes", default=None,
                   help="comma-separated classes the fusion updates (default: road; e.g. road,sky)")  # fmt: skip
    b.add_argument(
        "--input-short-side",
        type=int,
        default=None,
        help="a built-in network's working scale: frames run at their own aspect with this shorter side "
        "(default: the network's, 352 for ESPNetv2, 360 for ESPNet); queries run the same way",
    )
    b.add_argument("--label-map", default=None,
                   help=f"the --labels' encoding ({LABEL_MAP_HELP}; default: the network's first, camvid for a "
                   "built-in one; none for a network of your own without maps: its class ids)")  # fmt: skip
    b.add_argument("--search", default="auto", help="FAISS index type: auto, flat, hnsw, ivf, ivfpq")
    b.add_argument("--no-thumbnails", action="store_true", help="do not keep reference thumbnails")
    b.add_argument("--weights-dir", type=Path, default=None, help=WEIGHTS_HELP)
    b.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's own)")
    b.add_argument("--checkpoint-every", type=int, default=32, help="images between resumable checkpoints")
    b.add_argument("--if-missing", action="store_true", help="do nothing when a verified index is already at --out")
    b.add_argument("--engine", default="local", help="local (this process) or ray (a Ray Data actor pool; extra [ray])")
    b.add_argument("--workers", type=int, default=None, help="Ray actors, each with the network loaded (default 2)")
    b.add_argument("--ray-address", default=None, help="an existing Ray cluster (default: start a local instance)")
    _execution(b, "eager", priors=False)  # the references' logits come from the reference runtime
    _keep_versions(b)
    _wait(b)
    b.set_defaults(func=_cmd_index)
    add = isub.add_parser("add", help="a new version with more references: only the new images run the network")
    add.add_argument("--index", required=True, type=Path, help="the versioned index (the folder build wrote)")
    add.add_argument("--images", required=True, type=Path, help="folder of the new daytime reference images")
    add.add_argument("--meta", type=Path, help="CSV with image,place[,lat,lon] per new reference")
    add.add_argument(
        "--place-pattern", default=None, help="regex whose first group is the place (default: the build's)"
    )
    add.add_argument("--prefix", default="", help="put before each new name (names must stay unique; e.g. drive7/)")
    add.add_argument("--batch-size", type=int, default=8, help="images per forward pass")
    add.add_argument("--weights-dir", type=Path, default=None, help=WEIGHTS_HELP)
    add.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's own)")
    add.add_argument("--checkpoint-every", type=int, default=32, help="images between resumable checkpoints")
    add.add_argument("--engine", default="local", help="local (this process) or ray (a Ray Data actor pool)")
    add.add_argument("--workers", type=int, default=None, help="Ray actors, each with the network loaded (default 2)")
    add.add_argument("--ray-address", default=None, help="an existing Ray cluster (default: start a local instance)")
    _keep_versions(add)
    _wait(add)
    add.set_defaults(func=_cmd_versions)
    rm = isub.add_parser("remove", help="a new version without some references (no network runs)")
    rm.add_argument("--index", required=True, type=Path, help="the versioned index")
    rm.add_argument("--places", nargs="+", default=None, help="remove every reference of these places")
    rm.add_argument("--references", nargs="+", default=None, help="remove these references (ids or names)")
    _keep_versions(rm)
    _wait(rm)
    rm.set_defaults(func=_cmd_versions)
    ver = isub.add_parser("versions", help="list an index's versions (* marks the current one)")
    ver.add_argument("index", type=Path, help="the versioned index")
    ver.add_argument("--json", action="store_true", help="machine-readable output")
    ver.set_defaults(func=_cmd_versions)
    rb = isub.add_parser("rollback", help="make an earlier (or later) version current, after verifying it")
    rb.add_argument("--index", required=True, type=Path, help="the versioned index")
    rb.add_argument("--to", required=True, type=int, help="the version to serve")
    _wait(rb)
    rb.set_defaults(func=_cmd_versions)
    pr = isub.add_parser("prune", help="delete old versions (never the current one or one a server holds)")
    pr.add_argument("index", type=Path, help="the versioned index")
    _keep_versions(pr)
    _wait(pr)
    pr.set_defaults(func=_cmd_versions)
    ing = isub.add_parser("ingest", help="judge the frames proposed by POST /references and add the accepted ones")
    ing.add_argument("--index", required=True, type=Path, help="the versioned index the service serves")
    ing.add_argument("--spool", required=True, type=Path, help="the service's SIMPLACE_INGEST_DIR")
    ing.add_argument("--seed", type=Path, default=None,
                     help="an index calibrated for the fleet's camera whose statistics judge while --index cannot "
                     "(it does not exist yet: its first accepted batch builds it)")  # fmt: skip
    ing.add_argument("--alpha", type=float, default=0.05,
                     help="the gate's level: a proposal its tests (coverage, confidence, the frame's look) find "
                     "unlike the references at alpha is refused")  # fmt: skip
    ing.add_argument("--tests", choices=GATE_TESTS, default=DEFAULT_GATE_TESTS,
                     help="separate: each of the three tests at alpha/3; joint: the three as one conformal Fisher "
                     "test where the null's frames carry all three (measured worse: benchmarks/accuracy/"
                     "TABLE.md)")  # fmt: skip
    ing.add_argument("--frame-tests", choices=GATE_FRAME_TESTS, default=DEFAULT_GATE_FRAME_TESTS,
                     help="both (default): the frame's look as two tests, its nine statistics' Mahalanobis "
                     "distance and their largest single deviation, four tests in all (the judging index needs 80 "
                     "values); quadratic: the first alone, three tests (60 values; benchmarks/accuracy/"
                     "TABLE.md)")  # fmt: skip
    ing.add_argument("--min-sun-elevation", type=_sun_elevation, default=DEFAULT_MIN_SUN_ELEVATION_DEG,
                     metavar="DEG", help="refuse a proposal with a GPS position taken with the sun lower than DEG "
                     f"degrees (default {DEFAULT_MIN_SUN_ELEVATION_DEG}: sunrise to sunset; 6 leaves out the "
                     "low sun too; off: no daylight test)")  # fmt: skip
    ing.add_argument("--keep-per-place", type=int, default=0, help="ingested references kept per place, newest "
                     "first (0: all)")  # fmt: skip
    ing.add_argument("--keep-per-cell", type=int, default=0, help="ingested references kept per GPS cell, newest "
                     "first (0: all)")  # fmt: skip
    ing.add_argument("--cell-m", type=float, default=100.0, help="the side of a GPS cell in metres")
    ck = ing.add_argument_group(
        "publish check",
        "labelled frames of the fleet's camera a batch must not make the "
        "default worse on: the batch is staged, checked against the version serving now, and "
        "published only where no condition falls by more than the tolerance (docs/INDEXES.md)",
    )
    ck.add_argument(
        "--check-queries",
        type=Path,
        default=None,
        metavar="DIR",
        help="the check's frames (never propose them as references); off without it",
    )
    ck.add_argument("--check-labels", type=Path, default=None, metavar="DIR", help="their labels, as `evaluate` reads")
    ck.add_argument("--check-label-map", default=None, help="the labels' encoding (as `evaluate --label-map`)")
    ck.add_argument(
        "--check-conditions",
        default=",".join(DEFAULT_CHECK_CONDITIONS),
        help=f"conditions the frames are checked in (default {','.join(DEFAULT_CHECK_CONDITIONS)}; fog "
        "and snow need simplace[eval])",
    )
    ck.add_argument("--check-severity", type=int, default=DEFAULT_CHECK_SEVERITY, help="their severity, 1-5")
    ck.add_argument(
        "--check-tolerance",
        type=float,
        default=DEFAULT_CHECK_TOLERANCE,
        help="how far a condition's road IoU may fall below the version serving now",
    )
    ck.add_argument(
        "--check-rounds",
        type=int,
        default=DEFAULT_CHECK_ROUNDS,
        help="how often a harming batch is staged again without the references its worse-off frames "
        "retrieved, before it is held",
    )
    ck.add_argument(
        "--check-place-pattern",
        default=None,
        metavar="REGEX",
        help="the frames' place rule (a regex on the file stem; its first group): references of a "
        "frame's own place are left out of its retrieval",
    )
    ing.add_argument("--max", type=int, default=None, help="judge at most this many proposals (oldest first)")
    ing.add_argument("--every", type=float, default=0.0, metavar="SECONDS",
                     help="keep running, a batch every SECONDS (a worker; 0: one batch, then exit)")  # fmt: skip
    ing.add_argument("--weights-dir", type=Path, default=None, help=WEIGHTS_HELP)
    ing.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's own)")
    _wait(ing)
    ing.set_defaults(func=_cmd_ingest)
    sh = isub.add_parser("sheet", help="one picture of the references a version added (look at a batch before "
                         "serving it)")  # fmt: skip
    sh.add_argument("--index", required=True, type=Path, help="the versioned index")
    sh.add_argument("--version", type=int, default=None, help="the version to show (default: the current one)")
    sh.add_argument("--out", type=Path, default=Path("sheet.png"), help="the picture to write (.png or .jpg)")
    sh.add_argument("--all", action="store_true", help="every reference the version holds, not only those it added")
    sh.add_argument("--columns", type=int, default=SHEET_COLUMNS, help="thumbnails per row")
    sh.add_argument("--max", type=int, default=SHEET_MAX_FRAMES, help="the most thumbnails on one sheet")
    sh.add_argument("--first", type=int, default=1, help="the sheet number to start from (the next page of a large "
                    "version)")  # fmt: skip
    sh.set_defaults(func=_cmd_sheet)
    inf = isub.add_parser("info", help="summarise an index")
    inf.add_argument("index", type=Path, help="the index folder")
    inf.add_argument("--json", action="store_true", help="machine-readable output")
    inf.set_defaults(func=_cmd_index)
    v = isub.add_parser("verify", help="recompute every checksum and check shapes against the manifest")
    v.add_argument("index", type=Path, help="the index folder")
    v.add_argument("--deep", action="store_true",
                   help="also run the index's network on a sample of the reference images again and check "
                   "that each row is its own image's (the images must be reachable: where they were read, or "
                   "--images)")  # fmt: skip
    v.add_argument("--sample", type=int, default=64, help="references recomputed by --deep; 0: every one")
    v.add_argument("--seed", type=int, default=0, help="which references --deep samples")
    v.add_argument("--images", type=Path, default=None,
                   help="look for the reference images here (by their names in the index) before where they "
                   "were read")  # fmt: skip
    v.add_argument("--json", action="store_true", help="machine-readable report of --deep")
    v.add_argument("--weights-dir", type=Path, default=None, help=WEIGHTS_HELP)
    v.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's own)")
    v.set_defaults(func=_cmd_verify)
    cal = isub.add_parser("calibrate", help="measure the default's tests on your own camera's ordinary frames")
    cal.add_argument("--index", required=True, type=Path, help="the index to calibrate (a new version of it)")
    cal.add_argument("--images", type=Path, default=None,
                     help="ordinary, unlabelled frames of the fleet's camera, one size, 20 or more")  # fmt: skip
    cal.add_argument("--meta", type=Path, default=None, help="CSV name,place[,lat,lon]: frames of an indexed place "
                     "do not retrieve it (default: the place from the file name, as the build)")  # fmt: skip
    cal.add_argument("--place-pattern", default=None, help="regex whose first group is the place (as the build)")
    cal.add_argument("--name", default=None, help="what /version calls this calibration (default: the folder name)")
    cal.add_argument("--geometry", default=None, metavar="HxW",
                     help="no frames: the null for queries of this frame size (e.g. 375x1242) from the references' "
                     "stored rows, seen through the window such a query sees of them")  # fmt: skip
    cal.add_argument("--clear", action="store_true", help="remove the camera calibration: back to the references'")
    cal.add_argument("--weights-dir", type=Path, default=None, help=WEIGHTS_HELP)
    cal.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's own)")
    _wait(cal)
    cal.set_defaults(func=_cmd_calibrate)

    e = sub.add_parser("evaluate", help="score methods on labelled queries (road IoU, per frame)")
    e.add_argument("--index", required=True, type=Path, help="the index to evaluate against")
    e.add_argument("--queries", required=True, type=Path, help="folder of query images")
    e.add_argument("--labels", required=True, type=Path,
                   help="folder of label PNGs with the queries' relative names, in --label-map's encoding")  # fmt: skip
    e.add_argument("--condition", default="none",
                   help="none, night, fog, snow, rain; also frost, spatter, motion_blur, gaussian_noise, "
                   "contrast, jpeg_compression, pixelate, defocus_blur, elastic_transform, brightness, zoom_blur, "
                   "shot_noise, speckle_noise, saturate, gaussian_blur, glass_blur (slow); synthetic, "
                   "seeded")  # fmt: skip
    e.add_argument("--camera", default="none",
                   help="the queries as another camera takes them, before the condition: none, wide, narrow, half, "
                   "double, colour, mirror (app/evaluation/cameras.py)")  # fmt: skip
    e.add_argument("--place-pattern", default=None, metavar="REGEX",
                   help="the queries' place rule (a regex on the file stem; its first group): references of a "
                   "query's own place are left out of its retrieval (default: the index's own rule)")  # fmt: skip
    e.add_argument("--severity", type=int, default=3, help="condition severity, 1..5")
    e.add_argument("--seed", type=int, default=0, help="seed of the condition's random draws")
    e.add_argument("--k", type=int, default=5, help="references averaged into the template")
    e.add_argument("--l", type=int, default=20, help="references retrieved for the statistics")
    e.add_argument("--methods", default=None, help="comma-separated method names (default: all)")
    e.add_argument("--limit", type=int, default=None, help="only the first N queries")
    e.add_argument("--label-map", default=None,
                   help=f"the labels' encoding ({LABEL_MAP_HELP}; default: the network's first, camvid for a "
                   "built-in one)")  # fmt: skip
    e.add_argument("--out", type=Path, default=Path("evaluation"), help="folder for results.json, results.md, figures")
    e.add_argument("--weights-dir", type=Path, default=None, help=WEIGHTS_HELP)
    e.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's own)")
    e.add_argument("--no-figures", action="store_true", help="skip scatter.png and examples.png (no matplotlib)")
    _execution(e, "eager")  # Table I's reference; --runtime auto measures what the service runs
    e.set_defaults(func=_cmd_evaluate)

    sv = sub.add_parser("serve", help="run the REST service")
    sv.add_argument("--index", type=Path, default=None, help="index folder (or SIMPLACE_INDEX)")
    sv.add_argument("--host", default=None, help="address to listen on (or SIMPLACE_HOST; default 127.0.0.1)")
    sv.add_argument("--port", type=int, default=None, help="port (or SIMPLACE_PORT; default 8000)")
    sv.add_argument("--workers", type=int, default=None, help="worker processes (or SIMPLACE_WORKERS; default 1)")
    sv.set_defaults(func=_cmd_serve)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from app.errors import UserError

    try:
        rc = int(args.func(args) or 0)
        sys.stdout.flush()  # here, where a closed pipe is caught, not at the interpreter's exit
        return rc
    except UserError as e:
        print(f"simplace: error: {e}", file=sys.stderr)
        return int(getattr(e, "exit_status", 2))
    except KeyboardInterrupt:
        print("simplace: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # the reader left (`simplace models | head`): stop quietly, as other tools do
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # so the exit's flush cannot fail again
        return 141
    finally:
        _finish_background()


def _finish_background() -> None:
    """Wait for work a command started in the background (an export for a new input shape) before the
    interpreter shuts down under it, which aborts the process (status 134). A second Ctrl-C gives up on it."""
    runtime = sys.modules.get("app.models.runtime")  # not imported: nothing was started
    if runtime is None:
        return
    try:
        runtime.finish_background(say=lambda what: print(f"simplace: {what}", file=sys.stderr))
    except KeyboardInterrupt:
        print("simplace: interrupted while an export finished; it is left unfinished", file=sys.stderr)
        sys.stderr.flush()
        sys.stdout.flush()
        os._exit(130)  # without the interpreter's shutdown, which the running export would abort


if __name__ == "__main__":
    sys.exit(main())
