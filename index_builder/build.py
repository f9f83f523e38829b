"""``simplace index build|info|verify``: the batch pipeline from reference images to an index.

The network runs once per image; everything set-wide (sigma fallback, dataset mean, ground-truth
priors) is derived from the stored rows at the end, so an interrupted build resumes to exactly the
index an uninterrupted one gives.
"""

from __future__ import annotations

import argparse
import csv
import errno
import hashlib
import json
import re
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from app import imaging
from app.core.baselines import class_mean_logits, gt_pseudo_logits
from app.core.calibrated import DEFAULT_ALPHA, can_reach
from app.core.fusion import resize_logits
from app.defaults import DEFAULT_DESCRIPTOR
from app.errors import EXIT_SOME_REFUSED, UserError
from app.models.descriptors import Descriptor, get_descriptor
from app.models.registry import get_segmenter
from app.models.runtime import EAGER, Execution
from app.models.segmenter import ModelError, Segmenter
from app.progress import Progress
from app.store.failpoints import failpoint
from app.store.format import (
    MANIFEST,
    VERSIONS,
    Reference,
    StoreError,
    descriptor_sha256,
    is_versioned,
    read_manifest,
    resolve_index,
    sha256_file,
    verify_files,
)
from app.store.locks import LOCK_FILE, writer_lock
from app.store.versions import keep_versions_setting, next_version_dir, prune_versions, set_current
from app.store.writer import BuildPlan, IndexWriter
from index_builder.rows import downsample_logits, process_batch
from index_builder.statistics import (
    CALIBRATION_K,
    CALIBRATION_L,
    Calibration,
    LogitSums,
    StoredSet,
    calibrate_all,
)

#: Default place id: the file name up to its first underscore (CamVid's sequence prefix).
DEFAULT_PLACE_PATTERN = r"^(.+?)_"
#: Stored logits default to this fraction of the first image's size.
DEFAULT_STORE_DIVISOR = 4
#: Width of the stored reference thumbnails (height follows the first image's aspect).
THUMBNAIL_WIDTH = 96


def thumbnail_size(size: tuple[int, int]) -> tuple[int, int]:
    """(th, tw) of the thumbnail a build keeps of an (H, W) image: ``THUMBNAIL_WIDTH`` wide, its aspect."""
    return max(1, round(THUMBNAIL_WIDTH * size[0] / size[1])), THUMBNAIL_WIDTH


#: Build engines: the in-process loop, or a Ray Data actor pool (``index_builder.distributed``).
ENGINES = ("local", "ray")
#: Ray actors (each loads the network once) when ``--engine ray`` is given without ``--workers``.
DEFAULT_RAY_WORKERS = 2


@dataclass(frozen=True)
class EngineOptions:
    """Where the network batches run: in this process, or on a Ray Data actor pool."""

    name: str = "local"
    workers: int = DEFAULT_RAY_WORKERS
    address: str | None = None
    weights_dir: Path | None = None  # where Ray actors load the network from
    threads: int | None = None

    def manifest(self) -> dict[str, Any]:
        return {"engine": self.name, **({"workers": self.workers} if self.name == "ray" else {})}


class BuildError(UserError):
    code = "build_error"


@dataclass
class Source:
    path: Path
    name: str
    place: str
    lat: float | None
    lon: float | None
    label: Path | None
    size: tuple[int, int]
    #: the sha256 of the file's bytes when it was scanned: the row is computed from exactly these bytes
    sha256: str | None = None

    def reference(self, i: int) -> Reference:
        """Reference ``i`` of an index, with its provenance (the image's sha256 and where it was read)."""
        return Reference(i, self.name, self.place, self.lat, self.lon, self.sha256, str(self.path.resolve()))

    def decode(self) -> NDArray[np.uint8]:
        """The image, from bytes whose sha256 is the one scanned (a file changed since is refused, not indexed)."""
        data = self.path.read_bytes()
        if self.sha256 is not None and hashlib.sha256(data).hexdigest() != self.sha256:
            raise BuildError(f"{self.path} changed while the index was being written; run the command again")
        return imaging.decode(data)


def _read_meta(meta: Path) -> dict[str, dict[str, str]]:
    try:
        with meta.open(newline="") as f:
            rows = list(csv.DictReader(f))
    except OSError as e:
        raise BuildError(f"cannot read --meta {meta}: {e}") from e
    if not rows or "image" not in rows[0] or "place" not in rows[0]:
        raise BuildError(f"--meta {meta} needs a header with at least the columns image,place[,lat,lon]")
    out: dict[str, dict[str, str]] = {}
    for r in rows:
        out[r["image"]] = r
        out.setdefault(Path(r["image"]).name, r)
    return out


def _float_or_none(v: str | None) -> float | None:
    if v is None or v.strip() == "":
        return None
    try:
        return float(v)
    except ValueError:
        raise BuildError(f"latitude/longitude must be numbers, got {v!r}") from None


def scan_sources(
    images: Path,
    labels: Path | None,
    meta: Path | None,
    place_pattern: str | None,
    n_label_classes: int | None,
    label_map: str | None = None,
) -> tuple[list[Source], list[dict[str, str]]]:
    """Every readable image under ``images`` (sorted), with place ids and labels (in ``label_map``'s
    encoding and naming); and those skipped."""
    if not images.is_dir():
        raise BuildError(f"--images {images} is not a folder")
    files = sorted(
        (p for p in images.rglob("*") if p.is_file() and not p.name.startswith(".")),
        key=lambda p: p.relative_to(images).as_posix(),
    )
    if not files:
        raise BuildError(f"--images {images} holds no files: put the daytime reference images there")
    table = _read_meta(meta) if meta else None
    pattern = re.compile(place_pattern or DEFAULT_PLACE_PATTERN)
    sources: list[Source] = []
    skipped: list[dict[str, str]] = []
    checking = Progress(len(files), "checking images")
    for p in files:
        checking.update(1)
        rel = p.relative_to(images).as_posix()
        try:
            w, h = imaging.check_readable(p)  # truncated or damaged files are caught here, not mid-build
        except (imaging.ImageError, OSError) as e:
            skipped.append({"name": rel, "reason": str(e)})
            continue
        if table is not None:
            row = table.get(rel) or table.get(p.name)
            if row is None:
                raise BuildError(f"--meta has no row for {rel}; every image needs image,place")
            place, lat, lon = row["place"], _float_or_none(row.get("lat")), _float_or_none(row.get("lon"))
        else:
            m = pattern.search(p.stem)
            place, lat, lon = (m.group(1) if m and m.groups() else p.stem), None, None
        label = None
        if labels is not None:
            try:
                label = imaging.find_label(labels, rel, label_map)
            except imaging.ImageError as e:
                raise BuildError(str(e)) from e
            _check_label(label, (h, w), n_label_classes)
        sources.append(Source(p, rel, place, lat, lon, label, (h, w), sha256_file(p)))
    if not sources:
        raise BuildError(f"none of the {len(files)} files under {images} is a readable image")
    return sources, skipped


def _check_label(path: Path, size: tuple[int, int], n_classes: int | None) -> None:
    lab = imaging.load_label(path)
    if lab.shape != size:
        raise BuildError(f"label {path} is {lab.shape[1]}x{lab.shape[0]}, its image is {size[1]}x{size[0]}")
    if n_classes is not None and (lab.min() < 0 or lab.max() >= n_classes):
        raise BuildError(
            f"label {path} holds values {lab.min()}..{lab.max()}, outside the class set 0..{n_classes - 1}"
        )


def _label_map(seg: Segmenter, name: str | None) -> tuple[str | None, NDArray[np.int64] | None, int]:
    """(map name, network class -> label id table, number of label values); no table: the class ids."""
    try:
        name, values = seg.label_map(name)
    except ModelError as e:
        raise BuildError(str(e)) from e
    if name is None:
        return None, None, seg.num_classes
    table = np.asarray(values, dtype=np.int64)
    return name, table, int(table.max()) + 1


def fusion_targets(class_names: Sequence[str], road_class: int, names: Sequence[str] | None) -> list[int]:
    """Class indices for ``names``, the road class first (added where missing); road alone for None."""
    targets = [road_class]
    for name in names or ():
        name = name.strip()
        if name not in class_names:
            raise BuildError(
                f"--fusion-classes: {name!r} is not a class of the segmenter; it has {', '.join(class_names)}"
            )
        if class_names.index(name) not in targets:
            targets.append(class_names.index(name))
    return targets


def build_index(
    images: Path,
    out: Path,
    segmenter: str,
    descriptor: str = DEFAULT_DESCRIPTOR,
    labels: Path | None = None,
    meta: Path | None = None,
    place_pattern: str | None = None,
    batch_size: int = 8,
    store_resolution: tuple[int, int] | None = None,
    gt_priors: bool = False,
    label_map: str | None = None,
    search: str = "auto",
    thumbnails: bool = True,
    weights_dir: Path | None = None,
    threads: int | None = None,
    checkpoint_every: int = 32,
    progress: bool = True,
    seg: Segmenter | None = None,
    desc: Descriptor | None = None,
    engine: str = "local",
    workers: int = DEFAULT_RAY_WORKERS,
    ray_address: str | None = None,
    fusion_classes: Sequence[str] | None = None,
    input_short_side: int | None = None,
    keep_versions: int | None = None,
    execution: Execution = EAGER,
    wait_s: float = 0.0,
) -> Path:
    """Build (or resume building) an index at ``out``; returns its path.

    ``out`` becomes a versioned index whose version 1 this is; where it already is one, the build is its
    next version (a rebuild that the service's reload picks up, and that ``index rollback`` can undo).

    ``fusion_classes``: the segmenter's class names the fusion updates (METHOD.md's multi-class extension,
    for example ``["road", "sky"]``); the road class is always one of them and comes first. The index's
    calibration is made with the same classes, so they are fixed at build time.

    The build holds ``out``'s writer lock throughout (``app.store.locks``): where another writer holds it, it
    waits up to ``wait_s`` seconds, then raises ``WriterBusy``.

    ``engine="ray"`` runs the network batches on a Ray Data actor pool of ``workers`` (``index_builder.distributed``);
    the index is identical to the local engine's. ``execution``: the local engine's device and runtime (the
    batches run there); Ray's actors run eager PyTorch on their CPUs.
    """
    if batch_size < 1:
        raise BuildError("--batch-size must be at least 1")
    if engine not in ENGINES:
        raise BuildError(f"--engine must be one of {', '.join(ENGINES)}, got {engine!r}")
    if gt_priors and labels is None:
        raise BuildError("--gt-priors needs --labels (the reference label folder)")
    if engine == "ray" and execution != EAGER:
        raise BuildError("--device, --runtime and --precision apply to --engine local; Ray's actors run eager on CPUs")
    seg = seg or get_segmenter(segmenter, weights_dir, threads, input_short_side, execution)
    targets = fusion_targets(seg.class_names, seg.road_class, fusion_classes)
    desc = desc or get_descriptor(descriptor, seg)
    map_name, table, n_label = _label_map(seg, label_map) if labels is not None else (None, None, seg.num_classes)
    sources, skipped = scan_sources(images, labels, meta, place_pattern, n_label if labels is not None else None,
                                    map_name)  # fmt: skip
    h0, w0 = sources[0].size
    res = store_resolution or (max(1, h0 // DEFAULT_STORE_DIVISOR), max(1, w0 // DEFAULT_STORE_DIVISOR))
    thumb = thumbnail_size((h0, w0)) if thumbnails else None
    every = max(batch_size, (checkpoint_every // batch_size) * batch_size)  # batches align across resumes
    settings = {
        "segmenter": segmenter,
        "descriptor": descriptor,
        "batch_size": batch_size,
        "images": str(images),
        "labels": str(labels) if labels else None,
        "label_map": map_name,
        "place_pattern": None if meta else (place_pattern or DEFAULT_PLACE_PATTERN),
        "meta": str(meta) if meta else None,
        "weights_sha256": seg.weights_sha256,
        "input_short_side": input_short_side,
    }
    plan = BuildPlan(
        references=[s.reference(i) for i, s in enumerate(sources)],
        class_names=list(seg.class_names),
        road_class=seg.road_class,
        void_class=seg.void_class,
        store_resolution=res,
        descriptor_dim=desc.dim,
        gt_priors=gt_priors,
        thumbnail_size=thumb,
        settings=settings,
        fusion_classes=targets,
        reference_size=(h0, w0),
    )
    engine_opts = EngineOptions(engine, workers, ray_address, weights_dir, threads)
    try:
        with writer_lock(out, "build", wait_s):
            writer = IndexWriter(versioned_target(out), plan)
            return _run(
                writer,
                plan,
                sources,
                seg,
                desc,
                batch_size,
                every,
                progress,
                skipped,
                table,
                n_label,
                map_name,
                search,
                engine_opts,
                keep_versions,
            )
    except OSError as e:
        if e.errno in (errno.ENOSPC, errno.EDQUOT):
            raise BuildError(
                f"the disk under {out} is full ({e.strerror}); free space and run the same command "
                f"again to resume (no index was written at {out})"
            ) from e
        raise


def _run(
    writer: IndexWriter,
    plan: BuildPlan,
    sources: list[Source],
    seg: Segmenter,
    desc: Descriptor,
    batch_size: int,
    every: int,
    progress: bool,
    skipped: list[dict[str, str]],
    table: NDArray[np.int64] | None,
    n_label: int,
    map_name: str | None,
    search: str,
    engine: EngineOptions,
    keep_versions: int | None,
) -> Path:
    done = writer.open()
    started = time.perf_counter()
    if engine.name == "ray":
        from index_builder.distributed import run_ray

        run_ray(writer, plan, [s.path for s in sources], str(plan.settings["segmenter"]),
                str(plan.settings["descriptor"]), engine.weights_dir, engine.threads, batch_size,
                engine.workers, engine.address, progress=progress)  # fmt: skip
    else:
        run_local(writer, plan, sources, seg, desc, batch_size, every, progress, done)
    failpoint("rows")
    return _finish(writer, plan, sources, seg, desc, skipped, table, n_label, map_name, search,
                   time.perf_counter() - started, done, engine, keep_versions, progress)  # fmt: skip


def run_local(writer: IndexWriter, plan: BuildPlan, sources: Sequence[Source], seg: Segmenter, desc: Descriptor,
              batch_size: int, every: int, progress: bool, done: int, first: int = 0) -> None:  # fmt: skip
    """Rows ``first + j`` from ``sources[j]``, from row ``done`` on, checkpointed every ``every`` rows."""
    n = first + len(sources)
    bar = Progress(len(sources), "indexing", initial=max(0, done - first), enabled=progress)
    since_ckpt = 0
    for start in range(max(done, first), n, batch_size):
        batch = sources[start - first : start - first + batch_size]
        imgs = [s.decode() for s in batch]
        rows = process_batch(imgs, seg, desc, plan)
        writer.write(start, rows)
        since_ckpt += len(batch)
        end = start + len(batch)
        if since_ckpt >= every or end == n:
            writer.checkpoint(end, {})
            since_ckpt = 0
        bar.update(len(batch))
    bar.close()


def _finish(writer: IndexWriter, plan: BuildPlan, sources: list[Source], seg: Segmenter, desc: Descriptor,
            skipped: list[dict[str, str]], table: NDArray[np.int64] | None, n_label: int, map_name: str | None,
            search: str, forward_s: float, done: int, engine: EngineOptions, keep_versions: int | None,
            progress: bool) -> Path:  # fmt: skip
    n = len(sources)
    extra = _derive(writer, plan, sources, table, n_label, progress)
    failpoint("statistics")
    manifest = manifest_extra(seg.describe(), desc.info(), extra, map_name, forward_s, n - done, engine.manifest())
    return publish(writer, extra, manifest, search, skipped, None, keep_versions)


def manifest_extra(segmenter: dict[str, Any], descriptor: dict[str, Any], extra: dict[str, NDArray[Any]],
                   label_map: str | None, forward_s: float, images_run: int, engine: dict[str, Any],
                   recalibrated: dict[str, int] | None = None) -> dict[str, Any]:  # fmt: skip
    """What a build, an add and a remove record of the networks, the calibration and this run."""
    return {
        "segmenter": segmenter,
        "descriptor": {**descriptor, "sha256": descriptor_sha256(descriptor)},
        "calibration": {
            "l": CALIBRATION_L,
            "k": CALIBRATION_K,
            "references": int(extra["calibration"].size),
            "excludes": "the reference's own place",
            **({"recomputed": recalibrated} if recalibrated else {}),
        },
        "label_map": label_map,
        "build": {"seconds_last_run": round(forward_s, 2), "images_last_run": images_run, **engine},
    }


def publish(writer: IndexWriter, extra: dict[str, NDArray[Any]], manifest: dict[str, Any], search: str,
            skipped: Sequence[dict[str, str]], changes: dict[str, list[str]] | None,
            keep_versions: int | None = None) -> Path:  # fmt: skip
    """Finish a version, point CURRENT at it and prune old versions; returns the versioned root."""
    out = writer.finish(extra, manifest, search, skipped, changes)
    root = out.parent.parent
    switch_to(root, int(out.name), keep_versions)
    return root


def switch_to(root: Path, number: int, keep_versions: int | None = None) -> None:
    """Point CURRENT at a finished version and prune old versions, saying which."""
    set_current(root, number)
    gone = prune_versions(root, keep_versions)
    if gone:
        kept = keep_versions_setting(keep_versions)
        print(f"pruned versions {', '.join(map(str, gone))} (keeping the newest {kept})", file=sys.stderr)


def versioned_target(out: Path) -> Path:
    """The version folder a build of ``out`` writes: the next version of a versioned index, or version 1."""
    if (out / MANIFEST).is_file():
        raise BuildError(
            f"{out} holds an index from before versions; build into a new folder (or remove it) to get a "
            "versioned index that `simplace index add|remove|rollback` can change"
        )
    if out.exists() and not out.is_dir():
        raise BuildError(f"--out {out} is a file, not a folder")
    if out.is_dir() and not is_versioned(out) and any(not _ours(p.name) for p in out.iterdir()):
        raise BuildError(f"--out {out} is a folder that holds other files; name a new or empty folder")
    return next_version_dir(out)


def _ours(name: str) -> bool:
    """A name a versioned root holds before its first version: its versions folder and its writer lock's files."""
    return name in (VERSIONS, LOCK_FILE) or name.startswith(f".{LOCK_FILE}.") or name.startswith(f"{LOCK_FILE}.")


def _derive(
    writer: IndexWriter,
    plan: BuildPlan,
    sources: list[Source],
    table: NDArray[np.int64] | None,
    n_label: int,
    progress: bool = True,
) -> dict[str, NDArray[Any]]:
    """Set-wide statistics from the stored rows: sigma fallback, dataset mean, calibration, GT pseudo-logits."""
    logits = writer.read("logits")
    n, c, h, w = logits.shape
    sums = LogitSums.empty(c, h, w)
    sums.add(logits, 0, n)
    cal = calibrate_all(StoredSet.of(writer, plan.references, plan.targets), progress)
    extra = statistics_arrays(sums, cal, n)
    if plan.gt_priors:
        extra["gt_logits"] = _gt_priors(logits, sources, table, n_label, _void_label(plan, table))
    return extra


def statistics_arrays(sums: LogitSums, cal: Calibration, n: int) -> dict[str, NDArray[Any]]:
    """The files an index keeps of its set-wide statistics (app.store: the derived and the per-reference)."""
    calibration, corrections = cal.sorted_values()
    return {
        "sigma_ref": sums.sigma_ref(),
        "mean_logits": sums.mean(n),
        "calibration": calibration,
        "corrections": corrections,
        "logit_sums": sums.total,
        "logit_moments": sums.moments,
        "calibration_rows": cal.rows,
        "calibration_neighbours": cal.neighbours,
        "calibration_coverages": cal.coverages,
    }


def _gt_priors(
    logits: NDArray[np.float16],
    sources: list[Source],
    table: NDArray[np.int64] | None,
    n_label: int,
    void_label: int | None,
) -> NDArray[np.float16]:
    """GT pseudo-logits: each reference's labels painted with the network's mean logit vector per label."""
    n, c, h, w = logits.shape
    sums = np.zeros((n_label, c))
    counts = np.zeros(n_label, dtype=np.int64)
    overall = np.zeros(c)
    n_pix = 0
    for i, s in enumerate(sources):
        assert s.label is not None
        lab = imaging.load_label(s.label)
        full = resize_logits(np.asarray(logits[i], dtype=np.float32), lab.shape)  # as used at query time
        ps, po, pc = class_mean_logits(full, lab, n_label, void_label)
        sums += ps
        overall += po
        counts += pc
        n_pix += lab.size
    overall_mean = overall / max(n_pix, 1)
    mu = np.where(counts[:, None] > 0, sums / np.maximum(counts, 1)[:, None], overall_mean[None])
    out = np.empty((n, c, h, w), dtype=np.float16)
    for i, s in enumerate(sources):
        assert s.label is not None
        pseudo = gt_pseudo_logits(imaging.load_label(s.label), mu, overall_mean, void_label)
        out[i] = downsample_logits(pseudo[None], (h, w))[0]
    return out


def _void_label(plan: BuildPlan, table: NDArray[np.int64] | None) -> int | None:
    """The label value that means void: where the network's void class maps to (or itself)."""
    if plan.void_class is None:
        return None
    return int(table[plan.void_class]) if table is not None else plan.void_class


# ----------------------------------------------------------------------------- CLI


def info(path: Path) -> dict[str, Any]:
    m = read_manifest(path)
    folder = resolve_index(path)
    size = sum(f.stat().st_size for f in folder.iterdir() if f.is_file())
    n = m["counts"]["references"]
    return {
        "path": str(path),
        "version": m.get("version", {}).get("number"),
        "created": m["created"],
        "references": n,
        "places": m["counts"]["places"],
        "skipped": m["counts"]["skipped"],
        "classes": m["class_names"],
        "road_class": m["class_names"][m["road_class"]],
        "fusion_classes": [m["class_names"][c] for c in m["fusion_classes"]],
        "segmenter": m["segmenter"]["name"],
        "segmenter_sha256": m["segmenter"]["weights_sha256"],
        "descriptor": m["descriptor"],
        "search": m["search"]["type"],
        "store_resolution": m["store_resolution"],
        "gt_priors": m["gt_priors"],
        "size_bytes": size,
        "bytes_per_reference": round(size / max(n, 1)),
        "road_coverage": m["road_coverage"],
        # what the default's tests compare a query with: the references themselves, or a camera calibration
        "camera_calibration": m.get("camera_calibration"),
    }


def refused(count: int, total: int, what: str) -> int:
    """The exit status of a command that wrote its output: 0, or EXIT_SOME_REFUSED saying how many inputs it
    refused (each is named in the manifest's ``skipped``, with why)."""
    if not count:
        return 0
    print(f"simplace: {count} of {total} {what} were refused (unreadable or not images; the manifest's "
          "skipped lists each with why)", file=sys.stderr)  # fmt: skip
    return EXIT_SOME_REFUSED


def main(args: argparse.Namespace) -> int:
    cmd = args.index_command
    if cmd == "build":
        if args.if_missing and (resolve_index(args.out) / MANIFEST).is_file() and not verify_files(args.out):
            print(f"an index is already at {args.out} and verifies; nothing to do")
            return 0
        out = build_index(
            images=args.images,
            out=args.out,
            segmenter=args.segmenter,
            descriptor=args.descriptor,
            labels=args.labels,
            meta=args.meta,
            place_pattern=args.place_pattern,
            batch_size=args.batch_size,
            store_resolution=args.store_resolution,
            gt_priors=args.gt_priors,
            label_map=args.label_map,
            search=args.search,
            thumbnails=not args.no_thumbnails,
            weights_dir=args.weights_dir,
            threads=args.threads,
            checkpoint_every=args.checkpoint_every,
            engine=args.engine,
            workers=args.workers or DEFAULT_RAY_WORKERS,
            ray_address=args.ray_address,
            fusion_classes=args.fusion_classes.split(",") if args.fusion_classes else None,
            input_short_side=args.input_short_side,
            keep_versions=args.keep_versions,
            execution=Execution.of(args),
            wait_s=args.wait,
        )
        summary = info(out)
        print(
            f"index written to {out}: {summary['references']} references, {summary['places']} places, "
            f"{summary['skipped']} skipped, {summary['size_bytes'] / 1e6:.1f} MB"
        )
        calibrated = int(read_manifest(out).get("calibration", {}).get("references", 0))
        if not can_reach(calibrated):
            print(
                f"warning: {calibrated} references were calibrated; the default's tests need at least 20 to reach "
                f"alpha = {DEFAULT_ALPHA}, so until the index has more (`simplace index add`) or a camera "
                "calibration (`simplace index calibrate`), every answer is the network's own",
                file=sys.stderr,
            )
        return refused(summary["skipped"], summary["skipped"] + summary["references"], "images")
    if cmd == "info":
        summary = info(args.index)
        if args.json:
            print(json.dumps(summary, indent=2))
        else:
            for k, v in summary.items():
                print(f"{k}: {v}")
        return 0
    raise StoreError(f"unknown index command {cmd!r}")
