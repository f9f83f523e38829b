"""The reference index on disk: its format (files, manifest, layout) and its verification.

The one home of what an index folder holds; ``writer`` writes it, ``reader`` reads it, ``versions`` and
``locks`` manage a versioned root.

Layout of an index folder (format version 3)::

    manifest.json      what built it, counts, shapes, settings, and the sha256 of every other file
    references.json    per reference: id, name (relative path), place, lat, lon, and its provenance: the sha256
                       of the image its row was computed from and where that image was read (source)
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
    camera_frame_thumbnails.npy
                       optional, with those: (t, th, tw, 3) uint8 thumbnails of the tested frames (the
                       ingestion gate's frame test for that camera; ``thumbnail_size`` in the calibration)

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
    writer.lock        present while a command changes the index: who holds it (``locks.WriterLock``)

Every reader takes the root or a version folder alike (``resolve_index``). A version that adds or removes
little hard-links the files it shares with its parent, so versions cost the disk only what changed.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import faiss
import numpy as np

from app.errors import UserError

#: 2: confidence.npy (the confidence test's calibration). 3: corrections.npy (the correction test's).
#: 4: no search.faiss for exact search (built from descriptors.npy on opening).
FORMAT_VERSION = 4
#: Formats this build reads: 3 differs from 4 only in storing the exact search's index, which is still read.
READABLE_FORMATS = (3, 4)
SEARCH_FILE = "search.faiss"
#: The thumbnails file (also read for versions other than the one served: ``reader.version_thumbnails``).
THUMBNAILS = "thumbnails.npy"
MANIFEST = "manifest.json"
REFERENCES = "references.json"
PROGRESS = "progress.json"
PARTIAL_SUFFIX = ".partial"
#: The versioned layout: the pointer to the version in use, the versions, and the servers' leases.
CURRENT = "CURRENT"
VERSIONS = "versions"
SERVING = "serving"
CHANGES = "changes.json"
#: The per-reference statistics an add or remove updates instead of reading every row again.
STATISTICS_FILES = ("logit_sums.npy", "logit_moments.npy", "calibration_rows.npy", "calibration_neighbours.npy",
                    "calibration_coverages.npy")  # fmt: skip
#: A camera calibration's files: coverage deviations, prior corrections (both sorted) and confidences.
CAMERA_FILES = ("camera_calibration.npy", "camera_corrections.npy", "camera_confidence.npy")
#: A calibration on a camera's frames also keeps their rows (``FrameRows``), to be measured again after a change.
CAMERA_FRAME_FILES = (
    "camera_frame_descriptors.npy",
    "camera_frame_coverage.npy",
    "camera_frame_labels.npy",
    "camera_frame_places.npy",
)
#: ... and their thumbnails (as the references' are kept): the ingestion gate's frame test for that camera
#: compares a proposal with the camera's own ordinary frames, not with another camera's references.
CAMERA_FRAME_THUMBNAILS = "camera_frame_thumbnails.npy"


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
    #: provenance: the sha256 of the image the row was computed from, and the path it was read at (None in an
    #: index written before provenance was kept); ``simplace index verify --deep`` recomputes rows from them
    sha256: str | None = None
    source: str | None = None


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


def write_json_atomic(path: Path, obj: Any) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("w") as f:
        json.dump(obj, f, indent=2, sort_keys=False)
        f.flush()
        os.fsync(f.fileno())
    tmp.replace(path)


def fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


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
        expect[THUMBNAILS] = (n, *m["thumbnail_size"], 3)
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
        if CAMERA_FRAME_THUMBNAILS in files:
            expect[CAMERA_FRAME_THUMBNAILS] = (cam["tested"], *cam["thumbnail_size"], 3)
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


def descriptor_sha256(info: dict[str, Any]) -> str:
    """The sha256 of a descriptor's configuration (its name, size and any weights it names)."""
    return hashlib.sha256(json.dumps(info, sort_keys=True).encode()).hexdigest()
