"""Place descriptors: image -> (D,) float32, L2-normalised, so cosine similarity is an inner product.

Layout-aware descriptors suit this method (the paper's HybridNet conv6 beat viewpoint-invariant
NetVLAD): similar places should have road, buildings and sky in similar parts of the frame.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from PIL import Image as PILImage
from torch import Tensor
from torch.nn import functional as F

from app.core.geometry import Window, query_part, whole_cells
from app.models.segmenter import Image, ModelError, Segmenter, check_image, load_sidecar, sidecar_preprocessing

DESCRIPTOR_NAMES = ("thumbnail", "encoder-grid")
#: Thumbnail descriptor: grayscale size (H, W) and the side of its normalised patches.
THUMBNAIL_SIZE = (48, 64)
THUMBNAIL_PATCH = 8
#: Encoder-grid descriptor: the spatial grid (rows, columns) features are pooled to.
ENCODER_GRID = (3, 4)


def l2_normalise(x: NDArray[np.floating]) -> NDArray[np.float32]:
    """Rows to unit length (a zero row stays zero)."""
    v = np.asarray(x, dtype=np.float32)
    n = np.linalg.norm(v, axis=1, keepdims=True)
    return np.ascontiguousarray(v / np.maximum(n, 1e-12), dtype=np.float32)


class Descriptor(ABC):
    """A place descriptor.

    ``needs_features``: it is computed from the segmenter's encoder features of the same forward
    pass (so the engine passes them in), rather than from the image.
    """

    name: str
    dim: int
    needs_features: bool = False

    @abstractmethod
    def describe_batch(self, images: Sequence[Image], features: Tensor | None = None) -> NDArray[np.float32]:
        """(N, D) float32, each row L2-normalised."""

    def describe(self, image: Image, features: Tensor | None = None) -> NDArray[np.float32]:
        """(D,) float32, unit norm."""
        return self.describe_batch([image], features)[0]

    def describe_window(
        self, image: Image, window: Window, features: Tensor | None = None
    ) -> tuple[NDArray[np.float32], NDArray[np.bool_]] | None:
        """The query described as the references' part ``window`` of their frame would be, on the cells of
        the stored layout that the window holds whole: ((D,) values, zero elsewhere; (D,) mask of those
        cells' values). None where the descriptor has no layout to window, or no cell lies wholly inside.

        A query of another camera geometry (a wide band) sees only a window of a reference's scene; its
        whole-frame descriptor squeezes the band onto a layout of whole frames, so that retrieval would
        compare a band's horizon with a frame's road.
        """
        return None

    def info(self) -> dict[str, Any]:
        return {"name": self.name, "dim": self.dim}


class ThumbnailDescriptor(Descriptor):
    """Patch-normalised grayscale thumbnail in the style of SeqSLAM (weight-free).

    Each ``patch x patch`` block is shifted to zero mean and scaled to unit spread, which removes
    global and local illumination changes and keeps the scene's layout.
    """

    def __init__(self, size: tuple[int, int] = THUMBNAIL_SIZE, patch: int = THUMBNAIL_PATCH) -> None:
        if size[0] % patch or size[1] % patch:
            raise ModelError(f"thumbnail size {size} must be a multiple of the patch size {patch}")
        self.size = size
        self.patch = patch
        self.name = "thumbnail"
        self.dim = size[0] * size[1]

    def _one(self, image: Image) -> NDArray[np.float32]:
        arr = check_image(image)
        h, w = self.size
        gray = PILImage.fromarray(arr).convert("L").resize((w, h), PILImage.Resampling.BOX)
        return self._normalised(np.asarray(gray, dtype=np.float32)).reshape(-1)

    def _normalised(self, g: NDArray[np.float32]) -> NDArray[np.float32]:
        """(h, w) grey levels -> each patch shifted to zero mean and scaled to unit spread."""
        p, (h, w) = self.patch, g.shape
        blocks = g.reshape(h // p, p, w // p, p)
        mean = blocks.mean(axis=(1, 3), keepdims=True)
        std = blocks.std(axis=(1, 3), keepdims=True)
        return ((blocks - mean) / (std + 1.0)).reshape(h, w)  # +1 grey level: flat patches stay ~0

    def describe_window(
        self, image: Image, window: Window, features: Tensor | None = None
    ) -> tuple[NDArray[np.float32], NDArray[np.bool_]] | None:
        h, w = self.size
        p = self.patch
        cells = whole_cells(window, (h // p, w // p))
        if cells is None:
            return None
        rows, cols = cells
        arr = check_image(image)
        top, bottom, left, right = query_part(window, cells, (h // p, w // p))
        box = (left * arr.shape[1], top * arr.shape[0], right * arr.shape[1], bottom * arr.shape[0])
        size = ((cols.stop - cols.start) * p, (rows.stop - rows.start) * p)
        gray = PILImage.fromarray(arr).convert("L").resize(size, PILImage.Resampling.BOX, box=box)
        out = np.zeros((h, w), np.float32)
        mask = np.zeros((h, w), bool)
        part = (slice(rows.start * p, rows.stop * p), slice(cols.start * p, cols.stop * p))
        out[part] = self._normalised(np.asarray(gray, dtype=np.float32))
        mask[part] = True
        return l2_normalise(out.reshape(1, -1))[0], mask.reshape(-1)

    def describe_batch(self, images: Sequence[Image], features: Tensor | None = None) -> NDArray[np.float32]:
        if not images:
            raise ModelError("describe_batch() needs at least one image")
        return l2_normalise(np.stack([self._one(im) for im in images]))

    def info(self) -> dict[str, Any]:
        return {"name": self.name, "dim": self.dim, "size": list(self.size), "patch": self.patch}


class EncoderGridDescriptor(Descriptor):
    """The segmenter's encoder features average-pooled to a coarse grid (layout-aware, like conv6).

    Each grid cell's feature vector is L2-normalised before flattening, so every region of the frame
    weighs the same; then the whole vector is normalised.
    """

    needs_features = True

    def __init__(self, segmenter: Segmenter, channels: int, grid: tuple[int, int] = ENCODER_GRID) -> None:
        self.segmenter = segmenter
        self.grid = grid
        self.name = "encoder-grid"
        self.dim = channels * grid[0] * grid[1]

    def describe_batch(self, images: Sequence[Image], features: Tensor | None = None) -> NDArray[np.float32]:
        if features is None:
            features = self.segmenter.run(images).features
            if features is None:
                raise ModelError(f"{self.segmenter.name} exposes no encoder features; use the 'thumbnail' descriptor")
        with torch.inference_mode():
            pooled = F.adaptive_avg_pool2d(features.float(), self.grid)  # (N, F, gh, gw)
            pooled = F.normalize(pooled, dim=1)
            flat = pooled.flatten(1).numpy()
        if flat.shape[1] != self.dim:
            raise ModelError(f"encoder features give {flat.shape[1]} values, expected {self.dim}")
        return l2_normalise(flat)

    def describe_window(
        self, image: Image, window: Window, features: Tensor | None = None
    ) -> tuple[NDArray[np.float32], NDArray[np.bool_]] | None:
        cells = whole_cells(window, self.grid)
        if cells is None:
            return None
        if features is None:
            features = self.segmenter.run([image]).features
            if features is None:
                raise ModelError(f"{self.segmenter.name} exposes no encoder features; use the 'thumbnail' descriptor")
        rows, cols = cells
        fh, fw = features.shape[-2:]
        top, bottom, left, right = query_part(window, cells, self.grid)
        r0, r1 = round(top * fh), max(round(top * fh) + 1, round(bottom * fh))
        c0, c1 = round(left * fw), max(round(left * fw) + 1, round(right * fw))
        with torch.inference_mode():
            part = features[:1, :, r0:r1, c0:c1].float()
            pooled = F.normalize(F.adaptive_avg_pool2d(part, (rows.stop - rows.start, cols.stop - cols.start)), dim=1)
            out = torch.zeros((1, features.shape[1], *self.grid))
            out[:, :, rows, cols] = pooled
            mask = torch.zeros((1, features.shape[1], *self.grid), dtype=torch.bool)
            mask[:, :, rows, cols] = True
        if out[0].numel() != self.dim:
            raise ModelError(f"encoder features give {out[0].numel()} values, expected {self.dim}")
        return l2_normalise(out.flatten(1).numpy())[0], mask.flatten().numpy()

    def info(self) -> dict[str, Any]:
        return {"name": self.name, "dim": self.dim, "grid": list(self.grid), "features": self.segmenter.feature_info}


class TorchScriptDescriptor(Descriptor):
    """A user's TorchScript feature extractor: (N, 3, H, W) -> (N, D) (or a spatial map, flattened)."""

    def __init__(self, path: Path | str) -> None:
        p = Path(path)
        if not p.is_file():
            raise ModelError(f"descriptor file {p} does not exist")
        meta = load_sidecar(p)
        meta.setdefault("class_names", ["a", "b"])  # a descriptor sidecar needs no classes
        meta.setdefault("road_class", 0)
        _, _, _, self.preprocessing = sidecar_preprocessing(meta, str(p))
        try:
            self.module = torch.jit.load(str(p), map_location="cpu").eval()
        except Exception as e:
            raise ModelError(f"{p} is not a loadable TorchScript file: {e}") from e
        self.name = f"torchscript:{p.name}"
        probe = self._forward([np.zeros((*self.preprocessing.input_size(64, 64), 3), np.uint8)])
        self.dim = int(probe.shape[1])

    @torch.inference_mode()
    def _forward(self, images: Sequence[Image]) -> NDArray[np.float32]:
        out = self.module(self.preprocessing.to_tensor([check_image(i) for i in images]))
        return np.asarray(out.flatten(1).float().numpy(), dtype=np.float32)

    def describe_batch(self, images: Sequence[Image], features: Tensor | None = None) -> NDArray[np.float32]:
        return l2_normalise(self._forward(images))


def feature_channels(segmenter: Segmenter) -> int:
    """Channels of the segmenter's encoder features, from one probe forward."""
    pre = segmenter.preprocessing
    h, w = pre.input_size(pre.stride * 2, pre.stride * 2)
    out = segmenter.run([np.zeros((h, w, 3), np.uint8)])
    if out.features is None:
        raise ModelError(f"{segmenter.name} exposes no encoder features; use the 'thumbnail' descriptor")
    return int(out.features.shape[1])


def get_descriptor(name: str, segmenter: Segmenter | None = None) -> Descriptor:
    """A descriptor by name (``thumbnail``, ``encoder-grid``) or a TorchScript file path."""
    if name == "thumbnail":
        return ThumbnailDescriptor()
    if name == "encoder-grid":
        if segmenter is None:
            raise ModelError("the 'encoder-grid' descriptor needs the segmenter whose encoder it pools")
        return EncoderGridDescriptor(segmenter, feature_channels(segmenter))
    if Path(name).suffix in (".pt", ".ts", ".torchscript"):
        return TorchScriptDescriptor(name)
    raise ModelError(f"unknown descriptor {name!r}; valid names: {', '.join(DESCRIPTOR_NAMES)} or a TorchScript file")
