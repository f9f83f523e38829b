"""The reference index on disk: the one module that writes and reads its format.

Layout of an index folder (format version 3)::

    manifest.json      what built it, counts, shapes, settings, and the sha256 of every other file
    references.json    per reference: id, name (relative path), place, lat, lon
    logits.npy         (N, C, h, w) float16 class logits at the store resolution (memory-mapped)
    coverage.npy       (N, C) float32 fraction of each reference's pixels per argmax class
    descriptors.npy    (N, D) float32 L2-normalised place descriptors
    search.faiss       FAISS inner-product index over the descriptors, for approximate search only (HNSW, IVF):
                       exact search is the descriptors themselves, so it is built from them on opening
                       (an IndexFlatIP holds nothing else) rather than stored, hashed and verified twice
    sigma_ref.npy      (C,) float64 per-class logit spread over the whole set (the sigma fallback)
    mean_logits.npy    (C, h, w) float32 mean logits over all references (the Dataset-Avg prior)
    calibration.npy    (m,) float64 sorted coverage deviations of references from their own neighbours
    corrections.npy    (m,) float64 sorted prior corrections of the same references (the correction test)
    confidence.npy     (N,) float32 each reference's mean max-softmax (full resolution, the confidence test)
    gt_logits.npy      optional (N, C, h, w) float16 ground-truth pseudo-logits
    thumbnails.npy     optional (N, th, tw, 3) uint8 small copies of the reference images
    camera_calibration.npy, camera_corrections.npy, camera_confidence.npy
                       optional: the same three null statistics measured on a deployment's own camera
                       (``simplace index calibrate``; the manifest's ``camera_calibration`` says from what);
                       where present, the tests use them instead of the references' own
    camera_frame_descriptors.npy, camera_frame_coverage.npy, camera_frame_labels.npy, camera_frame_places.npy
                       optional, with a calibration on a camera's frames: per tested frame its descriptor,
                       class coverage, labels at the stored resolution over its window, and place, so
                       that ``index add|remove`` measures the calibration again without the frames

Arrays are plain ``.npy`` files read with ``allow_pickle=False``; the large ones are memory-mapped, so
an index may be larger than RAM. A build writes into ``<out>.partial/`` (with ``progress.json`` for
resuming) and renames it to ``<out>`` only once everything is written and hashed.

Per-reference rows behind the set-wide statistics, so that ``simplace index add|remove`` need not read
every row again (optional: an index without them is recomputed in full)::

    logit_sums.npy     (C, h, w) float64 sum of every reference's stored logits (mean_logits = sums / N)
    logit_moments.npy  (3, C) float64 per argmax class: pixel count, sum and sum of squares of its logit
    calibration_rows.npy        (N, 2) float64 each reference's coverage deviation and prior correction
                                (NaN where it is not calibrated); calibration.npy / corrections.npy sort them
    calibration_neighbours.npy  (N, l) int64 the neighbours each was calibrated against (-1: none)
    calibration_coverages.npy   (N, 2, C) float64 its coverage before and after its template's labels
    changes.json       what this version added and removed, by reference name

A versioned index (what ``simplace index build`` writes) is a folder of numbered, immutable versions, each
an index folder as above, and a pointer to the one in use::

    CURRENT            the number of the version served (replaced in one rename: a switch is atomic)
    versions/<N>/      version N; ``versions/<N>.partial/`` while it is being written
    serving/<host>-<pid>.json  one per server, naming the version it serves (pruning never removes it)

Every reader takes the root or a version folder alike (``resolve_index``). A version that adds or removes
little hard-links the files it shares with its parent, so versions cost the disk only what changed.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import math
import os
import shutil
import socket
from collections.abc import Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import faiss
import numpy as np
from numpy.typing import NDArray

from app.errors import UserError

#: 2: confidence.npy (the confidence test's calibration). 3: corrections.npy (the correction test's).
#: 4: no search.faiss for exact search (built from descriptors.npy on opening).
FORMAT_VERSION = 4
#: Formats this build reads: 3 differs from 4 only in storing the exact search's index, which is still read.
READABLE_FORMATS = (3, 4)
SEARCH_FILE = "search.faiss"
MANIFEST = "manifest.json"
REFERENCES = "references.json"
PROGRESS = "progress.json"
PARTIAL_SUFFIX = ".partial"
#: Inside ``<out>.partial``: row shards written by a distributed build, merged by ``IndexWriter.merge_shards``.
SHARDS = "shards"
SHARD_IDS = "ids.npy"
#: Below this many references the search is exact (IndexFlatIP); above, HNSW (see choose_search).
AUTO_EXACT_MAX = 100_000
#: Above this many references "auto" compresses with IVF-PQ to keep the descriptors in RAM.
AUTO_HNSW_MAX = 2_000_000
#: ... and above this many bytes of raw float32 descriptors (every replica holds them in RAM: 1e5 thumbnail
#: descriptors of 3072 values are 1.2 GB, see benchmarks/performance/replica_memory.py).
AUTO_RAW_VECTOR_MAX_BYTES = 4 * 2**30
SEARCH_TYPES = ("auto", "flat", "hnsw", "ivf", "ivfpq")
#: The versioned layout: the pointer to the version in use, the versions, and the servers' leases.
CURRENT = "CURRENT"
VERSIONS = "versions"
SERVING = "serving"
CHANGES = "changes.json"
#: How many versions ``index build|add|remove|calibrate`` keep (newest first; 0: all); SIMPLACE_INDEX_KEEP_VERSIONS.
DEFAULT_KEEP_VERSIONS = 5
#: The per-reference statistics an add or remove updates instead of reading every row again.
STATISTICS_FILES = ("logit_sums.npy", "logit_moments.npy", "calibration_rows.npy", "calibration_neighbours.npy",
                    "calibration_coverages.npy")  # fmt: skip
HNSW_M = 32
#: Search-time recall knobs, from benchmarks/performance/scale.py --sweep: at 1e5 clustered references efSearch 512
#: reaches recall@20 0.96 in 0.95 ms and nprobe 128 0.97 in 0.54 ms (128 / 16 gave 0.69 / 0.84).
HNSW_EF_SEARCH = 512
IVF_NPROBE = 128
#: Beyond this many references HNSW is built with a larger efSearch: at 1e6, 512 keeps 95.9 % of the exact
#: top-l's similarity in 2 ms, 2048 keeps 99.3 % in 8.9 ms (5 % of a forward). SEARCH_EFFORT overrides both.
HNSW_LARGE_FROM = 300_000
HNSW_EF_SEARCH_LARGE = 2048
EARTH_RADIUS_M = 6_371_000.0
#: Windowed descriptor matrices a reader keeps (one per query geometry seen: a fleet has one or two).
WINDOWS_KEPT = 4
#: The most references a windowed search (``search(dims=)``) serves: it is exact and keeps an (N, |dims|)
#: float32 matrix per window in memory, 0.4 GB for thumbnails' middle third at this size.
WINDOW_SEARCH_MAX = AUTO_EXACT_MAX


class StoreError(UserError):
    """The index is missing, incomplete, tampered with, or was asked for something it cannot give."""

    code = "index_error"


@dataclass(frozen=True)
class Reference:
    id: int
    name: str
    place: str
    lat: float | None = None
    lon: float | None = None


@dataclass(frozen=True)
class Neighbour:
    id: int
    similarity: float
    place: str
    name: str


def sha256_file(path: Path, chunk: int = 1 << 22) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def sha256_files(paths: Sequence[Path]) -> list[str]:
    """``sha256_file`` of each, several at once: hashlib and file reads release the GIL, so verifying and
    finishing an index use every core (the largest file still bounds the time)."""
    if len(paths) < 2:
        return [sha256_file(p) for p in paths]
    with ThreadPoolExecutor(max_workers=min(len(paths), os.cpu_count() or 1)) as pool:
        return list(pool.map(sha256_file, paths))


def _write_json_atomic(path: Path, obj: Any) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("w") as f:
        json.dump(obj, f, indent=2, sort_keys=False)
        f.flush()
        os.fsync(f.fileno())
    tmp.replace(path)


def choose_search(n: int, requested: str = "auto", dim: int | None = None) -> str:
    """The FAISS index type for ``n`` references of ``dim`` values (recorded in the manifest).

    Exact search up to ``AUTO_EXACT_MAX``, then HNSW, then IVF-PQ once the raw vectors would outgrow a
    replica's memory (``AUTO_HNSW_MAX`` references or ``AUTO_RAW_VECTOR_MAX_BYTES``).
    """
    if requested not in SEARCH_TYPES:
        raise StoreError(f"search type must be one of {', '.join(SEARCH_TYPES)}, got {requested!r}")
    if requested != "auto":
        return requested
    raw_bytes = n * (dim or 0) * 4
    if raw_bytes > AUTO_RAW_VECTOR_MAX_BYTES or n > AUTO_HNSW_MAX:
        return "ivfpq"
    return "flat" if n <= AUTO_EXACT_MAX else "hnsw"


def search_effort(index: faiss.Index) -> int | None:
    """The query-time recall knob of a FAISS index: HNSW efSearch or IVF nprobe; None for exact search."""
    if hasattr(index, "hnsw"):
        return int(index.hnsw.efSearch)
    ivf = faiss.try_extract_index_ivf(index)
    return None if ivf is None else int(ivf.nprobe)


def set_search_effort(index: faiss.Index, effort: int) -> None:
    """Set HNSW efSearch or IVF nprobe (capped at nlist); exact search has nothing to set."""
    if effort < 1:
        raise StoreError(f"search effort must be at least 1, got {effort}")
    if hasattr(index, "hnsw"):
        index.hnsw.efSearch = effort
    elif (ivf := faiss.try_extract_index_ivf(index)) is not None:
        ivf.nprobe = min(effort, ivf.nlist)


def build_search_index(descriptors: NDArray[np.float32], kind: str) -> faiss.Index:
    """A FAISS inner-product index of ``kind`` over L2-normalised rows."""
    x = np.ascontiguousarray(descriptors, dtype=np.float32)
    n, d = x.shape
    index: Any
    if kind == "flat":
        index = faiss.IndexFlatIP(d)
    elif kind == "hnsw":
        index = faiss.IndexHNSWFlat(d, HNSW_M, faiss.METRIC_INNER_PRODUCT)
        index.hnsw.efSearch = HNSW_EF_SEARCH if n <= HNSW_LARGE_FROM else HNSW_EF_SEARCH_LARGE
    elif kind in ("ivf", "ivfpq"):
        nlist = max(1, min(int(4 * math.sqrt(n)), n // 39 or 1))
        quantizer = faiss.IndexFlatIP(d)
        if kind == "ivf":
            index = faiss.IndexIVFFlat(quantizer, d, nlist, faiss.METRIC_INNER_PRODUCT)
        else:
            m = next(m for m in (64, 32, 16, 8, 4, 2, 1) if d % m == 0)
            index = faiss.IndexIVFPQ(quantizer, d, nlist, m, 8, faiss.METRIC_INNER_PRODUCT)
        index.train(x)
        index.nprobe = min(IVF_NPROBE, nlist)
    else:
        raise StoreError(f"unknown search type {kind!r}")
    index.add(x)
    return index


def haversine_m(lat1: float, lon1: float, lat2: NDArray[np.float64], lon2: NDArray[np.float64]) -> NDArray[np.float64]:
    p1, p2 = math.radians(lat1), np.radians(lat2)
    dp = p2 - p1
    dl = np.radians(lon2) - math.radians(lon1)
    a = np.sin(dp / 2) ** 2 + math.cos(p1) * np.cos(p2) * np.sin(dl / 2) ** 2
    return 2 * EARTH_RADIUS_M * np.arcsin(np.sqrt(np.clip(a, 0, 1)))


# ----------------------------------------------------------------------------- writing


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
        self.done = 0
        self._arrays: dict[str, np.memmap] = {}
        # hashed once: the plan is fixed for the writer's life, and hashing 10^4 references' entries at every
        # checkpoint cost a fast network's build three quarters of its time (benchmarks/performance/index_growth.py)
        self.fingerprint = plan.fingerprint()

    # -- lifecycle
    def open(self) -> int:
        """Create the partial folder, or reopen a matching one; returns how many rows are already done."""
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
        _write_json_atomic(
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
        _write_json_atomic(self.partial / REFERENCES, [asdict(r) for r in p.references])
        if changes is not None:
            _write_json_atomic(self.partial / CHANGES, changes)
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
        _write_json_atomic(self.partial / MANIFEST, manifest)
        _fsync_dir(self.partial)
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


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


# ----------------------------------------------------------------------------- reading


def read_manifest(path: Path | str) -> dict[str, Any]:
    """The manifest of an index folder, or of the version a versioned root's CURRENT names."""
    path = resolve_index(path)
    mpath = path / MANIFEST
    if not mpath.is_file():
        partials = [path.with_name(path.name + PARTIAL_SUFFIX), *sorted((path / VERSIONS).glob("*" + PARTIAL_SUFFIX))]
        partial = next((q for q in partials if q.exists()), None)
        hint = (
            f" (an unfinished build is in {partial}: run the same build command again to resume)"
            if partial is not None
            else ""
        )
        raise StoreError(f"{path} is not an index: {MANIFEST} is missing{hint}")
    try:
        manifest = json.loads(mpath.read_text())
    except json.JSONDecodeError as e:
        raise StoreError(f"{mpath} is not valid JSON: {e}") from e
    if manifest.get("format_version") not in READABLE_FORMATS:
        readable = " and ".join(map(str, READABLE_FORMATS))
        raise StoreError(
            f"{path} has format version {manifest.get('format_version')}; this build reads versions {readable}: "
            "rebuild the index"
        )
    # an index written before the multi-class extension fuses the road alone: filled in here, read everywhere
    targets = manifest.setdefault("fusion_classes", [manifest.get("road_class")])
    n_classes = len(manifest.get("class_names", []))
    if (
        not targets
        or targets[0] != manifest.get("road_class")
        or not all(isinstance(c, int) and 0 <= c < n_classes for c in targets)
    ):
        raise StoreError(f"{mpath}: fusion_classes {targets} must list class indices with the road class first")
    return dict(manifest)


def verify_files(path: Path, manifest: dict[str, Any] | None = None) -> list[str]:
    """Recompute every checksum and check shapes against the manifest; returns the problems found."""
    root = resolve_index(path)
    m = manifest or read_manifest(root)
    problems: list[str] = []
    files: dict[str, str] = m.get("files", {})
    there = [name for name in files if (root / name).is_file()]
    digests = dict(zip(there, sha256_files([root / name for name in there]), strict=True))
    for name, want in files.items():
        if name not in digests:
            problems.append(f"{name}: missing")
        elif digests[name] != want:
            problems.append(f"{name}: sha256 differs from the manifest (file changed or corrupt)")
    present = {f.name for f in root.iterdir() if f.is_file()} - {MANIFEST}
    for extra in sorted(present - set(files)):
        problems.append(f"{extra}: not listed in the manifest")
    if problems:
        return problems
    n = m["counts"]["references"]
    c = m["counts"]["classes"]
    h, w = m["store_resolution"]
    expect = {
        "logits.npy": (n, c, h, w),
        "coverage.npy": (n, c),
        "descriptors.npy": (n, m["counts"]["descriptor_dim"]),
        "sigma_ref.npy": (c,),
        "mean_logits.npy": (c, h, w),
        "calibration.npy": (m.get("calibration", {}).get("references", 0),),
        "corrections.npy": (m.get("calibration", {}).get("references", 0),),
        "confidence.npy": (n,),
    }
    if m.get("gt_priors"):
        expect["gt_logits.npy"] = (n, c, h, w)
    if m.get("thumbnail_size"):
        expect["thumbnails.npy"] = (n, *m["thumbnail_size"], 3)
    if "calibration_rows.npy" in files:
        ll = np.load(root / "calibration_neighbours.npy", mmap_mode="r", allow_pickle=False).shape[-1:]
        expect.update({"logit_sums.npy": (c, h, w), "logit_moments.npy": (3, c), "calibration_rows.npy": (n, 2),
                       "calibration_neighbours.npy": (n, *ll), "calibration_coverages.npy": (n, 2, c)})  # fmt: skip
    if m.get("camera_calibration"):
        cam = m["camera_calibration"]
        expect.update({CAMERA_FILES[0]: (cam["tested"],), CAMERA_FILES[1]: (cam["tested"],),
                       CAMERA_FILES[2]: (cam["images"],)})  # fmt: skip
        if CAMERA_FRAME_FILES[0] in files:
            rows, cols = calibration_window(cam) or (slice(0, h), slice(0, w))
            expect.update({CAMERA_FRAME_FILES[0]: (cam["tested"], m["counts"]["descriptor_dim"]),
                           CAMERA_FRAME_FILES[1]: (cam["tested"], c),
                           CAMERA_FRAME_FILES[2]: (cam["tested"], rows.stop - rows.start, cols.stop - cols.start),
                           CAMERA_FRAME_FILES[3]: (cam["tested"],)})  # fmt: skip
    for name, shape in expect.items():
        try:
            arr = np.load(root / name, mmap_mode="r", allow_pickle=False)
        except (OSError, ValueError) as e:
            problems.append(f"{name}: unreadable ({e})")
            continue
        if tuple(arr.shape) != tuple(shape):
            problems.append(f"{name}: shape {tuple(arr.shape)}, manifest implies {tuple(shape)}")
    try:
        refs = json.loads((root / REFERENCES).read_text())
        if len(refs) != n:
            problems.append(f"{REFERENCES}: {len(refs)} entries, manifest says {n}")
    except (OSError, json.JSONDecodeError) as e:
        problems.append(f"{REFERENCES}: unreadable ({e})")
    if SEARCH_FILE not in files:
        if m["search"]["type"] != "flat":
            problems.append(f"{SEARCH_FILE}: missing (a {m['search']['type']} search is stored, not rebuilt)")
        return problems
    try:
        if faiss.read_index(str(root / SEARCH_FILE)).ntotal != n:
            problems.append(f"{SEARCH_FILE}: holds a different number of vectors than {n}")
    except RuntimeError as e:
        problems.append(f"{SEARCH_FILE}: unreadable ({str(e).splitlines()[0]})")
    return problems


def window_entry(window: tuple[slice, slice] | None) -> list[list[int]] | None:
    """A camera calibration's ``window`` as its manifest entry keeps it: [[row start, stop], [column start, stop]]."""
    return None if window is None else [[int(s.start), int(s.stop)] for s in window]


def calibration_window(cam: dict[str, Any]) -> tuple[slice, slice] | None:
    """The part of the stored grid a camera calibration's frames see the references through (None: all of it)."""
    win = cam.get("window")
    return None if win is None else (slice(*win[0]), slice(*win[1]))


#: A camera calibration's files: coverage deviations, prior corrections (both sorted) and confidences.
CAMERA_FILES = ("camera_calibration.npy", "camera_corrections.npy", "camera_confidence.npy")
#: A calibration on a camera's frames also keeps their rows (``FrameRows``), to be measured again after a change.
CAMERA_FRAME_FILES = (
    "camera_frame_descriptors.npy",
    "camera_frame_coverage.npy",
    "camera_frame_labels.npy",
    "camera_frame_places.npy",
)


def write_camera_calibration(path: Path | str, arrays: Sequence[NDArray[Any]] | None, info: dict[str, Any]) -> None:
    """Give an index a camera calibration, or remove it (None). ``arrays``: the ``CAMERA_FILES``' three, then
    for a calibration on frames the ``CAMERA_FRAME_FILES``' four.

    A versioned index gets a new version holding them (the other files hard-linked), made current in one
    rename. An index folder from before versions is changed in place: the files are written under temporary
    names, then the manifest, which lists them with their sha256, replaces the old one in one rename.
    """
    names = CAMERA_FILES + CAMERA_FRAME_FILES
    if arrays is not None and len(arrays) not in (len(CAMERA_FILES), len(names)):
        raise ValueError(f"a camera calibration has {len(CAMERA_FILES)} or {len(names)} arrays, got {len(arrays)}")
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
    _write_json_atomic(root / MANIFEST, manifest)
    for name in names:
        if name not in given:
            (root / name).unlink(missing_ok=True)
    _fsync_dir(root)


# ----------------------------------------------------------------------------- versions


def is_versioned(root: Path | str) -> bool:
    """Whether ``root`` is a versioned index (a CURRENT pointer over numbered versions)."""
    return (Path(root) / CURRENT).is_file()


def current_version(root: Path | str) -> int:
    """The number CURRENT points at."""
    path = Path(root) / CURRENT
    try:
        return int(path.read_text().strip())
    except (OSError, ValueError) as e:
        raise StoreError(f"{path} does not name a version ({e}); point it at one with `simplace index rollback`") from e


def version_dir(root: Path | str, number: int) -> Path:
    return Path(root) / VERSIONS / str(number)


def resolve_index(path: Path | str) -> Path:
    """The folder whose files are read: a version folder as given, or the version a root's CURRENT names."""
    p = Path(path)
    if not (p / MANIFEST).is_file() and is_versioned(p):
        return version_dir(p, current_version(p))
    return p


def version_numbers(root: Path | str) -> list[int]:
    """The finished versions of a versioned index, oldest first."""
    folder = Path(root) / VERSIONS
    if not folder.is_dir():
        return []
    return sorted(int(d.name) for d in folder.iterdir() if d.name.isdigit() and (d / MANIFEST).is_file())


def next_version_dir(root: Path | str) -> Path:
    """Where the next version is written (its ``.partial`` sibling is resumed if a run was interrupted)."""
    return version_dir(root, max(version_numbers(root), default=0) + 1)


def set_current(root: Path | str, number: int) -> None:
    """Point CURRENT at version ``number`` in one rename (a server's reload sees the old or the new, never half)."""
    root = Path(root)
    if number not in version_numbers(root):
        have = ", ".join(map(str, version_numbers(root))) or "none"
        raise StoreError(f"{root} has no version {number}; it has: {have}")
    tmp = root / f".{CURRENT}.tmp"
    with tmp.open("w") as f:
        f.write(f"{number}\n")
        f.flush()
        os.fsync(f.fileno())
    tmp.replace(root / CURRENT)
    _fsync_dir(root)


def unswitched_version(root: Path | str, origin: dict[str, Any], changes: dict[str, list[str]]) -> int | None:
    """A finished version newer than CURRENT that made exactly this change (``origin``: its ``lineage`` record,
    ``changes``: the names added and removed) from the current version: what a run leaves when it is stopped
    between its version's final rename and the switch. Running the same change again switches to it."""
    root = Path(root)
    current = current_version(root)
    for n in reversed(version_numbers(root)):
        if n <= current:
            break
        folder = version_dir(root, n)
        try:
            made = json.loads((folder / MANIFEST).read_text()).get("version", {})
            made_changes = json.loads((folder / CHANGES).read_text())
        except (OSError, json.JSONDecodeError):
            continue
        if {k: made.get(k) for k in origin} == origin and made_changes == changes:
            return n
    return None


def version_summary(root: Path | str) -> list[dict[str, Any]]:
    """Each version's number, creation time, parent, operation, counts and whether it is current or served."""
    root = Path(root)
    current = current_version(root) if is_versioned(root) else None
    served = served_versions(root)
    out = []
    for n in version_numbers(root):
        m = json.loads((version_dir(root, n) / MANIFEST).read_text())
        v = m.get("version", {})
        out.append({
            "version": n, "created": m.get("created"), "parent": v.get("parent"), "operation": v.get("operation"),
            "added": v.get("added", 0), "removed": v.get("removed", 0), "references": m["counts"]["references"],
            "current": n == current, "served_by": served.get(n, 0),
        })  # fmt: skip
    return out


def _lease_alive(lease: dict[str, Any]) -> bool:
    """A lease from this host whose process is gone is stale; one from another host is taken as live."""
    if lease.get("host") != socket.gethostname():
        return True
    try:
        os.kill(int(lease.get("pid", -1)), 0)
    except ProcessLookupError:
        return False
    except (PermissionError, ValueError, OverflowError):
        return True
    return True


def served_versions(root: Path | str) -> dict[int, int]:
    """Version -> how many live servers hold a lease on it."""
    folder = Path(root) / SERVING
    counts: dict[int, int] = {}
    if not folder.is_dir():
        return counts
    for f in folder.glob("*.json"):
        try:
            lease = json.loads(f.read_text())
        except (OSError, json.JSONDecodeError):
            continue
        if _lease_alive(lease):
            counts[int(lease["version"])] = counts.get(int(lease["version"]), 0) + 1
    return counts


def write_lease(root: Path | str, number: int) -> Path:
    """Record that this process serves version ``number`` of ``root`` (replaced on every swap)."""
    folder = Path(root) / SERVING
    folder.mkdir(exist_ok=True)
    path = folder / f"{socket.gethostname()}-{os.getpid()}.json"
    _write_json_atomic(path, {"version": number, "host": socket.gethostname(), "pid": os.getpid(),
                              "since": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")})  # fmt: skip
    return path


def keep_versions_setting(given: int | None = None) -> int:
    """``given``, else $SIMPLACE_INDEX_KEEP_VERSIONS, else DEFAULT_KEEP_VERSIONS."""
    if given is not None:
        return given
    raw = os.environ.get("SIMPLACE_INDEX_KEEP_VERSIONS", "")
    try:
        return int(raw) if raw.strip() else DEFAULT_KEEP_VERSIONS
    except ValueError:
        raise StoreError(f"SIMPLACE_INDEX_KEEP_VERSIONS must be a whole number, got {raw!r}") from None


def prune_versions(root: Path | str, keep: int | None = None) -> list[int]:
    """Delete all but the newest ``keep`` versions (0: none deleted; None: the setting); never the current
    one or one a server holds a lease on. Returns the numbers deleted."""
    keep = keep_versions_setting(keep)
    if keep < 0:
        raise StoreError(f"keep must be 0 (all) or more, got {keep}")
    root = Path(root)
    numbers = version_numbers(root)
    if keep == 0 or len(numbers) <= keep:
        return []
    protected = set(numbers[-keep:]) | {current_version(root)} | set(served_versions(root))
    gone = [n for n in numbers if n not in protected]
    for n in gone:
        folder = version_dir(root, n)
        trash = folder.with_name(f".{n}.deleting")  # renamed first: a reader never sees half a version
        folder.replace(trash)
        shutil.rmtree(trash, ignore_errors=True)
    return gone


def derive_version(
    root: Path | str,
    replace: dict[str, NDArray[Any] | None],
    manifest_changes: dict[str, Any],
    operation: str,
    drop_manifest_keys: Sequence[str] = (),
) -> Path:
    """A new version from the current one: every file hard-linked (copied where links fail) except those in
    ``replace`` (written anew, or left out for None), the manifest updated; then CURRENT points at it."""
    root = Path(root)
    parent_no = current_version(root)
    parent = version_dir(root, parent_no)
    m = read_manifest(parent)
    out = next_version_dir(root)
    tmp = out.with_name(out.name + PARTIAL_SUFFIX)
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    files = dict(m["files"])
    for name in m["files"]:
        if name in replace or name == CHANGES:
            files.pop(name)
            continue
        try:
            os.link(parent / name, tmp / name)
        except OSError:
            shutil.copy2(parent / name, tmp / name)
    for name, values in replace.items():
        if values is None:
            continue
        with (tmp / name).open("wb") as f:
            np.save(f, np.ascontiguousarray(values), allow_pickle=False)
            f.flush()
            os.fsync(f.fileno())
        files[name] = sha256_file(tmp / name)
    manifest = {k: v for k, v in m.items() if k not in drop_manifest_keys}
    manifest.update(manifest_changes)
    manifest["created"] = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
    manifest["version"] = {"number": int(out.name), **lineage(parent_no, sha256_file(parent / MANIFEST), operation)}
    manifest["files"] = files
    _write_json_atomic(tmp / MANIFEST, manifest)
    _fsync_dir(tmp)
    tmp.replace(out)
    set_current(root, int(out.name))
    return out


def lineage(parent: int | None, parent_manifest_sha256: str, operation: str, added: int = 0, removed: int = 0,
            **what: Any) -> dict[str, Any]:  # fmt: skip
    """The manifest's ``version`` record (less its number): the parent, its manifest's sha256 and what changed."""
    return {"parent": parent, "parent_manifest_sha256": parent_manifest_sha256, "operation": operation,
            "added": added, "removed": removed, **what}  # fmt: skip


def descriptor_sha256(info: dict[str, Any]) -> str:
    """The sha256 of a descriptor's configuration (its name, size and any weights it names)."""
    return hashlib.sha256(json.dumps(info, sort_keys=True).encode()).hexdigest()


class ReferenceIndex:
    """A read-only index: search, stored logits (memory-mapped), coverages and set-wide statistics."""

    def __init__(self, path: Path | str, verify: bool = True, search_effort: int | None = None) -> None:
        """Open an index (a versioned root's current version, or a version folder); ``search_effort``
        overrides the approximate search's efSearch / nprobe."""
        self.root = Path(path)
        self.path = resolve_index(path)
        self.manifest = read_manifest(self.path)
        if verify:
            problems = verify_files(self.path, self.manifest)
            if problems:
                raise StoreError(f"index {self.path} failed verification: " + "; ".join(problems))
        root = self.path
        self.references = [Reference(**r) for r in json.loads((root / REFERENCES).read_text())]
        self.logits = np.load(root / "logits.npy", mmap_mode="r", allow_pickle=False)
        self.coverage = np.load(root / "coverage.npy", allow_pickle=False)
        self.descriptors = np.load(root / "descriptors.npy", mmap_mode="r", allow_pickle=False)
        self.sigma_ref = np.load(root / "sigma_ref.npy", allow_pickle=False)
        self.mean_logits = np.load(root / "mean_logits.npy", allow_pickle=False)
        self.calibration = np.load(root / "calibration.npy", allow_pickle=False)
        self.corrections = np.load(root / "corrections.npy", allow_pickle=False)
        self.confidence = np.load(root / "confidence.npy", allow_pickle=False)
        #: the references' own null (calibration, corrections, confidence), whichever one the tests use
        self.reference_null = (self.calibration, self.corrections, self.confidence)
        #: where the tests' null statistics come from: None (the references themselves) or a camera calibration
        self.camera_calibration: dict[str, Any] | None = self.manifest.get("camera_calibration")
        if self.camera_calibration:  # the deployment's own camera: the tests compare a query with its frames
            self.calibration, self.corrections, self.confidence = (
                np.load(root / name, allow_pickle=False) for name in CAMERA_FILES
            )
        self.gt_logits = (
            np.load(root / "gt_logits.npy", mmap_mode="r", allow_pickle=False)
            if self.manifest.get("gt_priors")
            else None
        )
        self.thumbnails = (
            np.load(root / "thumbnails.npy", mmap_mode="r", allow_pickle=False)
            if self.manifest.get("thumbnail_size")
            else None
        )
        if SEARCH_FILE in self.manifest.get("files", {}):
            try:
                self.search_index = faiss.read_index(str(root / SEARCH_FILE))
            except RuntimeError as e:
                raise StoreError(f"{root / SEARCH_FILE} is unreadable: {str(e).splitlines()[0]}") from e
        else:  # exact search: its index is the descriptors (verified above), added in the stored order
            self.search_index = build_search_index(self.descriptors, "flat")
        if search_effort is not None:
            set_search_effort(self.search_index, search_effort)
        self._manifest_sha256 = sha256_file(root / MANIFEST)  # read-only: hashed once, not per request
        self.places = np.array([r.place for r in self.references])
        lat = [np.nan if r.lat is None else r.lat for r in self.references]
        lon = [np.nan if r.lon is None else r.lon for r in self.references]
        self.lat = np.asarray(lat, dtype=np.float64)
        self.lon = np.asarray(lon, dtype=np.float64)
        self._place_counts: dict[str, int] = {}
        self._windows: dict[bytes, NDArray[np.float32]] = {}  # descriptor mask -> ``_window_rows``
        for pl in self.places:
            self._place_counts[str(pl)] = self._place_counts.get(str(pl), 0) + 1

    def __len__(self) -> int:
        return len(self.references)

    @property
    def class_names(self) -> list[str]:
        return list(self.manifest["class_names"])

    @property
    def version(self) -> int | None:
        """The version number served (None for an index folder written before versions)."""
        v = self.manifest.get("version", {}).get("number")
        return None if v is None else int(v)

    @property
    def road_class(self) -> int:
        return int(self.manifest["road_class"])

    @property
    def fusion_classes(self) -> tuple[int, ...]:
        """The classes the fusion updates, road first (the calibration's corrections were made with them)."""
        return tuple(int(c) for c in self.manifest["fusion_classes"])

    @property
    def reference_aspect(self) -> float:
        """Width / height of the reference images (of the stored grid, for an index that does not record them)."""
        h, w = self.manifest.get("reference_size") or self.manifest["store_resolution"]
        return float(w) / float(h)

    @property
    def fusion_class_names(self) -> list[str]:
        return [self.class_names[c] for c in self.fusion_classes]

    @property
    def identity(self) -> dict[str, Any]:
        """What /version and results files report about this index."""
        m = self.manifest
        return {
            "path": str(self.path),
            "version": self.version,
            "created": m["created"],
            "manifest_sha256": self._manifest_sha256,
            "references": m["counts"]["references"],
            "segmenter": m.get("segmenter", {}).get("name"),
            "descriptor": m.get("descriptor", {}).get("name"),
            "search": m["search"]["type"],
            "search_effort": search_effort(self.search_index),
            "calibration": "references"
            if not self.camera_calibration
            else {
                "source": self.camera_calibration.get("source", "frames"),
                **{
                    key: self.camera_calibration[key]
                    for key in ("name", "images", "created", "image_size", "measured_against")
                    if key in self.camera_calibration
                },
            },
        }

    def search(
        self,
        descriptor: NDArray[np.float32],
        l: int,
        exclude_place: str | None = None,
        exclude_gps: tuple[float, float] | None = None,
        radius_m: float = 0.0,
        exclude_ids: Iterable[int] = (),
        dims: NDArray[np.bool_] | None = None,
    ) -> list[Neighbour]:
        """The top ``l`` references by cosine similarity, best first (ties by id), skipping excluded ones.

        ``dims``: compare only these descriptor values (a query that sees a window of the references'
        frames, ``Descriptor.describe_window``): the cosine of the references' values there, searched
        exactly over every reference whatever the index's search type.

        Raises:
            StoreError: fewer than ``l`` references remain after the exclusions.
        """
        n = len(self)
        q = np.ascontiguousarray(np.asarray(descriptor, dtype=np.float32).reshape(1, -1))
        if q.shape[1] != self.search_index.d:
            raise StoreError(f"descriptor has {q.shape[1]} values, the index expects {self.search_index.d}")
        if dims is not None and (dims.shape != (q.shape[1],) or dims.dtype != np.bool_ or not dims.any()):
            raise StoreError(f"dims must be a boolean mask of {q.shape[1]} values with at least one set")
        if dims is not None and n > WINDOW_SEARCH_MAX:
            raise StoreError(f"a windowed search is exact, for at most {WINDOW_SEARCH_MAX} references; this index "
                             f"holds {n}: retrieve by the whole frame (retrieval fit 'frame')")  # fmt: skip
        excluded = np.zeros(n, dtype=bool)
        if exclude_place is not None:
            excluded |= self.places == exclude_place
        if exclude_gps is not None:
            with np.errstate(invalid="ignore"):
                excluded |= haversine_m(exclude_gps[0], exclude_gps[1], self.lat, self.lon) <= radius_m
        for i in exclude_ids:
            excluded[int(i)] = True
        available = n - int(excluded.sum())
        if available < l:
            raise StoreError(
                f"only {available} references remain after excluding the query's place; need l={l}: "
                "lower l or index more places"
            )
        if dims is not None:
            ids_k = np.flatnonzero(~excluded)
            sc_k = self._window_rows(dims)[ids_k] @ (q[0, dims] / max(float(np.linalg.norm(q[0, dims])), 1e-12))
        else:
            want = min(n, l + int(excluded.sum()))
            while True:
                scores, ids = self.search_index.search(q, want)
                keep = ids[0] >= 0
                ids_k, sc_k = ids[0][keep], scores[0][keep]
                ok = ~excluded[ids_k]
                ids_k, sc_k = ids_k[ok], sc_k[ok]
                if len(ids_k) >= l or want >= n:
                    break
                want = min(n, want * 2)  # approximate indexes may return fewer: widen the search
        order = np.lexsort((ids_k, -sc_k))[:l]
        if len(order) < l:
            raise StoreError(f"the search returned {len(order)} usable references, fewer than l={l}")
        return [
            Neighbour(
                int(ids_k[i]), float(sc_k[i]), self.references[int(ids_k[i])].place, self.references[int(ids_k[i])].name
            )
            for i in order
        ]

    def _window_rows(self, dims: NDArray[np.bool_]) -> NDArray[np.float32]:
        """(N, |dims|) the references' descriptor values at ``dims``, each row at unit length (kept for the
        few windows a deployment's cameras ask for)."""
        key = dims.tobytes()
        rows = self._windows.get(key)
        if rows is None:
            sub = np.asarray(self.descriptors[:, dims], dtype=np.float32)
            rows = np.ascontiguousarray(sub / np.maximum(np.linalg.norm(sub, axis=1, keepdims=True), 1e-12))
            self._windows = {**dict(list(self._windows.items())[-(WINDOWS_KEPT - 1) :]), key: rows}
        return rows

    def stored_logits(self, ids: Sequence[int], gt: bool = False, float32: bool = False) -> NDArray[np.floating]:
        """(k, C, h, w) rows for ``ids`` (read from the memory map, in the given order): float16 as
        stored, or decoded to float32 (the same values; torch's half-precision conversion is several
        times faster than NumPy's)."""
        src = self.gt_logits if gt else self.logits
        if src is None:
            raise StoreError("this index has no ground-truth priors: build it with --labels and --gt-priors")
        idx = np.asarray(ids, dtype=np.int64)
        order = np.argsort(idx)
        rows = src[idx[order]]  # sorted reads are kinder to the page cache
        if not float32:
            out = np.empty_like(rows)
            out[order] = rows
            return out
        import torch  # here, not above: only the service's read path needs it

        decoded = np.empty(rows.shape, dtype=np.float32)
        for i, row in zip(order, rows, strict=True):
            torch.from_numpy(decoded[i]).copy_(torch.from_numpy(row))
        return decoded

    def statistics_rows(self) -> dict[str, NDArray[Any]] | None:
        """The per-reference rows behind the set-wide statistics (``STATISTICS_FILES`` by stem), or None for
        an index built without them (an add or remove then recomputes the statistics from every row)."""
        if not all(name in self.manifest["files"] for name in STATISTICS_FILES):
            return None
        return {name[: -len(".npy")]: np.load(self.path / name, allow_pickle=False) for name in STATISTICS_FILES}

    def camera_frame_rows(self) -> list[NDArray[Any]] | None:
        """A calibration on a camera's frames: their rows, in ``CAMERA_FRAME_FILES`` order (None: no such
        calibration, or one written before frames' rows were kept)."""
        if not self.camera_calibration or CAMERA_FRAME_FILES[0] not in self.manifest["files"]:
            return None
        return [np.load(self.path / name, allow_pickle=False) for name in CAMERA_FRAME_FILES]

    def thumbnail(self, ref_id: int) -> NDArray[np.uint8]:
        if self.thumbnails is None:
            raise StoreError("this index keeps no thumbnails (it was built with --no-thumbnails)")
        if not 0 <= ref_id < len(self):
            raise StoreError(f"reference id {ref_id} is outside 0..{len(self) - 1}")
        return np.asarray(self.thumbnails[ref_id])
