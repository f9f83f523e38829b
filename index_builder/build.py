"""``simplace index build|info|verify``: the batch pipeline from reference images to an index.

The network runs once per image; everything set-wide (sigma fallback, dataset mean, ground-truth
priors) is derived from the stored rows at the end, so an interrupted build resumes to exactly the
index an uninterrupted one gives.
"""

from __future__ import annotations

import argparse
import csv
import errno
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
from app.core.calibrated import coverage_deviation, prior_correction
from app.core.fusion import argmax_labels, resize_logits, template_mean, union_mask
from app.core.methods import DEFAULT_K, DEFAULT_L
from app.errors import UserError
from app.models.descriptors import Descriptor, get_descriptor
from app.models.registry import get_segmenter
from app.models.segmenter import Segmenter
from app.progress import Progress
from app.store.index import (
    BuildPlan,
    IndexWriter,
    Reference,
    StoreError,
    build_search_index,
    choose_search,
    read_manifest,
    verify_files,
)
from index_builder.rows import downsample_logits, process_batch

#: Default place id: the file name up to its first underscore (CamVid's sequence prefix).
DEFAULT_PLACE_PATTERN = r"^(.+?)_"
#: Stored logits default to this fraction of the first image's size.
DEFAULT_STORE_DIVISOR = 4
#: Width of the stored reference thumbnails (height follows the first image's aspect).
THUMBNAIL_WIDTH = 96
#: Neighbours per reference when calibrating the product's fusion (the service's default l), and references
#: averaged into each one's template for its prior correction (the service's default k).
CALIBRATION_L = DEFAULT_L
CALIBRATION_K = DEFAULT_K
#: At most this many references are calibrated (evenly spaced over the set).
CALIBRATION_SAMPLE = 10_000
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
) -> tuple[list[Source], list[dict[str, str]]]:
    """Every readable image under ``images`` (sorted), with place ids and labels; and those skipped."""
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
            label = _find_label(labels, rel)
            _check_label(label, (h, w), n_label_classes)
        sources.append(Source(p, rel, place, lat, lon, label, (h, w)))
    if not sources:
        raise BuildError(f"none of the {len(files)} files under {images} is a readable image")
    return sources, skipped


def _find_label(labels: Path, rel: str) -> Path:
    for cand in (labels / rel, (labels / rel).with_suffix(".png")):
        if cand.is_file():
            return cand
    raise BuildError(f"no label for {rel} under {labels} (expected the same relative name, as PNG)")


def _check_label(path: Path, size: tuple[int, int], n_classes: int | None) -> None:
    lab = imaging.load_label(path)
    if lab.shape != size:
        raise BuildError(f"label {path} is {lab.shape[1]}x{lab.shape[0]}, its image is {size[1]}x{size[0]}")
    if n_classes is not None and (lab.min() < 0 or lab.max() >= n_classes):
        raise BuildError(
            f"label {path} holds values {lab.min()}..{lab.max()}, outside the class set 0..{n_classes - 1}"
        )


def _label_map(seg: Segmenter, name: str | None) -> tuple[str | None, NDArray[np.int64] | None, int]:
    """(map name, network class -> label id table, number of label values)."""
    if name is None:
        if len(seg.label_maps) == 1:
            name = next(iter(seg.label_maps))
        else:
            return None, None, seg.num_classes
    if name not in seg.label_maps:
        raise BuildError(f"{seg.name} has no label map {name!r}; it has: {', '.join(seg.label_maps) or 'none'}")
    table = np.asarray(seg.label_maps[name], dtype=np.int64)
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
    descriptor: str = "thumbnail",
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
) -> Path:
    """Build (or resume building) an index at ``out``; returns its path.

    ``fusion_classes``: the segmenter's class names the fusion updates (METHOD.md's multi-class extension,
    for example ``["road", "sky"]``); the road class is always one of them and comes first. The index's
    calibration is made with the same classes, so they are fixed at build time.

    ``engine="ray"`` runs the network batches on a Ray Data actor pool of ``workers`` (``index_builder.distributed``);
    the index is identical to the local engine's.
    """
    if batch_size < 1:
        raise BuildError("--batch-size must be at least 1")
    if engine not in ENGINES:
        raise BuildError(f"--engine must be one of {', '.join(ENGINES)}, got {engine!r}")
    if gt_priors and labels is None:
        raise BuildError("--gt-priors needs --labels (the reference label folder)")
    seg = seg or get_segmenter(segmenter, weights_dir, threads, input_short_side)
    targets = fusion_targets(seg.class_names, seg.road_class, fusion_classes)
    desc = desc or get_descriptor(descriptor, seg)
    map_name, table, n_label = _label_map(seg, label_map) if labels is not None else (None, None, seg.num_classes)
    sources, skipped = scan_sources(images, labels, meta, place_pattern, n_label if labels is not None else None)
    h0, w0 = sources[0].size
    res = store_resolution or (max(1, h0 // DEFAULT_STORE_DIVISOR), max(1, w0 // DEFAULT_STORE_DIVISOR))
    thumb = (max(1, round(THUMBNAIL_WIDTH * h0 / w0)), THUMBNAIL_WIDTH) if thumbnails else None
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
        references=[Reference(i, s.name, s.place, s.lat, s.lon) for i, s in enumerate(sources)],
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
    writer = IndexWriter(out, plan)
    engine_opts = EngineOptions(engine, workers, ray_address, weights_dir, threads)
    try:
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
        )
    except OSError as e:
        if e.errno in (errno.ENOSPC, errno.EDQUOT):
            raise BuildError(
                f"the disk under {writer.partial} is full ({e.strerror}); free space and run the same command "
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
) -> Path:
    done = writer.open()
    started = time.perf_counter()
    if engine.name == "ray":
        from index_builder.distributed import run_ray

        run_ray(writer, plan, [s.path for s in sources], str(plan.settings["segmenter"]),
                str(plan.settings["descriptor"]), engine.weights_dir, engine.threads, batch_size,
                engine.workers, engine.address, progress=progress)  # fmt: skip
    else:
        _run_local(writer, plan, sources, seg, desc, batch_size, every, progress, done)
    return _finish(writer, plan, sources, seg, desc, skipped, table, n_label, map_name, search,
                   time.perf_counter() - started, done, engine)  # fmt: skip


def _run_local(writer: IndexWriter, plan: BuildPlan, sources: list[Source], seg: Segmenter, desc: Descriptor,
               batch_size: int, every: int, progress: bool, done: int) -> None:  # fmt: skip
    n = len(sources)
    bar = Progress(n, "indexing", initial=done, enabled=progress)
    since_ckpt = 0
    for start in range(done, n, batch_size):
        batch = sources[start : start + batch_size]
        imgs = [imaging.decode(s.path) for s in batch]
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
            search: str, forward_s: float, done: int, engine: EngineOptions) -> Path:  # fmt: skip
    n = len(sources)
    extra = _derive(writer, plan, sources, table, n_label)
    manifest = {
        "segmenter": seg.describe(),
        "descriptor": desc.info(),
        "calibration": {
            "l": CALIBRATION_L,
            "k": CALIBRATION_K,
            "references": int(extra["calibration"].size),
            "excludes": "the reference's own place",
        },
        "label_map": map_name,
        "build": {
            "seconds_last_run": round(forward_s, 2),
            "images_last_run": n - done,
            **engine.manifest(),
        },
    }
    return writer.finish(extra, manifest, search, skipped)


def _derive(
    writer: IndexWriter, plan: BuildPlan, sources: list[Source], table: NDArray[np.int64] | None, n_label: int
) -> dict[str, NDArray[Any]]:
    """Set-wide statistics from the stored rows: sigma fallback, dataset mean, GT pseudo-logits."""
    logits = writer.read("logits")
    n, c, h, w = logits.shape
    counts = np.zeros(c)
    sums = np.zeros(c)
    sq = np.zeros(c)
    total = np.zeros((c, h, w), dtype=np.float64)
    for i in range(n):
        x = np.asarray(logits[i], dtype=np.float32)
        total += x
        lab = x.argmax(0).ravel()
        v = np.take_along_axis(x.reshape(c, -1), lab[None], 0)[0].astype(np.float64)
        counts += np.bincount(lab, minlength=c)[:c]
        sums += np.bincount(lab, weights=v, minlength=c)[:c]
        sq += np.bincount(lab, weights=v * v, minlength=c)[:c]
    with np.errstate(invalid="ignore", divide="ignore"):
        var = (sq - sums**2 / np.maximum(counts, 1)) / np.maximum(counts - 1, 1)
    sigma_ref = np.where(counts >= 2, np.sqrt(np.maximum(var, 0)), 1.0)
    extra: dict[str, NDArray[Any]] = {
        "sigma_ref": sigma_ref.astype(np.float64),
        "mean_logits": (total / n).astype(np.float32),
    }
    extra["calibration"], extra["corrections"] = calibration_statistics(
        writer.read("descriptors"), writer.read("coverage"), logits, [r.place for r in plan.references],
        plan.targets, CALIBRATION_L,
    )  # fmt: skip
    if plan.gt_priors:
        extra["gt_logits"] = _gt_priors(logits, sources, table, n_label, _void_label(plan, table))
    return extra


def calibration_statistics(
    descriptors: NDArray[np.float32],
    cov: NDArray[np.float32],
    logits: NDArray[np.floating],
    places: list[str],
    targets: Sequence[int],
    l: int,
    k: int = CALIBRATION_K,
    sample: int = CALIBRATION_SAMPLE,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Each reference's coverage deviation from its own top-l neighbours (other places where possible),
    and the prior's correction of it (``prior_correction`` with the mean of its top-k's stored logits).

    The null distributions of the product's Prior+Query: how far a correctly segmented image's class
    coverage lies from its look-alikes', and how far their template would pull it towards them. At most
    ``sample`` references (evenly spaced) are used; both come back sorted.
    """
    n = len(places)
    if n < 2:
        return np.zeros(0, dtype=np.float64), np.zeros(0, dtype=np.float64)
    ll = min(l, n - 1)
    desc = np.ascontiguousarray(descriptors, dtype=np.float32)
    index = build_search_index(desc, choose_search(n, dim=desc.shape[1]))
    pl = np.asarray(places)
    counts = {p: int((pl == p).sum()) for p in set(places)}
    rows = np.unique(np.linspace(0, n - 1, min(n, sample)).astype(np.int64))
    deviations, corrections = [], []
    c64 = np.asarray(cov, dtype=np.float64)
    n_classes = c64.shape[1]
    for i in rows:
        own = counts[str(pl[i])] if n - counts[str(pl[i])] >= ll else 1  # too few other places: skip itself only
        _, ids = index.search(desc[i : i + 1], min(n, ll + own))
        ids = ids[0][ids[0] >= 0]
        keep = ids[(pl[ids] != pl[i]) if own > 1 else (ids != i)][:ll]
        if len(keep):
            cl = c64[keep].mean(0)
            deviations.append(coverage_deviation(c64[i], cl))
            a_i = argmax_labels(np.asarray(logits[i], dtype=np.float32))
            a_s = argmax_labels(template_mean(np.asarray(logits[np.sort(keep[:k])], dtype=np.float32)))
            union = union_mask(a_i, a_s, targets)
            corrections.append(prior_correction(a_i, a_s, union, cl, n_classes))
    return np.sort(np.asarray(deviations, dtype=np.float64)), np.sort(np.asarray(corrections, dtype=np.float64))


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
    size = sum(f.stat().st_size for f in path.iterdir() if f.is_file())
    n = m["counts"]["references"]
    return {
        "path": str(path),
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
    }


def main(args: argparse.Namespace) -> int:
    cmd = args.index_command
    if cmd == "build":
        if args.if_missing and (args.out / "manifest.json").is_file() and not verify_files(args.out):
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
        )
        summary = info(out)
        print(
            f"index written to {out}: {summary['references']} references, {summary['places']} places, "
            f"{summary['skipped']} skipped, {summary['size_bytes'] / 1e6:.1f} MB"
        )
        return 0
    if cmd == "info":
        summary = info(args.index)
        if args.json:
            print(json.dumps(summary, indent=2))
        else:
            for k, v in summary.items():
                print(f"{k}: {v}")
        return 0
    if cmd == "verify":
        problems = verify_files(args.index)
        if problems:
            for p in problems:
                print(f"FAIL {args.index}/{p}", file=sys.stderr)
            return 1
        print(f"OK {args.index}: every checksum and shape matches the manifest")
        return 0
    raise StoreError(f"unknown index command {cmd!r}")
