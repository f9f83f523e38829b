"""Test helpers: small real-data folders and a tiny synthetic segmenter that needs no assets."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from app.models.segmenter import Preprocessing, Segmenter

SYN_CLASSES = ("road", "building", "sky", "void")


def link_frames(camvid: Path, out: Path, pattern: str, n: int, split: str = "train", labels: bool = False) -> Path:
    """Symlink (or copy) the first ``n`` frames matching ``pattern`` from a CamVid split into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    for f in sorted((camvid / split).glob(pattern))[:n]:
        src = camvid / (f"{split}annot" if labels else split) / f.name
        dst = out / f.name
        if not dst.exists():
            try:
                dst.symlink_to(src.resolve())
            except OSError:
                shutil.copy(src, dst)
    return out


def synthetic_scene(seed: int, h: int = 48, w: int = 64) -> np.ndarray:
    """A street-like picture: sky on top, buildings in the middle, a grey road trapezoid below."""
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w, 3), np.uint8)
    horizon = int(h * rng.uniform(0.3, 0.5))
    img[:horizon] = (110, 150, 230)
    img[horizon:] = (150, 60, 40)
    half = rng.uniform(0.2, 0.45) * w
    for y in range(horizon, h):
        t = (y - horizon) / max(h - horizon, 1)
        c = w / 2 + rng.normal(0, 1)
        x0, x1 = int(c - t * half * 1.8), int(c + t * half * 1.8)
        img[y, max(0, x0) : max(0, x1)] = (90, 90, 90)
    noise = rng.integers(-8, 9, size=img.shape)
    return np.clip(img.astype(np.int64) + noise, 0, 255).astype(np.uint8)


def write_scenes(folder: Path, n: int, prefix: str, seed0: int = 0, h: int = 48, w: int = 64) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for i in range(n):
        Image.fromarray(synthetic_scene(seed0 + i, h, w)).save(folder / f"{prefix}_{i:04d}.png")
    return folder


def synthetic_segmenter() -> Segmenter:
    """Logits from colour distances to prototype colours: deterministic, fast, no weights."""
    protos = torch.tensor([[90, 90, 90], [150, 60, 40], [110, 150, 230], [0, 0, 0]], dtype=torch.float32)

    def forward(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        rgb = x * 255.0  # the preprocessing below leaves 0..1 values
        d = ((rgb[:, None] - protos[None, :, :, None, None]) ** 2).sum(2).sqrt()  # (N, 4, H, W)
        logits = -d / 20.0
        feats = torch.nn.functional.avg_pool2d(logits, 4)
        return logits, feats

    return Segmenter(
        name="synthetic",
        class_names=SYN_CLASSES,
        road_class=0,
        void_class=3,
        preprocessing=Preprocessing(mean=(0.0, 0.0, 0.0), std=(1.0, 1.0, 1.0), stride=4),
        weights_sha256=None,
        forward_fn=forward,
        label_maps={"synthetic": (0, 1, 2, 3)},
        feature_info="pooled logits",
    )
