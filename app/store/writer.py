"""Writing an index: a build's rows into ``<out>.partial`` (resumable), a distributed build's shards, the
derived files and the manifest, then the rename into place; and a camera calibration's files."""

from __future__ import annotations

import contextlib
import datetime as _dt
import hashlib
import json
import os
import shutil
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import faiss
import numpy as np
from numpy.typing import NDArray

from app.store.failpoints import failpoint
from app.store.format import (
    CAMERA_FILES,
    CAMERA_FRAME_FILES,
    CAMERA_FRAME_THUMBNAILS,
    CHANGES,
    FORMAT_VERSION,
    MANIFEST,
    PARTIAL_SUFFIX,
    PROGRESS,
    REFERENCES,
    SEARCH_FILE,
    VERSIONS,
    Reference,
    StoreError,
    fsync_dir,
    is_versioned,
    read_manifest,
    sha256_file,
    sha256_files,
    write_json_atomic,
)
from app.store.locks import writer_lock
from app.store.search import build_search_index, choose_search
from app.store.versions import derive_version

#: Inside ``<out>.partial``: row shards written by a distributed build, merged by ``IndexWriter.merge_shards``.
SHARDS = "shards"
SHARD_IDS = "ids.npy"


@dataclass
class BuildPlan:
    """What a build will write: fixed before the first image, checked again on resume."""

    references: list[Reference]
    class_names: list[str]
    road_class: int
    void_class: int | None
    store_resolution: tuple[int, int]
    descriptor_dim: int
    gt_priors: bool
    thumbnail_size: tuple[int, int] | None
    settings: dict[str, Any]
    #: The classes the fusion updates, road first (METHOD.md's multi-class extension); None: road only.
    fusion_classes: list[int] | None = None
    #: (H, W) of the reference images, whose geometry the stored grid keeps (the first image's).
    reference_size: tuple[int, int] | None = None
    #: For a version made from another: its parent's number and manifest sha256, the operation and its counts.
    lineage: dict[str, Any] | None = None

    @property
    def targets(self) -> list[int]:
        return list(self.fusion_classes or [self.road_class])

    def fingerprint(self) -> str:
        d = asdict(self)
        return hashlib.sha256(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()


class IndexWriter:
    """Writes an index into ``<out>.partial`` row block by row block; resumable; ``finish`` renames."""

    def __init__(self, out: Path, plan: BuildPlan) -> None:
        self.out = Path(out)
        self.plan = plan
        self.partial = self.out.with_name(self.out.name + PARTIAL_SUFFIX)
        #: the versioned root this writes a version of (whose writer lock it works under), or None
        self.root = self.out.parent.parent if self.out.parent.name == VERSIONS else None
        self.done = 0
        self._arrays: dict[str, np.memmap] = {}
        # hashed once: the plan is fixed for the writer's life, and hashing 10^4 references' entries at every
        # checkpoint cost a fast network's build three quarters of its time (benchmarks/performance/index_growth.py)
        self.fingerprint = plan.fingerprint()

    # -- lifecycle
    def open(self) -> int:
        """Create the partial folder, or reopen a matching one; returns how many rows are already done."""
        with self._locked("write"):
            fp = self.fingerprint
            prog_path = self.partial / PROGRESS
            if prog_path.is_file():
                try:
                    prog = json.loads(prog_path.read_text())
                except (OSError, json.JSONDecodeError):
                    prog = {}
                if prog.get("fingerprint") == fp and all((self.partial / f"{a}.npy").is_file() for a in self._names()):
                    self.done = int(prog.get("done", 0))
                    self._arrays = {a: np.load(self.partial / f"{a}.npy", mmap_mode="r+") for a in self._names()}
                    return self.done
            if self.partial.exists():
                shutil.rmtree(self.partial)  # different settings or unreadable state: start over
            self.partial.mkdir(parents=True)
            for name, shape, dtype in self._shapes():
                path = self.partial / f"{name}.npy"
                arr = np.lib.format.open_memmap(path, mode="w+", dtype=dtype, shape=shape)
                _reserve(path)
                self._arrays[name] = arr
            self._save_progress({})
            return 0

    def _locked(self, operation: str) -> contextlib.AbstractContextManager[Any]:
        """The versioned root's writer lock (reentrant: the command that made this writer holds it already)."""
        return writer_lock(self.root, operation) if self.root is not None else contextlib.nullcontext()

    def _names(self) -> list[str]:
        return [s[0] for s in self._shapes()]

    def _shapes(self) -> list[tuple[str, tuple[int, ...], Any]]:
        p = self.plan
        n, c = len(p.references), len(p.class_names)
        h, w = p.store_resolution
        out: list[tuple[str, tuple[int, ...], Any]] = [
            ("logits", (n, c, h, w), np.float16),
            ("coverage", (n, c), np.float32),
            ("descriptors", (n, p.descriptor_dim), np.float32),
            ("confidence", (n,), np.float32),
        ]
        if p.thumbnail_size is not None:
            out.append(("thumbnails", (n, *p.thumbnail_size, 3), np.uint8))
        return out

    def _save_progress(self, accumulators: dict[str, Any]) -> None:
        write_json_atomic(
            self.partial / PROGRESS,
            {"fingerprint": self.fingerprint, "done": self.done, "accumulators": accumulators},
        )

    def accumulators(self) -> dict[str, Any]:
        """Running statistics saved with the last checkpoint (for resuming the set-wide sums)."""
        try:
            return dict(json.loads((self.partial / PROGRESS).read_text()).get("accumulators", {}))
        except (OSError, json.JSONDecodeError):
            return {}

    def write(self, start: int, rows: dict[str, NDArray[Any]]) -> None:
        """Write rows ``start .. start+len`` of each named array (not yet durable: see checkpoint)."""
        for name, values in rows.items():
            arr = self._arrays[name]
            arr[start : start + len(values)] = values

    def checkpoint(self, done: int, accumulators: dict[str, Any]) -> None:
        """Flush arrays to disk, then record ``done`` (in this order: a crash never records unwritten rows)."""
        for arr in self._arrays.values():
            arr.flush()
        self.done = done
        self._save_progress(accumulators)

    def read(self, name: str) -> NDArray[Any]:
        return self._arrays[name]

    def copy_rows(self, start: int, sources: dict[str, NDArray[Any]], ids: NDArray[np.int64]) -> None:
        """Rows ``start ..`` of each named array from ``sources[name][ids]`` (another index's arrays). A
        contiguous run from a memory-mapped file is copied file to file by the kernel, not through memory."""
        run = len(ids) > 0 and int(ids[-1]) - int(ids[0]) + 1 == len(ids)
        for name, src in sources.items():
            dst = self._arrays[name]
            if run and not _copy_file_rows(src, dst, int(ids[0]), start, len(ids)):
                dst[start : start + len(ids)] = src[int(ids[0]) : int(ids[-1]) + 1]
            elif not run:
                dst[start : start + len(ids)] = src[ids]

    # -- shards: rows written elsewhere (a distributed build's workers), merged here
    @property
    def shard_dir(self) -> Path:
        return self.partial / SHARDS

    def finished_shards(self) -> list[Path]:
        """Shards already written completely (a resumed build skips their rows)."""
        if not self.shard_dir.is_dir():
            return []
        return sorted(d for d in self.shard_dir.iterdir() if d.is_dir() and (d / SHARD_IDS).is_file())

    def merge_shards(self, shards: Sequence[Path], first: int = 0) -> None:
        """Copy every shard's rows to their ids; every reference from ``first`` on must be covered exactly once
        (those before it were written here). Then durable."""
        n = len(self.plan.references)
        seen = np.zeros(n, dtype=bool)
        seen[:first] = True
        for shard in shards:
            ids, rows = read_shard(shard, self._names())
            if ids.size and (ids.min() < 0 or ids.max() >= n):
                raise StoreError(f"shard {shard} holds ids outside 0..{n - 1}")
            if ids.size and ids.min() < first:
                raise StoreError(f"shard {shard} holds ids below {first}, rows this index already has")
            if seen[ids].any():
                raise StoreError(f"shard {shard} repeats rows another shard wrote")
            seen[ids] = True
            for name, values in rows.items():
                want = self._arrays[name].shape[1:]
                if values.shape != (ids.size, *want):
                    raise StoreError(f"shard {shard}: {name} is {values.shape}, expected {(ids.size, *want)}")
                self._arrays[name][ids] = values
        if not seen.all():
            after = f" after the first {first}" if first else ""
            raise StoreError(f"the shards cover {int(seen.sum()) - first} of {n - first} references{after}")
        self.checkpoint(n, {})
        shutil.rmtree(self.shard_dir, ignore_errors=True)

    def finish(
        self,
        extra_arrays: dict[str, NDArray[Any]],
        manifest_extra: dict[str, Any],
        search: str,
        skipped: Sequence[dict[str, str]],
        changes: dict[str, list[str]] | None = None,
    ) -> Path:
        """Write the derived files, the FAISS index and the manifest, then move the index into place.

        ``changes``: the reference names a version added and removed (written to changes.json)."""
        with self._locked("write") as lock:
            p = self.plan
            n = len(p.references)
            if self.done != n:
                raise StoreError(f"cannot finish: {self.done} of {n} references written")
            for arr in self._arrays.values():
                arr.flush()
            for name, values in extra_arrays.items():
                np.save(self.partial / f"{name}.npy", np.ascontiguousarray(values), allow_pickle=False)
            kind = choose_search(n, search, p.descriptor_dim)
            desc = np.asarray(self._arrays["descriptors"])
            if kind != "flat":  # an exact index is its descriptors: ReferenceIndex builds it from them
                faiss.write_index(build_search_index(desc, kind), str(self.partial / SEARCH_FILE))
            write_json_atomic(self.partial / REFERENCES, [asdict(r) for r in p.references])
            if changes is not None:
                write_json_atomic(self.partial / CHANGES, changes)
            self._arrays.clear()
            (self.partial / PROGRESS).unlink(missing_ok=True)
            shutil.rmtree(self.shard_dir, ignore_errors=True)  # an interrupted distributed run's leftovers
            names = sorted(f for f in self.partial.iterdir() if f.is_file())
            files = {f.name: digest for f, digest in zip(names, sha256_files(names), strict=True)}
            cov = np.load(self.partial / "coverage.npy", allow_pickle=False)
            manifest = {
                "format_version": FORMAT_VERSION,
                "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
                **manifest_extra,
                "class_names": p.class_names,
                "road_class": p.road_class,
                "fusion_classes": p.targets,
                "void_class": p.void_class,
                "store_resolution": list(p.store_resolution),
                "reference_size": list(p.reference_size) if p.reference_size else None,
                "counts": {
                    "references": n,
                    "places": len({r.place for r in p.references}),
                    "skipped": len(skipped),
                    "classes": len(p.class_names),
                    "descriptor_dim": p.descriptor_dim,
                },
                "search": {"type": kind, "requested": search, "metric": "inner_product"},
                "gt_priors": p.gt_priors,
                "thumbnail_size": list(p.thumbnail_size) if p.thumbnail_size else None,
                "road_coverage": {
                    "mean": float(cov[:, p.road_class].mean()),
                    "min": float(cov[:, p.road_class].min()),
                    "max": float(cov[:, p.road_class].max()),
                },
                "build_settings": p.settings,
                "version": {
                    "number": int(self.out.name) if self.out.name.isdigit() else None,
                    **(p.lineage or {"parent": None, "operation": "build", "added": n, "removed": 0}),
                },
                "skipped": list(skipped),
                "files": files,
            }
            write_json_atomic(self.partial / MANIFEST, manifest)
            fsync_dir(self.partial)
            failpoint("files")
            if lock is not None:
                lock.check()  # a writer whose lease ran out must not put its version in place
            if self.out.exists():
                old = self.out.with_name(self.out.name + ".old")
                shutil.rmtree(old, ignore_errors=True)
                self.out.replace(old)
                self.partial.replace(self.out)
                shutil.rmtree(old, ignore_errors=True)
            else:
                self.partial.replace(self.out)
            return self.out


def write_shard(shard_dir: Path, ids: NDArray[np.integer], rows: dict[str, NDArray[Any]]) -> Path:
    """Write rows for reference ``ids`` as one shard folder (atomically: a half-written shard never counts)."""
    ids = np.asarray(ids, dtype=np.int64)
    final = Path(shard_dir) / f"shard-{int(ids.min()):09d}-{ids.size}"
    tmp = final.with_name(final.name + PARTIAL_SUFFIX)
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    for name, values in rows.items():
        if len(values) != ids.size:
            raise StoreError(f"shard rows of {name} number {len(values)}, ids {ids.size}")
        np.save(tmp / f"{name}.npy", np.ascontiguousarray(values), allow_pickle=False)
    np.save(tmp / SHARD_IDS, ids, allow_pickle=False)  # written last: its presence marks the shard complete
    shutil.rmtree(final, ignore_errors=True)
    tmp.replace(final)
    return final


def read_shard(shard: Path, names: Sequence[str]) -> tuple[NDArray[np.int64], dict[str, NDArray[Any]]]:
    """(ids, rows) of one shard; every array in ``names`` must be there."""
    try:
        ids = np.load(Path(shard) / SHARD_IDS, allow_pickle=False).astype(np.int64)
        rows = {name: np.load(Path(shard) / f"{name}.npy", allow_pickle=False) for name in names}
    except (OSError, ValueError) as e:
        raise StoreError(f"shard {shard} is incomplete or unreadable: {e}") from e
    return ids, rows


def _copy_file_rows(src: NDArray[Any], dst: np.memmap, src_row: int, dst_row: int, rows: int) -> bool:
    """``dst[dst_row:+rows] = src[src_row:+rows]`` by ``os.copy_file_range`` where both are row-contiguous
    memory maps of .npy files with the same row layout; False where that does not apply."""
    if not (isinstance(src, np.memmap) and hasattr(os, "copy_file_range") and src.filename and dst.filename):
        return False
    same_rows = src.dtype == dst.dtype and src.shape[1:] == dst.shape[1:]
    if not (same_rows and src.flags.c_contiguous and dst.flags.c_contiguous):
        return False
    dst.flush()  # the kernel's copy and the map share the page cache; nothing of ours may be pending over it
    row = int(np.prod(src.shape[1:], dtype=np.int64)) * src.dtype.itemsize
    with open(src.filename, "rb") as fin, open(dst.filename, "r+b") as fout:
        left, src_off, dst_off = rows * row, src.offset + src_row * row, dst.offset + dst_row * row
        while left:
            done = os.copy_file_range(fin.fileno(), fout.fileno(), left, src_off, dst_off)
            if done <= 0:
                return False
            left, src_off, dst_off = left - done, src_off + done, dst_off + done
    return True


def _reserve(path: Path) -> None:
    """Allocate a memory-mapped file's blocks now: a full disk is then an OSError here, not a SIGBUS later."""
    size = path.stat().st_size
    fd = os.open(path, os.O_RDWR)
    try:
        if hasattr(os, "posix_fallocate"):
            os.posix_fallocate(fd, 0, size)
    finally:
        os.close(fd)


def write_camera_calibration(path: Path | str, arrays: Sequence[NDArray[Any]] | None, info: dict[str, Any]) -> None:
    """Give an index a camera calibration, or remove it (None). ``arrays``: the ``CAMERA_FILES``' three, then
    for a calibration on frames the ``CAMERA_FRAME_FILES``' four and, optionally, ``CAMERA_FRAME_THUMBNAILS``.

    A versioned index gets a new version holding them (the other files hard-linked), made current in one
    rename. An index folder from before versions is changed in place: the files are written under temporary
    names, then the manifest, which lists them with their sha256, replaces the old one in one rename.
    """
    names = (*CAMERA_FILES, *CAMERA_FRAME_FILES, CAMERA_FRAME_THUMBNAILS)
    allowed = (len(CAMERA_FILES), len(names) - 1, len(names))
    if arrays is not None and len(arrays) not in allowed:
        raise ValueError(f"a camera calibration has {allowed} arrays, got {len(arrays)}")
    given = dict(zip(names[: len(arrays)], arrays, strict=True)) if arrays is not None else {}
    if is_versioned(path):  # versions are immutable: the calibrated index is a new version
        replace: dict[str, NDArray[Any] | None] = {name: None for name in names}
        replace.update(given)
        derive_version(path, replace, {"camera_calibration": info} if arrays is not None else {},
                       "calibrate" if arrays is not None else "calibrate --clear", ("camera_calibration",))  # fmt: skip
        return
    root = Path(path)
    m = read_manifest(root)
    files = dict(m["files"])
    staged: list[tuple[Path, Path]] = []
    for name in names:
        files.pop(name, None)
    if arrays is not None:
        for name, values in given.items():
            tmp = root / f".{name}.tmp"
            with tmp.open("wb") as f:
                np.save(f, np.ascontiguousarray(values), allow_pickle=False)
                f.flush()
                os.fsync(f.fileno())
            staged.append((tmp, root / name))
            files[name] = sha256_file(tmp)
    manifest = {k: v for k, v in m.items() if k != "camera_calibration"}
    if arrays is not None:
        manifest["camera_calibration"] = info
    manifest["files"] = files
    for tmp, final in staged:
        tmp.replace(final)
    write_json_atomic(root / MANIFEST, manifest)
    for name in names:
        if name not in given:
            (root / name).unlink(missing_ok=True)
    fsync_dir(root)
