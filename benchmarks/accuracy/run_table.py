"""The product's Table I on the real CamVid data (protocol: the end of docs/METHOD.md).

    python -m benchmarks.accuracy.run_table --assets ../shared/assets --work /tmp/simplace-eval

Builds one index per network from the 406 day references (0006R0 + 0016E5, with GT priors), runs
`simplace evaluate`'s engine on every query set and condition, and writes results/<tag>/summary.json and
table.md beside this script (TABLE.md quotes them). Query sequences never retrieve from themselves (0001TP
and Seq05VD are not indexed at all). Figures and per-frame files stay in --work: they show the licensed images.

``--protocol queries-0006R0`` and ``queries-0016E5`` are held-out checks on other real frames
(prepare.py): the day queries come from another drive, the references from the other two day drives.
``--fusion-classes road,sky`` builds indexes whose fusion also updates the sky (METHOD.md's multi-class
extension) and adds each extra class's IoU to the table. ``--reference-camera wide`` indexes the references
as that camera takes them (a fleet's index of its own camera, NOTES section 14.4).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path
from typing import Any

from PIL import Image as PILImage

import research.variants
from app.core.geometry import DEFAULT_FIT, DEFAULT_RETRIEVAL_FIT, FITS, RETRIEVAL_FITS, Fit, RetrievalFit
from app.core.methods import PRODUCT
from app.engine import Engine
from app.evaluation.cameras import CAMERAS, query_frame
from app.evaluation.evaluate import evaluate
from app.execution import DEFAULT_PRECISION, PRECISIONS, RUNTIMES, Precision
from app.models.runtime import Execution, RuntimeName
from app.store.format import MANIFEST, read_manifest, resolve_index
from benchmarks.accuracy import prepare
from index_builder.build import build_index
from index_builder.calibrate import calibrate, calibrate_geometry

#: Table I's methods: the product's and the research variants it is compared with.
METHODS = [m.name for m in (*PRODUCT, *research.variants.METHODS)]
NETWORKS = ("espnetv2-s2.0-cityscapes", "espnet-cityscapes", "espnet-camvid")
#: (column, query folder, condition)
COLUMNS = (
    ("real dusk", "dusk", "none"),
    ("clean day", "day", "none"),
    ("night", "day", "night"),
    ("fog", "day", "fog"),
    ("snow", "day", "snow"),
    ("rain", "day", "rain"),
)
#: Conditions the default was never designed on, for held-out checks (``--columns``); not in Table I. The last
#: two combine two conditions, each at the run's severity (the partial-failure protocol, NOTES.md section 17).
HELD_OUT_COLUMNS = (
    ("frost", "day", "frost"),
    ("spatter", "day", "spatter"),
    ("motion blur", "day", "motion_blur"),
    ("noise", "day", "gaussian_noise"),
    ("low contrast", "day", "contrast"),
    ("jpeg", "day", "jpeg_compression"),
    ("pixelate", "day", "pixelate"),
    ("defocus blur", "day", "defocus_blur"),
    ("elastic", "day", "elastic_transform"),
    ("brightness", "day", "brightness"),
    ("zoom blur", "day", "zoom_blur"),
    ("shot noise", "day", "shot_noise"),
    ("speckle noise", "day", "speckle_noise"),
    ("saturate", "day", "saturate"),
    ("gaussian blur", "day", "gaussian_blur"),
    ("glass blur", "day", "glass_blur"),  # about 3 s a frame for the effect alone
    ("night and rain", "day", "night+rain"),
    ("fog and noise", "day", "fog+gaussian_noise"),
)
ROWS = (
    ("base", "Base network"),
    ("dataset-avg", "Dataset-Avg Prior"),
    ("prior", "Similar Place Prior"),
    ("paper", "Prior+Query (paper, Gaussian product corrected)"),
    ("paper-literal", "Prior+Query (paper, formula as printed)"),
    ("prior+query", "**Prior+Query (this product's default)**"),
    ("prior+query-both-tests", "Prior+Query, weight until the correction test passes too (a variant)"),
    ("prior+query-coverage-trigger", "Prior+Query, coverage test as the trigger (previous default)"),
    ("prior+query-coverage", "Prior+Query, coverage test only (an earlier default)"),
    ("prior+query-evidence", "Prior+Query, weight from the p-value (an earlier default)"),
    ("prior+query-product", "Prior+Query, query at full weight (first design)"),
    ("prior+query-domain-blind", "Prior+Query, coverage tests trusted on another camera geometry (ablation)"),
    ("gt-prior", "GT Similar Place Prior"),
    ("gt-prior+query", "GT Prior+Query (this product's fusion)"),
)


def run(assets: Path, work: Path, networks: list[str], k: int, l: int, severity: int, columns: list[str],
        descriptor: str, tag: str, methods: list[str] | None = None,
        protocol: str = "main", fusion: str | None = None, every: int = 1,
        every_ref: int = 1, camera: str = "none", reference_fit: Fit = DEFAULT_FIT,
        calibrate_camera: bool = False, runtime: RuntimeName = "eager",
        calibrate_geometry: bool = False, reference_camera: str = "none",
        retrieval_fit: RetrievalFit = DEFAULT_RETRIEVAL_FIT,
        precision: Precision = DEFAULT_PRECISION) -> dict[str, Any]:  # fmt: skip
    data = prepare.data_dir(work, protocol)
    prepare.main(assets, data, protocol, every, every_ref)
    refs, refs_labels = _camera_references(data, reference_camera)
    summary: dict[str, Any] = {"k": k, "l": l, "severity": severity, "descriptor": descriptor,
                               "protocol": protocol, "fusion_classes": fusion, "camera": camera,
                               "reference_fit": reference_fit, "every": every, "every_ref": every_ref,
                               "calibrate_camera": calibrate_camera, "runtime": runtime,
                               "calibrate_geometry": calibrate_geometry, "reference_camera": reference_camera,
                               "retrieval_fit": retrieval_fit, "precision": precision,
                               "networks": {}}  # fmt: skip
    for net in networks:
        idx = prepare.index_dir(work, net, descriptor, protocol, fusion)
        if reference_camera != "none":
            idx = idx.with_name(f"{idx.name}-refs-{reference_camera}")
        if not (resolve_index(idx) / MANIFEST).is_file():
            t0 = time.perf_counter()
            build_index(refs, idx, net, descriptor, labels=refs_labels, gt_priors=True,
                        weights_dir=assets / "weights", label_map="camvid",
                        fusion_classes=fusion.split(",") if fusion else None)  # fmt: skip
            print(f"built {idx} in {time.perf_counter() - t0:.0f} s", flush=True)
        n_refs, indexed = sum(1 for _ in refs.iterdir()), read_manifest(idx)["counts"]["references"]
        if indexed != n_refs:  # an index of another reference selection
            raise SystemExit(f"{idx} holds {indexed} references, the protocol {n_refs}: give this selection its "
                             "own --work")  # fmt: skip
        if calibrate_camera:
            idx = _camera_calibrated(idx, data, work, camera, assets)
        if calibrate_geometry:
            idx = _geometry_calibrated(idx, data, camera)
        eng = Engine.from_index(idx, assets / "weights", verify=False, reference_fit=reference_fit,
                                execution=Execution(runtime=runtime, precision=precision),
                                retrieval_fit=retrieval_fit)  # fmt: skip
        eng.prepare()  # the runtime readied for the references' frame size, as the service does
        summary.setdefault("runtime_info", {})[net] = eng.segmenter.runtime_info()
        net_res: dict[str, Any] = {}
        for col, folder, cond in COLUMNS + HELD_OUT_COLUMNS:
            if col not in columns:
                continue
            out = work / f"eval-{tag}" / net / col.replace(" ", "_")
            res = evaluate(eng, data / folder, data / f"{folder}_labels", out, condition=cond, severity=severity,
                           seed=0, k=k, l=l, label_map="camvid", methods=list(methods or METHODS),
                           figures=True, camera=camera)  # fmt: skip
            net_res[col] = {m: v for m, v in res["methods"].items()}
            net_res[col]["_timing_ms"] = res["timing_ms_per_query"]
            frames = res["per_frame"]
            net_res[col]["_same_geometry"] = sum(f["same_geometry"] for f in frames) / max(1, len(frames))
            print(net, col, {m: v["road_iou"] for m, v in res["methods"].items()}, flush=True)
        summary["networks"][net] = net_res
    return summary


def _camera_references(data: Path, camera: str) -> tuple[Path, Path]:
    """The protocol's reference folders (images, labels) as ``camera`` takes the frames, image and label alike
    (``refs`` itself for ``none``): ``refs-<camera>`` and ``refs-<camera>_labels``, holding exactly ``refs``' frames."""
    if camera == "none":
        return data / "refs", data / "refs_labels"
    out = data / f"refs-{camera}"
    labels = out.with_name(f"{out.name}_labels")
    wanted = {f.name for f in (data / "refs").iterdir()}
    for folder in (out, labels):
        folder.mkdir(parents=True, exist_ok=True)
        for f in folder.iterdir():  # frames of another --every-ref
            if f.name not in wanted:
                f.unlink()
    for name in sorted(wanted - {f.name for f in labels.iterdir()}):
        img, truth = query_frame(data / "refs" / name, data / "refs_labels" / name, name, camera)
        PILImage.fromarray(img).save(out / name)
        PILImage.fromarray(truth.astype("uint8")).save(labels / name)  # the label last: a frame is done
    return out, labels


def _camera_calibrated(idx: Path, data: Path, work: Path, camera: str, assets: Path) -> Path:
    """A copy of ``idx`` calibrated on the references' own frames as ``camera`` takes them (NOTES section 14):
    the fleet's camera driven where the references were, each frame kept from retrieving its own drive."""
    cal_idx = idx.with_name(f"{idx.name}-calibrated-{camera}")
    if (resolve_index(cal_idx) / MANIFEST).is_file() and read_manifest(cal_idx).get("camera_calibration"):
        return cal_idx
    shutil.rmtree(cal_idx, ignore_errors=True)  # a copy an interrupted run left uncalibrated
    frames = work / f"calibration-frames-{camera}"
    frames.mkdir(parents=True, exist_ok=True)
    for f in sorted((data / "refs").iterdir()):
        if not (frames / f.name).exists():
            img, _ = query_frame(f, data / "refs_labels" / f.name, f.name, camera)
            PILImage.fromarray(img).save(frames / f.name)
    shutil.copytree(idx, cal_idx)
    t0 = time.perf_counter()
    calibrate(cal_idx, frames, name=f"camera-{camera}", weights_dir=assets / "weights")
    print(f"calibrated {cal_idx} in {time.perf_counter() - t0:.0f} s", flush=True)
    return cal_idx


def _geometry_calibrated(idx: Path, data: Path, camera: str) -> Path:
    """A copy of ``idx`` calibrated for the frame size of ``camera``'s queries from its stored references alone
    (``index calibrate --geometry``, NOTES section 14.3): no frame is read beyond one query's size."""
    first = sorted((data / "day").iterdir())[0]
    img, _ = query_frame(first, data / "day_labels" / first.name, first.name, camera)
    size = (int(img.shape[0]), int(img.shape[1]))
    cal_idx = idx.with_name(f"{idx.name}-geometry-{size[0]}x{size[1]}")
    if (resolve_index(cal_idx) / MANIFEST).is_file() and read_manifest(cal_idx).get("camera_calibration"):
        return cal_idx
    shutil.rmtree(cal_idx, ignore_errors=True)  # a copy an interrupted run left uncalibrated
    shutil.copytree(idx, cal_idx)
    t0 = time.perf_counter()
    calibrate_geometry(cal_idx, size, progress=False)
    print(f"calibrated {cal_idx} for {size[1]}x{size[0]} in {time.perf_counter() - t0:.0f} s", flush=True)
    return cal_idx


def table(summary: dict[str, Any], columns: list[str]) -> str:
    lines = []
    for net, res in summary["networks"].items():
        cols = [c for c in columns if c in res]
        lines += [f"### {net}", "", "| method | " + " | ".join(cols) + " |", "|---|" + "---|" * len(cols)]
        for key, label in ROWS:
            if key not in res[cols[0]]:
                continue
            cells = []
            for c in cols:
                v = res[c][key]
                cell = f"{v['road_iou']:.1f}" if key == "base" else f"{v['road_iou']:.1f} ({v['delta_road_iou']:+.1f})"
                extra = v.get("class_iou", {})
                cells.append(cell + "".join(f"; {c} {x:.1f}" for c, x in extra.items() if x is not None))
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
        worse = [f"{100 * res[c]['prior+query']['frames_worse_by_5']:.0f}%" for c in cols]
        lines.append("| frames made worse by >5 IoU (default) | " + " | ".join(worse) + " |")
        lines.append("")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--assets", type=Path, required=True)
    ap.add_argument("--work", type=Path, default=Path("/tmp/simplace-eval"))
    ap.add_argument("--networks", default=",".join(NETWORKS))
    ap.add_argument("--columns", default=",".join(c for c, _, _ in COLUMNS),
                    help="comma-separated columns (default: Table I's); held out: "
                    + ",".join(c for c, _, _ in HELD_OUT_COLUMNS))  # fmt: skip
    ap.add_argument("--k", type=int, default=5)
    ap.add_argument("--l", type=int, default=20)
    ap.add_argument("--severity", type=int, default=3)
    ap.add_argument("--descriptor", default="thumbnail")
    ap.add_argument("--methods", default=None, help="comma-separated methods (default: all)")
    ap.add_argument("--fusion-classes", default=None, help="classes the fusion updates, e.g. road,sky (default: road)")
    ap.add_argument("--protocol", default="main", choices=sorted(prepare.PROTOCOLS),
                    help="which frames are queries and which references (prepare.py)")  # fmt: skip
    ap.add_argument(
        "--tag", default="main", help="name of this run (results go to <work>/eval-<tag>, summary-<tag>.json)"
    )
    ap.add_argument("--camera", default="none", choices=sorted(CAMERAS),
                    help="the queries as another camera takes them (app/evaluation/cameras.py)")  # fmt: skip
    ap.add_argument("--reference-camera", default="none", choices=sorted(CAMERAS),
                    help="index the references as this camera takes them (a fleet's own camera's index)")  # fmt: skip
    ap.add_argument("--reference-fit", default=DEFAULT_FIT, choices=FITS,
                    help="how references are laid onto a query of another aspect (app/core/geometry.py)")  # fmt: skip
    ap.add_argument("--retrieval-fit", default=DEFAULT_RETRIEVAL_FIT, choices=RETRIEVAL_FITS,
                    help="what a query of another aspect is retrieved by (app/core/geometry.py)")  # fmt: skip
    ap.add_argument("--calibrate-camera", action="store_true",
                    help="use a copy of the index calibrated on the references as --camera takes them")  # fmt: skip
    ap.add_argument("--calibrate-geometry", action="store_true",
                    help="use a copy of the index calibrated for --camera's frame size (no frames)")  # fmt: skip
    ap.add_argument("--every", type=int, default=1, help="every n-th query frame (a smoke run: not Table I)")
    ap.add_argument("--every-ref", type=int, default=1,
                    help="every n-th reference frame (a smoke run, or a small reference set; give it its own --work: "
                    "the folders and indexes under --work are reused as they are)")  # fmt: skip
    ap.add_argument("--results", type=Path, default=prepare.RESULTS, help="where results/<tag>/ goes")
    ap.add_argument("--runtime", default="eager", choices=RUNTIMES,
                    help="what runs the network on the queries (the indexes are built eagerly)")  # fmt: skip
    ap.add_argument("--precision", default=DEFAULT_PRECISION, choices=PRECISIONS,
                    help="the network's precision on the queries (fp16 runs eagerly; indexes stay fp32)")  # fmt: skip
    args = ap.parse_args()
    columns = args.columns.split(",")
    summary = run(args.assets, args.work, args.networks.split(","), args.k, args.l, args.severity, columns,
                  args.descriptor, args.tag, args.methods.split(",") if args.methods else None,
                  args.protocol, args.fusion_classes, args.every, args.every_ref, args.camera,
                  args.reference_fit, args.calibrate_camera, args.runtime, args.calibrate_geometry,
                  args.reference_camera, args.retrieval_fit, args.precision)  # fmt: skip
    summary["command"] = " ".join(sys.argv)
    out = args.results / args.tag
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    md = table(summary, columns)
    (out / "table.md").write_text(md)
    print(md)


if __name__ == "__main__":
    main()
