"""Test helpers: small real-data folders and a tiny synthetic segmenter that needs no assets."""

from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from app.models.segmenter import Segmenter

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
    return scene_and_truth(seed, h, w)[0]


def scene_and_truth(seed: int, h: int = 48, w: int = 64) -> tuple[np.ndarray, np.ndarray]:
    """``synthetic_scene`` and its true classes as drawn (SYN_CLASSES ids: road 0, building 1, sky 2):
    ground truth that owes nothing to any network."""
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w, 3), np.uint8)
    truth = np.full((h, w), 1, np.uint8)
    horizon = int(h * rng.uniform(0.3, 0.5))
    img[:horizon] = (110, 150, 230)
    truth[:horizon] = 2
    img[horizon:] = (150, 60, 40)
    half = rng.uniform(0.2, 0.45) * w
    for y in range(horizon, h):
        t = (y - horizon) / max(h - horizon, 1)
        c = w / 2 + rng.normal(0, 1)
        x0, x1 = int(c - t * half * 1.8), int(c + t * half * 1.8)
        img[y, max(0, x0) : max(0, x1)] = (90, 90, 90)
        truth[y, max(0, x0) : max(0, x1)] = 0
    noise = rng.integers(-8, 9, size=img.shape)
    return np.clip(img.astype(np.int64) + noise, 0, 255).astype(np.uint8), truth


def write_scenes(folder: Path, n: int, prefix: str, seed0: int = 0, h: int = 48, w: int = 64) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for i in range(n):
        Image.fromarray(synthetic_scene(seed0 + i, h, w)).save(folder / f"{prefix}_{i:04d}.png")
    return folder


class _ColourNet(torch.nn.Module):
    """Logits from distances to prototype colours (road grey, building brick, sky blue, void black)."""

    def __init__(self) -> None:
        super().__init__()
        self.register_buffer(
            "protos",
            torch.tensor([[90, 90, 90], [150, 60, 40], [110, 150, 230], [0, 0, 0]], dtype=torch.float32).view(
                1, 4, 3, 1, 1
            ),
        )

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        rgb = x * 255.0  # the sidecar's preprocessing leaves 0..1 values
        d = ((rgb[:, None] - self.protos) ** 2).sum(2).sqrt()  # (N, 4, H, W)
        logits = -d / 20.0
        return logits, torch.nn.functional.avg_pool2d(logits, 4)


def synthetic_torchscript(folder: Path) -> Path:
    """A bring-your-own TorchScript segmenter with its JSON sidecar: no weights, no assets needed."""
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "colournet.pt"
    if not path.exists():
        torch.jit.script(_ColourNet()).save(str(path))
        sidecar = {
            "name": "colournet",
            "class_names": list(SYN_CLASSES),
            "road_class": 0,
            "void_class": 3,
            "mean": [0, 0, 0],
            "std": [1, 1, 1],
            "channel_order": "RGB",
            "input_scale": 1 / 255,
            "stride": 4,
            "input_size": None,
            # "cityscapes": the classes at Cityscapes' labelIds (road 7, building 11, sky 23, unlabeled 0)
            "label_maps": {"synthetic": [0, 1, 2, 3], "cityscapes": [7, 11, 23, 0]},
            "features": "pooled logits",
        }
        path.with_suffix(".json").write_text(json.dumps(sidecar))
    return path


#: One folder per process for the network of ``synthetic_segmenter()``, removed at exit: the mutation run
#: calls it thousands of times, and a folder each would be left behind in the temporary folder.
_SCRATCH = tempfile.TemporaryDirectory(prefix="colournet-")


def synthetic_segmenter(folder: Path | None = None) -> Segmenter:
    """The synthetic network through the TorchScript path (one scratch folder per process when none is given)."""
    from app.models.registry import load_torchscript

    return load_torchscript(synthetic_torchscript(folder or Path(_SCRATCH.name)))
