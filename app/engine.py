"""One query: segment -> describe -> search -> template -> fuse. Used by the service, the CLI and the evaluation.

The engine holds what is loaded once (segmenter, descriptor, index) and knows nothing of HTTP.
``analyse`` does the expensive, method-independent part once; ``apply`` turns it into any method's
answer, so an evaluation scores every method from one forward pass.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray
from threadpoolctl import threadpool_limits

from app import imaging
from app.core import fusion as fu
from app.core import geometry, kernels, methods, photometry
from app.core.baselines import dataset_average_labels
from app.core.calibrated import (
    CONFIDENCE_STRIDE,
    DEFAULT_ALPHA,
    calibrated_evidence,
    calibrated_fusion,
    can_reach,
    confidence_fails,
    confidence_p_value,
    mean_confidence,
)
from app.core.checks import CoreInputError
from app.core.methods import DEFAULT_EXCLUSION_RADIUS_M, DEFAULT_K, DEFAULT_L, DEFAULT_METHOD, Method
from app.errors import UserError
from app.models.descriptors import Descriptor, get_descriptor
from app.models.device_logits import DeviceLogits
from app.models.registry import ENTRIES, get_segmenter
from app.models.runtime import EAGER, Execution, resolve_device, resolve_priors
from app.models.segmenter import Image, Segmenter
from app.store import reader as store_reader
from app.store.format import Neighbour, StoreError
from app.store.reader import ReferenceIndex


class EngineError(UserError):
    code = "engine_error"


@dataclass
class Analysis:
    """The method-independent work for one query."""

    image_size: tuple[int, int]
    #: (C, H, W): an array, or a ``DeviceLogits`` where the priors' passes run on the network's device
    logits: NDArray[np.float32] | DeviceLogits
    descriptor: NDArray[np.float32]  # (D,)
    neighbours: list[Neighbour]  # top-l, best first
    k: int
    l: int
    timings_ms: dict[str, float] = field(default_factory=dict)
    #: what the neighbours were retrieved by: the whole frame's descriptor, or the reference window's cells
    retrieval: geometry.RetrievalFit = "frame"
    # gt -> the template at the image's size, formed only where the method asks for it
    _templates: dict[bool, fu.ResizedLogits] = field(default_factory=dict)
    _coverages: dict[bool, tuple[NDArray[np.float64], NDArray[np.float64]]] = field(default_factory=dict)
    _labels: dict[str, NDArray[np.int64]] = field(default_factory=dict)  # argmaxes, computed once per query
    _query_coverage: NDArray[np.float64] | None = None
    _query_confidence: float | None = None
    _coverage_tests: dict[bool, tuple[float, float]] = field(default_factory=dict)  # gt -> (p, beta)
    _domain: ReferenceDomain | None = None
    #: the frame itself, for a method that tests its picture (rule ``look``); not copied
    image: Image | None = field(default=None, repr=False)
    _look_p: float | None = None

    @property
    def query_logits(self) -> NDArray[np.float32]:
        """The (C, H, W) logits as an array on the host (copied once from a device where they are kept there)."""
        if isinstance(self.logits, DeviceLogits):
            self.logits = self.logits.dense()
        return self.logits

    def use_template(self, template: fu.ResizedLogits, gt: bool = False) -> None:
        """Answer this query with another template (an ablation's): every method then fuses with it."""
        self._templates[gt] = template
        self._labels.pop("gt-template" if gt else "template", None)

    @property
    def top_k(self) -> list[Neighbour]:
        return self.neighbours[: self.k]

    def spent(self, stage: str, since: float) -> None:
        """Add the time since ``since`` (a ``perf_counter`` reading) to ``stage``."""
        self.timings_ms[stage] = self.timings_ms.get(stage, 0.0) + (time.perf_counter() - since) * 1e3


@dataclass
class MethodResult:
    """One method's answer for one query (arrays at the image's size)."""

    method: str
    labels: NDArray[np.int64]
    road_mask: NDArray[np.bool_]
    omega: NDArray[np.float64] | None = None
    gain: NDArray[np.float64] | None = None
    coverage_query: NDArray[np.float64] | None = None
    coverage_k: NDArray[np.float64] | None = None
    coverage_l: NDArray[np.float64] | None = None
    template_road: NDArray[np.bool_] | None = None
    extra: dict[str, Any] = field(default_factory=dict)
    # A template road the answer itself does not need (a normal query's, for its picture): formed on
    # first use by ``template_road_mask``, so that it costs the answer nothing.
    template_road_later: Callable[[], NDArray[np.bool_]] | None = field(default=None, repr=False)
    # The calibrated methods' prior weight per pixel (for pictures), formed on first use.
    weight_map_later: Callable[[], NDArray[np.float32]] | None = field(default=None, repr=False)

    def template_road_mask(self) -> NDArray[np.bool_] | None:
        """The template's road (for pictures), or None where the method used no template."""
        if self.template_road is None and self.template_road_later is not None:
            self.template_road, self.template_road_later = self.template_road_later(), None
        return self.template_road

    def prior_weight_map(self) -> NDArray[np.float32] | None:
        """(H, W) the template's weight at each pixel, in [0, 1]; None for the methods without one."""
        return None if self.weight_map_later is None else self.weight_map_later()


@dataclass(frozen=True)
class ReferenceDomain:
    """Whether the tests' null statistics speak for a query: the evidence drawn from them holds only then.

    The calibrated methods' coverage and correction tests compare the query with statistics measured on
    the references (or, after ``simplace index calibrate``, on the deployment camera's own frames). A frame
    of another camera geometry has other class proportions (less sky, more road in a wide frame) without
    being a failed segmentation, so for it only the network's own evidence (the confidence test) may
    move the answer.
    """

    same: bool
    query_aspect: float  # width / height
    reference_aspect: float  # of the frames the statistics were measured on
    calibration: str  # "references" or the camera calibration's name
    retrieval: geometry.RetrievalFit = "frame"  # what the neighbours were found by (``Analysis.retrieval``)

    @property
    def reasons(self) -> list[str]:
        if self.same:
            return []
        return [f"the query's aspect {self.query_aspect:.3g} is not that of the frames the tests were calibrated "
                f"on ({self.calibration}: {self.reference_aspect:.3g})"]  # fmt: skip

    def to_dict(self) -> dict[str, Any]:
        return {
            "same": self.same,
            "evidence": "references and network" if self.same else "network only",
            "query_aspect": round(self.query_aspect, 4),
            "reference_aspect": round(self.reference_aspect, 4),
            "calibration": self.calibration,
            "retrieval": self.retrieval,
            "reasons": self.reasons,
        }


@dataclass(frozen=True)
class ReferenceNeighbours:
    """An indexed reference's neighbours from other places, with the statistics a query would get."""

    neighbours: list[Neighbour]  # top-l, best first
    coverage_query: NDArray[np.float64]
    coverage_k: NDArray[np.floating]
    coverage_l: NDArray[np.floating]
    omega: NDArray[np.float64]


class Engine:
    """Answers queries against one index with one segmenter and one descriptor."""

    def __init__(
        self,
        index: ReferenceIndex,
        segmenter: Segmenter,
        descriptor: Descriptor,
        exclusion_radius_m: float = DEFAULT_EXCLUSION_RADIUS_M,
        alpha: float = DEFAULT_ALPHA,
        confidence_test: bool = True,
        reference_fit: geometry.Fit = geometry.DEFAULT_FIT,
        priors: Literal["numpy", "torch"] = "numpy",
        retrieval_fit: geometry.RetrievalFit = geometry.DEFAULT_RETRIEVAL_FIT,
    ) -> None:
        m = index.manifest
        if list(segmenter.class_names) != index.class_names:
            raise EngineError(
                f"segmenter {segmenter.name} has classes {segmenter.class_names}, the index has "
                f"{index.class_names}: use the segmenter the index was built with"
            )
        want_sha = m.get("segmenter", {}).get("weights_sha256")
        if want_sha and segmenter.weights_sha256 and want_sha != segmenter.weights_sha256:
            raise EngineError(
                f"segmenter weights {segmenter.weights_sha256[:12]} differ from the index's "
                f"{want_sha[:12]}: rebuild the index or load the same weights"
            )
        if descriptor.dim != m["counts"]["descriptor_dim"]:
            raise EngineError(
                f"descriptor {descriptor.name} has {descriptor.dim} dims, the index {m['counts']['descriptor_dim']}"
            )
        self.index = index
        self.segmenter = segmenter
        self.descriptor = descriptor
        self.exclusion_radius_m = exclusion_radius_m
        self.alpha = alpha
        self.confidence_test = confidence_test
        if reference_fit not in geometry.FITS:
            raise EngineError(f"reference fit must be one of {', '.join(geometry.FITS)}, got {reference_fit!r}")
        self.reference_fit: geometry.Fit = reference_fit
        if retrieval_fit not in geometry.RETRIEVAL_FITS:
            raise EngineError(
                f"retrieval fit must be one of {', '.join(geometry.RETRIEVAL_FITS)}, got {retrieval_fit!r}"
            )
        if retrieval_fit == "window" and len(index) > store_reader.WINDOW_SEARCH_MAX:
            raise EngineError(
                f"retrieval fit 'window' searches exactly, for at most {store_reader.WINDOW_SEARCH_MAX} references; "
                f"the index holds {len(index)}: use retrieval fit 'frame'"
            )
        self.retrieval_fit: geometry.RetrievalFit = retrieval_fit
        if priors not in ("numpy", "torch"):
            raise EngineError(f"priors backend must be numpy or torch, got {priors!r}")
        #: where the passes over every pixel of the query run (``app.execution.PriorsBackend``)
        self.priors: Literal["numpy", "torch"] = priors
        self.road = index.road_class
        self.targets = index.fusion_classes  # road first; the road mask is always the road class's
        self.n_classes = len(index.class_names)
        # the picture test (rule ``look``): its null per query size, and which statistics it reads
        self._look_nulls: dict[tuple[int, int], tuple[tuple[int, int], photometry.PhotometryNull]] = {}
        self._structure = [photometry.STATISTICS.index(s) for s in photometry.STRUCTURE]
        kernels.warm_up()  # compile the fusion's loops (or load them from the cache) before the first query

    @classmethod
    def from_index(
        cls,
        path: Path | str,
        weights_dir: Path | str | None = None,
        threads: int | None = None,
        verify: bool = True,
        exclusion_radius_m: float = DEFAULT_EXCLUSION_RADIUS_M,
        alpha: float = DEFAULT_ALPHA,
        search_effort: int | None = None,
        confidence_test: bool = True,
        reference_fit: geometry.Fit = geometry.DEFAULT_FIT,
        execution: Execution = EAGER,
        retrieval_fit: geometry.RetrievalFit = geometry.DEFAULT_RETRIEVAL_FIT,
    ) -> Engine:
        """Open an index and load the segmenter and descriptor it was built with.

        ``search_effort``: HNSW efSearch / IVF nprobe for an approximate index (None: as it was built).
        ``execution``: the network's device, precision and runtime (eager PyTorch on the CPU by default).
        """
        index = ReferenceIndex(path, verify=verify, search_effort=search_effort)
        settings = index.manifest.get("build_settings", {})
        seg_src = str(settings.get("segmenter") or index.manifest["segmenter"]["name"])
        if seg_src not in ENTRIES and not Path(seg_src).is_file():
            raise EngineError(
                f"the index was built with segmenter {seg_src!r}, which is neither a registry name nor an existing file"
            )
        # queries run at the working scale the references were built at
        seg = get_segmenter(seg_src, weights_dir, threads, settings.get("input_short_side"), execution)
        desc = get_descriptor(str(settings.get("descriptor") or index.manifest["descriptor"]["name"]), seg)
        priors = resolve_priors(execution.priors, resolve_device(execution.device))
        engine = cls(index, seg, desc, exclusion_radius_m, alpha, confidence_test, reference_fit, priors, retrieval_fit)
        # One computation = this many threads, for the network (get_segmenter) and every BLAS alike. Set once
        # the engine is built: compiling the fusion's kernels loads SciPy's BLAS (numba's) on the way.
        if threads:
            threadpool_limits(threads, user_api="blas")
        return engine

    def expected_sizes(self) -> list[tuple[int, int]]:
        """The frame sizes queries are expected at: the references' and a calibrated camera's."""
        sizes = []
        ref = self.index.manifest.get("reference_size")
        if ref:
            sizes.append((int(ref[0]), int(ref[1])))
        cam = self.index.camera_calibration
        if cam and cam.get("image_size"):
            sizes.append((int(cam["image_size"][0]), int(cam["image_size"][1])))
        return list(dict.fromkeys(sizes))

    def prepare(self) -> None:
        """Ready the network's runtime for the expected frame sizes (an export each, the first time)."""
        for h, w in self.expected_sizes():
            self.segmenter.prepare(h, w)

    # ------------------------------------------------------------------ the expensive part
    def analyse(
        self,
        image: Image,
        k: int = DEFAULT_K,
        l: int = DEFAULT_L,
        place: str | None = None,
        gps: tuple[float, float] | None = None,
        exclude_ids: Sequence[int] = (),
    ) -> Analysis:
        """Forward pass, descriptor (from the same pass where it allows), and the top-l search."""
        if not 1 <= k < l:
            raise EngineError(f"need 1 <= k < l, got k={k}, l={l}")
        if l > len(self.index):
            raise EngineError(f"l={l} exceeds the {len(self.index)} references in the index")
        t: dict[str, float] = {}
        t0 = time.perf_counter()
        logits: NDArray[np.float32] | DeviceLogits
        if self.priors == "torch":  # the logits stay on the network's device
            on_device, features = self.segmenter.run_on_device([image])
            logits = DeviceLogits(on_device[0])
            logits.wait()  # the forward's time is the forward's, not the first pass's that waits for it
        else:
            out = self.segmenter.run([image])
            logits, features = out.logits[0], out.features
        t1 = time.perf_counter()
        h, w = image.shape[:2]
        desc, dims = self._describe(image, (h, w), features if self.descriptor.needs_features else None)
        t2 = time.perf_counter()
        try:
            neigh = self.index.search(
                desc,
                l,
                exclude_place=place,
                exclude_gps=gps,
                radius_m=self.exclusion_radius_m,
                exclude_ids=exclude_ids,
                dims=dims,
            )
        except StoreError as e:
            raise EngineError(str(e)) from e
        t3 = time.perf_counter()
        t.update(forward=(t1 - t0) * 1e3, descriptor=(t2 - t1) * 1e3, search=(t3 - t2) * 1e3)
        return Analysis((h, w), logits, desc, neigh, k, l, t, retrieval="frame" if dims is None else "window",
                        image=image)  # fmt: skip

    def _describe(
        self, image: Image, size: tuple[int, int], features: Any
    ) -> tuple[NDArray[np.float32], NDArray[np.bool_] | None]:
        """The query's descriptor, and the values retrieval compares (None: all): through the reference
        window where the retrieval fit asks for it and the query sees a window (``geometry``)."""
        window = self.window_for(size) if self.retrieval_fit == "window" else None
        if window is not None:
            grid = self.index.manifest["store_resolution"]
            part = self.descriptor.describe_window(
                image, geometry.window_fractions(window, (int(grid[0]), int(grid[1]))), features
            )
            if part is not None:
                return part
        return self.descriptor.describe_batch([image], features)[0], None

    def reference_domain(self, a: Analysis) -> ReferenceDomain:
        """Whether the query sees the references through the same window as the frames the tests were
        calibrated on (``geometry`` module): the references themselves, or a camera calibration's frames."""
        if a._domain is None:
            cam = self.index.camera_calibration
            q_aspect = a.image_size[1] / a.image_size[0]
            home_aspect, name = self.index.reference_aspect, "references"
            if cam is not None:
                home_aspect, name = int(cam["image_size"][1]) / int(cam["image_size"][0]), str(cam["name"])
            a._domain = ReferenceDomain(self.tests_speak_for(a.image_size), q_aspect, home_aspect, name, a.retrieval)
        return a._domain

    def tests_speak_for(self, size: tuple[int, int]) -> bool:
        """Whether the tests' null statistics speak for a frame of ``size`` (H, W): it sees the references through
        the window the frames they were measured on saw them (the references' own, or a camera calibration's)."""
        h, w = self.index.manifest["store_resolution"]
        grid, ref_aspect, cam = (int(h), int(w)), self.index.reference_aspect, self.index.camera_calibration
        if cam is None:
            return geometry.same_geometry(grid, ref_aspect, size)
        home = (int(cam["image_size"][0]), int(cam["image_size"][1]))
        return geometry.aspect_window(grid, ref_aspect, size) == geometry.aspect_window(grid, ref_aspect, home)

    def reference_window(self, a: Analysis) -> tuple[slice, slice] | None:
        """The part of the stored grid laid onto this query (``geometry``), or None where it is all of it."""
        return self.window_for(a.image_size)

    def window_for(self, size: tuple[int, int]) -> tuple[slice, slice] | None:
        """The part of the stored grid laid onto a query of ``size`` (H, W), or None where it is all of it."""
        if self.reference_fit != "crop":
            return None
        h, w = self.index.manifest["store_resolution"]
        return geometry.partial_window((int(h), int(w)), self.index.reference_aspect, size)

    def _small_template(self, a: Analysis, gt: bool) -> NDArray[np.float32]:
        """The top-k's mean stored logits, laid onto the query's aspect by the engine's reference fit."""
        small = fu.template_mean(self.index.stored_logits([n.id for n in a.top_k], gt=gt, float32=True))
        fitted = geometry.fit_reference(small, self.index.reference_aspect, a.image_size, self.reference_fit)
        return np.ascontiguousarray(fitted, dtype=np.float32)

    def template(self, a: Analysis, gt: bool = False) -> fu.ResizedLogits:
        """The mean logits of the query's top-k, at the image's size (formed once per query)."""
        if gt not in a._templates:
            t0 = time.perf_counter()
            a._templates[gt] = fu.ResizedLogits(self._small_template(a, gt), a.image_size)
            a.spent("template", t0)
        return a._templates[gt]

    def query_labels(self, a: Analysis) -> NDArray[np.int64]:
        """(H, W) the network's own labels (computed once per query)."""
        if "query" not in a._labels:
            q = a.logits
            a._labels["query"] = q.labels() if isinstance(q, DeviceLogits) else fu.argmax_labels(q)
        return a._labels["query"]

    def template_labels(self, a: Analysis, gt: bool = False) -> NDArray[np.int64]:
        """(H, W) the template's labels (computed once per query)."""
        key = "gt-template" if gt else "template"
        if key not in a._labels:
            a._labels[key] = self.template(a, gt).labels()
        return a._labels[key]

    def query_coverage(self, a: Analysis) -> NDArray[np.float64]:
        """(C,) class coverage of the query's own labels (computed once per query)."""
        if a._query_coverage is None:
            q = a.logits
            a._query_coverage = (
                q.coverage() if isinstance(q, DeviceLogits) else fu.coverage(self.query_labels(a), self.n_classes)
            )
        return a._query_coverage

    def query_confidence(self, a: Analysis) -> float:
        """The query's mean max-softmax, as the references' were measured (computed once per query)."""
        if a._query_confidence is None:
            q = a.logits
            if isinstance(q, DeviceLogits):
                a._query_confidence = q.confidence(CONFIDENCE_STRIDE)
            else:
                a._query_confidence = mean_confidence(q, CONFIDENCE_STRIDE)
        return a._query_confidence

    def coverage_test(self, a: Analysis, gt: bool = False) -> tuple[float, float]:
        """(p, beta) of the query's coverage against its top-l neighbours' (computed once per query)."""
        if gt not in a._coverage_tests:
            a._coverage_tests[gt] = calibrated_evidence(
                self.query_coverage(a), self.neighbour_coverages(a, gt)[1], self.index.calibration, self.alpha
            )
        return a._coverage_tests[gt]

    def look_p_value(self, a: Analysis) -> float:
        """The query's picture-structure test (rule ``look``, NOTES.md section 19): its four MSCN statistics against
        the references' thumbnails' (a camera calibration's frames where it keeps them and speaks for the query),
        through the query's window, by the gate's conformal Mahalanobis test."""
        if a._look_p is None:
            if a.image is None:
                raise EngineError("this analysis keeps no image, which the picture test needs")
            shape, null = self._look_null(a.image_size)
            stats = photometry.frame_statistics(imaging.thumbnail(np.asarray(a.image), shape))
            a._look_p = null.p_value(stats[self._structure])
        return a._look_p

    def _look_null(self, size: tuple[int, int]) -> tuple[tuple[int, int], photometry.PhotometryNull]:
        if size not in self._look_nulls:
            shape, parts, _ = self.null_thumbnails(size)
            ref = np.stack([photometry.frame_statistics(p)[self._structure] for p in parts])
            self._look_nulls[size] = (shape, photometry.fit_null(ref))
        return self._look_nulls[size]

    def null_thumbnails(self, size: tuple[int, int]) -> tuple[tuple[int, int], list[NDArray[np.uint8]], str]:
        """The pictures a frame of ``size`` (H, W) is compared with by a test of its picture (the ingestion gate's,
        rule ``look``): a camera calibration's frames where it keeps their thumbnails and speaks for the frame (the
        camera's own resolution and optics), else the references' thumbnails through the frame's window. Returns
        the thumbnail shape to reduce the frame to, the thumbnails, and what they are ("camera frames",
        "references")."""
        own = self.index.camera_thumbnails()
        if own is not None and self.tests_speak_for(size):
            return (int(own.shape[1]), int(own.shape[2])), list(own), "camera frames"
        thumbs = self.index.thumbnails
        if thumbs is None:
            raise EngineError("this index keeps no thumbnails (built with --no-thumbnails), which a test of the "
                              "frame's picture needs")  # fmt: skip
        grid = (int(thumbs.shape[1]), int(thumbs.shape[2]))
        rows, cols = geometry.aspect_window(grid, self.index.reference_aspect, size)
        parts = [np.asarray(t[rows, cols]) for t in thumbs]
        return (rows.stop - rows.start, cols.stop - cols.start), parts, "references"

    def _tests_confidence(self, m: Method, a: Analysis) -> bool:
        """Whether the confidence test may run: the least-weight methods, on a query their trigger leaves.

        The correction test needs the template, so for those methods the fusion decides (the confidence
        costs 0.25 ms); the coverage trigger is known here already.
        """
        if not (self.confidence_test and m.tests_confidence):
            return False
        if not self._coverage_evidence(m, a):  # no coverage trigger: the confidence test decides alone
            return True
        return m.triggers_on_correction or self.coverage_test(a, m.uses_gt)[1] == 0.0

    def _coverage_evidence(self, m: Method, a: Analysis) -> bool:
        """Whether the references' coverage statistics may trigger the prior for this query (``ReferenceDomain``)."""
        return not m.checks_domain or self.reference_domain(a).same

    def neighbour_coverages(self, a: Analysis, gt: bool = False) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(C_k, C_l): the mean class coverage of the top-k and of the top-l (computed once per query)."""
        if gt not in a._coverages:
            ids = [n.id for n in a.neighbours]
            window = self.reference_window(a)
            if window is not None:  # another aspect: the references' proportions inside the query's window
                cov = geometry.window_coverages(self.index.stored_logits(ids, gt=gt), window, self.n_classes)
            elif gt:
                rows = self.index.stored_logits(ids, gt=True)
                cov = np.stack([fu.coverage(fu.argmax_labels(r), self.n_classes) for r in rows])
            else:
                cov = self.index.coverage[ids].astype(np.float64)
            a._coverages[gt] = (cov[: a.k].mean(0), cov.mean(0))
        return a._coverages[gt]

    # ------------------------------------------------------------------ methods
    def method(self, method: Method | str) -> Method:
        """The method value for a name (any registered one) or the value itself."""
        if isinstance(method, Method):
            return method
        try:
            return methods.get(method)
        except CoreInputError as e:
            raise EngineError(str(e)) from e

    def apply(self, a: Analysis, method: Method | str = DEFAULT_METHOD) -> MethodResult:
        """One method's answer for an analysed query, dispatched on the method's parts."""
        m = self.method(method)
        if m.prior == "none":
            lab = self.query_labels(a)
            return MethodResult(m.name, lab, lab == self.road)
        if m.prior == "dataset":
            lab = dataset_average_labels(self.index.mean_logits, a.image_size)
            return MethodResult(m.name, lab, lab == self.road)
        gt = m.uses_gt
        if gt and self.index.gt_logits is None:
            raise EngineError(f"method {m.name} needs an index built with --labels and --gt-priors")
        ck, cl = self.neighbour_coverages(a, gt)
        if m.fusion == "calibrated" and not m.triggers_on_correction:
            quick = self._unchanged_if_normal(a, m, ck, cl)
            if quick is not None:
                return quick
        s = self.template(a, gt)
        if m.fusion == "none":
            lab = self.template_labels(a, gt)
            return MethodResult(
                m.name, lab, lab == self.road, coverage_k=ck, coverage_l=cl, template_road=lab == self.road
            )
        t0 = time.perf_counter()
        if m.fusion == "calibrated":
            conf_test = self._tests_confidence(m, a)
            r = calibrated_fusion(
                a.logits,  # read at the pixels the fusion may change only
                s,
                ck,
                cl,
                self.targets,
                self.index.calibration,
                self.alpha,
                self.index.sigma_ref,
                m.pooling,
                query_labels=self.query_labels(a),
                template_labels=self.template_labels(a, gt),
                query_coverage=self.query_coverage(a),
                with_logits=False,
                rule=m.rule,
                # the query's confidence is measured only where its trigger may leave it (step 6)
                reference_confidences=self.index.confidence if conf_test else None,
                query_confidence=self.query_confidence(a) if conf_test else None,
                reference_corrections=self.index.corrections if m.triggers_on_correction else None,
                coverage_evidence=self._coverage_evidence(m, a),
                look_p_value=self.look_p_value(a) if m.rule == "look" else None,
            )
        else:
            r = fu.similar_place_fusion(a.query_logits, s, ck, cl, self.targets, sigma_fallback=self.index.sigma_ref,
                                        variant=m.paper_form)  # fmt: skip
        a.spent("fusion", t0)
        return MethodResult(
            m.name,
            r.labels,
            r.road_mask,
            omega=r.omega,
            gain=r.gain,
            coverage_query=r.coverage_query,
            coverage_k=ck,
            coverage_l=cl,
            template_road=self.template_labels(a, gt) == self.road,
            extra=_evidence(r.p_value, r.prior_weight, r.confidence_p_value, r.correction_p_value),
            weight_map_later=None if r.prior_weight is None else _weight_map(r),
        )

    def _unchanged_if_normal(self, a: Analysis, m: Method, ck: NDArray[np.float64],
                             cl: NDArray[np.float64]) -> MethodResult | None:  # fmt: skip
        """The calibrated methods leave a normal-looking query as it is: answer without building the template."""
        t0 = time.perf_counter()
        gt = m.uses_gt
        a_q = self.query_labels(a)
        cov_q = self.query_coverage(a)
        p, beta = self.coverage_test(a, gt)
        p_conf = None
        if self._tests_confidence(m, a):
            p_conf = confidence_p_value(self.query_confidence(a), self.index.confidence)
        triggered = beta > 0 and self._coverage_evidence(m, a)
        looks = m.rule == "look" and self.look_p_value(a) < self.alpha
        if triggered or looks or (p_conf is not None and confidence_fails(p_conf, self.index.confidence.size)):
            a.spent("fusion", t0)  # the tests are part of the fusion that follows
            return None
        ones = np.ones(self.n_classes)
        omega, _ = fu.omega_and_gain(cov_q, ck, cl, ones, ones, a_q.size)  # the paper's omega, for reporting
        a.spent("fusion", t0)
        return MethodResult(m.name, a_q, a_q == self.road, omega=omega, gain=np.zeros(self.n_classes),
                            coverage_query=cov_q, coverage_k=ck, coverage_l=cl,
                            template_road_later=lambda: self._coarse_template_road(a, gt),
                            weight_map_later=lambda: np.zeros(a_q.shape, np.float32),
                            extra=_evidence(p, beta, p_conf))  # fmt: skip

    def _coarse_template_road(self, a: Analysis, gt: bool) -> NDArray[np.bool_]:
        """The template's road at the stored resolution, enlarged (for pictures; the fusion never uses it)."""
        lab = fu.argmax_labels(self._small_template(a, gt))
        h, w = a.image_size
        yi = np.minimum((np.arange(h) * lab.shape[0]) // h, lab.shape[0] - 1)
        xi = np.minimum((np.arange(w) * lab.shape[1]) // w, lab.shape[1] - 1)
        return np.asarray(lab[yi][:, xi] == self.road)

    def reference_neighbours(self, reference_id: int, k: int, l: int) -> ReferenceNeighbours:
        """An indexed reference as a query: its top-l from other places, and the coverages and omega it
        would get (what /neighbours shows for a reference)."""
        if not 0 <= reference_id < len(self.index):
            raise EngineError(f"no reference {reference_id}; ids run 0..{len(self.index) - 1}")
        if not 1 <= k < l:
            raise EngineError(f"need 1 <= k < l, got k={k}, l={l}")
        ref = self.index.references[reference_id]
        try:
            ns = self.index.search(self.index.descriptors[reference_id], l, exclude_place=ref.place)
        except StoreError as e:
            raise EngineError(str(e)) from e
        cov = self.index.coverage
        ck = cov[[n.id for n in ns[:k]]].mean(0)
        cl = cov[[n.id for n in ns]].mean(0)
        cq = cov[reference_id].astype(np.float64)
        h, w = self.index.manifest["store_resolution"]
        ones = np.ones(len(cq))
        omega, _ = fu.omega_and_gain(cq, ck, cl, ones, ones, h * w)
        return ReferenceNeighbours(ns, cq, ck, cl, omega)

    def query(
        self,
        image: Image,
        method: Method | str = DEFAULT_METHOD,
        k: int = DEFAULT_K,
        l: int = DEFAULT_L,
        place: str | None = None,
        gps: tuple[float, float] | None = None,
    ) -> tuple[Analysis, MethodResult]:
        a = self.analyse(image, k, l, place, gps)
        return a, self.apply(a, method)

    def null_sizes(self) -> dict[str, int]:
        """How many calibration values each of the default's tests compares a query with."""
        idx = self.index
        return {"coverage": int(idx.calibration.size), "correction": int(idx.corrections.size),
                "confidence": int(idx.confidence.size)}  # fmt: skip

    @property
    def tests_can_fire(self) -> bool:
        """Whether every test can reach ``alpha`` with the values it has: with fewer than 20 at 0.05 none can,
        and the default then answers every query with the network's own labels."""
        return all(can_reach(n, self.alpha) for n in self.null_sizes().values())

    def identity(self) -> dict[str, Any]:
        return {
            "segmenter": self.segmenter.describe(),
            "descriptor": self.descriptor.info(),
            "index": self.index.identity,
        }


def _evidence(
    p: float | None, weight: float | None, p_conf: float | None, p_corr: float | None = None
) -> dict[str, float]:
    """The calibrated methods' evidence for a response (empty for the other methods)."""
    if p is None or weight is None:
        return {}
    out = {"p_value": p, "prior_weight": weight}
    if p_corr is not None:
        out["correction_p_value"] = p_corr
    if p_conf is not None:
        out["confidence_p_value"] = p_conf
    return out


def _weight_map(r: fu.FusionResult) -> Callable[[], NDArray[np.float32]]:
    """The prior's weight per pixel of a calibrated fusion: as fused after the confidence test, else beta."""
    if r.pixel_weights is not None:
        weights = r.pixel_weights
        return lambda: weights
    union, beta = r.union, np.float32(r.prior_weight or 0.0)
    return lambda: np.where(union, beta, np.float32(0.0))
