"""What several probes share: replaying a protocol's query folders, per-frame p-values, pooled road IoU.

The protocols' folders and indexes are the Table I command's (``benchmarks/accuracy/run_table.py --work``).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from app.core import fusion as fu
from app.core.calibrated import DEFAULT_ALPHA
from app.engine import Analysis, Engine
from app.evaluation.cameras import query_frame
from app.evaluation.evaluate import labelled_queries, place_of
from benchmarks.accuracy import prepare

#: Table I's columns: (column, query folder, condition).
COLUMNS = (("real_dusk", "dusk", "none"), ("clean_day", "day", "none"), ("night", "day", "night"),
           ("fog", "day", "fog"), ("snow", "day", "snow"), ("rain", "day", "rain"))  # fmt: skip
CONDITIONS = tuple(c for c, _, _ in COLUMNS)
#: The cells the frame probes replay: column -> (query folder, condition); jpeg as a held-out one.
CELL_SOURCES = {c: (folder, cond) for c, folder, cond in COLUMNS} | {"jpeg": ("day", "jpeg_compression")}


def labelled_frames(
    eng: Engine,
    data: Path,
    folder: str,
    cond: str,
    severity: int = 3,
    l: int = 20,
    limit: int | None = None,
    camera: str = "none",
) -> Iterator[tuple[Analysis, np.ndarray, np.ndarray, np.ndarray]]:
    """Replays a query folder as ``camera`` takes it, under a condition (its first ``limit`` frames, the top ``l``
    retrieved): per frame (analysis, CamVid labels, valid pixels, true road)."""
    seg = eng.segmenter
    table = np.asarray(seg.label_maps["camvid"], dtype=np.int64)
    void = int(table[seg.void_class]) if seg.void_class is not None else -1
    road_label = int(table[seg.road_class])
    for f, lab_path in labelled_queries(data / folder, data / f"{folder}_labels", limit):
        name = f.relative_to(data / folder).as_posix()
        img, truth = query_frame(f, lab_path, name, camera, cond, severity)
        valid = truth != void
        yield eng.analyse(img, 5, l, place=place_of(eng, name)), truth, valid, (truth == road_label) & valid


def road_frames(
    eng: Engine, data: Path, folder: str, cond: str, severity: int = 3
) -> Iterator[tuple[Analysis, np.ndarray, np.ndarray]]:
    """Replays a query folder under a condition: per frame (analysis, valid pixels, true road pixels)."""
    for a, _, valid, t_road in labelled_frames(eng, data, folder, cond, severity):
        yield a, valid, t_road


def engine_for(work: Path, assets: Path, net: str, protocol: str) -> tuple[Engine, Path]:
    """The thumbnail index the Table I command built for a network and protocol, and the protocol's folders."""
    index = prepare.index_dir(work, net, "thumbnail", protocol)
    return Engine.from_index(index, assets / "weights", verify=False), prepare.data_dir(work, protocol)


def p_high(t: NDArray[np.floating], ref: NDArray[np.floating]) -> NDArray[np.float64]:
    """Share of references at least as high (the coverage test's p-value), elementwise."""
    r = np.sort(ref)
    return (1 + r.size - np.searchsorted(r, t, side="left")) / (r.size + 1)


def p_low(t: NDArray[np.floating], ref: NDArray[np.floating]) -> NDArray[np.float64]:
    """Share of references at least as low (a confidence test's p-value), elementwise."""
    r = np.sort(ref)
    return (1 + np.searchsorted(r, t, side="right")) / (r.size + 1)


def pooled(z: dict[str, NDArray], i: NDArray[np.int64]) -> tuple[float, float]:
    """(pooled road IoU, % of frames worse than base by more than 5) when frame f uses grid index i[f]."""
    r = np.arange(len(i))
    inter, union = z["inter"][r, i], z["union"][r, i]
    frame = 100 * inter / np.maximum(union, 1)
    base = 100 * z["inter"][:, 0] / np.maximum(z["union"][:, 0], 1)
    return 100 * inter.sum() / union.sum(), 100 * float(np.mean(frame < base - 5))


class PooledRoad:
    """Pooled road IoU of several answers over a cell's frames (void ignored)."""

    def __init__(self, n: int, road: int) -> None:
        self.inter, self.union, self.road = np.zeros(n), np.zeros(n), road

    def add(
        self, answers: Sequence[NDArray[np.int64]], valid: NDArray[np.bool_], t_road: NDArray[np.bool_]
    ) -> NDArray[np.float64]:
        """Adds one frame's answers; returns that frame's road IoU (%) for each."""
        inter, union = np.zeros(len(answers)), np.zeros(len(answers))
        for j, labels in enumerate(answers):
            p = (labels == self.road) & valid
            inter[j], union[j] = (p & t_road).sum(), (p | t_road).sum()
        self.inter += inter
        self.union += union
        return 100 * inter / np.maximum(union, 1)

    def cells(self) -> str:
        return " | ".join(f"{v:.2f}" for v in 100 * self.inter / np.maximum(self.union, 1))


def step6_acts(ev: dict[str, float]) -> bool:
    """Whether the default's answer came from step 6 (the correction test left it, the confidence test fired)."""
    return (ev.get("correction_p_value", 1.0) >= DEFAULT_ALPHA and ev.get("confidence_p_value") is not None
            and ev.get("prior_weight", 0.0) > 0)  # fmt: skip


def union_columns(
    eng: Engine, a: Analysis, base: NDArray[np.int64]
) -> tuple[NDArray[np.intp], NDArray[np.float32], NDArray[np.float32]]:
    """The road union's flat pixel indices and the query's and template's logits there, (C, n) each."""
    q = a.query_logits
    idx = np.flatnonzero(fu.union_mask(base, eng.template_labels(a, False), eng.targets))
    qm = np.take(q.reshape(q.shape[0], -1), idx, axis=1).astype(np.float32)
    return idx, qm, fu.logit_columns(eng.template(a, False), idx)


def pooled_labels(
    base: NDArray[np.int64],
    idx: NDArray[np.intp],
    qm: NDArray[np.float32],
    sm: NDArray[np.float32],
    w: NDArray[np.floating],
) -> NDArray[np.int64]:
    """The query's labels with ``argmax (1 - w) Q + w S`` at the union's pixels ``idx`` (log-linear pooling)."""
    labels = base.copy()
    labels.reshape(-1)[idx] = fu.argmax_labels((1 - w) * qm + w * sm)
    return labels
