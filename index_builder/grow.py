"""``simplace index add|remove|versions|rollback``: change a versioned index without building it again.

An add copies the current version's rows, runs the network on the new images only (locally or on Ray, as a
build does) and updates the set-wide statistics from the rows the index keeps for them
(``index_builder.statistics``): the sums take the new rows, and only references whose neighbours changed are
calibrated again. A remove copies the rows that stay and needs no network at all. Either writes a new
version, resumable and atomic like a build, and points CURRENT at it; the old one stays for ``rollback``.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import sys
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from app.core.geometry import same_geometry
from app.models.descriptors import Descriptor, get_descriptor
from app.models.registry import get_segmenter
from app.models.segmenter import Segmenter
from app.progress import Progress
from app.store.failpoints import failpoint
from app.store.format import (
    CAMERA_FILES,
    CAMERA_FRAME_FILES,
    CAMERA_FRAME_THUMBNAILS,
    MANIFEST,
    Reference,
    StoreError,
    calibration_window,
    current_version,
    descriptor_sha256,
    is_versioned,
    read_manifest,
    version_dir,
)
from app.store.locks import writer_lock
from app.store.reader import ReferenceIndex
from app.store.versions import (
    lineage,
    next_version_dir,
    prune_versions,
    set_current,
    unswitched_version,
    version_changes,
    version_numbers,
    version_summary,
)
from app.store.writer import BuildPlan, IndexWriter
from index_builder.build import (
    DEFAULT_RAY_WORKERS,
    ENGINES,
    BuildError,
    EngineOptions,
    Source,
    manifest_extra,
    publish,
    refused,
    run_local,
    scan_sources,
    statistics_arrays,
    switch_to,
)
from index_builder.statistics import (
    Calibration,
    FrameRows,
    LogitSums,
    StoredSet,
    calibrate_all,
    calibrate_grown,
    calibrate_shrunk,
    frames_null,
    geometry_null,
)

#: Rows copied from the parent version between checkpoints.
COPY_CHUNK = 2048


def _open_versioned(index: Path) -> ReferenceIndex:
    if (index / MANIFEST).is_file():
        raise BuildError(
            f"{index} is an index from before versions (or a version folder): add and remove change a versioned "
            "index, which `simplace index build` writes; build one, or name the versioned root"
        )
    if not is_versioned(index):
        raise BuildError(f"{index} is not a versioned index (no CURRENT): build one with `simplace index build`")
    return ReferenceIndex(index)  # verified: a change never starts from a damaged version


def plan_like(parent: ReferenceIndex, references: list[Reference], lineage: dict[str, Any] | None) -> BuildPlan:
    """A plan for rows like ``parent``'s (its classes, grid, thumbnails and settings) of ``references``."""
    m = parent.manifest
    return BuildPlan(
        references=references,
        class_names=list(m["class_names"]),
        road_class=int(m["road_class"]),
        void_class=m.get("void_class"),
        store_resolution=tuple(m["store_resolution"]),
        descriptor_dim=int(m["counts"]["descriptor_dim"]),
        gt_priors=False,
        thumbnail_size=tuple(m["thumbnail_size"]) if m.get("thumbnail_size") else None,
        settings=dict(m["build_settings"]),
        fusion_classes=list(m["fusion_classes"]),
        reference_size=tuple(m["reference_size"]) if m.get("reference_size") else None,
        lineage=lineage,
    )


def _refuse_research_index(parent: ReferenceIndex, what: str) -> None:
    if parent.manifest.get("gt_priors"):
        raise BuildError(
            f"{parent.root} keeps ground-truth priors, whose class means are taken over every reference's labels: "
            f"{what} would change them all; build the changed set again instead"
        )


def _copy_rows(parent: ReferenceIndex, writer: IndexWriter, old_ids: NDArray[np.int64], progress: bool) -> None:
    """Rows ``0..len(old_ids)`` of the new version from the parent's ``old_ids``, checkpointed as they go."""
    n = len(old_ids)
    # the references' own confidences (``parent.confidence`` is a camera calibration's frames' where it has one)
    sources = {"logits": parent.logits, "coverage": parent.coverage, "descriptors": parent.descriptors,
               "confidence": parent.reference_null[2]}  # fmt: skip
    if parent.thumbnails is not None:
        sources["thumbnails"] = parent.thumbnails
    bar = Progress(n, "copying references", initial=min(writer.done, n), enabled=progress)
    for start in range(writer.done, n, COPY_CHUNK):
        ids = old_ids[start : start + COPY_CHUNK]
        writer.copy_rows(start, sources, ids)
        writer.checkpoint(start + len(ids), {})
        bar.update(len(ids))
    bar.close()


def _previous(parent: ReferenceIndex) -> tuple[LogitSums, Calibration] | None:
    rows = parent.statistics_rows()
    if rows is None:
        return None
    cal = Calibration(rows["calibration_rows"], rows["calibration_neighbours"], rows["calibration_coverages"])
    return LogitSums(rows["logit_sums"], rows["logit_moments"]), cal


def check_networks(parent: ReferenceIndex, seg: Segmenter, desc: Descriptor) -> None:
    """Refuse rows from another network or descriptor than the index's: they would not be comparable."""
    m = parent.manifest
    want_seg = m["segmenter"].get("weights_sha256")
    if seg.weights_sha256 != want_seg:
        raise BuildError(
            f"the segmenter's weights (sha256 {seg.weights_sha256}) differ from the index's ({want_seg}): "
            "an add must use the network the index was built with"
        )
    if json.loads(json.dumps(seg.describe()["preprocessing"])) != m["segmenter"].get("preprocessing"):
        raise BuildError("the segmenter's preprocessing differs from the index's (another --input-short-side?)")
    want = m["descriptor"].get("sha256") or descriptor_sha256(
        {k: v for k, v in m["descriptor"].items() if k != "sha256"}
    )
    if descriptor_sha256(desc.info()) != want:
        raise BuildError(f"the descriptor {desc.info()} differs from the index's {m['descriptor']}")


def add_references(
    index: Path,
    images: Path,
    meta: Path | None = None,
    place_pattern: str | None = None,
    prefix: str = "",
    batch_size: int = 8,
    weights_dir: Path | None = None,
    threads: int | None = None,
    checkpoint_every: int = 32,
    progress: bool = True,
    seg: Segmenter | None = None,
    desc: Descriptor | None = None,
    engine: str = "local",
    workers: int = DEFAULT_RAY_WORKERS,
    ray_address: str | None = None,
    keep_versions: int | None = None,
    wait_s: float = 0.0,
) -> Path:
    """A new version of ``index`` with the images under ``images`` added (names ``prefix`` + relative path),
    under the index's writer lock (waiting up to ``wait_s`` seconds for another writer)."""
    return _add(index, images, meta, place_pattern, prefix, batch_size, weights_dir, threads, checkpoint_every,
                progress, seg, desc, engine, workers, ray_address, keep_versions, wait_s, switch=True)[0]  # fmt: skip


def stage_references(index: Path, images: Path, meta: Path | None = None, prefix: str = "",
                     weights_dir: Path | None = None, threads: int | None = None,
                     progress: bool = True) -> int:  # fmt: skip
    """``add_references`` without pointing CURRENT at the new version: its number, for a check to decide on
    (``switch_to`` publishes it). Run again after a stop, it finds the version it finished (or, where CURRENT
    already holds the change, returns CURRENT)."""
    return _add(index, images, meta, place_pattern=None, prefix=prefix, batch_size=8, weights_dir=weights_dir,
                threads=threads, checkpoint_every=32, progress=progress, seg=None, desc=None, engine="local",
                workers=DEFAULT_RAY_WORKERS, ray_address=None, keep_versions=None, wait_s=0.0,
                switch=False)[1]  # as add_references' defaults, locally  # fmt: skip


def _add(index: Path, images: Path, meta: Path | None, place_pattern: str | None, prefix: str, batch_size: int,
         weights_dir: Path | None, threads: int | None, checkpoint_every: int, progress: bool, seg: Segmenter | None,
         desc: Descriptor | None, engine: str, workers: int, ray_address: str | None, keep_versions: int | None,
         wait_s: float, switch: bool) -> tuple[Path, int]:  # fmt: skip
    with writer_lock(index, "add", wait_s):
        if batch_size < 1:
            raise BuildError("--batch-size must be at least 1")
        if engine not in ENGINES:
            raise BuildError(f"--engine must be one of {', '.join(ENGINES)}, got {engine!r}")
        parent = _open_versioned(index)
        _refuse_research_index(parent, "an add")
        settings = parent.manifest["build_settings"]
        seg = seg or get_segmenter(settings["segmenter"], weights_dir, threads, settings.get("input_short_side"))
        desc = desc or get_descriptor(settings["descriptor"], seg)
        check_networks(parent, seg, desc)
        sources, skipped = scan_sources(images, None, meta, place_pattern or settings.get("place_pattern"), None)
        sources, skipped = _of_the_references_geometry(parent, sources, skipped)
        for s in sources:
            s.name = prefix + s.name
        changes = {"added": [s.name for s in sources], "removed": []}
        if _made_by(parent, "add", {"images": str(images), "prefix": prefix}, changes):
            return _already_done(index, parent, keep_versions), int(parent.version or 0)
        taken = {r.name for r in parent.references}
        clash = [s.name for s in sources if s.name in taken]
        if clash:
            raise BuildError(
                f"{len(clash)} of the new images have names the index already holds (first: {clash[0]}); "
                "give them a --prefix (for example the drive's name and a slash), or remove the old ones first"
            )
        n_old = len(parent)
        refs = list(parent.references) + [s.reference(n_old + j) for j, s in enumerate(sources)]
        origin = lineage(parent.version, parent.identity["manifest_sha256"], "add", len(sources), 0, images=str(images),
                         prefix=prefix)  # fmt: skip
        if not switch and (found := unswitched_version(index, origin, changes)) is not None:
            return index, found  # verified where it is published
        if (done_before := _switch_to_unswitched(index, origin, changes, keep_versions)) is not None:
            return done_before, current_version(index)
        plan = plan_like(parent, refs, origin)
        writer = IndexWriter(next_version_dir(index), plan)
        done = writer.open()
        started = time.perf_counter()
        _copy_rows(parent, writer, np.arange(n_old), progress)
        every = max(batch_size, (checkpoint_every // batch_size) * batch_size)
        if engine == "ray":
            from index_builder.distributed import run_ray

            run_ray(
                writer,
                plan,
                [s.path for s in sources],
                str(settings["segmenter"]),
                str(settings["descriptor"]),
                weights_dir,
                threads,
                batch_size,
                workers,
                ray_address,
                progress=progress,
                first=n_old,
            )
        else:
            run_local(writer, plan, sources, seg, desc, batch_size, every, progress, max(done, n_old), first=n_old)
        failpoint("rows")
        forward_s = time.perf_counter() - started
        extra, report = _grown_statistics(parent, writer, plan, n_old, progress)
        failpoint("statistics")
        manifest = manifest_extra(
            seg.describe(),
            desc.info(),
            extra,
            parent.manifest.get("label_map"),
            forward_s,
            len(sources),
            EngineOptions(engine, workers).manifest(),
            report,
        )
        _carry_camera_calibration(parent, writer, plan, extra, manifest, progress)
        failpoint("calibration")
        skipped_all = list(parent.manifest.get("skipped", [])) + skipped
        if not switch:
            out = writer.finish(extra, manifest, parent.manifest["search"]["requested"], skipped_all, changes)
            return index, int(out.name)
        root = publish(
            writer, extra, manifest, parent.manifest["search"]["requested"], skipped_all, changes, keep_versions
        )
        return root, current_version(root)


def _of_the_references_geometry(
    parent: ReferenceIndex, sources: list[Source], skipped: list[dict[str, str]]
) -> tuple[list[Source], list[dict[str, str]]]:
    """The sources of the references' camera geometry; the others refused (every row is stored on the
    references' grid: a frame of another aspect would be stored as if it were of theirs)."""
    grid = (int(parent.manifest["store_resolution"][0]), int(parent.manifest["store_resolution"][1]))
    keep, refused = [], list(skipped)
    for s in sources:
        if same_geometry(grid, parent.reference_aspect, s.size):
            keep.append(s)
        else:
            h, w = s.size
            refused.append({"name": s.name, "reason": f"{w}x{h} is not of the references' geometry (aspect "
                            f"{parent.reference_aspect:.3f}): build an index of that camera's frames"})  # fmt: skip
    if not keep:
        raise BuildError(f"none of the new images is of the index's geometry (aspect {parent.reference_aspect:.3f}):"
                         f" first refused: {refused[-1]['name']}: {refused[-1]['reason']}")  # fmt: skip
    return keep, refused


def _made_by(parent: ReferenceIndex, operation: str, what: dict[str, Any], changes: dict[str, list[str]]) -> bool:
    """Whether the current version is the one this very change made (a run stopped after switching CURRENT to
    it, before it could say so): running the same command again then has nothing left to do."""
    made = parent.manifest.get("version", {})
    if made.get("operation") != operation or any(made.get(k) != v for k, v in what.items()):
        return False
    return version_changes(parent.path) == changes


def _already_done(index: Path, parent: ReferenceIndex, keep_versions: int | None) -> Path:
    print(f"version {parent.version} already holds this change (it is current): nothing to do", file=sys.stderr)
    switch_to(index, int(parent.version or 0), keep_versions)  # and prune, as the run would have
    return index


def _switch_to_unswitched(
    index: Path, origin: dict[str, Any], changes: dict[str, list[str]], keep_versions: int | None
) -> Path | None:
    """Where an earlier run of this very change finished its version but stopped before switching CURRENT to
    it: verify that version and switch now (and prune, as the run would have); None where there is none, or
    where it fails verification (the change is then made afresh: a damaged leftover is never switched to)."""
    number = unswitched_version(index, origin, changes)
    if number is None:
        return None
    try:
        ReferenceIndex(version_dir(index, number))
    except StoreError as e:
        print(f"version {number} holds this change but is damaged ({e}); making it afresh", file=sys.stderr)
        return None
    print(
        f"version {number} already holds this change (an earlier run stopped before switching to it): switching to it",
        file=sys.stderr,
    )
    switch_to(index, number, keep_versions)
    return index


def _carry_camera_calibration(
    parent: ReferenceIndex,
    writer: IndexWriter,
    plan: BuildPlan,
    extra: dict[str, NDArray[Any]],
    manifest: dict[str, Any],
    progress: bool,
) -> None:
    """A camera calibration is measured again on the changed set, into the same version: a geometry calibration
    (``index calibrate --geometry``) from the stored rows, one on a camera's frames from the rows it kept of
    them (its confidences are the frames' own and stay). One kept without those rows is dropped, saying so."""
    cam = parent.camera_calibration
    if not cam:
        return
    if cam.get("source") == "references":
        cal = Calibration(extra["calibration_rows"], extra["calibration_neighbours"], extra["calibration_coverages"])
        size = (int(cam["image_size"][0]), int(cam["image_size"][1]))
        arrays, info = geometry_null(writer.read("logits"), writer.read("confidence"), cal, plan.targets,
                                     plan.store_resolution, parent.reference_aspect, size, cam["name"],
                                     progress)  # fmt: skip
        what = "geometry calibration"
    elif (rows := parent.camera_frame_rows()) is not None:
        dev, corr = frames_null(FrameRows(*rows), StoredSet.of(writer, plan.references, plan.targets),
                                calibration_window(cam), progress)  # fmt: skip
        arrays = [np.sort(dev), np.sort(corr), parent.confidence, *rows]  # the frames' own confidences
        if (thumbs := parent.camera_thumbnails()) is not None:
            arrays.append(thumbs)
        info = {**cam, "measured_against": len(plan.references),
                "measured": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")}  # fmt: skip
        what = "camera calibration"
    else:
        print(
            f"the camera calibration {cam.get('name')!r} was measured against the old references and keeps no "
            "rows of its frames to measure it again: run `simplace index calibrate` again",
            file=sys.stderr,
        )
        return
    names = (*CAMERA_FILES, *CAMERA_FRAME_FILES, CAMERA_FRAME_THUMBNAILS)[: len(arrays)]  # a geometry one keeps none
    extra.update({name.removesuffix(".npy"): values for name, values in zip(names, arrays, strict=True)})
    manifest["camera_calibration"] = info
    print(f"the {what} {cam['name']!r} was measured again on the changed references", file=sys.stderr)


def _grown_statistics(
    parent: ReferenceIndex, writer: IndexWriter, plan: BuildPlan, n_old: int, progress: bool
) -> tuple[dict[str, NDArray[Any]], dict[str, int]]:
    """The new version's statistics files, and what its calibration recomputed."""
    logits = writer.read("logits")
    n, c, h, w = logits.shape
    stored = StoredSet.of(writer, plan.references, plan.targets)
    previous = _previous(parent)
    if previous is None:  # an index written without its statistics' rows: computed from every row once
        sums = LogitSums.empty(c, h, w)
        sums.add(logits, 0, n)
        cal = calibrate_all(stored, progress)
    else:
        sums = LogitSums(previous[0].total.copy(), previous[0].moments.copy())
        sums.add(logits, n_old, n)  # the same order of additions as a build over the whole set
        cal = calibrate_grown(previous[1], n_old, stored, progress)
    return statistics_arrays(sums, cal, n), cal.report


def remove_references(
    index: Path,
    places: Sequence[str] = (),
    references: Sequence[str] = (),
    progress: bool = True,
    keep_versions: int | None = None,
    wait_s: float = 0.0,
) -> Path:
    """A new version of ``index`` without the references of ``places`` and those named in ``references``
    (ids or names). No network runs: the rows that stay are copied and the statistics updated from them.
    Under the index's writer lock (waiting up to ``wait_s`` seconds for another writer)."""
    with writer_lock(index, "remove", wait_s):
        parent = _open_versioned(index)
        _refuse_research_index(parent, "a remove")
        if not places and not references:
            raise BuildError("name what to remove: --places P [P ...] or --references ID|NAME [...]")
        what = {"places": list(places), "references": list(references)}
        made = parent.manifest.get("version", {})
        if made.get("operation") == "remove" and all(made.get(k) == v for k, v in what.items()):
            return _already_done(index, parent, keep_versions)
        gone = np.zeros(len(parent), dtype=bool)
        known_places = set(parent.places.tolist())
        for p in places:
            if p not in known_places:
                raise BuildError(
                    f"the index has no place {p!r}; it has {len(known_places)} (see `simplace index info`)"
                )
            gone |= parent.places == p
        by_name = {r.name: r.id for r in parent.references}
        for ref in references:
            rid = int(ref) if ref.isdigit() and ref not in by_name else by_name.get(ref)
            if rid is None or not 0 <= rid < len(parent):
                raise BuildError(f"the index has no reference {ref!r} (give an id 0..{len(parent) - 1} or a name)")
            gone[rid] = True
        kept = np.flatnonzero(~gone)
        if len(kept) < 2:
            raise BuildError(
                f"removing {int(gone.sum())} of {len(parent)} references leaves {len(kept)}; an index needs 2"
            )
        refs = [replace(parent.references[i], id=j) for j, i in enumerate(kept)]  # provenance kept
        origin = lineage(parent.version, parent.identity["manifest_sha256"], "remove", 0, int(gone.sum()),
                         places=list(places), references=list(references))  # fmt: skip
        changes = {"added": [], "removed": [parent.references[i].name for i in np.flatnonzero(gone)]}
        if (done_before := _switch_to_unswitched(index, origin, changes, keep_versions)) is not None:
            return done_before
        plan = plan_like(parent, refs, origin)
        writer = IndexWriter(next_version_dir(index), plan)
        writer.open()
        started = time.perf_counter()
        _copy_rows(parent, writer, kept, progress)
        failpoint("rows")
        logits = writer.read("logits")
        n, c, h, w = logits.shape
        stored = StoredSet.of(writer, refs, plan.targets)
        sums = LogitSums.empty(c, h, w)  # summed again over the rows that stay: exactly what a build of them sums
        sums.add(logits, 0, n, Progress(n, "summing", enabled=progress))
        previous = _previous(parent)
        cal = (
            calibrate_all(stored, progress)
            if previous is None
            else calibrate_shrunk(previous[1], parent.places.tolist(), kept, stored, progress)
        )
        extra = statistics_arrays(sums, cal, n)
        failpoint("statistics")
        m = parent.manifest
        manifest = manifest_extra(
            m["segmenter"],
            {k: v for k, v in m["descriptor"].items() if k != "sha256"},
            extra,
            m.get("label_map"),
            time.perf_counter() - started,
            0,
            {"engine": "local"},
            cal.report,
        )
        _carry_camera_calibration(parent, writer, plan, extra, manifest, progress)
        failpoint("calibration")
        return publish(writer, extra, manifest, m["search"]["requested"], m.get("skipped", []), changes, keep_versions)


def rollback(index: Path, to: int, wait_s: float = 0.0) -> int:
    """Point CURRENT at version ``to`` (after verifying it); returns the version it pointed at before."""
    with writer_lock(index, "rollback", wait_s):
        if not is_versioned(index):
            raise BuildError(f"{index} is not a versioned index (no CURRENT)")
        if to not in version_numbers(index):
            have = ", ".join(map(str, version_numbers(index))) or "none"
            raise BuildError(f"{index} has no version {to}; it has: {have}")
        ReferenceIndex(version_dir(index, to))  # verifies: never point the service at a damaged version
        before = current_version(index)
        set_current(index, to)
        return before


# ----------------------------------------------------------------------------- CLI


def main(args: argparse.Namespace) -> int:
    cmd = args.index_command
    if cmd == "add":
        root = add_references(
            args.index,
            args.images,
            meta=args.meta,
            place_pattern=args.place_pattern,
            prefix=args.prefix,
            batch_size=args.batch_size,
            weights_dir=args.weights_dir,
            threads=args.threads,
            checkpoint_every=args.checkpoint_every,
            engine=args.engine,
            workers=args.workers or DEFAULT_RAY_WORKERS,
            ray_address=args.ray_address,
            keep_versions=args.keep_versions,
            wait_s=args.wait,
        )
        _print_current(root)
        made = read_manifest(root)
        parent = made["version"].get("parent")
        before = read_manifest(version_dir(root, parent))["counts"]["skipped"] if parent in version_numbers(root) else 0
        new_refused = made["counts"]["skipped"] - before
        return refused(new_refused, made["version"].get("added", 0) + new_refused, "new images")
    if cmd == "remove":
        root = remove_references(
            args.index, args.places or (), args.references or (), keep_versions=args.keep_versions, wait_s=args.wait
        )
        _print_current(root)
        return 0
    if cmd == "versions":
        rows = version_summary(args.index)
        if args.json:
            print(json.dumps(rows, indent=2))
            return 0
        for v in rows:
            mark = "*" if v["current"] else " "
            served = f", served by {v['served_by']}" if v["served_by"] else ""
            print(
                f"{mark} {v['version']:>3}  {v['created']}  {v['operation']:<9} +{v['added']} -{v['removed']}  "
                f"{v['references']} references, parent {v['parent']}{served}"
            )
        return 0
    if cmd == "rollback":
        before = rollback(args.index, args.to, args.wait)
        print(f"{args.index}: current version {args.to} (was {before}); a serving process picks it up on reload")
        return 0
    if cmd == "prune":
        with writer_lock(args.index, "prune", args.wait):
            gone = prune_versions(args.index, args.keep_versions)
        print(f"{args.index}: pruned {', '.join(map(str, gone)) or 'nothing'}")
        return 0
    raise BuildError(f"unknown index command {cmd!r}")


def _print_current(root: Path) -> None:
    v = next(v for v in version_summary(root) if v["current"])
    print(
        f"{root}: version {v['version']} ({v['operation']} +{v['added']} -{v['removed']}), {v['references']} references"
    )
