"""One batch of reference images -> the rows the store keeps (run by the local loop and by Ray actors alike)."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from torch.nn import functional as F

from app.core.calibrated import CONFIDENCE_STRIDE, mean_confidence
from app.core.fusion import argmax_labels, coverage
from app.imaging import thumbnail
from app.models.descriptors import Descriptor
from app.models.segmenter import Segmenter
from app.store.writer import BuildPlan


def downsample_logits(logits: NDArray[np.float32], size: tuple[int, int]) -> NDArray[np.float16]:
    """(N, C, H, W) -> (N, C, h, w) float16 by area averaging (linear, so means are preserved)."""
    t = torch.from_numpy(np.ascontiguousarray(logits))
    if tuple(t.shape[2:]) != size:
        t = F.interpolate(t, size=size, mode="area")
    return t.numpy().astype(np.float16)


def process_batch(imgs: list[NDArray[np.uint8]], seg: Segmenter, desc: Descriptor, plan: BuildPlan) -> dict[str, Any]:
    """One batch through the network and the descriptor -> the rows the store keeps."""
    n_classes = len(plan.class_names)
    logits_rows, cov_rows, desc_rows, conf_rows, thumb_rows = [], [], [], [], []
    groups: dict[tuple[int, int], list[int]] = {}
    for i, im in enumerate(imgs):
        groups.setdefault((im.shape[0], im.shape[1]), []).append(i)
    order: list[int] = []
    for idx in groups.values():
        group = [imgs[i] for i in idx]
        out = seg.run(group)
        d = desc.describe_batch(group, out.features if desc.needs_features else None)
        logits_rows.append(downsample_logits(out.logits, plan.store_resolution))
        cov_rows.append(np.stack([coverage(argmax_labels(lg), n_classes) for lg in out.logits]))
        conf_rows.append(np.array([mean_confidence(lg, CONFIDENCE_STRIDE) for lg in out.logits], np.float32))
        desc_rows.append(d)
        if plan.thumbnail_size is not None:
            thumb_rows.append(np.stack([thumbnail(im, plan.thumbnail_size) for im in group]))
        order.extend(idx)
    inv = np.argsort(np.asarray(order))
    rows: dict[str, Any] = {
        "logits": np.concatenate(logits_rows)[inv],
        "coverage": np.concatenate(cov_rows).astype(np.float32)[inv],
        "descriptors": np.concatenate(desc_rows)[inv],
        "confidence": np.concatenate(conf_rows)[inv],
    }
    if plan.thumbnail_size is not None:
        rows["thumbnails"] = np.concatenate(thumb_rows)[inv]
    return rows
