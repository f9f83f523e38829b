"""An index's set-wide statistics from its stored rows: all of them for a build, what changed for an add or remove.

The sigma fallback and the dataset mean come from running sums the index keeps, so an add only adds its
own rows. The calibration keeps, per reference, its coverage deviation and prior correction, the neighbours
they were measured against and the two coverages behind the correction; an add or a remove recomputes only
the references whose neighbours changed, and the pixel work only where their top-k (the template) did.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import faiss
import numpy as np
from numpy.typing import NDArray

from app.core import geometry
from app.core.calibrated import corrected_coverages, correction_between, coverage_deviation, prior_correction
from app.core.fusion import argmax_labels, template_mean, union_mask
from app.core.methods import DEFAULT_K, DEFAULT_L
from app.progress import Progress
from app.store.format import calibration_window, window_entry
from app.store.reader import ReferenceIndex
from app.store.search import AUTO_EXACT_MAX, build_search_index, choose_search

#: Neighbours per reference when calibrating the product's fusion (the service's default l), and references
#: averaged into each one's template for its prior correction (the service's default k).
CALIBRATION_L = DEFAULT_L
CALIBRATION_K = DEFAULT_K
#: At most about this many references are calibrated: a stable random share of the set beyond it (a
#: reference is in it by a hash of its name, so an add or remove changes the share only at its edge).
CALIBRATION_SAMPLE = 10_000
#: References searched together: one product of a block of this many descriptors (zero-padded to it) with
#: all of them. The block's size never changes, so a reference's similarities are the same floats whichever
#: others it is searched with: an add or remove finds the neighbours a build of the same set finds.
SEARCH_CHUNK = 256
#: A newcomer this close below a reference's last neighbour still counts as entering its top-l (float32
#: similarities of the search and of NumPy differ by rounding; a spurious recompute costs time, never a value).
SIMILARITY_MARGIN = 1e-5


@dataclass
class Calibration:
    """Per reference: (deviation, correction) (NaN: not calibrated), its neighbours (-1: none), and the
    coverages before and after its template's labels (``corrected_coverages``; NaN: not measured)."""

    rows: NDArray[np.float64]
    neighbours: NDArray[np.int64]
    coverages: NDArray[np.float64]
    #: how many were recomputed and why (an add or remove reports it in the manifest)
    report: dict[str, int] = field(default_factory=dict)

    @classmethod
    def empty(cls, n: int, ll: int, n_classes: int) -> Calibration:
        return cls(np.full((n, 2), np.nan), np.full((n, ll), -1, np.int64), np.full((n, 2, n_classes), np.nan))

    def sorted_values(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The index's calibration and corrections: the calibrated references' values, each sorted."""
        ok = ~np.isnan(self.rows[:, 0])
        return np.sort(self.rows[ok, 0]), np.sort(self.rows[ok, 1])


@dataclass(frozen=True)
class StoredSet:
    """What the calibration reads of a set: its stored rows (memory-mapped is fine), names, places, fusion classes."""

    descriptors: NDArray[np.float32]
    coverage: NDArray[np.floating]
    logits: NDArray[np.floating]
    names: Sequence[str]
    places: NDArray[np.str_]
    targets: Sequence[int]

    @classmethod
    def of(cls, arrays: Any, references: Sequence[Any], targets: Sequence[int]) -> StoredSet:
        """From anything with ``read(name)`` (an IndexWriter) and the references' names and places."""
        return cls(arrays.read("descriptors"), arrays.read("coverage"), arrays.read("logits"),
                   [r.name for r in references], np.asarray([r.place for r in references]), list(targets))  # fmt: skip

    @classmethod
    def of_index(cls, idx: ReferenceIndex) -> StoredSet:
        """From an open index."""
        return cls(idx.descriptors, idx.coverage, idx.logits, [r.name for r in idx.references], idx.places,
                   idx.fusion_classes)  # fmt: skip

    def __len__(self) -> int:
        return len(self.names)


@dataclass
class LogitSums:
    """Running sums over the stored logits: per pixel (the mean) and per argmax class (the sigma fallback)."""

    total: NDArray[np.float64]  # (C, h, w)
    moments: NDArray[np.float64]  # (3, C): pixel count, sum and sum of squares of the argmax class's logit

    @classmethod
    def empty(cls, c: int, h: int, w: int) -> LogitSums:
        return cls(np.zeros((c, h, w)), np.zeros((3, c)))

    def add(self, logits: NDArray[np.floating], start: int, stop: int, bar: Progress | None = None) -> None:
        c = self.total.shape[0]
        for i in range(start, stop):
            x = np.asarray(logits[i], dtype=np.float32)
            self.total += x
            lab = x.argmax(0).ravel()
            v = np.take_along_axis(x.reshape(c, -1), lab[None], 0)[0].astype(np.float64)
            self.moments[0] += np.bincount(lab, minlength=c)[:c]
            self.moments[1] += np.bincount(lab, weights=v, minlength=c)[:c]
            self.moments[2] += np.bincount(lab, weights=v * v, minlength=c)[:c]
            if bar is not None:
                bar.update(1)

    def sigma_ref(self) -> NDArray[np.float64]:
        counts, sums, sq = self.moments
        with np.errstate(invalid="ignore", divide="ignore"):
            var = (sq - sums**2 / np.maximum(counts, 1)) / np.maximum(counts - 1, 1)
        return np.where(counts >= 2, np.sqrt(np.maximum(var, 0)), 1.0).astype(np.float64)

    def mean(self, n: int) -> NDArray[np.float32]:
        return (self.total / n).astype(np.float32)


def calibrated_mask(names: Sequence[str], sample: int = CALIBRATION_SAMPLE) -> NDArray[np.bool_]:
    """Which references are calibrated: all up to ``sample``, beyond it those whose name hashes below sample/n."""
    n = len(names)
    if n <= sample:
        return np.ones(n, dtype=bool)
    u = np.array([int.from_bytes(hashlib.sha256(nm.encode()).digest()[:8], "big") for nm in names], np.float64)
    return u / 2.0**64 < sample / n


def excludes_place(places: NDArray[np.str_], ll: int) -> NDArray[np.bool_]:
    """Per reference: whether its neighbours exclude its whole place (enough other places to find l), or itself only."""
    _, inv, cnt = np.unique(places, return_inverse=True, return_counts=True)
    return np.asarray(len(places) - cnt[inv] >= ll)


def calibration_depth(n: int) -> int:
    return max(0, min(CALIBRATION_L, n - 1))


def calibrate_rows(
    rows: NDArray[np.int64],
    stored: StoredSet,
    cal: Calibration,
    index: faiss.Index | None,
    previous: Calibration | None = None,
    progress: bool = False,
) -> int:
    """Fill ``cal`` for ``rows``: each reference's top-l of other places (itself only where too few), its
    coverage deviation from their mean, and its template's correction of it. Where ``previous`` holds the
    same top-k for a reference, its coverages are reused. ``index``: an approximate search over the set, or
    None for the exact one (``search_over``). Returns how many templates were computed."""
    descriptors, logits, places, targets = stored.descriptors, stored.logits, stored.places, stored.targets
    n = len(places)
    ll = cal.neighbours.shape[1]
    whole_place = excludes_place(places, ll)
    _, inv, cnt = np.unique(places, return_inverse=True, return_counts=True)
    own = np.where(whole_place, cnt[inv], 1)
    c64 = np.asarray(stored.coverage, dtype=np.float64)
    n_classes = c64.shape[1]
    templates = 0
    desc = np.ascontiguousarray(descriptors, dtype=np.float32) if index is None else None
    bar = Progress(len(rows), "calibrating", enabled=progress)
    for start in range(0, len(rows), SEARCH_CHUNK):
        chunk = rows[start : start + SEARCH_CHUNK]
        depth = min(n, ll + int(own[chunk].max()))
        if desc is None:
            assert index is not None
            found = list(index.search(np.ascontiguousarray(descriptors[chunk], dtype=np.float32), depth)[1])
        else:
            found = _exact_top(desc, desc[chunk], depth)
        for i, ids in zip(chunk, found, strict=True):
            ids = ids[ids >= 0]
            keep = ids[(places[ids] != places[i]) if own[i] > 1 else (ids != i)][:ll]
            cal.neighbours[i] = -1
            cal.neighbours[i, : len(keep)] = keep
            if not len(keep):
                cal.rows[i] = np.nan
                continue
            cl = c64[keep].mean(0)
            top_k = np.sort(keep[:CALIBRATION_K])
            if (
                previous is not None
                and not np.isnan(previous.coverages[i, 0, 0])
                and np.array_equal(np.sort(previous.neighbours[i, : len(top_k)]), top_k)
            ):
                before, after = previous.coverages[i]
            else:
                a_i = argmax_labels(np.asarray(logits[i], dtype=np.float32))
                a_s = argmax_labels(template_mean(np.asarray(logits[top_k], dtype=np.float32)))
                before, after = corrected_coverages(a_i, a_s, union_mask(a_i, a_s, targets), n_classes)
                templates += 1
            cal.coverages[i] = (before, after)
            cal.rows[i] = (coverage_deviation(c64[i], cl), correction_between(before, after, cl))
        bar.update(len(chunk))
    bar.close()
    return templates


def _exact_top(desc: NDArray[np.float32], queries: NDArray[np.float32], depth: int) -> list[NDArray[np.int64]]:
    """Each of ``queries``' (at most ``SEARCH_CHUNK``) ``depth`` most similar references, best first, ties by id."""
    block = np.zeros((SEARCH_CHUNK, desc.shape[1]), dtype=np.float32)
    block[: len(queries)] = queries
    sims = (block @ desc.T)[: len(queries)]
    out = []
    for s in sims:
        kth = np.partition(s, len(s) - depth)[len(s) - depth]
        cand = np.flatnonzero(s >= kth)
        out.append(cand[np.lexsort((cand, -s[cand]))][:depth])
    return out


def search_over(descriptors: NDArray[np.float32]) -> faiss.Index | None:
    """The search the calibration uses: exact (None: ``_exact_top``) up to ``AUTO_EXACT_MAX`` references, as a
    build's own search is; above, the approximate kind a build of this many references chooses."""
    n, d = np.shape(descriptors)
    if n <= AUTO_EXACT_MAX:
        return None
    return build_search_index(np.ascontiguousarray(descriptors, dtype=np.float32), choose_search(n, dim=d))


def calibrate_all(stored: StoredSet, progress: bool = False) -> Calibration:
    """The whole calibration of a set (what a build computes)."""
    n = len(stored)
    cal = Calibration.empty(n, calibration_depth(n), np.shape(stored.coverage)[1])
    if n >= 2:
        rows = np.flatnonzero(calibrated_mask(stored.names))
        templates = calibrate_rows(rows, stored, cal, search_over(stored.descriptors), progress=progress)
        cal.report = {"recalibrated": int(rows.size), "templates": templates}
    return cal


def calibrate_grown(previous: Calibration, n_old: int, stored: StoredSet, progress: bool = False) -> Calibration:
    """The calibration after references ``n_old..`` were appended to a set calibrated as ``previous``.

    Recomputed: the new references; old ones a newcomer (of another place, where places are excluded) enters
    the top-l of; old ones whose exclusion changed (their place now has enough others, or not) or that had
    no value. Everything else keeps its value, which is what a build over the whole set computes for it.
    """
    n = len(stored)
    ll = calibration_depth(n)
    if ll != previous.neighbours.shape[1] or n < 2:
        cal = calibrate_all(stored, progress)
        cal.report["why_all"] = 1  # fewer than l + 1 references before: every neighbourhood was short
        return cal
    pl = stored.places
    cal = Calibration.empty(n, ll, previous.coverages.shape[2])
    cal.rows[:n_old], cal.neighbours[:n_old], cal.coverages[:n_old] = (
        previous.rows,
        previous.neighbours,
        previous.coverages,
    )
    sampled = calibrated_mask(stored.names)
    cal.rows[~sampled] = np.nan
    whole_now = excludes_place(pl, ll)
    mode_changed = whole_now[:n_old] != excludes_place(pl[:n_old], ll)
    missing = np.isnan(previous.rows[:, 0]) | (previous.neighbours[:, -1] < 0)
    desc = np.asarray(stored.descriptors, dtype=np.float32)
    new = np.arange(n_old, n)
    entered = np.zeros(n_old, dtype=bool)
    check = np.flatnonzero(sampled[:n_old] & ~mode_changed & ~missing)
    for start in range(0, len(check), SEARCH_CHUNK):
        rows = check[start : start + SEARCH_CHUNK]
        sims = desc[rows] @ desc[new].T  # (rows, new)
        last = np.einsum("ij,ij->i", desc[rows], desc[previous.neighbours[rows, -1]])
        eligible = (pl[new][None, :] != pl[rows][:, None]) | ~whole_now[rows][:, None]
        entered[rows] = ((sims >= last[:, None] - SIMILARITY_MARGIN) & eligible).any(1)
    old_todo = sampled[:n_old] & (mode_changed | missing | entered)
    todo = np.concatenate([np.flatnonzero(old_todo), new[sampled[n_old:]]])
    previous_all = Calibration.empty(n, ll, previous.coverages.shape[2])
    previous_all.neighbours[:n_old], previous_all.coverages[:n_old] = previous.neighbours, previous.coverages
    templates = calibrate_rows(todo, stored, cal, search_over(desc), previous_all, progress)
    cal.report = {
        "recalibrated": int(todo.size),
        "templates": templates,
        "new": int(sampled[n_old:].sum()),
        "newcomer_in_top_l": int(entered.sum()),
        "exclusion_changed": int((sampled[:n_old] & mode_changed).sum()),
        "had_no_value": int((sampled[:n_old] & missing).sum()),
    }
    return cal


def calibrate_shrunk(
    previous: Calibration,
    previous_places: Sequence[str],
    kept: NDArray[np.int64],
    stored: StoredSet,
    progress: bool = False,
) -> Calibration:
    """The calibration after only the old references ``kept`` (in order) remain of a set calibrated as ``previous``.

    Recomputed: references that lost a neighbour, whose exclusion changed, that had no value, or that the
    sample now takes in; everything else keeps its value (removing never brings a reference closer)."""
    n = len(stored)
    ll = calibration_depth(n)
    if ll != previous.neighbours.shape[1] or n < 2:
        cal = calibrate_all(stored, progress)
        cal.report["why_all"] = 1  # fewer than l + 1 references remain: every neighbourhood is short
        return cal
    pl = stored.places
    remap = np.full(len(previous.rows) + 1, -1, np.int64)  # old id -> new id; the last slot maps -1 to -1
    remap[kept] = np.arange(n)
    cal = Calibration.empty(n, ll, previous.coverages.shape[2])
    neighbours = remap[previous.neighbours[kept]]
    cal.rows[:], cal.neighbours[:], cal.coverages[:] = previous.rows[kept], neighbours, previous.coverages[kept]
    sampled = calibrated_mask(stored.names)
    cal.rows[~sampled] = np.nan
    lost = ((neighbours < 0) & (previous.neighbours[kept] >= 0)).any(1)
    missing = np.isnan(previous.rows[kept, 0]) | (previous.neighbours[kept, -1] < 0)
    mode_changed = excludes_place(pl, ll) != excludes_place(np.asarray(previous_places), ll)[kept]
    todo = np.flatnonzero(sampled & (lost | missing | mode_changed))
    previous_kept = Calibration(cal.rows.copy(), neighbours, previous.coverages[kept].copy())
    templates = calibrate_rows(todo, stored, cal, search_over(stored.descriptors), previous_kept, progress)
    cal.report = {
        "recalibrated": int(todo.size),
        "templates": templates,
        "lost_a_neighbour": int((sampled & lost).sum()),
        "exclusion_changed": int((sampled & mode_changed).sum()),
        "had_no_value": int((sampled & missing).sum()),
    }
    return cal


def null_through_window(
    logits: NDArray[np.floating],
    cal: Calibration,
    targets: Sequence[int],
    window: tuple[slice, slice] | None,
    progress: bool = False,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The calibrated references' (deviations, corrections) as queries seeing the references through ``window``
    would have them: each against the neighbours it was calibrated against, its own labels, their coverages
    and its template all read through the window (as ``Engine.neighbour_coverages`` and the template are for
    such a query). ``window`` None (the references' own geometry) gives the build's values, unchanged."""
    ok = np.flatnonzero(~np.isnan(cal.rows[:, 0]))
    if window is None:
        return cal.rows[ok, 0].copy(), cal.rows[ok, 1].copy()
    rows, cols = window
    n_classes = np.shape(logits)[1]
    seen = geometry.window_coverages(logits, window, n_classes)  # (n, C): every reference as the window shows it
    dev, corr = np.empty(len(ok)), np.empty(len(ok))
    bar = Progress(len(ok), "calibrating", enabled=progress)
    for j, i in enumerate(ok):
        keep = cal.neighbours[i][cal.neighbours[i] >= 0]
        cl = seen[keep].mean(0)
        a_i = argmax_labels(np.ascontiguousarray(logits[i][:, rows, cols], dtype=np.float32))
        top_k = np.sort(keep[:CALIBRATION_K])
        tmpl = template_mean(np.asarray(logits[top_k], dtype=np.float32))[:, rows, cols]
        a_s = argmax_labels(np.ascontiguousarray(tmpl))
        before, after = corrected_coverages(a_i, a_s, union_mask(a_i, a_s, targets), n_classes)
        dev[j], corr[j] = coverage_deviation(seen[i], cl), correction_between(before, after, cl)
        bar.update(1)
    bar.close()
    return dev, corr


@dataclass(frozen=True)
class FrameRows:
    """What a calibration on a camera's frames keeps of each frame it tested: enough to measure the frame again
    against a changed reference set without the network (the frame's rows never depend on the references)."""

    descriptors: NDArray[np.float32]  # (t, D) as the index's own
    coverage: NDArray[np.float32]  # (t, C) the class coverage of the frame's labels, stored as the index's
    labels: NDArray[np.integer]  # (t, h, w) its labels at the stored resolution, over the part its window sees
    places: NDArray[np.str_]  # (t,) its place: references of it are left out where enough others remain

    def arrays(self) -> list[NDArray[Any]]:
        return [self.descriptors, self.coverage, self.labels, self.places]


def frame_labels_dtype(n_classes: int) -> type[np.integer]:
    return np.uint8 if n_classes <= 256 else np.int16


def frames_null(frames: FrameRows, stored: StoredSet, window: tuple[slice, slice] | None,
                progress: bool = False) -> tuple[NDArray[np.float64], NDArray[np.float64]]:  # fmt: skip
    """Each frame's (coverage deviation, prior correction) against ``stored``, as the build measures a reference's:
    its top-l of other places (all of them where too few others remain), their coverages and its template's
    labels read through ``window`` (None: the whole grid), and the frame's own labels and coverage."""
    n = len(stored)
    ll = calibration_depth(n)
    logits, places, targets = stored.logits, stored.places, stored.targets
    c64 = np.asarray(stored.coverage, dtype=np.float64)
    n_classes = c64.shape[1]
    names, counts = np.unique(places, return_counts=True)
    own = dict(zip(names.tolist(), counts.tolist(), strict=True))
    index = search_over(stored.descriptors)
    desc = np.ascontiguousarray(stored.descriptors, dtype=np.float32) if index is None else None
    t = len(frames.places)
    dev, corr = np.empty(t), np.empty(t)
    bar = Progress(t, "calibrating", enabled=progress)
    for start in range(0, t, SEARCH_CHUNK):
        chunk = np.arange(start, min(t, start + SEARCH_CHUNK))
        same = np.asarray([own.get(str(frames.places[j]), 0) for j in chunk])
        whole = n - same >= ll
        depth = min(n, ll + int(same[whole].max(initial=0)))
        queries = np.ascontiguousarray(frames.descriptors[chunk], dtype=np.float32)
        if index is None:
            assert desc is not None  # made above for the exact search
            found = _exact_top(desc, queries, depth)
        else:
            found = list(index.search(queries, depth)[1])
        for j, ids, skip_place in zip(chunk, found, whole, strict=True):
            ids = ids[ids >= 0]
            keep = (ids[places[ids] != frames.places[j]] if skip_place else ids)[:ll]
            if len(keep) < ll:  # an approximate search came back short: this frame is searched exactly
                if desc is None:
                    desc = np.ascontiguousarray(stored.descriptors, dtype=np.float32)
                ids = _exact_top(desc, queries[j - start : j - start + 1], n)[0]
                keep = (ids[places[ids] != frames.places[j]] if skip_place else ids)[:ll]
            rows_k = np.asarray(logits[keep])
            cl = (geometry.window_coverages(rows_k, window, n_classes) if window is not None
                  else c64[keep]).mean(0)  # fmt: skip
            tmpl = template_mean(np.asarray(logits[np.sort(keep[:CALIBRATION_K])], dtype=np.float32))
            if window is not None:
                tmpl = tmpl[:, window[0], window[1]]
            a_s = argmax_labels(np.ascontiguousarray(tmpl))
            a_i = np.asarray(frames.labels[j], dtype=np.int64)
            union = union_mask(a_i, a_s, targets)
            dev[j] = coverage_deviation(np.asarray(frames.coverage[j], dtype=np.float64), cl)
            corr[j] = prior_correction(a_i, a_s, union, cl, n_classes)
        bar.update(len(chunk))
    bar.close()
    return dev, corr


def geometry_null(logits: NDArray[np.floating], confidence: NDArray[np.floating], cal: Calibration,
                  targets: Sequence[int], grid: tuple[int, int], reference_aspect: float,
                  size: tuple[int, int], name: str | None = None,
                  progress: bool = False) -> tuple[list[NDArray[Any]], dict[str, Any]]:  # fmt: skip
    """A set's null for queries of ``size`` from its stored rows (``CAMERA_FILES``' arrays) and the manifest's entry:
    what ``--geometry`` stores, and what an add or remove measures again for the changed set."""
    window = geometry.partial_window(grid, reference_aspect, size)
    dev, corr = null_through_window(logits, cal, targets, window, progress)
    h, w = size
    info = {
        "name": name or f"geometry-{h}x{w}",
        "images": len(confidence),  # the references, measured as stored: no frame was read
        "source": "references",
        "tested": len(dev),
        "measured_against": len(confidence),
        "image_size": [h, w],
        "window": window_entry(window),
        "l": int(cal.neighbours.shape[1]),
        "k": CALIBRATION_K,
        "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
    }
    return [np.sort(dev), np.sort(corr), np.asarray(confidence)], info


def null_frame_deviations(idx: ReferenceIndex) -> tuple[NDArray[np.float64], str] | None:
    """Each frame of the tests' null its coverage deviation, in that null's frame order, and what the frames are:
    a calibration's tested frames (``"camera frames"``), else the references (``"references"``: through a
    geometry calibration's window, or as built). The store keeps these values sorted, so they are measured
    again from its rows; None where they cannot be (no per-reference rows, or references not calibrated).
    Their sorted values are the stored null's."""
    cam = idx.camera_calibration
    window = calibration_window(cam) if cam else None
    frame_rows = idx.camera_frame_rows()
    if cam and frame_rows is not None:
        return frames_null(FrameRows(*frame_rows), StoredSet.of_index(idx), window)[0], "camera frames"
    rows = idx.statistics_rows()
    if rows is None or (cam and cam.get("source") != "references"):
        return None
    cal = Calibration(rows["calibration_rows"], rows["calibration_neighbours"], rows["calibration_coverages"])
    if np.isnan(cal.rows[:, 0]).any():
        return None
    if cam:
        return null_through_window(idx.logits, cal, idx.fusion_classes, window)[0], "references"
    return np.asarray(cal.rows[:, 0], dtype=np.float64).copy(), "references"
