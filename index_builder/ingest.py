"""``simplace index ingest``: frames the fleet proposed (POST /references) judged by a quality gate, and the
accepted ones added to the index as one ``index add`` under its writer lock.

The gate takes a proposal only where it would be a good reference, by the statistics the index already keeps:

- ``unreadable``: the bytes do not decode;
- ``geometry``: the index's tests do not speak for it (the service's reference domain: it is not of the
  references' geometry, nor of their camera calibration's), or it is not of the geometry of the index it would
  join: every row is stored on its references' grid (`index add` refuses such a frame too);
- ``sun_down``: it was taken with the sun below the horizon (``min_sun_elevation``: sunrise to sunset by default),
  by its GPS position and capture time (``index_builder.daylight``); untested where it has no GPS position or
  its time no UTC offset. References are daytime frames, and a dusk frame can pass every test below;
- ``network_fails``: the default's own tests find the network failing on it: its class coverage deviates from
  its look-alikes' more than the references' own do (the coverage test against the index's calibration), or
  it is less confident than the references are (the confidence test against their confidences);
- ``conditions``: the frame itself does not look like the references: its brightness, contrast, haze and
  colourfulness lie further from the references' than theirs from each other (``app.core.photometry``; the
  references' thumbnails, through the proposal's window). A network that segments fog well still makes a
  foggy frame a bad reference: foggy and snowy queries retrieve it;
- ``duplicate``: its bytes are a reference's, or its picture is one: a reference of its own place (or within
  the GPS exclusion radius), or a frame accepted before it in the batch, differs from it (the thumbnails' RMS
  difference) no more than two exposures of one scene from a standing camera do. The frame against its own
  next exposure (moved by one pixel and saved again as a JPEG at quality 75) measures one exposure's noise;
  two exposures each carry their own, so they lie sqrt(2) times that apart (independent noises add in
  squares). The picture, not the descriptor: a place descriptor is made to call different frames of one
  place alike (benchmarks/accuracy/TABLE.md, the second gate: the encoder grid put a frame's own next
  exposure as far from it as a frame two seconds apart).

The frame's look is two tests by default (``frame_tests="both"``): the photometry's quadratic score, which
sees a frame whose statistics all drift a little, and its largest single deviation, which sees one that drifts
far on one (TABLE.md, "The sixth gate"); ``frame_tests="quadratic"`` takes the first alone. The tests (four by
default, three with ``quadratic``) are taken at a family-wise level ``alpha``, each at ``alpha`` over their
count (Bonferroni; ``tests="separate"``, the default), so the judging index needs 80 values (60 with
``quadratic``). ``tests="joint"`` takes coverage, confidence and the quadratic score as one test at ``alpha``
instead: Fisher's score ``-sum log p`` of the proposal's three p-values ranked among the same score of each
frame of the tests' null (``app.core.combination``; where the null's three statistics are not of the same
frames, the tests are taken apart), and a refusal's reason is then the test with the smallest p-value. On the
ingestion protocol it accepted fewer clear frames and more under conditions than Bonferroni
(benchmarks/accuracy/TABLE.md, "The fifth gate"), so it is not the default.

Accepted frames are added as ``ingest/<id>`` with their place and GPS position; the new version equals a
build of its set, as every add does. A fleet whose camera is not its index's starts that camera's own index
from its traffic: ``--seed INDEX`` names an index calibrated for the camera (``index calibrate``) whose
statistics judge the proposals until the new index could serve (its own tests reach the gate's level and it
holds two places: ``can_judge_itself``), and the first accepted batch builds the new index, with the seed's
network and descriptor. A retention rule (``--keep-per-place``, ``--keep-per-cell``) then removes the oldest
ingested references beyond it, by capture time. A batch is undone with ``index rollback``. With a publish check
(``check``, ``app.evaluation.check``) a batch is staged and published only where the default on the check's
labelled frames is nowhere worse than with the version serving now; what harms is refused as ``batch_harms``.
"""

from __future__ import annotations

import argparse
import csv
import datetime as _dt
import hashlib
import io
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray
from PIL import Image as PILImage

from app import imaging
from app.core.calibrated import DEFAULT_ALPHA, can_reach, confidence_p_value
from app.core.combination import joint_p_value, own_p_values
from app.core.geometry import same_geometry
from app.core.photometry import STATISTICS, MaxDeviationNull, PhotometryNull, fit_max_null, fit_null, frame_statistics
from app.defaults import (
    DEFAULT_GATE_FRAME_TESTS,
    DEFAULT_GATE_TESTS,
    DEFAULT_MIN_SUN_ELEVATION_DEG,
    GATE_FRAME_TESTS,
    GATE_TESTS,
)
from app.engine import DEFAULT_K, DEFAULT_L, Engine
from app.errors import UserError
from app.progress import Progress
from app.spool import Proposal, Spool
from app.store.format import current_version, is_versioned, resolve_index, version_dir
from app.store.locks import writer_lock
from app.store.reader import ReferenceIndex, haversine_m
from index_builder.build import build_index, switch_to, thumbnail_size
from index_builder.daylight import daylight
from index_builder.grow import add_references, remove_references, stage_references
from index_builder.statistics import null_frame_deviations

#: Ingested references are named under this prefix (retention touches only them).
PREFIX = "ingest/"
#: The GPS radius within which a reference counts as of the proposal's place (the service's exclusion radius).
DUPLICATE_RADIUS_M = 25.0


class IngestError(UserError):
    code = "ingest_error"


class Check(Protocol):
    """A publish check (``app.evaluation.check.PublishCheck``): it measures the default with a version folder and
    says which conditions a staged version harms and which of its references are to blame. The builder stages and
    publishes; the check measures and decides."""

    @property
    def rounds(self) -> int: ...

    def validate(self) -> None: ...

    def measure(self, version: Path, cache: Path, weights_dir: Path | None = None, threads: int | None = None,
                progress: bool = True) -> Any: ...  # fmt: skip

    def harmed(self, before: Any, after: Any) -> dict[str, dict[str, float]]: ...

    def blamed(self, before: Any, after: Any, conditions: Sequence[str],
               candidates: set[str]) -> dict[str, dict[str, Any]]: ...  # fmt: skip


@dataclass(frozen=True)
class Retention:
    """The most ingested references kept per place and per GPS cell of ``cell_m`` metres (0: no limit)."""

    per_place: int = 0
    per_cell: int = 0
    cell_m: float = 100.0


#: The gate's tests (coverage, confidence, the frame's photometry), each at ``alpha / TESTS`` where taken apart;
#: with ``frame_tests="both"`` the frame's look is two tests, and there are ``TESTS + 1``.
TESTS = 3


def tests_of(frame_tests: str = DEFAULT_GATE_FRAME_TESTS) -> int:
    """How many tests the gate takes with ``frame_tests`` (``GATE_FRAME_TESTS``)."""
    return TESTS + (frame_tests == "both")


#: The next exposure of a standing camera, against which a duplicate is measured: moved by this many pixels
#: and saved again as a JPEG of this quality (the common encoders' default).
RECAPTURE_SHIFT_PX = 1
RECAPTURE_JPEG_QUALITY = 75


@dataclass
class Gate:
    """The quality gate: the statistics of ``engine``'s index judge a proposal (its tests, its geometry or its
    camera calibration's, its references' thumbnails), the index it would join (``target``, None for the
    first batch of a new index) sets the geometry it must have and what it would duplicate.
    ``min_sun_elevation``: the daylight test's least sun elevation in degrees (None: not taken)."""

    engine: Engine
    alpha: float = DEFAULT_ALPHA
    target: ReferenceIndex | None = None
    tests: str = DEFAULT_GATE_TESTS
    frame_tests: str = DEFAULT_GATE_FRAME_TESTS
    min_sun_elevation: float | None = DEFAULT_MIN_SUN_ELEVATION_DEG

    def __post_init__(self) -> None:
        if self.tests not in GATE_TESTS:
            raise IngestError(f"tests must be one of {', '.join(GATE_TESTS)}, got {self.tests!r}")
        if self.frame_tests not in GATE_FRAME_TESTS:
            raise IngestError(f"frame tests must be one of {', '.join(GATE_FRAME_TESTS)}, got {self.frame_tests!r}")
        idx, n = self.engine.index, tests_of(self.frame_tests)
        if not can_judge(idx, self.alpha, self.frame_tests):
            fewer = ""
            if self.frame_tests == "both" and can_judge(idx, self.alpha, "quadratic"):
                fewer = (
                    f", or take the frame's look as one test (--frame-tests quadratic: {math.ceil(TESTS / self.alpha)})"
                )
            raise IngestError(
                f"{idx.root} has {judge_size(idx)} calibration values and thumbnails; the gate tests at "
                f"{self.alpha / n:g} and needs at least {math.ceil(n / self.alpha)}: grow the index by "
                f"hand, or judge by another index (--seed){fewer}"
            )
        if idx.thumbnails is None:
            raise IngestError(f"{idx.root} keeps no thumbnails (built with --no-thumbnails), which the gate's frame "
                              "test needs: rebuild it with them, or judge by another index (--seed)")  # fmt: skip
        if self.target is not None and self.target.thumbnails is None:
            raise IngestError(f"{self.target.root} keeps no thumbnails (built with --no-thumbnails), against which "
                              "the gate finds duplicates: rebuild it with them")  # fmt: skip
        self.known = set() if self.target is None else {r.sha256 for r in self.target.references if r.sha256}
        # by frame size: the thumbnail shape, the nulls (quadratic, largest deviation), and what they were made of
        # ("camera frames", "references")
        self._photometry: dict[tuple[int, int], tuple[tuple[int, int], FrameNulls, str]] = {}
        self._joint: dict[tuple[int, int], NDArray[np.float64] | None] = {}
        self._deviations: tuple[NDArray[np.float64], str] | None = None
        self._measured = False  # the null frames' deviations: the store keeps them sorted, not by frame

    @property
    def level(self) -> float:
        """The level of each test taken apart."""
        return self.alpha / tests_of(self.frame_tests)

    def joint_null(self, size: tuple[int, int]) -> NDArray[np.float64] | None:
        """(n, 3) each null frame's coverage, confidence and frame p-values against the other frames (n, 4 with
        both frame tests), for a proposal of ``size`` (None: the tests are taken apart, by choice or because the
        frame test's null is not made of the frames the network's tests' are)."""
        if self.tests != "joint":
            return None
        if size not in self._joint:
            idx = self.engine.index
            _, nulls, source = self._frame_null(size)
            if not self._measured:
                self._deviations, self._measured = null_frame_deviations(idx), True
            self._joint[size] = None
            if self._deviations is not None:
                dev, of = self._deviations
                # one frame per row: the frame test's null must be made of the frames the network's tests' is
                if (of == source and dev.size == idx.confidence.size == nulls.quadratic.scores.size
                        and np.allclose(np.sort(dev), idx.calibration, rtol=0, atol=1e-9)):  # fmt: skip
                    frame = [own_p_values(nulls.quadratic.scores, "upper")]
                    if nulls.largest is not None:
                        frame.append(own_p_values(nulls.largest.scores, "upper"))
                    self._joint[size] = np.stack([own_p_values(dev, "upper"), own_p_values(idx.confidence, "lower"),
                                                  *frame], axis=1)  # fmt: skip
        return self._joint[size]

    def judge(self, p: Proposal, data: bytes, accepted: Sequence[NDArray[np.float32]] = ()) -> dict[str, Any]:
        """The verdict on one proposal (without its index version): status, reason, what was measured."""
        if hashlib.sha256(data).hexdigest() in self.known:
            return refused("duplicate", {"same_bytes_as_a_reference": True})
        try:
            img = imaging.decode(data)
        except imaging.ImageError as e:
            return refused("unreadable", {"error": str(e)})
        eng, size = self.engine, img.shape[:2]
        if not eng.tests_speak_for(size) or not (self.target is None or of_its_geometry(self.target, size)):
            joins = self.target if self.target is not None else eng.index
            by = str((eng.index.camera_calibration or {}).get("name", "references"))
            measured = {"aspect": round(size[1] / size[0], 4), "references_aspect": round(joins.reference_aspect, 4)}
            return refused("geometry", {**measured, "judged_by": by})
        lit, sun = daylight(p.lat, p.lon, p.captured_at, self.min_sun_elevation)
        if not lit:  # before the network: the clock needs no forward pass
            return refused("sun_down", sun)
        gps = (p.lat, p.lon) if p.lat is not None and p.lon is not None else None
        k, l = min(DEFAULT_K, len(eng.index) - 1), min(DEFAULT_L, len(eng.index))
        a = eng.analyse(img, k, l, place=p.place, gps=gps)
        p_cov = eng.coverage_test(a)[0]
        p_conf = confidence_p_value(eng.query_confidence(a), eng.index.confidence)
        stats, p_frame, frame_null = self.frame_test(img)
        frame = {name: round(float(v), 4) for name, v in zip(STATISTICS, stats, strict=True)}
        details: dict[str, Any] = {"p_coverage": round(p_cov, 6), "p_confidence": round(p_conf, 6),
                                   "p_frame": round(p_frame, 6), "frame_null": frame_null, "frame": frame,
                                   "frame_tests": self.frame_tests, **sun}  # fmt: skip
        p_frames = [p_frame]
        largest = self._frame_null(size)[1].largest
        if largest is not None:  # the frame's look as two tests: its largest single deviation too
            p_frames.append(largest.p_value(stats))
            details["p_frame_largest"] = round(p_frames[1], 6)
        joint = self.joint_null(size)
        if joint is not None:  # one test: its reason is the test that is most unusual
            p_joint = joint_p_value([p_cov, p_conf, *p_frames], joint)
            details.update(tests="joint", p_joint=round(p_joint, 6), level=round(self.alpha, 6))
            if p_joint < self.alpha:
                return refused("network_fails" if min(p_cov, p_conf) <= min(p_frames) else "conditions", details)
        else:
            details.update(tests="separate", level=round(self.level, 6))
            if min(p_cov, p_conf) < self.level:
                return refused("network_fails", details)
            if min(p_frames) < self.level:
                return refused("conditions", details)
        small = self._small(img)
        nearest = self._nearest(small, p, accepted)
        if nearest is not None:  # something to duplicate: measure the frame against its own next exposure
            itself = rms(small, self._small(recaptured(img)))
            details.update(nearest_same_place_difference=round(nearest, 6), recapture_difference=round(itself, 6),
                           duplicate_within=round(math.sqrt(2.0) * itself, 6))  # fmt: skip
            if nearest <= details["duplicate_within"]:
                return refused("duplicate", details)
        return {"status": "accepted", "reason": None, "details": details, "thumbnail": small}

    def _small(self, img: NDArray[np.uint8]) -> NDArray[np.float32]:
        """The frame's thumbnail as the index it would join keeps them, in [0, 1]."""
        if self.target is not None and self.target.thumbnails is not None:
            size = (int(self.target.thumbnails.shape[1]), int(self.target.thumbnails.shape[2]))
        else:  # the first batch of a new index: the size its build will keep
            size = thumbnail_size((int(img.shape[0]), int(img.shape[1])))
        return imaging.thumbnail(img, size).astype(np.float32) / 255.0

    def frame_test(self, img: NDArray[np.uint8]) -> tuple[NDArray[np.float64], float, str]:
        """The frame's photometric statistics and their p-value against those of the judge's camera calibration's
        frames where it keeps their thumbnails (the camera's own ordinary frames: its resolution, optics and
        colour are theirs; the geometry test has matched the frame to them), else against the references'
        thumbnails seen through the frame's window (the whole thumbnail for the references' geometry). Returns
        the statistics, the p-value and what the null was made of ("camera frames" or "references")."""
        shape, nulls, source = self._frame_null((int(img.shape[0]), int(img.shape[1])))
        stats = frame_statistics(imaging.thumbnail(img, shape))
        return stats, nulls.quadratic.p_value(stats), source

    def _frame_null(self, size: tuple[int, int]) -> tuple[tuple[int, int], FrameNulls, str]:
        """The frame tests' nulls for a proposal of ``size``: (thumbnail shape, nulls, what they are made of)."""
        if size not in self._photometry:
            shape, parts, source = self.engine.null_thumbnails(size)
            ref = np.stack([frame_statistics(t) for t in parts])
            nulls = FrameNulls(fit_null(ref), fit_max_null(ref) if self.frame_tests == "both" else None)
            self._photometry[size] = (shape, nulls, source)
        return self._photometry[size]

    def _nearest(self, small: NDArray[np.float32], p: Proposal,
                 accepted: Sequence[NDArray[np.float32]]) -> float | None:  # fmt: skip
        """The least RMS difference of the frame's thumbnail to a reference of its place (or GPS radius) in the
        index it would join, or to a frame accepted earlier in this batch (None where there is none)."""
        best: float | None = None
        idx = self.target
        if idx is not None and idx.thumbnails is not None:
            near = np.zeros(len(idx), dtype=bool)
            if p.place is not None:
                near |= idx.places == p.place
            if p.lat is not None and p.lon is not None:
                with np.errstate(invalid="ignore"):
                    near |= haversine_m(p.lat, p.lon, idx.lat, idx.lon) <= DUPLICATE_RADIUS_M
            ids = np.flatnonzero(near)
            for start in range(0, ids.size, 1024):  # in chunks: a place may hold many references
                thumbs = np.asarray(idx.thumbnails[ids[start : start + 1024]], np.float32) / 255.0
                d = float(np.sqrt(np.mean(np.square(thumbs - small), axis=(1, 2, 3))).min())
                best = d if best is None else min(best, d)
        for other in accepted:
            d = rms(small, other)
            best = d if best is None else min(best, d)
        return best


def rms(a: NDArray[np.float32], b: NDArray[np.float32]) -> float:
    return float(np.sqrt(np.mean(np.square(a - b))))


def recaptured(img: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """The frame's next exposure from a standing camera: moved by ``RECAPTURE_SHIFT_PX`` and saved again as
    a JPEG at ``RECAPTURE_JPEG_QUALITY``."""
    s = RECAPTURE_SHIFT_PX
    moved = np.concatenate([img[:, s:], np.repeat(img[:, -1:], s, axis=1)], axis=1)
    buf = io.BytesIO()
    PILImage.fromarray(moved).save(buf, "JPEG", quality=RECAPTURE_JPEG_QUALITY)
    return imaging.decode(buf.getvalue())


@dataclass(frozen=True)
class FrameNulls:
    """The frame tests' nulls: the quadratic one always, the largest deviation's where the gate takes both."""

    quadratic: PhotometryNull
    largest: MaxDeviationNull | None


def judge_size(idx: ReferenceIndex) -> int:
    """The fewest values any of the gate's tests has: calibration, confidences, thumbnails."""
    thumbs = 0 if idx.thumbnails is None else len(idx.thumbnails)
    return min(idx.calibration.size, idx.confidence.size, thumbs)


def can_judge(idx: ReferenceIndex, alpha: float = DEFAULT_ALPHA, frame_tests: str = DEFAULT_GATE_FRAME_TESTS) -> bool:
    """Whether an index's tests can reach the gate's level (``alpha`` over its tests) with the values it keeps."""
    return can_reach(judge_size(idx), alpha / tests_of(frame_tests))


def can_judge_itself(idx: ReferenceIndex, alpha: float = DEFAULT_ALPHA,
                     frame_tests: str = DEFAULT_GATE_FRAME_TESTS) -> bool:  # fmt: skip
    """Whether an index grown from a seed judges its own proposals: its tests reach the gate's level, and it is
    ready to serve (``not_ready``). Until then the seed judges."""
    return can_judge(idx, alpha, frame_tests) and not_ready(idx, alpha) is None


def of_its_geometry(idx: ReferenceIndex, size: tuple[int, int]) -> bool:
    grid = (int(idx.manifest["store_resolution"][0]), int(idx.manifest["store_resolution"][1]))
    return same_geometry(grid, idx.reference_aspect, size)


def refused(reason: str, details: dict[str, Any]) -> dict[str, Any]:
    return {"status": "refused", "reason": reason, "details": details}


def not_ready(idx: ReferenceIndex, alpha: float = DEFAULT_ALPHA) -> str | None:
    """Why the default cannot yet answer well with ``idx`` (None: it can). Its tests must reach ``alpha``, and
    it must hold two places: each reference's null is measured against references of *other* places, so an
    index of one drive measures it against that drive's own frames, a null far tighter than a query's (on the
    ingestion protocol's one-drive index the default fell 12-14 below the seed at night, TABLE.md)."""
    if not (can_reach(idx.calibration.size, alpha) and can_reach(idx.confidence.size, alpha)):
        return f"its tests have {min(idx.calibration.size, idx.confidence.size)} values and cannot reach {alpha:g}"
    if len(set(idx.places.tolist())) < 2:
        return "it holds one place, and its references' nulls need others"
    return None


def ingest(index: Path, spool_dir: Path, alpha: float = DEFAULT_ALPHA, retention: Retention = Retention(),
           limit: int | None = None, weights_dir: Path | None = None, threads: int | None = None, wait_s: float = 0.0,
           progress: bool = True, seed: Path | None = None, tests: str = DEFAULT_GATE_TESTS,
           frame_tests: str = DEFAULT_GATE_FRAME_TESTS,
           min_sun_elevation: float | None = DEFAULT_MIN_SUN_ELEVATION_DEG,
           check: Check | None = None) -> dict[str, Any]:  # fmt: skip
    """Judge the pending proposals and add the accepted ones, all under ``index``'s writer lock; returns what
    was decided. A run stopped part-way is finished by the next (added frames are found in the index).

    ``seed``: the index whose statistics judge while ``index`` cannot (it does not exist yet, or its tests do
    not reach the gate's level); the first accepted batch then builds ``index``. ``tests``: how the gate takes
    its tests (``GATE_TESTS``); ``frame_tests``: which tests of the frame's look it takes (``GATE_FRAME_TESTS``);
    ``min_sun_elevation``: the daylight test's least sun elevation in degrees (None: not taken); ``check``: the
    publish check a batch must pass before CURRENT points at it (``app.evaluation.check``; None: none)."""
    if check is not None:
        check.validate()
    with writer_lock(index, "ingest", wait_s):
        return _ingest(index, Spool(spool_dir), alpha, retention, limit, weights_dir, threads, progress, seed, tests,
                       frame_tests, min_sun_elevation, check)  # fmt: skip


def _ingest(index: Path, spool: Spool, alpha: float, retention: Retention, limit: int | None,
            weights_dir: Path | None, threads: int | None, progress: bool, seed: Path | None, tests: str,
            frame_tests: str, min_sun_elevation: float | None,
            check: Check | None) -> dict[str, Any]:  # fmt: skip
    if not is_versioned(index) and seed is None:
        raise IngestError(f"{index} is not an index: build one, or give --seed INDEX to start it from the proposals")
    pending = list(spool.pending())[:limit]
    report: dict[str, Any] = {"pending": len(pending), "accepted": 0, "refused": {}, "version": None, "removed": 0}
    if not pending:
        return report
    started = time.perf_counter()
    target = ReferenceIndex(index) if is_versioned(index) else None
    # the index judges its own proposals once it could serve: its tests reach the gate's level and it holds two
    # places (a one-place index's nulls are measured against its own drive, too tight for any newcomer's)
    judge_by = index if target is not None and (seed is None or can_judge_itself(target, alpha, frame_tests)) else seed
    assert judge_by is not None
    eng = Engine.from_index(judge_by, weights_dir, threads)
    report["judged_by"] = str(judge_by)
    # a run stopped after its add and before its verdicts: those proposals are in the index already
    present = {r.name.removeprefix(PREFIX): r for r in target.references if r.name.startswith(PREFIX)} if target else {}
    gate = Gate(eng, alpha, target, tests, frame_tests, min_sun_elevation)
    verdicts: dict[str, dict[str, Any]] = {}
    accepted: list[Proposal] = []
    kept: list[NDArray[np.float32]] = []
    bar = Progress(len(pending), "judging proposals", unit="img", enabled=progress)
    for p in pending:
        if p.image in present:
            verdicts[p.id] = {"status": "accepted", "reason": None, "details": {"found_in_index": True}}
            bar.update(1)
            continue
        data = spool.image_path(p).read_bytes()
        v = gate.judge(p, data, kept)
        if v["status"] == "accepted":
            kept.append(v.pop("thumbnail"))
            accepted.append(p)
        verdicts[p.id] = v
        bar.update(1)
    bar.close()
    version = current_version(index) if target is not None else None
    if accepted:
        if target is not None and check is not None:  # staged, checked, then published or held
            report["check"] = _checked_add(index, target, seed, spool, accepted, check, verdicts, alpha, weights_dir,
                                           threads, progress)  # fmt: skip
        else:
            batch, meta = _batch_folder(spool, accepted)
            if target is not None:
                add_references(index, batch / PREFIX, meta=meta, prefix=PREFIX, progress=progress)
            else:  # the first batch of a new index: built from the frames, with the seed's network and descriptor
                built = eng.index.manifest["build_settings"]
                build_index(batch, index, str(built["segmenter"]), str(built["descriptor"]), meta=meta,
                            weights_dir=weights_dir, threads=threads, input_short_side=built.get("input_short_side"),
                            progress=progress)  # fmt: skip
        version = current_version(index)
    decided = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
    for v in verdicts.values():
        v["decided"] = decided
        if v["status"] == "accepted":
            v["version"] = version
    spool.decide(verdicts)
    report.update(accepted=sum(v["status"] == "accepted" for v in verdicts.values()), version=version)
    for v in verdicts.values():
        if v["status"] == "refused":
            report["refused"][v["reason"]] = report["refused"].get(v["reason"], 0) + 1
    gone = retired(ReferenceIndex(index), spool, retention) if version is not None else []
    if gone:
        remove_references(index, references=gone, progress=progress)
        report["removed"], report["version"] = len(gone), current_version(index)
    if version is not None:
        report["not_ready"] = not_ready(ReferenceIndex(index), alpha)
    report["seconds"] = round(time.perf_counter() - started, 1)
    return report


def _checked_add(index: Path, target: ReferenceIndex, seed: Path | None, spool: Spool, accepted: list[Proposal],
                 check: Check, verdicts: dict[str, dict[str, Any]], alpha: float, weights_dir: Path | None,
                 threads: int | None, progress: bool) -> dict[str, Any]:  # fmt: skip
    """Stage the batch, check it against the version serving now, and publish it, or refuse the references the
    worse-off frames retrieved and stage the rest again (``check.rounds`` times), or hold it. Refusals are written
    into ``verdicts``; returns what the check found."""
    # what serves now: the index once it could serve (``not_ready``), the seed until then
    serving = resolve_index(index) if not_ready(target, alpha) is None else resolve_index(seed) if seed else None
    cache = spool.root / "checks"
    kept, before = list(accepted), None
    rounds: list[dict[str, Any]] = []
    while True:
        batch, meta = _batch_folder(spool, kept)
        number = stage_references(index, batch / PREFIX, meta=meta, prefix=PREFIX, weights_dir=weights_dir,
                                  threads=threads, progress=progress)  # fmt: skip
        staged = version_dir(index, number)
        why = "nothing serves to compare with" if serving is None else not_ready(ReferenceIndex(staged), alpha)
        if serving is None or why is not None:  # it will not serve yet: nothing to check it against
            switch_to(index, number)
            return {"published": number, "skipped": why, "rounds": rounds}
        before = before or check.measure(serving, cache, weights_dir, threads, progress)
        after = check.measure(staged, cache, weights_dir, threads, progress)
        harm = check.harmed(before, after)
        rounds.append({"version": number, "references": len(kept), "before": before.road_iou,
                       "after": after.road_iou, "harmed": sorted(harm)})  # fmt: skip
        if not harm:
            switch_to(index, number)
            return {"published": number, "rounds": rounds}
        names = {PREFIX + p.image: p for p in kept}
        blame = check.blamed(before, after, sorted(harm), set(names))
        for name, why_ref in blame.items():
            verdicts[names[name].id] = refused("batch_harms", {"check": why_ref, "staged_version": number})
        kept = [p for p in kept if PREFIX + p.image not in blame]
        if not blame or not kept or len(rounds) == check.rounds:
            for p in kept:
                verdicts[p.id] = refused("batch_harms", {"held_version": number, "harmed": harm})
            return {"published": None, "held": number, "rounds": rounds}


def _batch_folder(spool: Spool, accepted: Sequence[Proposal]) -> tuple[Path, Path]:
    """The accepted frames as one folder an add reads (hard links to the spool's bytes), and a CSV of their
    places beside it (outside: an add indexes every file of its folder)."""
    batch = spool.root / "batches" / _dt.datetime.now(_dt.UTC).strftime("%Y%m%dT%H%M%S%f")
    (batch / PREFIX).mkdir(parents=True)
    meta = batch.with_name(batch.name + ".csv")
    with meta.open("w", newline="") as f:
        out = csv.writer(f)
        out.writerow(["image", "place", "lat", "lon"])
        for p in accepted:
            src, dst = spool.image_path(p), batch / PREFIX / p.image
            try:
                dst.hardlink_to(src)
            except OSError:
                dst.write_bytes(src.read_bytes())
            place = p.place if p.place is not None else gps_cell(p.lat or 0.0, p.lon or 0.0, 100.0)
            out.writerow([p.image, place, "" if p.lat is None else p.lat, "" if p.lon is None else p.lon])
    return batch, meta


def gps_cell(lat: float, lon: float, cell_m: float) -> str:
    """A square cell of about ``cell_m`` metres holding a GPS position, as a place id."""
    dlat = cell_m / 111_320.0
    dlon = cell_m / (111_320.0 * max(math.cos(math.radians(lat)), 1e-6))
    return f"cell{math.floor(lat / dlat)}_{math.floor(lon / dlon)}"


def retired(idx: ReferenceIndex, spool: Spool, retention: Retention) -> list[str]:
    """The ingested references beyond the retention rule, oldest first out (by their proposals' capture time)."""
    if not (retention.per_place or retention.per_cell):
        return []
    captured: dict[str, tuple[str, Any]] = {}
    for r in idx.references:
        if not r.name.startswith(PREFIX):
            continue
        p = spool.proposal(Path(r.name.removeprefix(PREFIX)).stem)
        captured[r.name] = (p.captured_at if p else "", r)
    gone: set[str] = set()
    groups: list[tuple[int, dict[str, list[str]]]] = []
    if retention.per_place:
        by_place: dict[str, list[str]] = {}
        for name, (_, r) in captured.items():
            by_place.setdefault(r.place, []).append(name)
        groups.append((retention.per_place, by_place))
    if retention.per_cell:
        by_cell: dict[str, list[str]] = {}
        for name, (_, r) in captured.items():
            if r.lat is not None and r.lon is not None:
                by_cell.setdefault(gps_cell(r.lat, r.lon, retention.cell_m), []).append(name)
        groups.append((retention.per_cell, by_cell))
    for keep, grouped in groups:
        for names in grouped.values():
            newest_first = sorted(names, key=lambda n: captured[n][0], reverse=True)
            gone.update(newest_first[keep:])
    return sorted(gone)


# ----------------------------------------------------------------------------- CLI


def main(args: argparse.Namespace) -> int:
    retention = Retention(args.keep_per_place, args.keep_per_cell, args.cell_m)
    check = getattr(args, "check", None)  # the command line's publish check (app.cli builds it)
    while True:
        report = ingest(args.index, args.spool, args.alpha, retention, args.max, args.weights_dir, args.threads,
                        args.wait, seed=args.seed, tests=args.tests, frame_tests=args.frame_tests,
                        min_sun_elevation=args.min_sun_elevation, check=check)  # fmt: skip
        refusals = ", ".join(f"{n} {r}" for r, n in sorted(report["refused"].items())) or "none"
        if report["pending"] or not args.every:
            retired_note = f", {report['removed']} older ingested references retired" if report["removed"] else ""
            print(f"{args.index}: {report['pending']} proposals judged: {report['accepted']} accepted, refused: "
                  f"{refusals}; version {report['version']}{retired_note}")  # fmt: skip
            if (held := report.get("check", {}).get("held")) is not None:
                anyway = f"`simplace index rollback --index {args.index} --to {held}` serves it anyway"
                print(f"{args.index}: the batch harms the publish check and is held as version {held} (not "
                      f"published; {anyway})")  # fmt: skip
            if report.get("not_ready"):
                keep = "the seed" if args.seed else "the index it served before"
                print(f"{args.index} is not ready to serve: {report['not_ready']}; keep the service on {keep}")
            sys.stdout.flush()
        if not args.every:
            return 0
        time.sleep(args.every)
