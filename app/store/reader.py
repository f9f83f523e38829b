"""Reading an index: search (FAISS, or exact over a window of the descriptors), the memory-mapped logits,
coverages and set-wide statistics, thumbnails."""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import faiss
import numpy as np
from numpy.typing import NDArray

from app.store.format import (
    CAMERA_FILES,
    CAMERA_FRAME_FILES,
    CAMERA_FRAME_THUMBNAILS,
    MANIFEST,
    REFERENCES,
    SEARCH_FILE,
    STATISTICS_FILES,
    THUMBNAILS,
    Neighbour,
    Reference,
    StoreError,
    is_versioned,
    read_manifest,
    resolve_index,
    sha256_file,
    verify_files,
    version_dir,
)
from app.store.search import AUTO_EXACT_MAX, build_search_index, search_effort, set_search_effort

EARTH_RADIUS_M = 6_371_000.0
#: Windowed descriptor matrices a reader keeps (one per query geometry seen: a fleet has one or two).
WINDOWS_KEPT = 4
#: The most references a windowed search (``search(dims=)``) serves: it is exact and keeps an (N, |dims|)
#: float32 matrix per window in memory, 0.4 GB for thumbnails' middle third at this size.
WINDOW_SEARCH_MAX = AUTO_EXACT_MAX


def haversine_m(lat1: float, lon1: float, lat2: NDArray[np.float64], lon2: NDArray[np.float64]) -> NDArray[np.float64]:
    p1, p2 = math.radians(lat1), np.radians(lat2)
    dp = p2 - p1
    dl = np.radians(lon2) - math.radians(lon1)
    a = np.sin(dp / 2) ** 2 + math.cos(p1) * np.cos(p2) * np.sin(dl / 2) ** 2
    return 2 * EARTH_RADIUS_M * np.arcsin(np.sqrt(np.clip(a, 0, 1)))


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
            np.load(root / THUMBNAILS, mmap_mode="r", allow_pickle=False)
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

    def camera_thumbnails(self) -> NDArray[np.uint8] | None:
        """(t, th, tw, 3) thumbnails of a camera calibration's frames (None: no calibration on frames, or one
        written before they were kept)."""
        if not self.camera_calibration or CAMERA_FRAME_THUMBNAILS not in self.manifest["files"]:
            return None
        return np.asarray(np.load(self.path / CAMERA_FRAME_THUMBNAILS, allow_pickle=False), dtype=np.uint8)

    def thumbnail(self, ref_id: int) -> NDArray[np.uint8]:
        if self.thumbnails is None:
            raise StoreError("this index keeps no thumbnails (it was built with --no-thumbnails)")
        if not 0 <= ref_id < len(self):
            raise StoreError(f"reference id {ref_id} is outside 0..{len(self) - 1}")
        return np.asarray(self.thumbnails[ref_id])


def version_thumbnails(root: Path | str, number: int) -> NDArray[np.uint8]:
    """The thumbnails of version ``number`` of a versioned index (memory-mapped, its file's sha256 checked
    against that version's manifest): the pictures a link pinned to that version shows, whichever version a
    server serves now. StoreError where the version is not kept (pruned) or keeps no thumbnails."""
    root = Path(root)
    folder = version_dir(root, number)
    if not is_versioned(root) or not (folder / MANIFEST).is_file():
        raise StoreError(f"version {number} of the index is no longer kept (pruning keeps the newest few)")
    manifest = read_manifest(folder)
    want = manifest.get("files", {}).get(THUMBNAILS)
    if not manifest.get("thumbnail_size") or want is None:
        raise StoreError(f"version {number} of the index keeps no thumbnails (built with --no-thumbnails)")
    if sha256_file(folder / THUMBNAILS) != want:
        raise StoreError(f"version {number}'s {THUMBNAILS} differs from its manifest: it is not served")
    return np.load(folder / THUMBNAILS, mmap_mode="r", allow_pickle=False)
